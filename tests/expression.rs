//! Pose apart from expression, with synthetic truth on the built-in ICT
//! face and MediaPipe landmarks: an expression the shipped model spans is
//! not read as head motion, under a still and a turned head; `head_pose:
//! ignore` keeps the depth of 3D landmarks; the stats say how much of the
//! motion the model explained. A neutral that is neutral: a reference with
//! an expression is estimated and taken away (`neutral: estimate`), and a
//! stream refines its neutral from a calmer frame of the same face.

use nalgebra::{Rotation3, Vector3};
use visage::engine::deform::{Attachment, DeformOptions};
use visage::engine::expression::{FaceFrame, model};
use visage::engine::landmarks::{MEDIAPIPE_POINTS, correspond_mediapipe};
use visage::engine::pipeline::{
    Anchors, FrameInput, HandleSpec, HeadPoseMode, Measurement, NeutralMode, On, Rig, RigConfig,
    Stream,
};
use visage::engine::pose::rotation_angle;
use visage::samples::SampleFace;

const PX: f64 = 23.0;

fn point_at(a: &Attachment, p: &[[f64; 3]]) -> [f64; 3] {
    a.point(p).unwrap()
}

/// MediaPipe-convention image points of mesh points turned by `r` about
/// `c`.
fn mediapipe_pixels(
    points: &[Option<[f64; 3]>],
    c: [f64; 3],
    r: &Rotation3<f64>,
) -> Vec<Option<[f64; 3]>> {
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
    rig_on(
        s,
        &s.rest,
        RigConfig {
            head_pose: mode,
            ..Default::default()
        },
    )
}

/// A rig whose reference frame shows the face's landmarks at `reference`
/// (mesh units), head-on.
fn rig_on(s: &Scene, reference: &[Option<[f64; 3]>], config: RigConfig) -> Rig {
    let reference = points(&mediapipe_pixels(
        reference,
        s.centre,
        &Rotation3::identity(),
    ));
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
        config,
    )
    .unwrap()
}

/// Image points as a reference frame's entries.
fn points(p: &[Option<[f64; 3]>]) -> Vec<Option<Vec<f64>>> {
    p.iter().map(|p| p.map(|p| p.to_vec())).collect()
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
            .run(
                &FrameInput::new(Measurement::Points3d(mediapipe_pixels(
                    &expr, s.centre, &truth,
                ))),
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
        .run(
            &FrameInput::new(Measurement::Points3d(mediapipe_pixels(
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
        .run(
            &FrameInput::new(Measurement::Points3d(mediapipe_pixels(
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

/// The mesh a rig gives for the face's landmarks at `at` (mesh units), seen
/// head-on.
fn mesh_for(s: &Scene, r: &Rig, at: &[Option<[f64; 3]>]) -> Vec<[f64; 3]> {
    let m = Measurement::Points3d(mediapipe_pixels(at, s.centre, &Rotation3::identity()));
    r.run(&FrameInput::new(m), &mut Stream::default())
        .unwrap()
        .frame
        .positions
}

/// Mean distance between two vertex lists, mesh units.
fn apart(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| {
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .sum::<f64>()
        / a.len() as f64
}

fn neutral(mode: NeutralMode) -> RigConfig {
    RigConfig {
        neutral: Some(mode),
        ..Default::default()
    }
}

#[test]
fn an_estimated_neutral_takes_the_references_expression_away() {
    let s = scene();
    let talking = expressed(&s, 0.3);
    let rest = &s.face.mesh.positions;
    let paper = rig_on(&s, &talking, neutral(NeutralMode::Reference));
    let estimated = rig_on(&s, &talking, neutral(NeutralMode::Estimate));
    // the reference's expression as the mesh shows it, for scale
    let truth = mesh_for(&s, &rig(&s, HeadPoseMode::Remove), &talking);
    let size = apart(&truth, rest);
    assert!(size > 0.01, "the expression moves the mesh ({size})");
    // a neutral frame: the paper's neutral shows the expression reversed;
    // the estimate shows the neutral mesh
    let calm_paper = apart(&mesh_for(&s, &paper, &s.rest), rest);
    let calm = apart(&mesh_for(&s, &estimated, &s.rest), rest);
    assert!(calm_paper > 0.6 * size, "{calm_paper} of {size}");
    assert!(calm < 0.1 * size, "{calm} of {size}");
    // the reference frame itself shows its expression, not the neutral mesh
    let own = apart(&mesh_for(&s, &estimated, &talking), &truth);
    assert!(own < 0.1 * size, "{own} of {size}");
    assert!(apart(&mesh_for(&s, &paper, &talking), rest) < 1e-6);
    // what the estimate found: the first component, near the amount put in
    let e = estimated.reference().expression().unwrap();
    assert_eq!(estimated.reference().mode(), NeutralMode::Estimate);
    assert!(
        (e.coefficients[0] - 0.3).abs() < 0.05,
        "{:?}",
        e.coefficients
    );
    assert!(
        e.residual < 0.2 * e.size,
        "{} against {}",
        e.residual,
        e.size
    );
    assert!(paper.reference().expression().is_none());
}

#[test]
fn with_a_neutral_reference_the_estimate_changes_nothing() {
    let s = scene();
    let plain = rig_on(&s, &s.rest, neutral(NeutralMode::Reference));
    let estimated = rig_on(&s, &s.rest, neutral(NeutralMode::Estimate));
    let frame = expressed(&s, 0.4);
    let a = mesh_for(&s, &plain, &frame);
    let b = mesh_for(&s, &estimated, &frame);
    let size = apart(&a, &s.face.mesh.positions);
    assert!(apart(&a, &b) < 0.01 * size, "{} of {size}", apart(&a, &b));
    assert!(estimated.reference().expression().unwrap().size < 1e-3);
}

#[test]
fn a_stream_refines_its_neutral_from_a_calmer_frame_of_the_same_face() {
    let s = scene();
    let r = rig_on(&s, &expressed(&s, 0.3), neutral(NeutralMode::Estimate));
    let current = r.reference().clone();
    let turn = Rotation3::from_euler_angles(0.1, 0.3, 0.0);
    let seen = |at: &[Option<[f64; 3]>], rot: &Rotation3<f64>| {
        points(&mediapipe_pixels(at, s.centre, rot))
    };
    // a more expressive frame is no better neutral
    assert!(
        r.refine(&current, &seen(&expressed(&s, 0.5), &turn))
            .is_none()
    );
    // another face (its eyes and mouth a fifth wider apart) is not this one's neutral
    let other: Vec<Option<[f64; 3]>> = s
        .rest
        .iter()
        .map(|p| p.map(|p| [s.centre[0] + 1.2 * (p[0] - s.centre[0]), p[1], p[2]]))
        .collect();
    assert!(
        r.refine(&current, &seen(&other, &Rotation3::identity()))
            .is_none()
    );
    // a calm frame, with the head turned, is
    let calm = r.refine(&current, &seen(&s.rest, &turn)).unwrap();
    assert!(calm.expression().unwrap().size < 0.1 * current.expression().unwrap().size);
    // and the head pose stays relative to the first reference
    let checked = r
        .check(FrameInput::new(Measurement::Points3d(mediapipe_pixels(
            &s.rest, s.centre, &turn,
        ))))
        .unwrap();
    let out = r
        .run(&checked, On::stream(&mut Stream::default()).against(&calm))
        .unwrap();
    let err = angle(&out.head_pose.unwrap(), &turn);
    assert!(err < 0.1, "rotation error {err}°");
    assert!(out.quality.max_displacement < 1e-3 * r.face_size());
}
