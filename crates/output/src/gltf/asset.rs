//! The documents frames are written into: our own mesh's, or the uploaded
//! asset with the deformed primitives re-pointed; the head-pose root node;
//! and dropping what nothing references any more.

use super::GltfWriteError;
use super::doc::{Doc, push_aligned};
use gltf::json::material::{PbrBaseColorFactor, PbrMetallicRoughness, StrengthFactor};
use gltf::json::mesh::{Mode, Primitive, Semantic};
use gltf::json::scene::UnitQuaternion;
use gltf::json::validation::{Checked, USize64};
use gltf::json::{Index, Material, Node, Root, Scene};
use std::collections::BTreeMap;
use visage_engine::mesh::Mesh;
use visage_engine::mesh::gltf_in::{GltfSource, IDENTITY, PrimitiveSlot};

/// The single primitive of a [`mesh_doc`] document.
pub(super) fn own_slot(n: usize) -> PrimitiveSlot {
    PrimitiveSlot {
        mesh: 0,
        primitive: 0,
        offset: 0,
        count: n,
        world: IDENTITY,
    }
}

/// A document of `mesh` at `positions`: normals recomputed, the mesh's UVs,
/// u32 indices, and a non-metal skin material (without one, loaders fall
/// back to white metal).
pub(super) fn mesh_doc(mesh: &Mesh, positions: &[[f64; 3]]) -> Doc {
    let pos: Vec<[f32; 3]> = positions.iter().map(|p| p.map(|x| x as f32)).collect();
    let nrm = mesh.vertex_normals(positions);
    let mut doc = Doc::default();
    doc.root.asset.generator = Some("visage".into());
    let pa = doc.add_vec3(&pos, true);
    let na = doc.add_vec3(&nrm, false);
    let mut attributes = BTreeMap::new();
    attributes.insert(Checked::Valid(Semantic::Positions), pa);
    attributes.insert(Checked::Valid(Semantic::Normals), na);
    if let Some(uvs) = &mesh.uvs {
        let ta = doc.add_vec2(uvs);
        attributes.insert(Checked::Valid(Semantic::TexCoords(0)), ta);
    }
    let ia = doc.add_indices(&mesh.triangles);
    let material = doc.root.push(Material {
        name: Some("skin".into()),
        pbr_metallic_roughness: PbrMetallicRoughness {
            base_color_factor: PbrBaseColorFactor([0.80, 0.62, 0.52, 1.0]),
            metallic_factor: StrengthFactor(0.0),
            roughness_factor: StrengthFactor(0.6),
            ..Default::default()
        },
        ..Default::default()
    });
    let face = doc.root.push(gltf::json::Mesh {
        extensions: None,
        extras: Default::default(),
        name: Some("face".into()),
        primitives: vec![Primitive {
            attributes,
            extensions: None,
            extras: Default::default(),
            indices: Some(ia),
            material: Some(material),
            mode: Checked::Valid(Mode::Triangles),
            targets: None,
        }],
        weights: None,
    });
    let node = doc.root.push(Node {
        mesh: Some(face),
        name: Some("face".into()),
        ..Default::default()
    });
    let scene = doc.root.push(Scene {
        extensions: None,
        extras: Default::default(),
        name: None,
        nodes: vec![node],
    });
    doc.root.scene = Some(scene);
    doc
}

/// Inverse of a column-major affine 4×4.
pub(super) fn inverse(m: &[[f64; 4]; 4]) -> Option<nalgebra::Matrix4<f64>> {
    let mat = nalgebra::Matrix4::from_fn(|r, c| m[c][r]);
    mat.try_inverse()
}

/// The uploaded asset as a typed document, every buffer packed into buffer
/// 0 (the BIN chunk).
pub(super) fn source_root(src: &GltfSource) -> Result<Doc, GltfWriteError> {
    let mut root: Root = serde_json::from_value(src.json.clone())
        .map_err(|e| GltfWriteError(format!("the source document does not read back: {e}")))?;
    let mut bin = Vec::new();
    let mut offsets = Vec::with_capacity(src.buffers.len());
    for b in &src.buffers {
        while bin.len() % 8 != 0 {
            bin.push(0);
        }
        offsets.push(bin.len());
        bin.extend_from_slice(b);
    }
    for v in &mut root.buffer_views {
        let off = v.byte_offset.map_or(0, |o| o.0)
            + offsets.get(v.buffer.value()).copied().unwrap_or(0) as u64;
        v.buffer = Index::new(0);
        v.byte_offset = Some(USize64(off));
    }
    Ok(Doc { root, bin })
}

/// The uploaded asset with the deformed positions (upload order, world
/// units) written into its primitives: new POSITION and NORMAL accessors,
/// mapped back through each primitive's inverse node transform.
pub(super) fn source_doc(
    src: &GltfSource,
    mesh: &Mesh,
    positions: &[[f64; 3]],
) -> Result<Doc, GltfWriteError> {
    let mut doc = source_root(src)?;
    let normals = mesh.vertex_normals(positions);
    for slot in &src.primitives {
        let inv = inverse(&slot.world).ok_or_else(|| {
            GltfWriteError(format!("the node matrix of mesh {} is singular", slot.mesh))
        })?;
        let range = slot.offset..slot.offset + slot.count;
        let local: Vec<[f32; 3]> = positions[range.clone()]
            .iter()
            .map(|p| {
                let v = inv * nalgebra::Vector4::new(p[0], p[1], p[2], 1.0);
                [v[0] as f32, v[1] as f32, v[2] as f32]
            })
            .collect();
        let w3t = nalgebra::Matrix3::from_fn(|r, c| slot.world[c][r]).transpose();
        let local_n: Vec<[f32; 3]> = normals[range]
            .iter()
            .map(|n| {
                let v =
                    w3t * nalgebra::Vector3::new(f64::from(n[0]), f64::from(n[1]), f64::from(n[2]));
                let l = v.norm();
                if l > 0.0 {
                    [(v[0] / l) as f32, (v[1] / l) as f32, (v[2] / l) as f32]
                } else {
                    [0.0, 0.0, 1.0]
                }
            })
            .collect();
        let pa = doc.add_vec3(&local, true);
        let na = doc.add_vec3(&local_n, false);
        let prim = primitive_mut(&mut doc.root, slot)?;
        prim.attributes
            .insert(Checked::Valid(Semantic::Positions), pa);
        prim.attributes
            .insert(Checked::Valid(Semantic::Normals), na);
    }
    Ok(doc)
}

/// The primitive a slot names.
pub(super) fn primitive_mut<'a>(
    root: &'a mut Root,
    slot: &PrimitiveSlot,
) -> Result<&'a mut Primitive, GltfWriteError> {
    root.meshes
        .get_mut(slot.mesh)
        .and_then(|m| m.primitives.get_mut(slot.primitive))
        .ok_or_else(|| {
            GltfWriteError(format!(
                "meshes[{}].primitives[{}] is missing",
                slot.mesh, slot.primitive
            ))
        })
}

/// Puts the default scene's root nodes under a new node `head_pose` (the
/// head's rigid motion; a neck bone in an engine) and returns it.
pub(super) fn wrap_scene(root: &mut Root) -> Option<Index<Node>> {
    let scene = root.scene.map_or(0, |s| s.value());
    let roots = root.scenes.get(scene)?.nodes.clone();
    let node = root.push(Node {
        name: Some("head_pose".into()),
        children: Some(roots),
        ..Default::default()
    });
    root.scenes.get_mut(scene)?.nodes = vec![node];
    Some(node)
}

/// The head pose as the transform of a new root node that holds the
/// default scene (`None`: no such node).
pub(super) fn add_pose_node(root: &mut Root, pose: Option<&visage_engine::pipeline::HeadPose>) {
    if let Some(p) = pose
        && let Some(node) = wrap_scene(root)
    {
        set_pose(
            root,
            node,
            p.rotation.map(|x| x as f32),
            p.translation.map(|x| x as f32),
        );
    }
}

/// Sets a node's rotation (unit quaternion `[x, y, z, w]`) and translation.
pub(super) fn set_pose(
    root: &mut Root,
    node: Index<Node>,
    rotation: [f32; 4],
    translation: [f32; 3],
) {
    if let Some(n) = root.nodes.get_mut(node.value()) {
        n.rotation = Some(UnitQuaternion(rotation));
        n.translation = Some(translation);
    }
}

/// Keeps the `used` entries of `items`; returns old index → new.
fn renumber<T>(items: &mut Vec<T>, used: &[bool]) -> Vec<Option<u32>> {
    let mut map = vec![None; used.len()];
    let mut next = 0;
    for (i, &u) in used.iter().enumerate() {
        if u {
            map[i] = Some(next);
            next += 1;
        }
    }
    let mut k = 0;
    items.retain(|_| {
        let keep = used.get(k).copied().unwrap_or(true);
        k += 1;
        keep
    });
    map
}

/// Index `i` through `map` (unchanged when it is not in it).
fn remap<T>(i: &mut Index<T>, map: &[Option<u32>]) {
    if let Some(Some(j)) = map.get(i.value()) {
        *i = Index::new(*j);
    }
}

/// Every accessor index the document's meshes, skins and animations hold.
fn accessor_refs(root: &mut Root) -> Vec<&mut Index<gltf::json::Accessor>> {
    let mut refs = Vec::new();
    for m in &mut root.meshes {
        for p in &mut m.primitives {
            refs.extend(p.attributes.values_mut());
            refs.extend(p.indices.as_mut());
            for t in p.targets.iter_mut().flatten() {
                refs.extend(t.positions.as_mut());
                refs.extend(t.normals.as_mut());
                refs.extend(t.tangents.as_mut());
            }
        }
    }
    for sk in &mut root.skins {
        refs.extend(sk.inverse_bind_matrices.as_mut());
    }
    for an in &mut root.animations {
        for sm in &mut an.samplers {
            refs.push(&mut sm.input);
            refs.push(&mut sm.output);
        }
    }
    refs
}

/// Every buffer-view index the document's accessors and images hold.
fn view_refs(root: &mut Root) -> Vec<&mut Index<gltf::json::buffer::View>> {
    let mut refs = Vec::new();
    for a in &mut root.accessors {
        refs.extend(a.buffer_view.as_mut());
        if let Some(s) = &mut a.sparse {
            refs.push(&mut s.indices.buffer_view);
            refs.push(&mut s.values.buffer_view);
        }
    }
    for im in &mut root.images {
        refs.extend(im.buffer_view.as_mut());
    }
    refs
}

/// Drops accessors and buffer views that nothing references (the uploaded
/// asset's replaced POSITION and NORMAL data) and their bytes, and
/// renumbers the rest. Skipped for documents with extensions, which may
/// reference either in ways this does not know.
pub(super) fn drop_unused(doc: &mut Doc) {
    let root = &mut doc.root;
    if !root.extensions_used.is_empty() {
        return;
    }
    let mut used = vec![false; root.accessors.len()];
    for i in accessor_refs(root) {
        if let Some(u) = used.get_mut(i.value()) {
            *u = true;
        }
    }
    let acc_map = renumber(&mut root.accessors, &used);
    for i in accessor_refs(root) {
        remap(i, &acc_map);
    }
    let mut vused = vec![false; root.buffer_views.len()];
    for i in view_refs(root) {
        if let Some(u) = vused.get_mut(i.value()) {
            *u = true;
        }
    }
    // repack the bytes of the kept views (all views live in buffer 0 here)
    let mut packed = Vec::with_capacity(doc.bin.len());
    for (v, keep) in root.buffer_views.iter_mut().zip(&vused) {
        if !keep {
            continue;
        }
        let off = v.byte_offset.map_or(0, |o| o.0) as usize;
        let len = v.byte_length.0 as usize;
        let Some(bytes) = doc.bin.get(off..off.saturating_add(len)) else {
            return; // inconsistent document: leave it as it is
        };
        let at = push_aligned(&mut packed, bytes);
        v.byte_offset = Some(USize64::from(at));
    }
    let view_map = renumber(&mut root.buffer_views, &vused);
    for i in view_refs(root) {
        remap(i, &view_map);
    }
    doc.bin = packed;
}
