//! glTF and GLB import (accessors, sparse accessors, data URIs).
#![no_main]
use libfuzzer_sys::fuzz_target;
use visage::engine::mesh::{MeshFormat, MeshLimits, import};

fuzz_target!(|data: &[u8]| {
    let limits = MeshLimits {
        max_vertices: 20_000,
        max_triangles: 80_000,
    };
    let _ = import(data, MeshFormat::Glb, &limits, None);
    let _ = import(data, MeshFormat::Gltf, &limits, Some(0));
});
