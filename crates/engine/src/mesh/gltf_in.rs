//! glTF 2.0 import (`.glb`, and `.gltf` with embedded `data:` buffers).
//!
//! **Vertex order.** The uploaded vertex order is every triangle primitive of
//! every mesh reachable from the default scene (or the first scene, or, with
//! no scene, every mesh in document order), visited depth-first in
//! scene-graph order (scene roots in order, children in order), each mesh's
//! primitives in primitive order, each primitive's vertices in accessor order,
//! concatenated. Node transforms are applied, so positions are in scene
//! (world) units. A mesh instanced by several nodes is taken once, at its
//! first instance. Alternatively the caller names one mesh by index.
//!
//! Primitives in `TRIANGLES`, `TRIANGLE_STRIP` and `TRIANGLE_FAN` mode are
//! read (indexed or not); points and lines are skipped. Nothing outside the
//! upload is ever read: a buffer or image with a non-`data:` URI is refused.
//!
//! **Morph targets.** Each primitive's `POSITION` targets are kept, their
//! deltas mapped through the node's linear part into world units, named by
//! the mesh's `extras.targetNames` (`target_{k}` when unnamed). Targets of
//! the same name on different meshes (a head and its separate eyelashes)
//! are one target of the concatenated mesh; vertices of primitives without
//! it do not move in it.

use super::gltf_check::{check_accessor_references, check_images_embedded, gltf_err};
use super::{Mesh, MeshError, MeshLimits, MorphTarget, check_target_room};
use base64::Engine as _;
use gltf::mesh::Mode;

/// Where one primitive's vertices sit in the concatenated vertex order and
/// how to map them back into the asset.
#[derive(Debug, Clone)]
pub struct PrimitiveSlot {
    /// glTF mesh index.
    pub mesh: usize,
    /// Primitive index within the mesh.
    pub primitive: usize,
    /// First vertex of this primitive in the concatenated order.
    pub offset: usize,
    /// Vertex count of this primitive.
    pub count: usize,
    /// Node-to-world matrix (column-major 4×4) applied at import.
    pub world: [[f64; 4]; 4],
}

/// The parsed source asset, kept so outputs can be written back into it.
#[derive(Debug, Clone)]
pub struct GltfSource {
    /// The original glTF JSON document.
    pub json: serde_json::Value,
    /// Buffer contents, by buffer index (GLB BIN chunk and decoded `data:` URIs).
    pub buffers: Vec<Vec<u8>>,
    /// The primitives that make up the mesh, in vertex order.
    pub primitives: Vec<PrimitiveSlot>,
    /// Per glTF mesh with morph targets, which of [`Mesh::morph_targets`]
    /// each of its own targets is.
    pub targets: Vec<MeshTargets>,
}

/// One glTF mesh's morph targets as indices into the imported mesh's
/// [`Mesh::morph_targets`], in the glTF mesh's own target order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MeshTargets {
    /// glTF mesh index.
    pub mesh: usize,
    /// Per target of that mesh, its index in [`Mesh::morph_targets`].
    pub targets: Vec<usize>,
}

/// Decodes a `data:[mime];base64,...` URI.
pub(crate) fn decode_data_uri(uri: &str) -> Option<Vec<u8>> {
    let rest = uri.strip_prefix("data:")?;
    let (meta, data) = rest.split_once(',')?;
    if !meta.ends_with(";base64") {
        return None;
    }
    base64::engine::general_purpose::STANDARD
        .decode(data.trim())
        .ok()
}

fn mat_mul(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    // column-major: (a·b)[c][r] = Σ_k a[k][r]·b[c][k]
    let mut out = [[0.0; 4]; 4];
    for c in 0..4 {
        for r in 0..4 {
            out[c][r] = (0..4).map(|k| a[k][r] * b[c][k]).sum();
        }
    }
    out
}

/// Applies a column-major affine matrix to a point.
pub(crate) fn transform_point(m: &[[f64; 4]; 4], p: [f64; 3]) -> [f64; 3] {
    let mut out = [0.0; 3];
    for (r, o) in out.iter_mut().enumerate() {
        *o = m[0][r] * p[0] + m[1][r] * p[1] + m[2][r] * p[2] + m[3][r];
    }
    out
}

/// Identity 4×4.
pub const IDENTITY: [[f64; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// Parses a GLB or glTF upload into a [`Mesh`] and its [`GltfSource`].
///
/// # Errors
/// [`MeshError::Parse`] for malformed files, [`MeshError::Unsupported`] for
/// external URIs or missing positions, [`MeshError::TooLarge`] past limits.
pub fn parse(
    bytes: &[u8],
    limits: &MeshLimits,
    only_mesh: Option<usize>,
) -> Result<(Mesh, GltfSource), MeshError> {
    let (json, gltf) = document(bytes)?;
    let buffers = embedded_buffers(&gltf)?;
    check_images_embedded(&gltf)?;
    let order = mesh_order(&gltf, only_mesh)?;
    let mut out = Assembled::default();
    for (mesh_index, world) in order {
        let Some(gmesh) = gltf.meshes().nth(mesh_index) else {
            continue;
        };
        for prim in gmesh.primitives() {
            if matches!(
                prim.mode(),
                Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
            ) {
                let names = target_names(&json, mesh_index);
                out.add_primitive(&prim, (mesh_index, &names), world, &buffers, limits)?;
            }
        }
    }
    let Assembled {
        mut mesh,
        uvs,
        any_uv,
        primitives,
        targets,
        ..
    } = out;
    if any_uv {
        mesh.uvs = Some(uvs);
    }
    let n = mesh.positions.len();
    for t in &mut mesh.morph_targets {
        t.deltas.resize(n, [0.0; 3]);
    }
    Ok((
        mesh,
        GltfSource {
            json,
            buffers,
            primitives,
            targets,
        },
    ))
}

/// The document as JSON (kept for round trips) and as parsed by the `gltf`
/// crate, its references checked first: gltf-json's validation indexes a
/// primitive's POSITION accessor without a bounds check (it panics on a
/// dangling index).
fn document(bytes: &[u8]) -> Result<(serde_json::Value, gltf::Gltf), MeshError> {
    let json_bytes: Vec<u8> = if bytes.starts_with(b"glTF") {
        gltf::binary::Glb::from_slice(bytes)
            .map_err(|e| gltf_err(e.to_string()))?
            .json
            .into_owned()
    } else {
        bytes.to_vec()
    };
    let json: serde_json::Value =
        serde_json::from_slice(&json_bytes).map_err(|e| gltf_err(e.to_string()))?;
    check_accessor_references(&json)?;
    let gltf = std::panic::catch_unwind(|| gltf::Gltf::from_slice(bytes))
        .map_err(|_| gltf_err("the glTF parser rejected the document's references"))?
        .map_err(|e| gltf_err(e.to_string()))?;
    Ok((json, gltf))
}

/// Every buffer's bytes: the GLB BIN chunk or a `data:` URI; a file or URL
/// is refused (the service never reads them).
fn embedded_buffers(gltf: &gltf::Gltf) -> Result<Vec<Vec<u8>>, MeshError> {
    let mut buffers = Vec::new();
    for buffer in gltf.buffers() {
        let data = match buffer.source() {
            gltf::buffer::Source::Bin => gltf
                .blob
                .clone()
                .ok_or_else(|| gltf_err(format!("buffer {} refers to a missing GLB BIN chunk", buffer.index())))?,
            gltf::buffer::Source::Uri(uri) => decode_data_uri(uri).ok_or_else(|| {
                MeshError::Unsupported(format!(
                    "buffers[{}] has uri '{}', which is not an embedded base64 data: URI; embed buffers (GLB or data: URIs), the service never reads files or URLs",
                    buffer.index(),
                    uri.chars().take(80).collect::<String>()
                ))
            })?,
        };
        if data.len() < buffer.length() {
            return Err(gltf_err(format!(
                "buffers[{}] declares {} bytes but holds {}",
                buffer.index(),
                buffer.length(),
                data.len()
            )));
        }
        buffers.push(data);
    }
    Ok(buffers)
}

/// A column-major 4×4 transform.
type Matrix = [[f64; 4]; 4];

/// Which meshes, in which order, with which world matrix: the default
/// scene depth-first (a mesh used twice counts once), or every mesh without
/// a scene; `only_mesh` takes that one mesh.
fn mesh_order(
    gltf: &gltf::Gltf,
    only_mesh: Option<usize>,
) -> Result<Vec<(usize, Matrix)>, MeshError> {
    let mut order: Vec<(usize, Matrix)> = Vec::new();
    let mut seen = vec![false; gltf.meshes().len()];
    let scene = gltf.default_scene().or_else(|| gltf.scenes().next());
    if let Some(scene) = scene {
        let mut stack: Vec<(gltf::Node, [[f64; 4]; 4], usize)> = scene
            .nodes()
            .map(|n| (n, IDENTITY, 0))
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect();
        while let Some((node, parent, depth)) = stack.pop() {
            if depth > 64 {
                return Err(gltf_err("the node hierarchy is deeper than 64 levels"));
            }
            let local = node.transform().matrix().map(|c| c.map(f64::from));
            let world = mat_mul(&parent, &local);
            if let Some(mesh) = node.mesh()
                && !seen[mesh.index()]
            {
                seen[mesh.index()] = true;
                order.push((mesh.index(), world));
            }
            for child in node.children().collect::<Vec<_>>().into_iter().rev() {
                stack.push((child, world, depth + 1));
            }
        }
    } else {
        order = (0..gltf.meshes().len()).map(|i| (i, IDENTITY)).collect();
    }
    if let Some(m) = only_mesh {
        if m >= gltf.meshes().len() {
            return Err(MeshError::Unsupported(format!(
                "gltf_mesh = {m} is not a mesh of this asset, which has {} meshes",
                gltf.meshes().len()
            )));
        }
        let world = order
            .iter()
            .find(|(i, _)| *i == m)
            .map(|o| o.1)
            .unwrap_or(IDENTITY);
        order = vec![(m, world)];
    }
    Ok(order)
}

/// The mesh being assembled from the asset's triangle primitives.
#[derive(Default)]
struct Assembled {
    mesh: Mesh,
    uvs: Vec<[f32; 2]>,
    any_uv: bool,
    primitives: Vec<PrimitiveSlot>,
    targets: Vec<MeshTargets>,
}

/// A glTF mesh's `extras.targetNames`, as far as they are strings.
fn target_names(json: &serde_json::Value, mesh: usize) -> Vec<Option<String>> {
    json["meshes"][mesh]["extras"]["targetNames"]
        .as_array()
        .map(|a| a.iter().map(|v| v.as_str().map(str::to_string)).collect())
        .unwrap_or_default()
}

/// Applies the linear part of a column-major affine matrix to a delta.
fn transform_delta(m: &[[f64; 4]; 4], d: [f32; 3]) -> [f32; 3] {
    let d = d.map(f64::from);
    [0, 1, 2].map(|r| (m[0][r] * d[0] + m[1][r] * d[1] + m[2][r] * d[2]) as f32)
}

/// A primitive's index list as triangles (strips and fans unrolled,
/// counter-clockwise kept).
fn triangles_of(mode: Mode, idx: &[u32]) -> Vec<[u32; 3]> {
    let mut tris: Vec<[u32; 3]> = Vec::new();
    match mode {
        Mode::Triangles => {
            for c in idx.chunks_exact(3) {
                tris.push([c[0], c[1], c[2]]);
            }
        }
        Mode::TriangleStrip => {
            for k in 2..idx.len() {
                if k % 2 == 0 {
                    tris.push([idx[k - 2], idx[k - 1], idx[k]]);
                } else {
                    tris.push([idx[k - 1], idx[k - 2], idx[k]]);
                }
            }
        }
        _ => {
            for k in 2..idx.len() {
                tris.push([idx[0], idx[k - 1], idx[k]]);
            }
        }
    }
    tris
}

impl Assembled {
    /// Which of the mesh's targets each of glTF mesh `mesh`'s `k` targets
    /// is (made on its first primitive: by name, a name repeated within the
    /// mesh made unique with `.{j}`).
    fn mesh_targets(
        &mut self,
        mesh: usize,
        k: usize,
        names: &[Option<String>],
    ) -> Result<Vec<usize>, MeshError> {
        if let Some(m) = self.targets.iter().find(|m| m.mesh == mesh) {
            if m.targets.len() != k {
                return Err(gltf_err(format!(
                    "the primitives of meshes[{mesh}] have {} and {k} morph targets; glTF requires the same count",
                    m.targets.len()
                )));
            }
            return Ok(m.targets.clone());
        }
        let mut own: Vec<usize> = Vec::with_capacity(k);
        for j in 0..k {
            let mut name = names
                .get(j)
                .cloned()
                .flatten()
                .unwrap_or_else(|| format!("target_{j}"));
            let taken = |name: &str, own: &[usize], all: &[MorphTarget]| {
                own.iter().any(|&g| all[g].name == name)
            };
            if taken(&name, &own, &self.mesh.morph_targets) {
                name = format!("{name}.{j}");
            }
            let g = match self.mesh.morph_targets.iter().position(|t| t.name == name) {
                Some(g) => g,
                None => {
                    self.mesh.morph_targets.push(MorphTarget {
                        name,
                        deltas: Vec::new(),
                    });
                    self.mesh.morph_targets.len() - 1
                }
            };
            own.push(g);
        }
        self.targets.push(MeshTargets {
            mesh,
            targets: own.clone(),
        });
        Ok(own)
    }

    /// Appends a primitive's morph targets (world units) for its vertices
    /// `offset..offset + count`, their room checked before any is read.
    fn add_targets(
        &mut self,
        morphs: Vec<Option<gltf::mesh::util::ReadPositions<'_>>>,
        (mesh, names): (usize, &[Option<String>]),
        world: &[[f64; 4]; 4],
        (offset, count): (usize, usize),
    ) -> Result<(), MeshError> {
        if morphs.is_empty() {
            return Ok(());
        }
        check_target_room(morphs.len(), offset + count)?;
        let own = self.mesh_targets(mesh, morphs.len(), names)?;
        check_target_room(self.mesh.morph_targets.len(), offset + count)?;
        for (positions, g) in morphs.into_iter().zip(own) {
            let t = &mut self.mesh.morph_targets[g].deltas;
            t.resize(offset, [0.0; 3]);
            if let Some(p) = positions {
                t.extend(p.take(count).map(|d| transform_delta(world, d)));
            }
            t.resize(offset + count, [0.0; 3]);
        }
        Ok(())
    }

    /// Appends one triangle primitive in world units, its limits checked
    /// before its data is read.
    fn add_primitive(
        &mut self,
        prim: &gltf::Primitive<'_>,
        (mesh_index, names): (usize, &[Option<String>]),
        world: [[f64; 4]; 4],
        buffers: &[Vec<u8>],
        limits: &MeshLimits,
    ) -> Result<(), MeshError> {
        let mode = prim.mode();
        let mesh = &mut self.mesh;
        let reader = prim.reader(|b| buffers.get(b.index()).map(|v| v.as_slice()));
        let Some(pos) = reader.read_positions() else {
            return Err(MeshError::Unsupported(format!(
                "meshes[{mesh_index}].primitives[{}] has no readable float POSITION attribute",
                prim.index()
            )));
        };
        let offset = mesh.positions.len();
        let count = pos.len();
        if offset.saturating_add(count) > limits.max_vertices {
            return Err(MeshError::TooLarge {
                what: "vertices",
                count: offset.saturating_add(count),
                limit: limits.max_vertices,
            });
        }
        // the index count decides the triangles: check it before a single
        // index is read (a sparse accessor can declare any count without
        // bytes behind it)
        if let Some(acc) = prim.indices() {
            let n = acc.count();
            let tris = match mode {
                Mode::Triangles => n / 3,
                _ => n.saturating_sub(2),
            };
            if mesh.triangles.len().saturating_add(tris) > limits.max_triangles {
                return Err(MeshError::TooLarge {
                    what: "triangles",
                    count: mesh.triangles.len().saturating_add(tris),
                    limit: limits.max_triangles,
                });
            }
        }
        mesh.positions
            .extend(pos.map(|p| transform_point(&world, p.map(f64::from))));
        match reader.read_tex_coords(0) {
            Some(tc) => {
                self.any_uv = true;
                self.uvs.extend(tc.into_f32().take(count));
                self.uvs.resize(offset + count, [0.0, 0.0]);
            }
            None => self.uvs.resize(offset + count, [0.0, 0.0]),
        }
        let idx: Vec<u32> = match reader.read_indices() {
            Some(i) => i.into_u32().collect(),
            None => (0..count as u32).collect(),
        };
        let first_tri = mesh.triangles.len();
        let tris = triangles_of(mode, &idx);
        if first_tri + tris.len() > limits.max_triangles {
            return Err(MeshError::TooLarge {
                what: "triangles",
                count: first_tri + tris.len(),
                limit: limits.max_triangles,
            });
        }
        for (t, tri) in tris.iter().enumerate() {
            for (corner, &i) in tri.iter().enumerate() {
                if i as usize >= count {
                    return Err(MeshError::IndexOutOfRange {
                        triangle: first_tri + t,
                        corner,
                        index: u64::from(i),
                        vertex_count: count,
                    });
                }
            }
            mesh.triangles.push(tri.map(|i| i + offset as u32));
        }
        let morphs = reader.read_morph_targets().map(|t| t.0).collect();
        self.add_targets(morphs, (mesh_index, names), &world, (offset, count))?;
        self.primitives.push(PrimitiveSlot {
            mesh: mesh_index,
            primitive: prim.index(),
            offset,
            count,
            world,
        });
        Ok(())
    }
}
