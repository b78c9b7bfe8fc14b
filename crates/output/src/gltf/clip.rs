//! A clip as one GLB: morph targets on the deformed primitives, a weight
//! animation at the clip's rate, and the head pose as the root node's
//! rotation and translation channels.

use super::GltfWriteError;
use super::asset::{inverse, primitive_mut, set_pose, wrap_scene};
use super::doc::Doc;
use crate::animation::MorphSet;
use gltf::json::accessor::Type;
use gltf::json::animation::{Channel, Interpolation, Property, Sampler, Target};
use gltf::json::mesh::{MorphTarget, Semantic};
use gltf::json::validation::Checked;
use gltf::json::{Accessor, Animation, Index, Node};
use serde_json::{Value, json};
use visage_engine::mesh::Mesh;
use visage_engine::mesh::gltf_in::PrimitiveSlot;
use visage_engine::pipeline::HeadPose;

/// The deformed primitives whose mesh has a vertex that moves in some
/// target (eyeballs and teeth get none), and those meshes, sorted.
fn moving_slots(slots: Vec<PrimitiveSlot>, morph: &MorphSet) -> (Vec<PrimitiveSlot>, Vec<usize>) {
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
    (slots, touched)
}

/// Per target, the normals of `rest + target` (the target at weight 1),
/// world axes: NORMAL deltas come from the deformed geometry.
pub(super) fn target_normals(
    mesh: &Mesh,
    rest: &[[f64; 3]],
    morph: &MorphSet,
) -> Vec<Vec<[f32; 3]>> {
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
}

/// Appends every target to `slot`'s primitive, in its local frame.
pub(super) fn add_slot_targets(
    doc: &mut Doc,
    slot: &PrimitiveSlot,
    morph: &MorphSet,
    rest_normals: &[[f32; 3]],
    target_normals: &[Vec<[f32; 3]>],
) -> Result<(), GltfWriteError> {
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
    let mut targets = Vec::with_capacity(morph.targets.len());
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
                let v =
                    lin * nalgebra::Vector3::new(f64::from(d[0]), f64::from(d[1]), f64::from(d[2]));
                [v[0] as f32, v[1] as f32, v[2] as f32]
            })
            .collect();
        let pa = doc.add_target(&local);
        let na = doc.add_target(&normals);
        targets.push(MorphTarget {
            positions: Some(pa),
            normals: Some(na),
            tangents: None,
        });
    }
    primitive_mut(&mut doc.root, slot)?
        .targets
        .get_or_insert_with(Vec::new)
        .extend(targets);
    Ok(())
}

/// Primitives of touched meshes that are not deformed (points, lines) get
/// `k` zero targets, so every primitive of a mesh has the same count.
fn add_zero_targets(doc: &mut Doc, touched: &[usize], slots: &[PrimitiveSlot], k: usize) {
    for &m in touched {
        let nprims = doc
            .root
            .meshes
            .get(m)
            .map_or(0, |mesh| mesh.primitives.len());
        for p in 0..nprims {
            if slots.iter().any(|s| s.mesh == m && s.primitive == p) {
                continue;
            }
            let count = doc.root.meshes[m].primitives[p]
                .attributes
                .get(&Checked::Valid(Semantic::Positions))
                .and_then(|a| doc.root.accessors.get(a.value()))
                .map_or(0, |a| a.count.0);
            let zeros: Vec<MorphTarget> = (0..k)
                .map(|_| MorphTarget {
                    positions: Some(doc.add_zero_vec3(count)),
                    normals: None,
                    tangents: None,
                })
                .collect();
            doc.root.meshes[m].primitives[p]
                .targets
                .get_or_insert_with(Vec::new)
                .extend(zeros);
        }
    }
}

/// Mesh `m`'s weights and `extras.targetNames` (what three.js, Blender and
/// Babylon read) grown by the clip's targets after the `existing` ones.
pub(super) fn name_targets(doc: &mut Doc, m: usize, existing: usize, morph: &MorphSet) {
    let mesh = &mut doc.root.meshes[m];
    let mut w = mesh.weights.clone().unwrap_or_else(|| vec![0.0; existing]);
    w.extend(std::iter::repeat_n(0.0, morph.targets.len()));
    mesh.weights = Some(w);
    let mut extras: Value = mesh
        .extras
        .as_ref()
        .and_then(|r| serde_json::from_str(r.get()).ok())
        .unwrap_or(Value::Null);
    let mut names: Vec<Value> = extras["targetNames"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    names.resize(existing, Value::Null);
    for (j, n) in names.iter_mut().enumerate() {
        if !n.is_string() {
            *n = json!(format!("source_{j:02}"));
        }
    }
    names.truncate(existing);
    names.extend(morph.names.iter().map(|n| json!(n)));
    if !extras.is_object() {
        extras = json!({});
    }
    extras["targetNames"] = json!(names);
    mesh.extras = serde_json::value::to_raw_value(&extras).ok();
}

/// An animation channel's sampler and target.
pub(super) fn channel(
    samplers: &mut Vec<Sampler>,
    channels: &mut Vec<Channel>,
    input: Index<Accessor>,
    output: Index<Accessor>,
    nodes: &[Index<Node>],
    path: Property,
) {
    samplers.push(Sampler {
        extensions: None,
        extras: Default::default(),
        input,
        interpolation: Checked::Valid(Interpolation::Linear),
        output,
    });
    let sampler = Index::new(samplers.len() as u32 - 1);
    channels.extend(nodes.iter().map(|&node| Channel {
        sampler,
        target: Target {
            extensions: None,
            extras: Default::default(),
            node,
            path: Checked::Valid(path),
        },
        extensions: None,
        extras: Default::default(),
    }));
}

/// The head pose as the new root node's rotation and translation channels;
/// quaternions kept in one hemisphere so LINEAR interpolation takes the
/// short way.
pub(super) fn add_pose_channels(
    doc: &mut Doc,
    poses: &[HeadPose],
    input: Index<Accessor>,
    samplers: &mut Vec<Sampler>,
    channels: &mut Vec<Channel>,
) {
    let Some(node) = wrap_scene(&mut doc.root) else {
        return;
    };
    let mut rot: Vec<f32> = Vec::with_capacity(4 * poses.len());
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
        set_pose(
            &mut doc.root,
            node,
            [r0[0], r0[1], r0[2], r0[3]],
            [t0[0], t0[1], t0[2]],
        );
    }
    let ra = doc.add_floats(&rot, Type::Vec4, false);
    channel(samplers, channels, input, ra, &[node], Property::Rotation);
    let ta = doc.add_floats(&tr, Type::Vec3, false);
    channel(
        samplers,
        channels,
        input,
        ta,
        &[node],
        Property::Translation,
    );
}

/// Adds `morph` to `doc` (built on `slots`, the deformed primitives) as
/// targets and a weight animation at `fps`, with the head `poses` when
/// there is one a frame.
///
/// # Errors
/// [`GltfWriteError`] for a singular node matrix or a missing primitive.
pub(super) fn add_clip(
    doc: &mut Doc,
    slots: Vec<PrimitiveSlot>,
    mesh: &Mesh,
    rest: &[[f64; 3]],
    morph: &MorphSet,
    fps: f64,
    poses: Option<&[HeadPose]>,
) -> Result<(), GltfWriteError> {
    let k = morph.targets.len();
    let (slots, touched) = moving_slots(slots, morph);
    // existing targets per touched mesh (all primitives of a mesh agree)
    let existing: Vec<usize> = touched
        .iter()
        .map(|&m| {
            doc.root.meshes[m]
                .primitives
                .first()
                .and_then(|p| p.targets.as_ref())
                .map_or(0, Vec::len)
        })
        .collect();
    let rest_normals = mesh.vertex_normals(rest);
    let normals = if slots.is_empty() {
        Vec::new()
    } else {
        target_normals(mesh, rest, morph)
    };
    for slot in &slots {
        add_slot_targets(doc, slot, morph, &rest_normals, &normals)?;
    }
    add_zero_targets(doc, &touched, &slots, k);
    let frames = morph.weights.len();
    let times: Vec<f32> = (0..frames).map(|f| (f as f64 / fps) as f32).collect();
    let input = doc.add_floats(&times, Type::Scalar, true);
    let mut samplers = Vec::new();
    let mut channels = Vec::new();
    for (&m, &e) in touched.iter().zip(&existing) {
        name_targets(doc, m, e, morph);
        let nodes: Vec<Index<Node>> = (0..doc.root.nodes.len())
            .filter(|&i| doc.root.nodes[i].mesh.map(|x| x.value()) == Some(m))
            .map(|i| Index::new(i as u32))
            .collect();
        if nodes.is_empty() {
            continue;
        }
        let out: Vec<f32> = morph
            .weights
            .iter()
            .flat_map(|fw| std::iter::repeat_n(0.0f32, e).chain(fw.iter().copied()))
            .collect();
        let output = doc.add_floats(&out, Type::Scalar, false);
        channel(
            &mut samplers,
            &mut channels,
            input,
            output,
            &nodes,
            Property::MorphTargetWeights,
        );
    }
    if let Some(poses) = poses.filter(|p| p.len() == frames) {
        add_pose_channels(doc, poses, input, &mut samplers, &mut channels);
    }
    if !samplers.is_empty() {
        doc.root.push(Animation {
            extensions: None,
            extras: Default::default(),
            channels,
            name: Some("visage clip".into()),
            samplers,
        });
    }
    Ok(())
}
