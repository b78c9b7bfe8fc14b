//! Indexed triangle meshes: the [`Mesh`] type, validation, import and welding.
//!
//! Shapes use a fixed vocabulary: `V` is `#V×3` positions in mesh units (y up,
//! the face looking down +Z), `F` is `#F×3` vertex indices, counter-clockwise
//! seen from outside.
//!
//! Import keeps the uploader's vertex order exactly: vertex `i` of a [`Mesh`]
//! is the `i`-th `v` line of an OBJ, the `i`-th position of a JSON buffer, or
//! the `i`-th vertex of the concatenated glTF primitives (see [`gltf_in`]).
//! Feature indices always count in that order.

mod gltf_check;
pub mod gltf_in;
pub mod json;
pub mod obj;
pub mod procedural;
pub mod weld;

use thiserror::Error;

/// An indexed triangle mesh in the uploader's vertex order.
#[derive(Debug, Clone, Default)]
pub struct Mesh {
    /// `#V×3` positions in mesh units (y up).
    pub positions: Vec<[f64; 3]>,
    /// `#F×3` vertex indices, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
    /// Optional `#V×2` texture coordinates (glTF convention: v down from the
    /// top of the texture). Where the source stores UVs per corner (OBJ), the
    /// first corner that names a vertex gives its UV.
    pub uvs: Option<Vec<[f32; 2]>>,
    /// The avatar's own morph targets (blendshapes), in upload order; empty
    /// for OBJ uploads and meshes without targets.
    pub morph_targets: Vec<MorphTarget>,
}

/// One morph target (blendshape) of an uploaded mesh: a name and, per
/// vertex in upload order, its displacement from the neutral at weight 1
/// (mesh units, y up; glTF's `POSITION` target, in world units).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MorphTarget {
    /// The target's name (glTF `mesh.extras.targetNames`, or the JSON
    /// `name`); `target_{k}` when the upload names none.
    pub name: String,
    /// `#V` displacements, mesh units.
    pub deltas: Vec<[f32; 3]>,
}

/// Most morph targets a mesh may carry.
pub(crate) const MAX_MORPH_TARGETS: usize = 256;
/// Most target displacements (targets × vertices) a mesh may carry: 16.8 M,
/// about 200 MB as f32.
pub(crate) const MAX_TARGET_VALUES: usize = 1 << 24;
/// Longest morph-target name, bytes.
pub(crate) const MAX_TARGET_NAME: usize = 256;

/// Size limits applied while importing, chosen by the caller (the service
/// passes its configured limits).
#[derive(Debug, Clone, Copy)]
pub struct MeshLimits {
    /// Largest accepted vertex count.
    pub max_vertices: usize,
    /// Largest accepted triangle count.
    pub max_triangles: usize,
}

impl Default for MeshLimits {
    fn default() -> Self {
        Self {
            max_vertices: 2_000_000,
            max_triangles: 4_000_000,
        }
    }
}

/// Why a mesh was refused. Every variant names the place at fault; the
/// service maps all of them to 422 except [`MeshError::TooLarge`] (413) and
/// [`MeshError::Parse`] (400).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MeshError {
    /// The mesh has no vertices or no triangles.
    #[error("the mesh is empty: it has {vertices} vertices and {triangles} triangles")]
    Empty {
        /// vertex count found
        vertices: usize,
        /// triangle count found
        triangles: usize,
    },
    /// More vertices or triangles than the caller allows.
    #[error("the mesh has {count} {what}, more than the limit of {limit}")]
    TooLarge {
        /// "vertices" or "triangles"
        what: &'static str,
        /// count found (or a lower bound on it)
        count: usize,
        /// the limit
        limit: usize,
    },
    /// A coordinate is NaN or infinite.
    #[error("vertex {vertex} has a non-finite {axis} coordinate ({value})")]
    NonFinite {
        /// vertex index in upload order
        vertex: usize,
        /// "x", "y" or "z"
        axis: &'static str,
        /// the value as text
        value: String,
    },
    /// A triangle names a vertex that does not exist.
    #[error(
        "triangle {triangle} corner {corner} = {index} is not a vertex of a {vertex_count}-vertex mesh"
    )]
    IndexOutOfRange {
        /// triangle index
        triangle: usize,
        /// corner 0, 1 or 2
        corner: usize,
        /// the offending index
        index: u64,
        /// number of vertices
        vertex_count: usize,
    },
    /// A flat buffer whose length is not a multiple of its tuple size.
    #[error("{field} has {len} numbers, which is not a multiple of {multiple}")]
    BadLength {
        /// the field ("positions", "indices", "uvs")
        field: &'static str,
        /// its length
        len: usize,
        /// required multiple
        multiple: usize,
    },
    /// The file could not be parsed.
    #[error("{format} parse error: {message}")]
    Parse {
        /// "OBJ", "glTF" or "JSON"
        format: &'static str,
        /// what and where
        message: String,
    },
    /// The file is well-formed but uses something this service does not read
    /// (external URIs, unsupported primitive modes, compressed attributes).
    #[error("{0}")]
    Unsupported(String),
}

impl Mesh {
    /// Checks finiteness, index ranges and limits. Zero-area triangles are
    /// legal here (the operators drop them and count them).
    ///
    /// # Errors
    /// The first problem found, naming the vertex or triangle.
    pub fn validate(&self, limits: &MeshLimits) -> Result<(), MeshError> {
        if self.positions.len() > limits.max_vertices {
            return Err(MeshError::TooLarge {
                what: "vertices",
                count: self.positions.len(),
                limit: limits.max_vertices,
            });
        }
        if self.triangles.len() > limits.max_triangles {
            return Err(MeshError::TooLarge {
                what: "triangles",
                count: self.triangles.len(),
                limit: limits.max_triangles,
            });
        }
        if self.positions.is_empty() || self.triangles.is_empty() {
            return Err(MeshError::Empty {
                vertices: self.positions.len(),
                triangles: self.triangles.len(),
            });
        }
        for (vertex, p) in self.positions.iter().enumerate() {
            for (k, axis) in ["x", "y", "z"].iter().enumerate() {
                if !p[k].is_finite() {
                    return Err(MeshError::NonFinite {
                        vertex,
                        axis,
                        value: p[k].to_string(),
                    });
                }
            }
        }
        let n = self.positions.len();
        for (triangle, t) in self.triangles.iter().enumerate() {
            for (corner, &index) in t.iter().enumerate() {
                if index as usize >= n {
                    return Err(MeshError::IndexOutOfRange {
                        triangle,
                        corner,
                        index: u64::from(index),
                        vertex_count: n,
                    });
                }
            }
        }
        if let Some(uvs) = &self.uvs
            && uvs.len() != n
        {
            return Err(MeshError::BadLength {
                field: "uvs",
                len: uvs.len() * 2,
                multiple: 2 * n,
            });
        }
        self.validate_targets()
    }

    /// Checks the morph targets: counts within [`MAX_MORPH_TARGETS`] and
    /// [`MAX_TARGET_VALUES`], one displacement per vertex, finite values,
    /// names of at most [`MAX_TARGET_NAME`] bytes.
    ///
    /// # Errors
    /// [`MeshError::TooLarge`], [`MeshError::BadLength`] or
    /// [`MeshError::Unsupported`] naming the target.
    pub(crate) fn validate_targets(&self) -> Result<(), MeshError> {
        check_target_room(self.morph_targets.len(), self.positions.len())?;
        let n = self.positions.len();
        for (k, t) in self.morph_targets.iter().enumerate() {
            if t.deltas.len() != n {
                return Err(MeshError::BadLength {
                    field: "morph_targets",
                    len: 3 * t.deltas.len(),
                    multiple: 3 * n,
                });
            }
            if t.name.len() > MAX_TARGET_NAME {
                return Err(MeshError::Unsupported(format!(
                    "morph target {k}'s name is {} bytes, longer than {MAX_TARGET_NAME}",
                    t.name.len()
                )));
            }
            if let Some(v) = t
                .deltas
                .iter()
                .position(|d| d.iter().any(|x| !x.is_finite()))
            {
                return Err(MeshError::Unsupported(format!(
                    "morph target {k} ('{}') has a non-finite displacement at vertex {v}",
                    t.name
                )));
            }
        }
        Ok(())
    }

    /// Axis-aligned bounding box `(min, max)` of all vertices, in mesh units.
    pub fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        bounds(&self.positions)
    }

    /// Length of the bounding-box diagonal, in mesh units.
    pub fn diagonal(&self) -> f64 {
        let (lo, hi) = self.bounds();
        crate::geom::norm(crate::geom::sub(hi, lo))
    }

    /// Area-weighted vertex normals for `positions` (same length as
    /// `self.positions`) on this mesh's triangles; unit length, `[0, 0, 1]`
    /// for a vertex no non-degenerate triangle touches.
    pub fn vertex_normals(&self, positions: &[[f64; 3]]) -> Vec<[f32; 3]> {
        use crate::geom::{cross, normalize_or, sub};
        let mut acc = vec![[0.0f64; 3]; positions.len()];
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| i as usize);
            let n = cross(
                sub(positions[b], positions[a]),
                sub(positions[c], positions[a]),
            );
            for v in [a, b, c] {
                for k in 0..3 {
                    acc[v][k] += n[k];
                }
            }
        }
        // Seam copies (identical positions) share one normal, so welded
        // seams do not show a crease.
        let mut by_pos: std::collections::HashMap<[u64; 3], [f64; 3]> =
            std::collections::HashMap::new();
        for (p, n) in positions.iter().zip(&acc) {
            let e = by_pos.entry(p.map(f64::to_bits)).or_insert([0.0; 3]);
            for k in 0..3 {
                e[k] += n[k];
            }
        }
        positions
            .iter()
            .map(|p| normalize_or(by_pos[&p.map(f64::to_bits)], [0.0, 0.0, 1.0]).map(|x| x as f32))
            .collect()
    }
}

/// Refuses `targets` morph targets over `vertices` vertices past
/// [`MAX_MORPH_TARGETS`] or [`MAX_TARGET_VALUES`], before any is read.
///
/// # Errors
/// [`MeshError::TooLarge`].
pub(crate) fn check_target_room(targets: usize, vertices: usize) -> Result<(), MeshError> {
    if targets > MAX_MORPH_TARGETS {
        return Err(MeshError::TooLarge {
            what: "morph targets",
            count: targets,
            limit: MAX_MORPH_TARGETS,
        });
    }
    let values = targets.saturating_mul(vertices);
    if values > MAX_TARGET_VALUES {
        return Err(MeshError::TooLarge {
            what: "morph-target displacements (targets × vertices)",
            count: values,
            limit: MAX_TARGET_VALUES,
        });
    }
    Ok(())
}

/// Bounding box of a point set; `([0;3],[0;3])` when empty.
pub fn bounds(points: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    if points.is_empty() {
        return ([0.0; 3], [0.0; 3]);
    }
    (lo, hi)
}

/// The formats [`import`] understands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshFormat {
    /// Wavefront OBJ text.
    Obj,
    /// Binary glTF 2.0.
    Glb,
    /// glTF 2.0 JSON with embedded (`data:`) buffers.
    Gltf,
    /// `{"positions": [...], "indices": [...]}` flat buffers.
    Json,
}

impl MeshFormat {
    /// Picks the format from a content type when it is specific, else from
    /// the first bytes (GLB magic `glTF`, a JSON object with `"asset"` for
    /// glTF, another JSON object for flat buffers, anything else as OBJ).
    pub fn detect(content_type: Option<&str>, bytes: &[u8]) -> MeshFormat {
        let ct = content_type
            .map(|c| {
                c.split(';')
                    .next()
                    .unwrap_or("")
                    .trim()
                    .to_ascii_lowercase()
            })
            .unwrap_or_default();
        match ct.as_str() {
            "model/gltf-binary" => return MeshFormat::Glb,
            "model/gltf+json" => return MeshFormat::Gltf,
            "model/obj" | "text/x-obj" => return MeshFormat::Obj,
            _ => {}
        }
        if bytes.starts_with(b"glTF") {
            return MeshFormat::Glb;
        }
        let head = bytes
            .iter()
            .skip_while(|b| b.is_ascii_whitespace())
            .take(1)
            .next();
        if head == Some(&b'{') {
            let probe = &bytes[..bytes.len().min(1 << 16)];
            if probe.windows(7).any(|w| w == b"\"asset\"") {
                return MeshFormat::Gltf;
            }
            return MeshFormat::Json;
        }
        MeshFormat::Obj
    }
}

/// What an import produced: the mesh, plus the parsed glTF asset when the
/// source was glTF (so outputs can replace positions inside the same asset).
#[derive(Debug, Clone)]
pub struct Imported {
    /// The mesh in upload order.
    pub mesh: Mesh,
    /// The source asset, for glTF and GLB uploads.
    pub gltf: Option<gltf_in::GltfSource>,
}

/// Imports `bytes` in `format`, then validates against `limits`.
///
/// `gltf_mesh` names a single glTF mesh (by index) instead of every mesh in
/// the default scene; it is ignored for other formats.
///
/// # Errors
/// A [`MeshError`] naming what and where.
pub fn import(
    bytes: &[u8],
    format: MeshFormat,
    limits: &MeshLimits,
    gltf_mesh: Option<usize>,
) -> Result<Imported, MeshError> {
    let imported = match format {
        MeshFormat::Obj => Imported {
            mesh: obj::parse(bytes, limits)?,
            gltf: None,
        },
        MeshFormat::Json => Imported {
            mesh: json::parse(bytes, limits)?,
            gltf: None,
        },
        MeshFormat::Glb | MeshFormat::Gltf => {
            let (mesh, source) = gltf_in::parse(bytes, limits, gltf_mesh)?;
            Imported {
                mesh,
                gltf: Some(source),
            }
        }
    };
    imported.mesh.validate(limits)?;
    Ok(imported)
}
