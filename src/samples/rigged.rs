//! The sample face as a rigged avatar: a GLB whose morph targets carry
//! ARKit names, so a newcomer can try blendshape weights (`output:
//! weights`, `encoding: rig`) with curl and no asset of their own.
//!
//! The targets are not an artist's: each is the face's own deformation
//! (default options, automatic anchors) of a scripted motion of the 16
//! features, so they are as smooth as the service's output, and frames made
//! from the same motions recover their weights.

use super::SampleFace;
use crate::engine::deform::{DeformError, DeformOptions, DeformationSession, Workspace};
use crate::engine::mesh::MorphTarget;

/// One feature's motion: its position in the features, and where it moves.
type FeatureMove = (usize, [f64; 3]);

/// Feature motions of the demo targets, in units of the mouth width
/// (x to the subject's left, y up, z toward the camera), by feature
/// position in [`super::FEATURE_NAMES`] order.
const DEMO: [(&str, &[FeatureMove]); 9] = [
    (
        "jawOpen",
        &[
            (15, [0.0, -0.16, 0.0]),
            (12, [0.01, -0.05, 0.0]),
            (13, [-0.01, -0.05, 0.0]),
        ],
    ),
    ("mouthSmileLeft", &[(13, [0.06, 0.06, -0.01])]),
    ("mouthSmileRight", &[(12, [-0.06, 0.06, -0.01])]),
    (
        "mouthPucker",
        &[
            (12, [0.06, 0.0, 0.04]),
            (13, [-0.06, 0.0, 0.04]),
            (14, [0.0, 0.0, 0.04]),
            (15, [0.0, 0.0, 0.04]),
        ],
    ),
    (
        "mouthStretchLeft",
        &[(13, [0.05, -0.03, 0.0]), (15, [0.01, -0.02, 0.0])],
    ),
    (
        "browInnerUp",
        &[(1, [0.0, 0.08, 0.0]), (2, [0.0, 0.08, 0.0])],
    ),
    (
        "browDownLeft",
        &[(2, [-0.01, -0.05, 0.0]), (3, [0.0, -0.04, 0.0])],
    ),
    (
        "browDownRight",
        &[(1, [0.01, -0.05, 0.0]), (0, [0.0, -0.04, 0.0])],
    ),
    (
        "noseSneerLeft",
        &[(10, [0.01, 0.04, 0.0]), (3, [0.0, -0.02, 0.0])],
    ),
];

/// The demo targets' names, in the GLB's order.
pub fn demo_names() -> Vec<&'static str> {
    DEMO.iter().map(|d| d.0).collect()
}

/// The 16 features' displacements (mesh units) of demo target `k` at
/// weight 1 on `face`.
pub fn demo_motion(face: &SampleFace, k: usize) -> Vec<[f64; 3]> {
    let s = face.mouth_width();
    let mut d = vec![[0.0; 3]; face.features.len()];
    if let Some((_, moves)) = DEMO.get(k) {
        for &(f, m) in moves.iter() {
            if let Some(slot) = d.get_mut(f) {
                *slot = m.map(|x| x * s);
            }
        }
    }
    d
}

/// The face with its demo morph targets (the session's own solves).
///
/// # Errors
/// A deformation error (not expected for the built-in faces).
pub fn rigged_face(face: &SampleFace) -> Result<crate::engine::mesh::Mesh, DeformError> {
    let options = DeformOptions::default();
    let anchors = face.auto_anchors(options.weld_tolerance);
    let session = DeformationSession::new(&face.mesh, &face.features, &anchors, options)?;
    let mut ws = Workspace::default();
    let mut mesh = face.mesh.clone();
    for (k, (name, _)) in DEMO.iter().enumerate() {
        let f = session.solve(&demo_motion(face, k), None, &mut ws)?;
        mesh.morph_targets.push(MorphTarget {
            name: (*name).to_string(),
            deltas: f
                .positions
                .iter()
                .zip(&face.mesh.positions)
                .map(|(p, r)| [0, 1, 2].map(|a| (p[a] - r[a]) as f32))
                .collect(),
        });
    }
    Ok(mesh)
}

/// Why the rigged sample could not be made (not expected for the built-in
/// faces).
#[derive(Debug, Clone, thiserror::Error)]
pub enum RiggedError {
    /// A target's solve failed.
    #[error(transparent)]
    Deform(#[from] DeformError),
    /// The GLB could not be written.
    #[error(transparent)]
    Write(#[from] crate::output::gltf::GltfWriteError),
}

/// The rigged face as a GLB: the mesh, its targets (with normal deltas)
/// named in `extras.targetNames`, weights 0.
///
/// # Errors
/// [`RiggedError`].
pub fn rigged_glb(face: &SampleFace) -> Result<Vec<u8>, RiggedError> {
    let mesh = rigged_face(face)?;
    let zeros = vec![0.0; mesh.morph_targets.len()];
    Ok(crate::output::gltf::rig_pose(None, &mesh, &zeros, None)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_weights_come_back_from_their_own_motions() {
        let face = SampleFace::procedural(1500);
        let mesh = rigged_face(&face).unwrap();
        let fit = crate::output::blendshapes::BlendshapeFit::new(&mesh, &[]).unwrap();
        let session = DeformationSession::new(
            &face.mesh,
            &face.features,
            &face.auto_anchors(1e-6),
            DeformOptions::default(),
        )
        .unwrap();
        let mut ws = Workspace::default();
        for k in 0..DEMO.len() {
            let f = session
                .solve(&demo_motion(&face, k), None, &mut ws)
                .unwrap();
            let w = fit.fit_surface(&face.mesh.positions, &f.positions);
            assert!((w.weights[k] - 1.0).abs() < 0.02, "{k}: {:?}", w.weights);
        }
    }
}
