//! GLB output, through `gltf-json`'s typed document.
//!
//! * [`mesh_glb`]: a self-contained GLB of one mesh (positions, recomputed
//!   normals, the uploaded UVs, indices) in the uploaded vertex order.
//! * [`source_glb`]: the uploaded glTF asset itself (materials, textures,
//!   other meshes and nodes, and extensions, untouched) with only the
//!   deformed primitives' `POSITION` and `NORMAL` replaced. All buffers are
//!   packed into the GLB's single BIN chunk; new accessors are appended and
//!   the primitives re-pointed, positions mapped back through the inverse
//!   node transform.
//! * [`posed_glb`]: either, with the head pose on a new root node.
//! * [`animated_glb`]: a clip as morph targets and a weight animation.
//! * [`rig_pose`] and [`rig_clip`]: the avatar's own morph targets driven by
//!   fitted weights (one frame as the meshes' `weights`, a clip as one weight
//!   animation), no target added.
//!
//! Units and axes are the upload's (glTF: metres by convention, y up).
//! `doc.rs` is the document and its accessors, `asset.rs` the documents
//! frames go into, `clip.rs` the animation, `rig.rs` the weights on the
//! avatar's own targets.

mod asset;
mod clip;
mod doc;
mod rig;

pub use rig::{rig_clip, rig_pose};

use crate::animation::MorphSet;
use asset::{add_pose_node, drop_unused, mesh_doc, own_slot, source_doc};
use serde_json::{Value, json};
use visage_engine::mesh::Mesh;
use visage_engine::mesh::gltf_in::GltfSource;
use visage_engine::pipeline::HeadPose;

/// Errors writing a source asset back (the upload was accepted, so these
/// are rare: a matrix that cannot be inverted, a document we cannot edit).
#[derive(Debug, Clone, thiserror::Error)]
#[error("cannot write the glTF asset: {0}")]
pub struct GltfWriteError(pub String);

/// Serialises a GLB container from a JSON document and its BIN chunk
/// (buffer 0, whose declared length is set here). For documents built
/// elsewhere; the service's own go through the typed document.
pub fn write_glb(mut json: Value, bin: &[u8]) -> Vec<u8> {
    if bin.is_empty() {
        if let Some(o) = json.as_object_mut() {
            o.remove("buffers");
        }
    } else {
        json["buffers"] = json!([{"byteLength": doc::padded(bin.len())}]);
    }
    doc::container(serde_json::to_vec(&json).unwrap_or_default(), bin)
}

/// A self-contained GLB of `mesh` with `positions` (upload order), normals
/// recomputed, the mesh's UVs if it has any.
pub fn mesh_glb(mesh: &Mesh, positions: &[[f64; 3]]) -> Vec<u8> {
    // our own document always serialises
    mesh_doc(mesh, positions).into_glb().unwrap_or_default()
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

/// [`glb`] with the head pose as the transform of a new root node that
/// holds the default scene (`pose = None`: no such node).
///
/// # Errors
/// As [`source_glb`].
pub fn posed_glb(
    src: Option<&GltfSource>,
    mesh: &Mesh,
    positions: &[[f64; 3]],
    pose: Option<&HeadPose>,
) -> Result<Vec<u8>, GltfWriteError> {
    let mut doc = match src {
        Some(src) => source_doc(src, mesh, positions)?,
        None => mesh_doc(mesh, positions),
    };
    drop_unused(&mut doc);
    add_pose_node(&mut doc.root, pose);
    doc.into_glb()
}

/// The uploaded glTF asset with the deformed positions (upload order, world
/// units) written into its primitives.
///
/// # Errors
/// [`GltfWriteError`] when a node matrix is singular or the document lacks
/// the structure it had at upload.
pub(crate) fn source_glb(
    src: &GltfSource,
    mesh: &Mesh,
    positions: &[[f64; 3]],
) -> Result<Vec<u8>, GltfWriteError> {
    source_doc(src, mesh, positions)?.into_glb()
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
    morph: &MorphSet,
    fps: f64,
    poses: Option<&[HeadPose]>,
) -> Result<Vec<u8>, GltfWriteError> {
    let (mut doc, slots) = match src {
        Some(s) => (source_doc(s, mesh, rest)?, s.primitives.clone()),
        None => (mesh_doc(mesh, rest), vec![own_slot(rest.len())]),
    };
    clip::add_clip(&mut doc, slots, mesh, rest, morph, fps, poses)?;
    drop_unused(&mut doc);
    doc.into_glb()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mesh_glb_reimports_with_same_positions() {
        let face = visage_engine::mesh::procedural::procedural_face(800);
        let glb = mesh_glb(&face.mesh, &face.mesh.positions);
        let (m, src) =
            visage_engine::mesh::gltf_in::parse(&glb, &Default::default(), None).unwrap();
        assert_eq!(m.positions.len(), face.mesh.positions.len());
        assert_eq!(m.triangles, face.mesh.triangles);
        for (a, b) in m.positions.iter().zip(&face.mesh.positions) {
            assert!(visage_engine::geom::norm(visage_engine::geom::sub(*a, *b)) < 1e-5);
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
            visage_engine::mesh::gltf_in::parse(&again, &Default::default(), None).unwrap();
        assert!((m2.positions[5][0] - moved[5][0]).abs() < 1e-5);
    }

    #[test]
    fn rig_clips_keep_the_assets_other_animations_and_drop_its_weight_channels() {
        let face = visage_engine::mesh::procedural::procedural_face(600);
        let rest = &face.mesh.positions;
        let lift: Vec<[f32; 3]> = rest
            .iter()
            .map(|p| [0.0, (0.1 * p[0]) as f32, 0.0])
            .collect();
        let morph = MorphSet {
            targets: vec![lift],
            weights: vec![vec![0.0], vec![1.0]],
            max_error: 0.0,
            names: vec!["lift".into()],
        };
        let pose = HeadPose {
            rotation: [0.0, 0.0, 0.0, 1.0],
            translation: [0.0; 3],
            scale: 1.0,
        };
        let asset =
            animated_glb(None, &face.mesh, rest, &morph, 25.0, Some(&[pose, pose])).unwrap();
        let (mesh, src) =
            visage_engine::mesh::gltf_in::parse(&asset, &Default::default(), None).unwrap();
        assert_eq!(mesh.morph_targets.len(), 1);
        assert_eq!(mesh.morph_targets[0].name, "lift");
        assert_eq!(src.targets[0].targets, vec![0]);
        let clip = rig_clip(
            Some(&src),
            &mesh,
            &[vec![0.2], vec![0.7], vec![0.4]],
            25.0,
            None,
        )
        .unwrap();
        let g = gltf::Gltf::from_slice(&clip).unwrap();
        let anims: Vec<_> = g.animations().collect();
        assert_eq!(anims.len(), 2);
        let weights = |a: &gltf::Animation| {
            a.channels()
                .filter(|c| c.target().property() == gltf::animation::Property::MorphTargetWeights)
                .count()
        };
        // the asset's pose channels stay, its weight channel is gone
        assert_eq!(weights(&anims[0]), 0);
        assert_eq!(anims[0].channels().count(), 2);
        assert_eq!(anims[0].samplers().count(), 2);
        assert_eq!(weights(&anims[1]), 1);
        assert_eq!(g.meshes().next().unwrap().weights(), Some(&[0.2f32][..]));
    }
}
