//! JSON flat buffers: `{"positions": [x0,y0,z0, ...], "indices": [i0,i1,i2, ...], "uvs": [u0,v0, ...]}`.
//!
//! Positions are in mesh units (y up); indices are 0-based, three per
//! triangle; `uvs` is optional (two per vertex, glTF convention);
//! `morph_targets` is optional: `[{"name", "positions": [dx0,dy0,dz0, ...]}]`,
//! each target's displacements from the neutral at weight 1, as glTF's
//! `POSITION` targets.

use super::{Mesh, MeshError, MeshLimits, MorphTarget, check_target_room};
use serde::{Deserialize, Serialize};

/// The flat-buffer form of a mesh, as it appears in request bodies.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FlatMesh {
    /// `3·#V` coordinates, mesh units.
    pub positions: Vec<f64>,
    /// `3·#F` zero-based vertex indices.
    pub indices: Vec<u64>,
    /// Optional `2·#V` texture coordinates.
    #[serde(default)]
    pub uvs: Option<Vec<f32>>,
    /// Optional morph targets (blendshapes).
    #[serde(default)]
    pub morph_targets: Option<Vec<FlatTarget>>,
}

/// One morph target in flat-buffer form.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FlatTarget {
    /// The target's name (e.g. ARKit's `jawOpen`).
    pub name: String,
    /// `3·#V` displacements from the neutral at weight 1, mesh units.
    pub positions: Vec<f64>,
}

/// The flat targets as [`MorphTarget`]s over `n` vertices, lengths and
/// counts checked.
fn targets(flat: Option<Vec<FlatTarget>>, n: usize) -> Result<Vec<MorphTarget>, MeshError> {
    let flat = flat.unwrap_or_default();
    check_target_room(flat.len(), n)?;
    flat.into_iter()
        .map(|t| {
            if t.positions.len() != 3 * n {
                return Err(MeshError::BadLength {
                    field: "morph_targets[].positions",
                    len: t.positions.len(),
                    multiple: 3 * n,
                });
            }
            Ok(MorphTarget {
                name: t.name,
                deltas: t
                    .positions
                    .chunks_exact(3)
                    .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32])
                    .collect(),
            })
        })
        .collect()
}

impl FlatMesh {
    /// Converts to a [`Mesh`], checking lengths, index ranges and limits.
    ///
    /// # Errors
    /// [`MeshError::BadLength`], [`MeshError::TooLarge`],
    /// [`MeshError::IndexOutOfRange`] (naming `indices[k]`'s triangle and
    /// corner) or a validation error.
    pub fn into_mesh(self, limits: &MeshLimits) -> Result<Mesh, MeshError> {
        if !self.positions.len().is_multiple_of(3) {
            return Err(MeshError::BadLength {
                field: "positions",
                len: self.positions.len(),
                multiple: 3,
            });
        }
        if !self.indices.len().is_multiple_of(3) {
            return Err(MeshError::BadLength {
                field: "indices",
                len: self.indices.len(),
                multiple: 3,
            });
        }
        let n = self.positions.len() / 3;
        if n > limits.max_vertices {
            return Err(MeshError::TooLarge {
                what: "vertices",
                count: n,
                limit: limits.max_vertices,
            });
        }
        let positions: Vec<[f64; 3]> = self
            .positions
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let mut triangles = Vec::with_capacity(self.indices.len() / 3);
        for (t, c) in self.indices.chunks_exact(3).enumerate() {
            let mut tri = [0u32; 3];
            for k in 0..3 {
                if c[k] >= n as u64 {
                    return Err(MeshError::IndexOutOfRange {
                        triangle: t,
                        corner: k,
                        index: c[k],
                        vertex_count: n,
                    });
                }
                tri[k] = c[k] as u32;
            }
            triangles.push(tri);
        }
        let uvs = match self.uvs {
            None => None,
            Some(u) if u.len() == 2 * n => Some(u.chunks_exact(2).map(|c| [c[0], c[1]]).collect()),
            Some(u) => {
                return Err(MeshError::BadLength {
                    field: "uvs",
                    len: u.len(),
                    multiple: 2 * n,
                });
            }
        };
        let mesh = Mesh {
            positions,
            triangles,
            uvs,
            morph_targets: targets(self.morph_targets, n)?,
        };
        mesh.validate(limits)?;
        Ok(mesh)
    }
}

/// Parses a JSON flat-buffer document.
///
/// # Errors
/// [`MeshError::Parse`] with serde's line and column, or a validation error.
pub fn parse(bytes: &[u8], limits: &MeshLimits) -> Result<Mesh, MeshError> {
    let flat: FlatMesh = serde_json::from_slice(bytes).map_err(|e| MeshError::Parse {
        format: "JSON",
        message: e.to_string(),
    })?;
    flat.into_mesh(limits)
}
