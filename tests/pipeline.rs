//! The frame pipeline with synthetic truth: a procedural face, an
//! expression with depth from the shipped expression model, and known head
//! poses projected orthographically and through a pinhole. The head pose
//! must come back, and the expression alone must reach the mesh.

use nalgebra::{Rotation3, Vector3};
use visage::engine::deform::DeformOptions;
use visage::engine::expression::{self, FaceFrame};
use visage::engine::pipeline::{
    Anchors, FrameInput, HandleSpec, HeadPoseMode, Measurement, Rig, RigConfig, Stream,
};
use visage::engine::pose::{Camera, rotation_angle};
use visage::samples::{self, SampleFace};

fn face() -> SampleFace {
    SampleFace::procedural(2500)
}

#[derive(Clone, Copy)]
enum Cam {
    Ortho,
    Pinhole { f: f64, depth: f64 },
}

/// Image points of the face's handles displaced by `d` (mesh units), posed
/// by `r` about the handles' centroid, scaled by `s` and shifted by `t`
/// pixels.
fn posed_pixels(
    rest: &[[f64; 3]],
    d: &[[f64; 3]],
    r: &Rotation3<f64>,
    s: f64,
    t: [f64; 2],
    cam: Cam,
) -> Vec<Option<[f64; 2]>> {
    let n = rest.len() as f64;
    let c = rest
        .iter()
        .fold(Vector3::zeros(), |a, p| a + Vector3::from(*p))
        / n;
    rest.iter()
        .zip(d)
        .map(|(p, d)| {
            let q = r * (Vector3::from(*p) + Vector3::from(*d) - c);
            Some(match cam {
                Cam::Ortho => [320.0 + t[0] + s * 20.0 * q.x, 240.0 + t[1] - s * 20.0 * q.y],
                Cam::Pinhole { f, depth } => {
                    // a rigid move: `t` pixels' worth at the head's depth
                    let d = depth / s;
                    let q = q + Vector3::new(t[0] * d / f, -t[1] * d / f, 0.0);
                    let z = d - q.z;
                    [320.0 + f * q.x / z, 240.0 - f * q.y / z]
                }
            })
        })
        .collect()
}

fn rig(f: &SampleFace, cam: Cam) -> Rig {
    let probe = visage::engine::deform::DeformationSession::new(
        &f.mesh,
        &f.features,
        &[],
        DeformOptions::default(),
    )
    .unwrap();
    let rest = probe.feature_rest();
    let zero = vec![[0.0; 3]; 16];
    let reference: Vec<Option<Vec<f64>>> =
        posed_pixels(&rest, &zero, &Rotation3::identity(), 1.0, [0.0; 2], cam)
            .into_iter()
            .map(|p| p.map(|p| p.to_vec()))
            .collect();
    let camera = match cam {
        Cam::Ortho => None,
        Cam::Pinhole { f, .. } => Some(Camera {
            focal_px: f,
            center: Some([320.0, 240.0]),
        }),
    };
    Rig::new(
        &f.mesh,
        &HandleSpec {
            field: "features",
            attachments: f
                .features
                .iter()
                .map(|&v| Some(visage::engine::deform::Attachment::Vertex(v)))
                .collect(),
            reference: Some(reference),
            mouth_corners: samples::MOUTH_CORNERS,
        },
        &Anchors::Auto,
        DeformOptions::default(),
        RigConfig {
            camera,
            ..Default::default()
        },
    )
    .unwrap()
}

fn rel_rms(a: &[[f64; 3]], b: &[[f64; 3]], rest: &[[f64; 3]]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>())
        .sum();
    let den: f64 = b
        .iter()
        .zip(rest)
        .map(|(p, q)| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>())
        .sum();
    (num / den.max(1e-300)).sqrt()
}

fn poses() -> Vec<(f64, f64, f64, f64, [f64; 2])> {
    let mut v = Vec::new();
    for &yaw in &[-30.0, -15.0, 0.0, 15.0, 30.0] {
        for &pitch in &[-20.0, 0.0, 20.0] {
            for &roll in &[-15.0, 15.0] {
                let s = 1.0 + 0.1 * (yaw / 30.0);
                v.push((
                    yaw,
                    pitch,
                    roll,
                    s,
                    [12.0 * pitch / 20.0, -9.0 * roll / 15.0],
                ));
            }
        }
    }
    v
}

/// An expression with depth, as real faces move: a mix of the shipped
/// expression model's first components at the rig's handles (mesh units).
/// (A 2D pose fit from 16 points cannot see depth; the rig reads the image
/// motion under a turned head with the model's depth, so an expression
/// without the depth real faces have, a scripted X–Y one, comes back
/// bent. The bench measures expressions outside the model, held out.)
fn model_expression(rest: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let frame = FaceFrame::new(rest[12], rest[13], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
    let at = expression::model().unwrap().at_handles(rest, &frame);
    let mix = [1.5, -1.0, 0.8, 0.5];
    (0..rest.len())
        .map(|k| {
            let mut d = [0.0; 3];
            for ((b, s), c) in at.basis.iter().zip(&at.sigma).zip(mix) {
                for (x, v) in d.iter_mut().zip(b[k]) {
                    *x += c * s * v;
                }
            }
            d
        })
        .collect()
}

fn check(cam: Cam) {
    let f = face();
    let rig = rig(&f, cam);
    let rest = rig.session.feature_rest();
    let expression = model_expression(&rest);
    let still = {
        let pts = posed_pixels(
            &rest,
            &expression,
            &Rotation3::identity(),
            1.0,
            [0.0; 2],
            cam,
        );
        rig.run(
            &FrameInput::new(Measurement::Points2d(pts)),
            &mut Stream::default(),
        )
        .unwrap()
    };
    let mut errs = Vec::new();
    let mut worst_rel: f64 = 0.0;
    for (yaw, pitch, roll, s, t) in poses() {
        let r =
            Rotation3::from_euler_angles(pitch.to_radians(), yaw.to_radians(), roll.to_radians());
        let pts = posed_pixels(&rest, &expression, &r, s, t, cam);
        let out = rig
            .run(
                &FrameInput::new(Measurement::Points2d(pts)),
                &mut Stream::default(),
            )
            .unwrap();
        let hp = out.head_pose.expect("a pose");
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            hp.rotation[3],
            hp.rotation[0],
            hp.rotation[1],
            hp.rotation[2],
        ));
        let err = rotation_angle(&(q.to_rotation_matrix().inverse() * r)).to_degrees();
        errs.push(err);
        let rel = rel_rms(
            &out.frame.positions,
            &still.frame.positions,
            &f.mesh.positions,
        );
        worst_rel = worst_rel.max(rel);
    }
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let max = errs.iter().copied().fold(0.0, f64::max);
    assert!(
        mean <= 1.0 && max <= 2.0,
        "rotation error mean {mean}° max {max}°"
    );
    // measured 0.21 orthographic, 0.20 through the pinhole; reading the
    // image motion without the model's depth gives 0.73
    assert!(worst_rel <= 0.25, "expression rel RMS {worst_rel}");
}

#[test]
fn orthographic_poses_come_back_and_leave_the_expression() {
    check(Cam::Ortho);
}

#[test]
fn perspective_poses_come_back_with_the_camera_given() {
    check(Cam::Pinhole {
        f: 1200.0,
        depth: 60.0,
    });
}

#[test]
fn the_reference_frame_is_rest_and_ignore_is_the_paper() {
    let f = face();
    let r = rig(&f, Cam::Ortho);
    let rest = r.session.feature_rest();
    let zero = vec![[0.0; 3]; 16];
    let pts = posed_pixels(
        &rest,
        &zero,
        &Rotation3::identity(),
        1.0,
        [0.0; 2],
        Cam::Ortho,
    );
    let out = r
        .run(
            &FrameInput::new(Measurement::Points2d(pts.clone())),
            &mut Stream::default(),
        )
        .unwrap();
    let diag = f.mesh.diagonal();
    let moved = out
        .frame
        .positions
        .iter()
        .zip(&f.mesh.positions)
        .map(|(a, b)| visage::engine::geom::norm(visage::engine::geom::sub(*a, *b)))
        .fold(0.0, f64::max);
    assert!(moved <= 1e-6 * diag, "{moved}");
    let hp = out.head_pose.unwrap();
    assert!((hp.rotation[3] - 1.0).abs() < 1e-9 && (hp.scale - 1.0).abs() < 1e-9);
    // a pure head turn: with head_pose = ignore it all becomes expression
    let turn = Rotation3::from_euler_angles(0.0, 0.3, 0.0);
    let turned = posed_pixels(&rest, &zero, &turn, 1.0, [0.0; 2], Cam::Ortho);
    let kept = r
        .run(
            &FrameInput::new(Measurement::Points2d(turned.clone())),
            &mut Stream::default(),
        )
        .unwrap();
    assert!(
        kept.quality.max_displacement < 1e-3 * diag,
        "{}",
        kept.quality.max_displacement
    );
    let paper = Rig::new(
        &f.mesh,
        &HandleSpec {
            field: "features",
            attachments: f
                .features
                .iter()
                .map(|&v| Some(visage::engine::deform::Attachment::Vertex(v)))
                .collect(),
            reference: Some(pts.iter().map(|p| p.map(|p| p.to_vec())).collect()),
            mouth_corners: samples::MOUTH_CORNERS,
        },
        &Anchors::List(vec![]),
        DeformOptions::default(),
        RigConfig {
            head_pose: HeadPoseMode::Ignore,
            ..Default::default()
        },
    )
    .unwrap();
    let fake = paper
        .run(
            &FrameInput::new(Measurement::Points2d(turned)),
            &mut Stream::default(),
        )
        .unwrap();
    assert!(fake.head_pose.is_none());
    assert!(fake.quality.max_displacement > 0.5);
}

#[test]
fn missing_points_are_reported_and_ignored() {
    let f = face();
    let r = rig(&f, Cam::Ortho);
    let rest = r.session.feature_rest();
    let expression = samples::clip_displacements(1.0);
    let mut pts = posed_pixels(
        &rest,
        &expression,
        &Rotation3::identity(),
        1.0,
        [0.0; 2],
        Cam::Ortho,
    );
    pts[15] = None;
    let out = r
        .run(
            &FrameInput::new(Measurement::Points2d(pts)),
            &mut Stream::default(),
        )
        .unwrap();
    assert_eq!(out.quality.missing, vec![15]);
    assert_eq!(out.displacements[15], [0.0; 3]);
    // too few points for a pose
    let none: Vec<Option<[f64; 2]>> = (0..16).map(|k| (k < 3).then_some([1.0, 2.0])).collect();
    assert!(
        r.run(
            &FrameInput::new(Measurement::Points2d(none)),
            &mut Stream::default()
        )
        .is_err()
    );
}

/// The rig's handles in the image, head-on and still (no expression).
fn still_points(r: &Rig) -> Vec<Option<[f64; 2]>> {
    let rest = r.session.feature_rest();
    let zero = vec![[0.0; 3]; rest.len()];
    posed_pixels(
        &rest,
        &zero,
        &Rotation3::identity(),
        1.0,
        [0.0; 2],
        Cam::Ortho,
    )
}

/// `base` with uniform noise of `amplitude` pixels peak to peak on each
/// coordinate, from a deterministic generator at `seed`.
fn noisy(base: &[Option<[f64; 2]>], seed: &mut u64, amplitude: f64) -> Vec<Option<[f64; 2]>> {
    let mut next = || {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
        ((*seed >> 11) as f64 / (1u64 << 53) as f64) - 0.5
    };
    base.iter()
        .map(|p| p.map(|p| [p[0] + amplitude * next(), p[1] + amplitude * next()]))
        .collect()
}

#[test]
fn the_pose_prior_steadies_a_still_head_and_is_off_by_default() {
    let f = face();
    let r = rig(&f, Cam::Ortho);
    let base = still_points(&r);
    // per setting: the head pose's frame-to-frame turn (degrees) and the
    // displacements' frame-to-frame change, summed over frames 11..40
    let mut turn = [0.0f64; 3];
    let mut jitter = [0.0f64; 3];
    let mut answers: Vec<Vec<Vec<[f64; 3]>>> = vec![Vec::new(); 3];
    let settings = [
        None,
        Some(None),
        Some(Some(visage::engine::smoothing::OneEuro::default())),
    ];
    for (k, pose_smoothing) in settings.into_iter().enumerate() {
        let mut stream = Stream::default();
        let mut seed = 11u64;
        let mut prev: Option<(Rotation3<f64>, Vec<[f64; 3]>)> = None;
        for n in 0..40 {
            let pts = noisy(&base, &mut seed, 0.6);
            let mut input = FrameInput::new(Measurement::Points2d(pts));
            input.pose_smoothing = pose_smoothing;
            let out = r.run(&input, &mut stream).unwrap();
            let q = out.head_pose.unwrap().rotation;
            let rot = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q[3], q[0], q[1], q[2],
            ))
            .to_rotation_matrix();
            if n > 10
                && let Some((pr, pd)) = &prev
            {
                turn[k] += rotation_angle(&(pr.inverse() * rot)).to_degrees();
                jitter[k] += out
                    .displacements
                    .iter()
                    .zip(pd)
                    .map(|(a, b)| visage::engine::geom::norm(visage::engine::geom::sub(*a, *b)))
                    .sum::<f64>();
            }
            answers[k].push(out.displacements.clone());
            prev = Some((rot, out.displacements));
        }
    }
    // off by default: the rig's default and an explicit off are the same frames
    assert_eq!(answers[0], answers[1]);
    assert!(turn[2] < 0.5 * turn[0], "head turn per frame {turn:?}");
    // the expression is taken at each frame's own fit: the prior does not move it
    assert_eq!(answers[0], answers[2]);
    assert_eq!(jitter[0], jitter[2]);
}

#[test]
fn smoothing_reduces_jitter_on_a_still_face() {
    let f = face();
    let r = rig(&f, Cam::Ortho);
    let base = still_points(&r);
    let mut jitter = [0.0f64; 2];
    for (k, smoothing) in [None, Some(visage::engine::smoothing::OneEuro::default())]
        .into_iter()
        .enumerate()
    {
        let mut stream = Stream::default();
        let mut seed = 7u64;
        let mut prev: Option<Vec<[f64; 3]>> = None;
        for n in 0..40 {
            let pts = noisy(&base, &mut seed, 1.0);
            let mut input = FrameInput::new(Measurement::Points2d(pts));
            input.smoothing = Some(smoothing);
            let out = r.run(&input, &mut stream).unwrap();
            if n > 10
                && let Some(p) = &prev
            {
                jitter[k] += out
                    .displacements
                    .iter()
                    .zip(p)
                    .map(|(a, b)| visage::engine::geom::norm(visage::engine::geom::sub(*a, *b)))
                    .sum::<f64>();
            }
            prev = Some(out.displacements);
        }
    }
    assert!(jitter[1] < 0.5 * jitter[0], "{jitter:?}");
}

/// A clip's smoothing runs over the whole clip, in order, whatever the
/// thread count: every frame's handle displacements (the smoothed input,
/// before the solve) are the same with one thread and with two.
#[test]
fn a_clips_smoothing_does_not_depend_on_the_threads() {
    let f = face();
    let r = rig(&f, Cam::Ortho);
    let base = still_points(&r);
    let mut seed = 11u64;
    let inputs: Vec<_> = (0..12)
        .map(|_| {
            let mut input = FrameInput::new(Measurement::Points2d(noisy(&base, &mut seed, 1.0)));
            input.smoothing = Some(Some(visage::engine::smoothing::OneEuro::default()));
            r.check(input).unwrap()
        })
        .collect();
    let one = visage::engine::pipeline::solve_clip(&r, &inputs, 1).unwrap();
    let two = visage::engine::pipeline::solve_clip(&r, &inputs, 2).unwrap();
    assert_eq!(one.len(), two.len());
    for (k, (a, b)) in one.iter().zip(&two).enumerate() {
        assert_eq!(a.displacements, b.displacements, "frame {k}");
    }
}
