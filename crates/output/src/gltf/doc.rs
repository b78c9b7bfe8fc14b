//! A glTF document being written: the typed JSON (`gltf-json`'s [`Root`])
//! and the bytes of its one buffer, with the few kinds of accessor the
//! service writes, and the GLB container.

use super::GltfWriteError;
use gltf::json::accessor::sparse;
use gltf::json::accessor::{ComponentType, GenericComponentType, IndexComponentType, Type};
use gltf::json::buffer::{Target, View};
use gltf::json::validation::{Checked, USize64};
use gltf::json::{Accessor, Buffer, Index, Root};
use serde_json::json;

/// The typed document and its BIN chunk (buffer 0).
#[derive(Debug, Clone, Default)]
pub(super) struct Doc {
    pub(super) root: Root,
    pub(super) bin: Vec<u8>,
}

/// Appends `bytes` to `bin` at a 4-byte boundary and returns the offset.
pub(super) fn push_aligned(bin: &mut Vec<u8>, bytes: &[u8]) -> usize {
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let off = bin.len();
    bin.extend_from_slice(bytes);
    off
}

/// Little-endian f32 bytes.
pub(super) fn f32_bytes(v: impl Iterator<Item = f32>) -> Vec<u8> {
    v.flat_map(f32::to_le_bytes).collect()
}

/// Per-axis bounds of `points`.
pub(super) fn min_max(points: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// A float accessor of `count` elements of `kind` on `view`.
fn float_accessor(view: Option<Index<View>>, count: usize, kind: Type) -> Accessor {
    Accessor {
        buffer_view: view,
        byte_offset: None,
        count: USize64::from(count),
        component_type: Checked::Valid(GenericComponentType(ComponentType::F32)),
        extensions: None,
        extras: Default::default(),
        type_: Checked::Valid(kind),
        min: None,
        max: None,
        name: None,
        normalized: false,
        sparse: None,
    }
}

impl Doc {
    /// Adds a buffer view over `bytes` (appended to the BIN chunk).
    pub(super) fn push_view(&mut self, bytes: &[u8], target: Option<Target>) -> Index<View> {
        let off = push_aligned(&mut self.bin, bytes);
        self.root.push(View {
            buffer: Index::new(0),
            byte_length: USize64::from(bytes.len()),
            byte_offset: Some(USize64::from(off)),
            byte_stride: None,
            name: None,
            target: target.map(Checked::Valid),
            extensions: None,
            extras: Default::default(),
        })
    }

    /// Adds a VEC3 float accessor (vertex data), with its bounds when asked.
    pub(super) fn add_vec3(&mut self, data: &[[f32; 3]], with_bounds: bool) -> Index<Accessor> {
        let view = self.push_view(
            &f32_bytes(data.iter().flatten().copied()),
            Some(Target::ArrayBuffer),
        );
        let mut acc = float_accessor(Some(view), data.len(), Type::Vec3);
        if with_bounds {
            let (lo, hi) = min_max(data);
            acc.min = Some(json!(lo));
            acc.max = Some(json!(hi));
        }
        self.root.push(acc)
    }

    /// Adds a VEC2 float accessor (texture coordinates).
    pub(super) fn add_vec2(&mut self, data: &[[f32; 2]]) -> Index<Accessor> {
        let view = self.push_view(
            &f32_bytes(data.iter().flatten().copied()),
            Some(Target::ArrayBuffer),
        );
        self.root
            .push(float_accessor(Some(view), data.len(), Type::Vec2))
    }

    /// Adds a u32 index accessor.
    pub(super) fn add_indices(&mut self, triangles: &[[u32; 3]]) -> Index<Accessor> {
        let idx: Vec<u8> = triangles
            .iter()
            .flatten()
            .flat_map(|i| i.to_le_bytes())
            .collect();
        let view = self.push_view(&idx, Some(Target::ElementArrayBuffer));
        let mut acc = float_accessor(Some(view), triangles.len() * 3, Type::Scalar);
        acc.component_type = Checked::Valid(GenericComponentType(ComponentType::U32));
        self.root.push(acc)
    }

    /// A morph-target accessor: sparse when fewer than half the vertices
    /// move.
    pub(super) fn add_target(&mut self, deltas: &[[f32; 3]]) -> Index<Accessor> {
        let mut moving: Vec<u32> = (0..deltas.len() as u32)
            .filter(|&i| deltas[i as usize] != [0.0; 3])
            .collect();
        if moving.is_empty() && !deltas.is_empty() {
            // an all-zero target: one explicit zero, since some readers
            // (gltf-rs) refuse an accessor with neither bytes nor sparse values
            moving.push(0);
        }
        if moving.len() * 2 >= deltas.len() {
            return self.add_vec3(deltas, true);
        }
        let (lo, hi) = min_max(deltas);
        let mut acc = float_accessor(None, deltas.len(), Type::Vec3);
        acc.min = Some(json!(lo));
        acc.max = Some(json!(hi));
        if !moving.is_empty() {
            let idx: Vec<u8> = moving.iter().flat_map(|i| i.to_le_bytes()).collect();
            let vals = f32_bytes(moving.iter().flat_map(|&i| deltas[i as usize]));
            let iv = self.push_view(&idx, None);
            let vv = self.push_view(&vals, None);
            acc.sparse = Some(sparse::Sparse {
                count: USize64::from(moving.len()),
                indices: sparse::Indices {
                    buffer_view: iv,
                    byte_offset: USize64(0),
                    component_type: Checked::Valid(IndexComponentType(ComponentType::U32)),
                    extensions: None,
                    extras: Default::default(),
                },
                values: sparse::Values {
                    buffer_view: vv,
                    byte_offset: USize64(0),
                    extensions: None,
                    extras: Default::default(),
                },
                extensions: None,
                extras: Default::default(),
            });
        }
        self.root.push(acc)
    }

    /// A VEC3 accessor of `count` zeros with no bytes (the zero targets of
    /// primitives that are not deformed).
    pub(super) fn add_zero_vec3(&mut self, count: u64) -> Index<Accessor> {
        let mut acc = float_accessor(None, 0, Type::Vec3);
        acc.count = USize64(count);
        acc.min = Some(json!([0.0, 0.0, 0.0]));
        acc.max = Some(json!([0.0, 0.0, 0.0]));
        self.root.push(acc)
    }

    /// Adds a float accessor of `kind` over `v` (animation data), with
    /// scalar bounds when asked.
    pub(super) fn add_floats(&mut self, v: &[f32], kind: Type, bounds: bool) -> Index<Accessor> {
        let width = match kind {
            Type::Vec3 => 3,
            Type::Vec4 => 4,
            _ => 1,
        };
        let view = self.push_view(&f32_bytes(v.iter().copied()), None);
        let mut acc = float_accessor(Some(view), v.len() / width, kind);
        if bounds {
            let lo = v.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            acc.min = Some(json!([lo]));
            acc.max = Some(json!([hi]));
        }
        self.root.push(acc)
    }

    /// The GLB container of this document.
    ///
    /// # Errors
    /// [`GltfWriteError`] when the document does not serialise (an invalid
    /// value kept from a source asset).
    pub(super) fn into_glb(mut self) -> Result<Vec<u8>, GltfWriteError> {
        self.root.buffers = if self.bin.is_empty() {
            Vec::new()
        } else {
            vec![Buffer {
                byte_length: USize64::from(padded(self.bin.len())),
                name: None,
                uri: None,
                extensions: None,
                extras: Default::default(),
            }]
        };
        let json = serde_json::to_vec(&self.root)
            .map_err(|e| GltfWriteError(format!("the document does not serialise: {e}")))?;
        Ok(container(json, &self.bin))
    }
}

/// `n` rounded up to a multiple of 4.
pub(super) fn padded(n: usize) -> usize {
    n.div_ceil(4) * 4
}

/// The GLB container: header, JSON chunk (space-padded), BIN chunk
/// (zero-padded; left out when empty).
pub(super) fn container(mut j: Vec<u8>, bin: &[u8]) -> Vec<u8> {
    while !j.len().is_multiple_of(4) {
        j.push(b' ');
    }
    let mut b = bin.to_vec();
    while !b.len().is_multiple_of(4) {
        b.push(0);
    }
    let total = 12 + 8 + j.len() + if b.is_empty() { 0 } else { 8 + b.len() };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(j.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&j);
    if !b.is_empty() {
        out.extend_from_slice(&(b.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&b);
    }
    out
}
