//! The JSON flat-buffer mesh format.
#![no_main]
use libfuzzer_sys::fuzz_target;
use visage::engine::mesh::{MeshFormat, MeshLimits, import};

fuzz_target!(|data: &[u8]| {
    let limits = MeshLimits {
        max_vertices: 20_000,
        max_triangles: 80_000,
    };
    let _ = import(data, MeshFormat::Json, &limits, None);
});
