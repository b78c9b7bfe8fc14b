//! Pose apart from expression, with synthetic truth on the built-in ICT
//! face and MediaPipe landmarks: an expression the shipped model spans is
//! not read as head motion, under a still and a turned head; `head_pose:
//! ignore` keeps the depth of 3D landmarks; the stats say how much of the
//! motion the model explained.

use nalgebra::{Rotation3, Vector3};
use visage::engine::deform::{Attachment, DeformOptions};
use visage::engine::expression::{FaceFrame, model};
use visage::engine::landmarks::{MEDIAPIPE_POINTS, correspond_mediapipe};
use visage::engine::pipeline::{
    Anchors, FrameInput, HandleSpec, HeadPoseMode, Measurement, Rig, RigConfig, Stream,
};
use visage::engine::pose::rotation_angle;
use visage::samples::SampleFace;

const PX: f64 = 23.0;

fn point_at(a: &Attachment, p: &[[f64; 3]]) -> [f64; 3] {
    a.point(p).unwrap()
}

/// MediaPipe-convention image points of mesh points turned by `r` about
/// `c`.
fn shoot(points: &[Option<[f64; 3]>], c: [f64; 3], r: &Rotation3<f64>) -> Vec<Option<[f64; 3]>> {
    points
        .iter()
        .map(|p| {
            p.map(|p| {
                let q = r * (Vector3::from(p) - Vector3::from(c));
                [360.0 + PX * q.x, 264.0 - PX * q.y, -PX * q.z]
            })
        })
        .collect()
}

struct Scene {
    face: SampleFace,
    attachments: Vec<Option<Attachment>>,
    rest: Vec<Option<[f64; 3]>>,
    centre: [f64; 3],
}

fn scene() -> Scene {
    let face = SampleFace::ict().unwrap();
    let c = correspond_mediapipe(&face.mesh, &face.features).unwrap();
    let mut attachments = c.attachments;
    attachments.resize(MEDIAPIPE_POINTS, None);
    let rest: Vec<Option<[f64; 3]>> = attachments
        .iter()
        .map(|a| a.map(|a| point_at(&a, &face.mesh.positions)))
        .collect();
    let n = rest.iter().flatten().count() as f64;
    let mut centre = [0.0; 3];
    for p in rest.iter().flatten() {
        for k in 0..3 {
            centre[k] += p[k] / n;
        }
    }
    Scene {
        face,
        attachments,
        rest,
        centre,
    }
}

fn rig(s: &Scene, mode: HeadPoseMode) -> Rig {
    let reference = shoot(&s.rest, s.centre, &Rotation3::identity())
        .into_iter()
        .map(|p| p.map(|p| p.to_vec()))
        .collect();
    Rig::new(
        &s.face.mesh,
        &HandleSpec {
            field: "landmarks",
            attachments: s.attachments.clone(),
            reference: Some(reference),
            mouth_corners: [61, 291],
        },
        &Anchors::Auto,
        DeformOptions::default(),
        RigConfig {
            head_pose: mode,
            ..Default::default()
        },
    )
    .unwrap()
}

/// The landmarks moved by `amount` of the shipped model's first component
/// (its largest: the jaw and lips), carried to the face's landmarks.
fn expressed(s: &Scene, amount: f64) -> Vec<Option<[f64; 3]>> {
    let [a, b] = [61, 291].map(|i| s.rest[i].unwrap());
    let frame = FaceFrame::new(a, b, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
    let present: Vec<[f64; 3]> = s.rest.iter().flatten().copied().collect();
    let at = model().unwrap().at_handles(&present, &frame);
    let mut k = 0;
    s.rest
        .iter()
        .map(|p| {
            p.map(|p| {
                let d = at.basis[0][k];
                k += 1;
                [0, 1, 2].map(|c| p[c] + amount * d[c])
            })
        })
        .collect()
}

fn angle(hp: &visage::engine::pipeline::HeadPose, truth: &Rotation3<f64>) -> f64 {
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        hp.rotation[3],
        hp.rotation[0],
        hp.rotation[1],
        hp.rotation[2],
    ));
    rotation_angle(&(q.to_rotation_matrix().inverse() * truth)).to_degrees()
}

#[test]
fn a_modelled_expression_is_not_read_as_head_motion() {
    let s = scene();
    let r = rig(&s, HeadPoseMode::Remove);
    let expr = expressed(&s, 0.3);
    for truth in [
        Rotation3::identity(),
        Rotation3::from_euler_angles(0.2, -0.4, 0.1),
    ] {
        let out = r
            .frame(
                &FrameInput::new(Measurement::Points3d(shoot(&expr, s.centre, &truth))),
                &mut Stream::default(),
            )
            .unwrap();
        let err = angle(&out.head_pose.unwrap(), &truth);
        assert!(err < 0.05, "rotation error {err}°");
        let share = out.quality.expression_share.unwrap();
        assert!(share > 0.9, "expression share {share}");
        assert!(out.quality.expression_residual.unwrap() < 0.05);
    }
    // the neutral is explained by nothing, and nothing is left
    let out = r
        .frame(
            &FrameInput::new(Measurement::Points3d(shoot(
                &s.rest,
                s.centre,
                &Rotation3::identity(),
            ))),
            &mut Stream::default(),
        )
        .unwrap();
    assert!(out.quality.max_displacement < 1e-6);
}

#[test]
fn ignore_keeps_the_depth_of_3d_landmarks() {
    let s = scene();
    let r = rig(&s, HeadPoseMode::Ignore);
    // the nose tip (landmark 1) comes 0.5 units toward the camera
    let mut moved = s.rest.clone();
    if let Some(p) = moved[1].as_mut() {
        p[2] += 0.5;
    }
    let out = r
        .frame(
            &FrameInput::new(Measurement::Points3d(shoot(
                &moved,
                s.centre,
                &Rotation3::identity(),
            ))),
            &mut Stream::default(),
        )
        .unwrap();
    assert!(out.head_pose.is_none());
    let h = r.handle_of_point()[1].unwrap().get();
    let d = out.displacements[h];
    // f3/f2 turns the 23 px per unit back into mesh units
    assert!((d[2] - 0.5).abs() < 0.01, "{d:?}");
    assert!(d[0].abs() < 1e-6 && d[1].abs() < 1e-6, "{d:?}");
}
