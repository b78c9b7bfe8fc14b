//! GLB output.
//!
//! * [`mesh_glb`]: a self-contained GLB of one mesh (positions, recomputed
//!   normals, the uploaded UVs, indices) in the uploaded vertex order.
//! * [`source_glb`]: the uploaded glTF asset itself (materials, textures,
//!   other meshes and nodes untouched) with only the deformed primitives'
//!   `POSITION` and `NORMAL` replaced. All buffers are packed into the GLB's
//!   single BIN chunk; new accessors are appended and the primitives
//!   re-pointed, positions mapped back through the inverse node transform.
//!
//! Units and axes are the upload's (glTF: metres by convention, y up).

use crate::engine::mesh::Mesh;
use crate::engine::mesh::gltf_in::{GltfSource, IDENTITY, PrimitiveSlot};
use serde_json::{Value, json};

/// Errors writing a source asset back (the upload was accepted, so these
/// are rare: a matrix that cannot be inverted, a document we cannot edit).
#[derive(Debug, Clone, thiserror::Error)]
#[error("cannot write the glTF asset: {0}")]
pub struct GltfWriteError(pub String);

/// Appends `bytes` to `bin` at a 4-byte boundary and returns the offset.
fn push_aligned(bin: &mut Vec<u8>, bytes: &[u8]) -> usize {
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let off = bin.len();
    bin.extend_from_slice(bytes);
    off
}

fn f32_bytes(v: impl Iterator<Item = f32>) -> Vec<u8> {
    v.flat_map(f32::to_le_bytes).collect()
}

/// Serialises a GLB container from a JSON document and its BIN chunk
/// (buffer 0, whose declared length is set here).
pub fn write_glb(mut json: Value, bin: &[u8]) -> Vec<u8> {
    if bin.is_empty() {
        if let Some(o) = json.as_object_mut() {
            o.remove("buffers");
        }
    } else {
        json["buffers"] = json!([{"byteLength": padded(bin.len())}]);
    }
    let mut j = serde_json::to_vec(&json).unwrap_or_default();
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

fn min_max(points: &[[f32; 3]]) -> (Vec<f32>, Vec<f32>) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo.to_vec(), hi.to_vec())
}

/// Adds a VEC3 float accessor (with its buffer view) and returns its index.
fn add_vec3(doc: &mut Value, bin: &mut Vec<u8>, data: &[[f32; 3]], with_bounds: bool) -> usize {
    let off = push_aligned(bin, &f32_bytes(data.iter().flatten().copied()));
    let views = doc["bufferViews"]
        .as_array_mut()
        .map(|v| v.len())
        .unwrap_or(0);
    if !doc["bufferViews"].is_array() {
        doc["bufferViews"] = json!([]);
    }
    if let Some(v) = doc["bufferViews"].as_array_mut() {
        v.push(
            json!({"buffer": 0, "byteOffset": off, "byteLength": data.len() * 12, "target": 34962}),
        );
    }
    let mut acc =
        json!({"bufferView": views, "componentType": 5126, "count": data.len(), "type": "VEC3"});
    if with_bounds {
        let (lo, hi) = min_max(data);
        acc["min"] = json!(lo);
        acc["max"] = json!(hi);
    }
    if !doc["accessors"].is_array() {
        doc["accessors"] = json!([]);
    }
    let a = doc["accessors"].as_array_mut().map(|a| {
        a.push(acc);
        a.len() - 1
    });
    a.unwrap_or(0)
}

/// A self-contained GLB of `mesh` with `positions` (upload order), normals
/// recomputed, the mesh's UVs if it has any.
pub fn mesh_glb(mesh: &Mesh, positions: &[[f64; 3]]) -> Vec<u8> {
    let (doc, bin) = mesh_doc(mesh, positions);
    write_glb(doc, &bin)
}

/// The GLB for a session's output: the source asset with `positions`
/// written in when there is one, else a self-contained mesh.
///
/// # Errors
/// As [`source_glb`].
pub fn glb(
    src: Option<&GltfSource>,
    mesh: &Mesh,
    positions: &[[f64; 3]],
) -> Result<Vec<u8>, GltfWriteError> {
    match src {
        Some(src) => source_glb(src, mesh, positions),
        None => Ok(mesh_glb(mesh, positions)),
    }
}

/// Drops accessors and buffer views that nothing references (the
/// uploaded asset's replaced POSITION and NORMAL data) and their bytes, and
/// renumbers the rest. Skipped for documents with extensions, which may
/// reference either in ways this does not know.
fn drop_unused(doc: &mut Value, bin: &mut Vec<u8>) {
    if doc["extensionsUsed"]
        .as_array()
        .is_some_and(|a| !a.is_empty())
    {
        return;
    }
    let n_acc = doc["accessors"].as_array().map_or(0, Vec::len);
    let mut used = vec![false; n_acc];
    let mark = |v: &Value, used: &mut [bool]| {
        if let Some(i) = v.as_u64().map(|i| i as usize)
            && i < used.len()
        {
            used[i] = true;
        }
    };
    for m in doc["meshes"].as_array().into_iter().flatten() {
        for p in m["primitives"].as_array().into_iter().flatten() {
            for a in p["attributes"]
                .as_object()
                .into_iter()
                .flat_map(|o| o.values())
            {
                mark(a, &mut used);
            }
            mark(&p["indices"], &mut used);
            for t in p["targets"].as_array().into_iter().flatten() {
                for a in t.as_object().into_iter().flat_map(|o| o.values()) {
                    mark(a, &mut used);
                }
            }
        }
    }
    for sk in doc["skins"].as_array().into_iter().flatten() {
        mark(&sk["inverseBindMatrices"], &mut used);
    }
    for an in doc["animations"].as_array().into_iter().flatten() {
        for sm in an["samplers"].as_array().into_iter().flatten() {
            mark(&sm["input"], &mut used);
            mark(&sm["output"], &mut used);
        }
    }
    let acc_map = renumber(doc, "accessors", &used);
    let remap = |v: &mut Value, map: &[Option<usize>]| {
        if let Some(i) = v.as_u64().map(|i| i as usize)
            && let Some(Some(j)) = map.get(i)
        {
            *v = json!(j);
        }
    };
    if let Some(ms) = doc.get_mut("meshes").and_then(Value::as_array_mut) {
        for m in ms {
            for p in m["primitives"].as_array_mut().into_iter().flatten() {
                for a in p["attributes"]
                    .as_object_mut()
                    .into_iter()
                    .flat_map(|o| o.values_mut())
                {
                    remap(a, &acc_map);
                }
                if !p["indices"].is_null() {
                    remap(&mut p["indices"], &acc_map);
                }
                for t in p
                    .get_mut("targets")
                    .and_then(Value::as_array_mut)
                    .into_iter()
                    .flatten()
                {
                    for a in t.as_object_mut().into_iter().flat_map(|o| o.values_mut()) {
                        remap(a, &acc_map);
                    }
                }
            }
        }
    }
    for sk in doc
        .get_mut("skins")
        .and_then(Value::as_array_mut)
        .into_iter()
        .flatten()
    {
        if !sk["inverseBindMatrices"].is_null() {
            remap(&mut sk["inverseBindMatrices"], &acc_map);
        }
    }
    for an in doc
        .get_mut("animations")
        .and_then(Value::as_array_mut)
        .into_iter()
        .flatten()
    {
        for sm in an["samplers"].as_array_mut().into_iter().flatten() {
            remap(&mut sm["input"], &acc_map);
            remap(&mut sm["output"], &acc_map);
        }
    }
    // buffer views: those of the kept accessors (and sparse parts), images
    let n_views = doc["bufferViews"].as_array().map_or(0, Vec::len);
    let mut vused = vec![false; n_views];
    for a in doc["accessors"].as_array().into_iter().flatten() {
        mark(&a["bufferView"], &mut vused);
        mark(&a["sparse"]["indices"]["bufferView"], &mut vused);
        mark(&a["sparse"]["values"]["bufferView"], &mut vused);
    }
    for im in doc["images"].as_array().into_iter().flatten() {
        mark(&im["bufferView"], &mut vused);
    }
    // repack the bytes of the kept views (all views live in buffer 0 here)
    let mut packed = Vec::with_capacity(bin.len());
    if let Some(views) = doc.get_mut("bufferViews").and_then(Value::as_array_mut) {
        for (v, keep) in views.iter_mut().zip(&vused) {
            if !keep {
                continue;
            }
            let off = v["byteOffset"].as_u64().unwrap_or(0) as usize;
            let len = v["byteLength"].as_u64().unwrap_or(0) as usize;
            let Some(bytes) = bin.get(off..off.saturating_add(len)) else {
                return; // inconsistent document: leave it as it is
            };
            let at = push_aligned(&mut packed, bytes);
            v["byteOffset"] = json!(at);
        }
    }
    let view_map = renumber(doc, "bufferViews", &vused);
    for a in doc
        .get_mut("accessors")
        .and_then(Value::as_array_mut)
        .into_iter()
        .flatten()
    {
        if !a["bufferView"].is_null() {
            remap(&mut a["bufferView"], &view_map);
        }
        if a["sparse"].is_object() {
            remap(&mut a["sparse"]["indices"]["bufferView"], &view_map);
            remap(&mut a["sparse"]["values"]["bufferView"], &view_map);
        }
    }
    for im in doc
        .get_mut("images")
        .and_then(Value::as_array_mut)
        .into_iter()
        .flatten()
    {
        if !im["bufferView"].is_null() {
            remap(&mut im["bufferView"], &view_map);
        }
    }
    *bin = packed;
}

/// Keeps the `used` entries of `doc[array]`; returns old index → new.
fn renumber(doc: &mut Value, array: &str, used: &[bool]) -> Vec<Option<usize>> {
    let mut map = vec![None; used.len()];
    let mut next = 0;
    for (i, &u) in used.iter().enumerate() {
        if u {
            map[i] = Some(next);
            next += 1;
        }
    }
    if let Some(a) = doc.get_mut(array).and_then(Value::as_array_mut) {
        let mut k = 0;
        a.retain(|_| {
            let keep = used.get(k).copied().unwrap_or(true);
            k += 1;
            keep
        });
    }
    map
}

/// [`glb`] with the head pose as the transform of a new root node that
/// holds the default scene (`pose = None`: no such node).
///
/// # Errors
/// As [`source_glb`].
pub fn posed_glb(
    src: Option<&GltfSource>,
    mesh: &Mesh,
    positions: &[[f64; 3]],
    pose: Option<&crate::engine::pipeline::HeadPose>,
) -> Result<Vec<u8>, GltfWriteError> {
    let (mut doc, mut bin) = match src {
        Some(src) => source_doc(src, mesh, positions)?,
        None => mesh_doc(mesh, positions),
    };
    drop_unused(&mut doc, &mut bin);
    if let Some(p) = pose
        && let Some(node) = wrap_scene(&mut doc)
    {
        doc["nodes"][node]["rotation"] = json!(p.rotation);
        doc["nodes"][node]["translation"] = json!(p.translation);
    }
    Ok(write_glb(doc, &bin))
}

/// Puts the default scene's root nodes under a new node `head_pose`
/// (the head's rigid motion; a neck bone in an engine) and returns it.
fn wrap_scene(doc: &mut Value) -> Option<usize> {
    let scene = doc["scene"].as_u64().unwrap_or(0) as usize;
    let roots = doc["scenes"].get(scene)?["nodes"].clone();
    let node = push(
        doc,
        "nodes",
        json!({"name": "head_pose", "children": roots}),
    );
    doc["scenes"][scene]["nodes"] = json!([node]);
    Some(node)
}

/// The single primitive of a [`mesh_doc`] document.
fn own_slot(n: usize) -> PrimitiveSlot {
    PrimitiveSlot {
        mesh: 0,
        primitive: 0,
        offset: 0,
        count: n,
        world: IDENTITY,
    }
}

fn mesh_doc(mesh: &Mesh, positions: &[[f64; 3]]) -> (Value, Vec<u8>) {
    let pos: Vec<[f32; 3]> = positions.iter().map(|p| p.map(|x| x as f32)).collect();
    let nrm = mesh.vertex_normals(positions);
    let mut bin = Vec::new();
    let mut doc = json!({
        "asset": {"version": "2.0", "generator": "visage"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "face"}],
        "bufferViews": [],
        "accessors": [],
    });
    let pa = add_vec3(&mut doc, &mut bin, &pos, true);
    let na = add_vec3(&mut doc, &mut bin, &nrm, false);
    let mut attributes = json!({"POSITION": pa, "NORMAL": na});
    if let Some(uvs) = &mesh.uvs {
        let off = push_aligned(&mut bin, &f32_bytes(uvs.iter().flatten().copied()));
        let view = doc["bufferViews"].as_array().map(|v| v.len()).unwrap_or(0);
        if let Some(v) = doc["bufferViews"].as_array_mut() {
            v.push(json!({"buffer": 0, "byteOffset": off, "byteLength": uvs.len() * 8, "target": 34962}));
        }
        if let Some(a) = doc["accessors"].as_array_mut() {
            a.push(json!({"bufferView": view, "componentType": 5126, "count": uvs.len(), "type": "VEC2"}));
            attributes["TEXCOORD_0"] = json!(a.len() - 1);
        }
    }
    let idx: Vec<u8> = mesh
        .triangles
        .iter()
        .flatten()
        .flat_map(|i| i.to_le_bytes())
        .collect();
    let off = push_aligned(&mut bin, &idx);
    let view = doc["bufferViews"].as_array().map(|v| v.len()).unwrap_or(0);
    if let Some(v) = doc["bufferViews"].as_array_mut() {
        v.push(json!({"buffer": 0, "byteOffset": off, "byteLength": idx.len(), "target": 34963}));
    }
    let ia = doc["accessors"].as_array_mut().map(|a| {
        a.push(json!({"bufferView": view, "componentType": 5125, "count": mesh.triangles.len() * 3, "type": "SCALAR"}));
        a.len() - 1
    });
    // a default material: without one, loaders fall back to white metal
    doc["materials"] = json!([{
        "name": "skin",
        "pbrMetallicRoughness": {
            "baseColorFactor": [0.80, 0.62, 0.52, 1.0],
            "metallicFactor": 0.0,
            "roughnessFactor": 0.6
        }
    }]);
    doc["meshes"] = json!([{"name": "face", "primitives": [{"attributes": attributes, "indices": ia, "mode": 4, "material": 0}]}]);
    (doc, bin)
}

fn padded(n: usize) -> usize {
    n.div_ceil(4) * 4
}

/// Inverse of a column-major affine 4×4, and the transpose of its 3×3 part
/// (maps world normals back to local ones, up to normalisation).
fn inverse(m: &[[f64; 4]; 4]) -> Option<nalgebra::Matrix4<f64>> {
    let mat = nalgebra::Matrix4::from_fn(|r, c| m[c][r]);
    mat.try_inverse()
}

/// The uploaded glTF asset with the deformed positions (upload order, world
/// units) written into its primitives.
///
/// # Errors
/// [`GltfWriteError`] when a node matrix is singular or the document lacks
/// the structure it had at upload.
pub fn source_glb(
    src: &GltfSource,
    mesh: &Mesh,
    positions: &[[f64; 3]],
) -> Result<Vec<u8>, GltfWriteError> {
    let (doc, bin) = source_doc(src, mesh, positions)?;
    Ok(write_glb(doc, &bin))
}

fn source_doc(
    src: &GltfSource,
    mesh: &Mesh,
    positions: &[[f64; 3]],
) -> Result<(Value, Vec<u8>), GltfWriteError> {
    let mut doc = src.json.clone();
    // Pack every buffer into buffer 0 (the BIN chunk).
    let mut bin = Vec::new();
    let mut offsets = Vec::with_capacity(src.buffers.len());
    for b in &src.buffers {
        while bin.len() % 8 != 0 {
            bin.push(0);
        }
        offsets.push(bin.len());
        bin.extend_from_slice(b);
    }
    if let Some(views) = doc["bufferViews"].as_array_mut() {
        for v in views {
            let b = v["buffer"].as_u64().unwrap_or(0) as usize;
            let off = v["byteOffset"].as_u64().unwrap_or(0) as usize
                + offsets.get(b).copied().unwrap_or(0);
            v["buffer"] = json!(0);
            v["byteOffset"] = json!(off);
        }
    }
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
        let w3 = nalgebra::Matrix3::from_fn(|r, c| slot.world[c][r]);
        let local_n: Vec<[f32; 3]> = normals[range]
            .iter()
            .map(|n| {
                let v = w3.transpose()
                    * nalgebra::Vector3::new(f64::from(n[0]), f64::from(n[1]), f64::from(n[2]));
                let l = v.norm();
                if l > 0.0 {
                    [(v[0] / l) as f32, (v[1] / l) as f32, (v[2] / l) as f32]
                } else {
                    [0.0, 0.0, 1.0]
                }
            })
            .collect();
        let pa = add_vec3(&mut doc, &mut bin, &local, true);
        let na = add_vec3(&mut doc, &mut bin, &local_n, false);
        let prim = doc
            .get_mut("meshes")
            .and_then(|m| m.get_mut(slot.mesh))
            .and_then(|m| m.get_mut("primitives"))
            .and_then(|p| p.get_mut(slot.primitive))
            .ok_or_else(|| {
                GltfWriteError(format!(
                    "meshes[{}].primitives[{}] is missing",
                    slot.mesh, slot.primitive
                ))
            })?;
        prim["attributes"]["POSITION"] = json!(pa);
        prim["attributes"]["NORMAL"] = json!(na);
    }
    Ok((doc, bin))
}

fn push_view(doc: &mut Value, bin: &mut Vec<u8>, bytes: &[u8], target: Option<u32>) -> usize {
    let off = push_aligned(bin, bytes);
    let mut view = json!({"buffer": 0, "byteOffset": off, "byteLength": bytes.len()});
    if let Some(t) = target {
        view["target"] = json!(t);
    }
    push(doc, "bufferViews", view)
}

fn push(doc: &mut Value, array: &str, item: Value) -> usize {
    if !doc[array].is_array() {
        doc[array] = json!([]);
    }
    match doc[array].as_array_mut() {
        Some(a) => {
            a.push(item);
            a.len() - 1
        }
        None => 0,
    }
}

/// A morph-target accessor: sparse when fewer than half the vertices move.
fn add_target(doc: &mut Value, bin: &mut Vec<u8>, deltas: &[[f32; 3]]) -> usize {
    let mut moving: Vec<u32> = (0..deltas.len() as u32)
        .filter(|&i| deltas[i as usize] != [0.0; 3])
        .collect();
    if moving.is_empty() && !deltas.is_empty() {
        // an all-zero target: one explicit zero, since some readers
        // (gltf-rs) refuse an accessor with neither bytes nor sparse values
        moving.push(0);
    }
    if moving.len() * 2 >= deltas.len() {
        return add_vec3(doc, bin, deltas, true);
    }
    let (lo, hi) = min_max(deltas);
    let mut acc =
        json!({"componentType": 5126, "count": deltas.len(), "type": "VEC3", "min": lo, "max": hi});
    if !moving.is_empty() {
        let idx: Vec<u8> = moving.iter().flat_map(|i| i.to_le_bytes()).collect();
        let vals = f32_bytes(moving.iter().flat_map(|&i| deltas[i as usize]));
        let iv = push_view(doc, bin, &idx, None);
        let vv = push_view(doc, bin, &vals, None);
        acc["sparse"] = json!({"count": moving.len(), "indices": {"bufferView": iv, "componentType": 5125}, "values": {"bufferView": vv}});
    }
    push(doc, "accessors", acc)
}

fn add_scalars(doc: &mut Value, bin: &mut Vec<u8>, v: &[f32], bounds: bool) -> usize {
    let view = push_view(doc, bin, &f32_bytes(v.iter().copied()), None);
    let mut acc =
        json!({"bufferView": view, "componentType": 5126, "count": v.len(), "type": "SCALAR"});
    if bounds {
        let lo = v.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        acc["min"] = json!([lo]);
        acc["max"] = json!([hi]);
    }
    push(doc, "accessors", acc)
}

/// One GLB holding the neutral mesh (the source asset when there is one)
/// with `morph`'s targets on the deformed primitives and an animation of
/// the morph weights at `fps`, linear between keys, so a viewer plays the
/// clip as is. Morph deltas are mapped into each primitive's local frame.
///
/// # Errors
/// As [`source_glb`].
pub fn animated_glb(
    src: Option<&GltfSource>,
    mesh: &Mesh,
    rest: &[[f64; 3]],
    morph: &crate::output::animation::MorphSet,
    fps: f64,
    poses: Option<&[crate::engine::pipeline::HeadPose]>,
) -> Result<Vec<u8>, GltfWriteError> {
    let (mut doc, mut bin, slots) = match src {
        Some(s) => {
            let (d, b) = source_doc(s, mesh, rest)?;
            (d, b, s.primitives.clone())
        }
        None => {
            let (d, b) = mesh_doc(mesh, rest);
            (d, b, vec![own_slot(rest.len())])
        }
    };
    let k = morph.targets.len();
    // meshes none of whose vertices move (eyeballs, teeth) get no targets
    let moves = |s: &PrimitiveSlot| {
        morph.targets.iter().any(|t| {
            t[s.offset..s.offset + s.count]
                .iter()
                .any(|d| *d != [0.0; 3])
        })
    };
    let moving: Vec<usize> = slots.iter().filter(|s| moves(s)).map(|s| s.mesh).collect();
    let slots: Vec<PrimitiveSlot> = slots
        .into_iter()
        .filter(|s| moving.contains(&s.mesh))
        .collect();
    let mut touched: Vec<usize> = slots.iter().map(|s| s.mesh).collect();
    touched.sort_unstable();
    touched.dedup();
    // existing targets per touched mesh (all primitives of a mesh agree)
    let existing: Vec<usize> = touched
        .iter()
        .map(|&m| {
            doc["meshes"][m]["primitives"][0]["targets"]
                .as_array()
                .map(|t| t.len())
                .unwrap_or(0)
        })
        .collect();
    // NORMAL deltas from the deformed geometry: normals of rest + target
    // (the target at weight 1) minus the rest normals, in world axes
    let rest_normals = mesh.vertex_normals(rest);
    let target_normals: Vec<Vec<[f32; 3]>> = if slots.is_empty() {
        Vec::new()
    } else {
        morph
            .targets
            .iter()
            .map(|t| {
                let posed: Vec<[f64; 3]> = rest
                    .iter()
                    .zip(t)
                    .map(|(p, d)| [0, 1, 2].map(|a| p[a] + f64::from(d[a])))
                    .collect();
                mesh.vertex_normals(&posed)
            })
            .collect()
    };
    for slot in &slots {
        let inv = inverse(&slot.world).ok_or_else(|| {
            GltfWriteError(format!("the node matrix of mesh {} is singular", slot.mesh))
        })?;
        let lin = inv.fixed_view::<3, 3>(0, 0).into_owned();
        let w3t = nalgebra::Matrix3::from_fn(|r, c| slot.world[c][r]).transpose();
        let local_normal = |n: [f32; 3]| {
            let v = w3t * nalgebra::Vector3::new(f64::from(n[0]), f64::from(n[1]), f64::from(n[2]));
            let l = v.norm();
            if l > 0.0 { v / l } else { v }
        };
        let mut accs = Vec::with_capacity(k);
        for (ti, t) in morph.targets.iter().enumerate() {
            let normals: Vec<[f32; 3]> = (slot.offset..slot.offset + slot.count)
                .map(|i| {
                    if t[i] == [0.0; 3] {
                        return [0.0; 3];
                    }
                    let d = local_normal(target_normals[ti][i]) - local_normal(rest_normals[i]);
                    if d.norm() < 1e-6 {
                        [0.0; 3]
                    } else {
                        [d[0] as f32, d[1] as f32, d[2] as f32]
                    }
                })
                .collect();
            let local: Vec<[f32; 3]> = t[slot.offset..slot.offset + slot.count]
                .iter()
                .map(|d| {
                    if *d == [0.0; 3] {
                        return [0.0; 3];
                    }
                    let v = lin
                        * nalgebra::Vector3::new(f64::from(d[0]), f64::from(d[1]), f64::from(d[2]));
                    [v[0] as f32, v[1] as f32, v[2] as f32]
                })
                .collect();
            let pa = add_target(&mut doc, &mut bin, &local);
            let na = add_target(&mut doc, &mut bin, &normals);
            accs.push(json!({"POSITION": pa, "NORMAL": na}));
        }
        let prim = &mut doc["meshes"][slot.mesh]["primitives"][slot.primitive];
        if !prim["targets"].is_array() {
            prim["targets"] = json!([]);
        }
        if let Some(ts) = prim["targets"].as_array_mut() {
            ts.extend(accs);
        }
    }
    // primitives of touched meshes that are not deformed (points, lines) get zero targets
    for &m in &touched {
        let nprims = doc["meshes"][m]["primitives"]
            .as_array()
            .map(|p| p.len())
            .unwrap_or(0);
        for p in 0..nprims {
            if slots.iter().any(|s| s.mesh == m && s.primitive == p) {
                continue;
            }
            let count = doc["meshes"][m]["primitives"][p]["attributes"]["POSITION"]
                .as_u64()
                .and_then(|a| doc["accessors"][a as usize]["count"].as_u64())
                .unwrap_or(0);
            let zeros: Vec<Value> = (0..k).map(|_| json!({"POSITION": push(&mut doc, "accessors", json!({"componentType": 5126, "count": count, "type": "VEC3", "min": [0.0, 0.0, 0.0], "max": [0.0, 0.0, 0.0]}))})).collect();
            let prim = &mut doc["meshes"][m]["primitives"][p];
            if !prim["targets"].is_array() {
                prim["targets"] = json!([]);
            }
            if let Some(ts) = prim["targets"].as_array_mut() {
                ts.extend(zeros);
            }
        }
    }
    let frames = morph.weights.len();
    let times: Vec<f32> = (0..frames).map(|f| (f as f64 / fps) as f32).collect();
    let input = add_scalars(&mut doc, &mut bin, &times, true);
    let mut samplers = Vec::new();
    let mut channels = Vec::new();
    for (&m, &e) in touched.iter().zip(&existing) {
        let mut w = doc["meshes"][m]["weights"]
            .as_array()
            .cloned()
            .unwrap_or_else(|| vec![json!(0.0); e]);
        w.extend((0..k).map(|_| json!(0.0)));
        doc["meshes"][m]["weights"] = json!(w);
        // extras.targetNames, the names three.js, Blender and Babylon read
        let mut names: Vec<Value> = doc["meshes"][m]["extras"]["targetNames"]
            .as_array()
            .cloned()
            .unwrap_or_default();
        names.resize(e, Value::Null);
        for (j, n) in names.iter_mut().enumerate() {
            if !n.is_string() {
                *n = json!(format!("source_{j:02}"));
            }
        }
        names.truncate(e);
        names.extend(morph.names.iter().map(|n| json!(n)));
        if !doc["meshes"][m]["extras"].is_object() {
            doc["meshes"][m]["extras"] = json!({});
        }
        doc["meshes"][m]["extras"]["targetNames"] = json!(names);
        let nodes: Vec<usize> = doc["nodes"]
            .as_array()
            .map(|ns| {
                ns.iter()
                    .enumerate()
                    .filter(|(_, n)| n["mesh"].as_u64() == Some(m as u64))
                    .map(|(i, _)| i)
                    .collect()
            })
            .unwrap_or_default();
        if nodes.is_empty() {
            continue;
        }
        let out: Vec<f32> = morph
            .weights
            .iter()
            .flat_map(|fw| std::iter::repeat_n(0.0f32, e).chain(fw.iter().copied()))
            .collect();
        let output = add_scalars(&mut doc, &mut bin, &out, false);
        samplers.push(json!({"input": input, "output": output, "interpolation": "LINEAR"}));
        let si = samplers.len() - 1;
        channels.extend(
            nodes
                .into_iter()
                .map(|node| json!({"sampler": si, "target": {"node": node, "path": "weights"}})),
        );
    }
    if let Some(poses) = poses.filter(|p| p.len() == frames)
        && let Some(node) = wrap_scene(&mut doc)
    {
        // quaternions kept in one hemisphere so LINEAR interpolation takes
        // the short way
        let mut rot: Vec<f32> = Vec::with_capacity(4 * frames);
        let mut last = [0.0f64, 0.0, 0.0, 1.0];
        for p in poses {
            let mut q = p.rotation;
            if q.iter().zip(&last).map(|(a, b)| a * b).sum::<f64>() < 0.0 {
                q = q.map(|x| -x);
            }
            last = q;
            rot.extend(q.iter().map(|&x| x as f32));
        }
        let tr: Vec<f32> = poses
            .iter()
            .flat_map(|p| p.translation.map(|x| x as f32))
            .collect();
        if let (Some(r0), Some(t0)) = (rot.get(..4), tr.get(..3)) {
            doc["nodes"][node]["rotation"] = json!(r0);
            doc["nodes"][node]["translation"] = json!(t0);
        }
        for (data, kind, path) in [(&rot, "VEC4", "rotation"), (&tr, "VEC3", "translation")] {
            let view = push_view(&mut doc, &mut bin, &f32_bytes(data.iter().copied()), None);
            let width = if kind == "VEC4" { 4 } else { 3 };
            let acc = push(
                &mut doc,
                "accessors",
                json!({"bufferView": view, "componentType": 5126, "count": data.len() / width, "type": kind}),
            );
            samplers.push(json!({"input": input, "output": acc, "interpolation": "LINEAR"}));
            channels.push(
                json!({"sampler": samplers.len() - 1, "target": {"node": node, "path": path}}),
            );
        }
    }
    if !samplers.is_empty() {
        push(
            &mut doc,
            "animations",
            json!({"name": "visage clip", "samplers": samplers, "channels": channels}),
        );
    }
    drop_unused(&mut doc, &mut bin);
    Ok(write_glb(doc, &bin))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mesh_glb_reimports_with_same_positions() {
        let face = crate::samples::SampleFace::procedural(800);
        let glb = mesh_glb(&face.mesh, &face.mesh.positions);
        let (m, src) =
            crate::engine::mesh::gltf_in::parse(&glb, &Default::default(), None).unwrap();
        assert_eq!(m.positions.len(), face.mesh.positions.len());
        assert_eq!(m.triangles, face.mesh.triangles);
        for (a, b) in m.positions.iter().zip(&face.mesh.positions) {
            assert!(crate::engine::geom::norm(crate::engine::geom::sub(*a, *b)) < 1e-5);
        }
        // and writing back into the source keeps it importable
        let moved: Vec<_> = face
            .mesh
            .positions
            .iter()
            .map(|p| [p[0] + 1.0, p[1], p[2]])
            .collect();
        let again = source_glb(&src, &m, &moved).unwrap();
        let (m2, _) =
            crate::engine::mesh::gltf_in::parse(&again, &Default::default(), None).unwrap();
        assert!((m2.positions[5][0] - moved[5][0]).abs() < 1e-5);
    }
}
