//! The avatar's own rig driven by weights: the uploaded asset unchanged
//! (or our mesh with its own morph targets), the fitted weights on its
//! targets as the meshes' `weights`, or as one weight animation of a clip.
//! No target is added, so a clip costs a few bytes a frame beyond the asset.

use super::GltfWriteError;
use super::asset::{add_pose_node, mesh_doc, own_slot, source_root};
use super::clip::{add_pose_channels, add_slot_targets, channel, name_targets, target_normals};
use super::doc::Doc;
use crate::animation::MorphSet;
use gltf::json::accessor::Type;
use gltf::json::animation::Property;
use gltf::json::validation::Checked;
use gltf::json::{Animation, Index, Node};
use visage_engine::mesh::Mesh;
use visage_engine::mesh::gltf_in::{GltfSource, MeshTargets};
use visage_engine::pipeline::HeadPose;

/// The document the weights go into, and which of the mesh's targets each
/// glTF mesh's targets are: the source asset as uploaded, or our own mesh
/// document with the mesh's morph targets (and their normal deltas) added.
///
/// # Errors
/// [`GltfWriteError`] when the source does not read back.
pub(super) fn rig_doc(
    src: Option<&GltfSource>,
    mesh: &Mesh,
) -> Result<(Doc, Vec<MeshTargets>), GltfWriteError> {
    if let Some(s) = src {
        return Ok((source_root(s)?, s.targets.clone()));
    }
    let rest = &mesh.positions;
    let mut doc = mesh_doc(mesh, rest);
    let k = mesh.morph_targets.len();
    let morph = MorphSet {
        targets: mesh
            .morph_targets
            .iter()
            .map(|t| t.deltas.clone())
            .collect(),
        weights: Vec::new(),
        max_error: 0.0,
        names: mesh.morph_targets.iter().map(|t| t.name.clone()).collect(),
    };
    let rest_normals = mesh.vertex_normals(rest);
    let normals = target_normals(mesh, rest, &morph);
    add_slot_targets(
        &mut doc,
        &own_slot(rest.len()),
        &morph,
        &rest_normals,
        &normals,
    )?;
    name_targets(&mut doc, 0, 0, &morph);
    Ok((
        doc,
        vec![MeshTargets {
            mesh: 0,
            targets: (0..k).collect(),
        }],
    ))
}

/// Glue: one glTF mesh's weights out of the session's (target order).
fn local(map: &MeshTargets, weights: &[f32]) -> Vec<f32> {
    map.targets
        .iter()
        .map(|&g| weights.get(g).copied().unwrap_or(0.0))
        .collect()
}

/// The nodes that instance glTF mesh `m`.
fn nodes_of(doc: &Doc, m: usize) -> Vec<Index<Node>> {
    (0..doc.root.nodes.len())
        .filter(|&i| doc.root.nodes[i].mesh.map(|x| x.value()) == Some(m))
        .map(|i| Index::new(i as u32))
        .collect()
}

/// Sets every morphed mesh's default `weights` from `weights` (the
/// session's target order).
fn set_weights(doc: &mut Doc, maps: &[MeshTargets], weights: &[f32]) {
    for map in maps {
        if let Some(m) = doc.root.meshes.get_mut(map.mesh) {
            m.weights = Some(local(map, weights));
        }
    }
}

/// Removes the asset's own animation channels of the driven meshes'
/// weights (they would fight the fitted ones), and animations left empty;
/// every other animation (a body's idle loop) is kept.
fn drop_weight_channels(doc: &mut Doc, maps: &[MeshTargets]) {
    let driven: Vec<bool> = (0..doc.root.nodes.len())
        .map(|i| {
            doc.root.nodes[i]
                .mesh
                .is_some_and(|m| maps.iter().any(|t| t.mesh == m.value()))
        })
        .collect();
    for a in &mut doc.root.animations {
        a.channels.retain(|c| {
            !(c.target.path == Checked::Valid(Property::MorphTargetWeights)
                && driven.get(c.target.node.value()).copied().unwrap_or(false))
        });
    }
    doc.root.animations.retain(|a| !a.channels.is_empty());
    for a in &mut doc.root.animations {
        let mut map: Vec<Option<u32>> = vec![None; a.samplers.len()];
        let mut kept = Vec::new();
        for c in &mut a.channels {
            let old = c.sampler.value();
            let new = match map.get(old).copied().flatten() {
                Some(n) => n,
                None => {
                    let Some(sampler) = a.samplers.get(old) else {
                        continue;
                    };
                    kept.push(sampler.clone());
                    let n = kept.len() as u32 - 1;
                    if let Some(slot) = map.get_mut(old) {
                        *slot = Some(n);
                    }
                    n
                }
            };
            c.sampler = Index::new(new);
        }
        a.samplers = kept;
    }
}

/// One frame on the rig: the asset with its meshes' `weights` set and the
/// head pose on a new root node (the asset's own animations of those
/// weights dropped).
///
/// # Errors
/// As [`rig_doc`].
pub fn rig_pose(
    src: Option<&GltfSource>,
    mesh: &Mesh,
    weights: &[f32],
    pose: Option<&HeadPose>,
) -> Result<Vec<u8>, GltfWriteError> {
    let (mut doc, maps) = rig_doc(src, mesh)?;
    drop_weight_channels(&mut doc, &maps);
    set_weights(&mut doc, &maps, weights);
    add_pose_node(&mut doc.root, pose);
    doc.into_glb()
}

/// A clip on the rig: the asset with one animation of its own targets'
/// weights at `fps` (linear between keys) and, with a pose a frame, the
/// head pose as a root node's channels. The first frame's weights are the
/// meshes' defaults; the asset's own animations of those weights are
/// dropped, its other animations kept.
///
/// # Errors
/// As [`rig_doc`].
pub fn rig_clip(
    src: Option<&GltfSource>,
    mesh: &Mesh,
    frames: &[Vec<f32>],
    fps: f64,
    poses: Option<&[HeadPose]>,
) -> Result<Vec<u8>, GltfWriteError> {
    let (mut doc, maps) = rig_doc(src, mesh)?;
    drop_weight_channels(&mut doc, &maps);
    if let Some(first) = frames.first() {
        set_weights(&mut doc, &maps, first);
    }
    let times: Vec<f32> = (0..frames.len()).map(|f| (f as f64 / fps) as f32).collect();
    let input = doc.add_floats(&times, Type::Scalar, true);
    let (mut samplers, mut channels) = (Vec::new(), Vec::new());
    for map in &maps {
        let nodes = nodes_of(&doc, map.mesh);
        if nodes.is_empty() {
            continue;
        }
        let out: Vec<f32> = frames.iter().flat_map(|w| local(map, w)).collect();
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
    if let Some(poses) = poses.filter(|p| p.len() == frames.len()) {
        add_pose_channels(&mut doc, poses, input, &mut samplers, &mut channels);
    }
    if !samplers.is_empty() {
        doc.root.push(Animation {
            extensions: None,
            extras: Default::default(),
            channels,
            name: Some("visage rig clip".into()),
            samplers,
        });
    }
    doc.into_glb()
}
