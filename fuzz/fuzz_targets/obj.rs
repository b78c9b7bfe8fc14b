//! OBJ import: any bytes give a mesh or an error, never a panic or a huge
//! allocation.
#![no_main]
use libfuzzer_sys::fuzz_target;
use visage::engine::mesh::{MeshFormat, MeshLimits, import};

fuzz_target!(|data: &[u8]| {
    let limits = MeshLimits {
        max_vertices: 20_000,
        max_triangles: 80_000,
    };
    let _ = import(data, MeshFormat::Obj, &limits, None);
});
