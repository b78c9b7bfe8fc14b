//! Never a broken answer (issue 42): whatever a stream sends, every frame's
//! answer is finite and within ten bounding-box diagonals of the mesh's
//! centre, and a stream recovers after its wild frames.
//!
//! Seeded random streams mix jitter, jumps, a face flipped or squashed,
//! points collapsing onto a line and neutral frames between wild ones, on
//! the procedural sample face through the one frame pipeline (3D
//! displacements of the 16 features, warm-started frame to frame).

use proptest::prelude::*;
use std::sync::OnceLock;
use visage::engine::deform::Settled;
use visage::engine::pipeline::{FrameInput, Implausible, Measurement, Rig, Stream};
use visage::samples::SampleFace;

struct Fixture {
    rig: Rig,
    /// The features' rest positions, mesh units.
    rest: Vec<[f64; 3]>,
    /// The rest mesh in upload order.
    rest_mesh: Vec<[f64; 3]>,
    centre: [f64; 3],
    diagonal: f64,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let face = SampleFace::procedural(800);
        let rig = visage::samples::tracking::sample_rig(&face).expect("the sample rig builds");
        let rest = rig.session.feature_rest();
        let rest_mesh = rig.session.rest_positions().to_vec();
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in &rest_mesh {
            for c in 0..3 {
                lo[c] = lo[c].min(p[c]);
                hi[c] = hi[c].max(p[c]);
            }
        }
        // the engine's bound is about the solve mesh's centroid (its centred
        // positions), not the box's centre: the sample face is one component
        let n = rest_mesh.len() as f64;
        let centre = [0, 1, 2].map(|c| rest_mesh.iter().map(|p| p[c]).sum::<f64>() / n);
        let diagonal = (0..3).map(|c| (hi[c] - lo[c]).powi(2)).sum::<f64>().sqrt();
        Fixture {
            rig,
            rest,
            rest_mesh,
            centre,
            diagonal,
        }
    })
}

/// One frame of a hostile stream.
#[derive(Debug, Clone)]
enum Wild {
    /// Every feature jittered by up to `amplitude` face diagonals.
    Jitter { amplitude: f64, seed: u64 },
    /// One feature thrown `size` diagonals along `direction`.
    Jump {
        feature: usize,
        size: f64,
        direction: [f64; 3],
    },
    /// The face mirrored left to right (the features cross over).
    Flip,
    /// The face squashed to `factor` of its height.
    Squash { factor: f64 },
    /// Every feature onto one horizontal line.
    Collapse,
    /// No motion at all.
    Neutral,
}

fn wild() -> impl Strategy<Value = Wild> {
    prop_oneof![
        (0.0..0.05f64, any::<u64>()).prop_map(|(amplitude, seed)| Wild::Jitter { amplitude, seed }),
        (
            0..16usize,
            0.05..30.0f64,
            prop::array::uniform3(-1.0..1.0f64)
        )
            .prop_map(|(feature, size, direction)| Wild::Jump {
                feature,
                size,
                direction
            }),
        Just(Wild::Flip),
        (0.0..0.3f64).prop_map(|factor| Wild::Squash { factor }),
        Just(Wild::Collapse),
        Just(Wild::Neutral),
    ]
}

/// The features' displacements for one wild frame, mesh units.
fn displacements(f: &Fixture, w: &Wild) -> Vec<[f64; 3]> {
    let mid = f.rest.iter().fold([0.0; 3], |a, p| {
        [0, 1, 2].map(|c| a[c] + p[c] / f.rest.len() as f64)
    });
    f.rest
        .iter()
        .enumerate()
        .map(|(k, p)| match w {
            Wild::Jitter { amplitude, seed } => {
                let mut s = seed
                    .wrapping_add(k as u64)
                    .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    | 1;
                [0, 1, 2].map(|_| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    (s as f64 / u64::MAX as f64 - 0.5) * 2.0 * amplitude * f.diagonal
                })
            }
            Wild::Jump {
                feature,
                size,
                direction,
            } if *feature == k => direction.map(|d| d * size * f.diagonal),
            Wild::Jump { .. } | Wild::Neutral => [0.0; 3],
            Wild::Flip => [2.0 * (mid[0] - p[0]), 0.0, 0.0],
            Wild::Squash { factor } => [0.0, (factor - 1.0) * (p[1] - mid[1]), 0.0],
            Wild::Collapse => [0.0, mid[1] - p[1], mid[2] - p[2]],
        })
        .collect()
}

fn frame(f: &Fixture, stream: &mut Stream, d: Vec<[f64; 3]>) -> visage::engine::pipeline::RigFrame {
    let input = FrameInput::new(Measurement::Displacements3d(d));
    f.rig
        .run(&input, stream)
        .expect("a finite frame of the right size is always answered")
}

/// Every coordinate finite and within ten diagonals of the centroid (the
/// engine's guard bound, `BOUND_DIAGONALS`).
fn bounded(f: &Fixture, positions: &[[f64; 3]]) -> Result<(), String> {
    let limit = 10.0 * f.diagonal;
    for (i, p) in positions.iter().enumerate() {
        for c in 0..3 {
            if !(p[c].is_finite() && (p[c] - f.centre[c]).abs() <= limit) {
                return Err(format!(
                    "vertex {i} is at {p:?}, outside {limit} of {:?}",
                    f.centre
                ));
            }
        }
    }
    Ok(())
}

/// The largest distance between matching vertices, mesh units.
fn max_apart(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f64>().sqrt())
        .fold(0.0, f64::max)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn every_answer_is_finite_and_bounded_and_the_stream_recovers(
        frames in prop::collection::vec(wild(), 4..12),
    ) {
        let f = fixture();
        let mut stream = Stream::default();
        for w in &frames {
            let out = frame(f, &mut stream, displacements(f, w));
            prop_assert!(bounded(f, &out.frame.positions).is_ok(), "{w:?}: {:?}", bounded(f, &out.frame.positions));
            if matches!(w, Wild::Neutral) {
                // a neutral frame starts cold: rest (to rounding), whatever came before
                let off = max_apart(&out.frame.positions, &f.rest_mesh);
                prop_assert!(off < 1e-12 * f.diagonal, "{off} from rest");
            }
        }
        // after the wild frames, a small motion settles again
        let calm = Wild::Jitter { amplitude: 0.002, seed: 7 };
        let out = frame(f, &mut stream, displacements(f, &calm));
        prop_assert!(bounded(f, &out.frame.positions).is_ok());
        prop_assert!(out.frame.stats.converged, "{:?}", out.frame.stats);
        prop_assert!(!out.quality.implausible);
    }
}

/// A target far outside any face: the solve has no sane iterate even from
/// rest, so the frame answers the stream's last good mesh, flagged, and the
/// next frame starts clean.
#[test]
fn a_frame_with_nothing_sane_answers_the_last_good_mesh_flagged() {
    let f = fixture();
    let mut stream = Stream::default();
    let calm = displacements(
        f,
        &Wild::Jitter {
            amplitude: 0.01,
            seed: 3,
        },
    );
    let good = frame(f, &mut stream, calm.clone());
    assert!(good.frame.stats.converged);
    // within the pipeline's bound on input (100 × the handles' size), far outside the mesh's
    let mut far = calm.clone();
    let face_size = {
        let (lo, hi) = f.rest.iter().fold(
            ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
            |(lo, hi), p| {
                (
                    [0, 1, 2].map(|c| lo[c].min(p[c])),
                    [0, 1, 2].map(|c| hi[c].max(p[c])),
                )
            },
        );
        (0..3).map(|c| (hi[c] - lo[c]).powi(2)).sum::<f64>().sqrt()
    };
    far[5] = [0.0, 0.0, 90.0 * face_size];
    assert!(
        90.0 * face_size > 20.0 * f.diagonal,
        "the test needs a target outside the bound"
    );
    let out = frame(f, &mut stream, far);
    assert!(out.quality.implausible);
    assert_eq!(out.quality.implausible_reason, Some(Implausible::Diverged));
    assert_eq!(out.frame.stats.settled, Settled::Recovered);
    assert_eq!(out.frame.positions, good.frame.positions);
    // the next frame is solved as on a fresh stream
    let next = frame(f, &mut stream, calm.clone());
    let fresh = frame(f, &mut Stream::default(), calm);
    bounded(f, &next.frame.positions).unwrap();
    let tol = f.rig.session.tolerance();
    let apart = max_apart(&next.frame.positions, &fresh.frame.positions);
    assert!(apart < 4.0 * tol, "{apart} apart (tolerance {tol})");
}

/// The guard's own restart: with Anderson's memory and the slow region on, a
/// stream of large alternating jumps is still answered finite and bounded at
/// the iteration cap, never NaN.
#[test]
fn alternating_wild_frames_never_leave_the_bound() {
    let f = fixture();
    let mut stream = Stream::default();
    for k in 0..30 {
        let w = if k % 2 == 0 {
            Wild::Flip
        } else {
            Wild::Jump {
                feature: k % 16,
                size: 2.0,
                direction: [1.0, -1.0, 0.5],
            }
        };
        let out = frame(f, &mut stream, displacements(f, &w));
        bounded(f, &out.frame.positions).unwrap();
    }
}

/// A synthetic fold (the shape of the webcam stream's frames that circled):
/// the right mouth corner pushed inward, up and toward the camera while the
/// lower lip rises. The plain iteration has no stable fixed point there, so
/// the strict rule runs to the cap; by default the frame settles as
/// `stalled` within the stall tolerance, in far fewer solves.
#[test]
fn a_fold_at_the_mouth_corner_settles_as_stalled() {
    use visage::engine::deform::DeformOptions;
    let face = SampleFace::ict().expect("the ICT face parses");
    let fold: Vec<[f64; 3]> = vec![
        [0.16, 0.03, -0.07],
        [0.10, -0.13, -0.02],
        [0.07, -0.02, -0.05],
        [0.26, 0.30, -0.17],
        [0.02, -0.13, 0.06],
        [-0.13, -0.04, -0.02],
        [0.05, 0.0, 0.10],
        [0.11, 0.02, -0.04],
        [-0.07, -0.09, -0.08],
        [-0.05, 0.07, 0.09],
        [0.01, 0.06, -0.08],
        [-0.07, 0.06, 0.03],
        [0.18, 0.17, 0.16],
        [-0.05, 0.06, 0.22],
        [-0.11, 0.16, 0.09],
        [-0.13, 0.43, -0.10],
    ];
    let solve = |options: DeformOptions| {
        let rig = visage::engine::pipeline::Rig::new(
            &face.mesh,
            &visage::engine::pipeline::HandleSpec {
                field: "features",
                attachments: face
                    .features
                    .iter()
                    .map(|&v| Some(visage::engine::deform::Attachment::Vertex(v)))
                    .collect(),
                reference: None,
                mouth_corners: visage::samples::MOUTH_CORNERS,
            },
            &visage::engine::pipeline::Anchors::Auto,
            options,
            visage::engine::pipeline::RigConfig::default(),
        )
        .expect("the ICT rig builds");
        let out = rig
            .run(
                &FrameInput::new(Measurement::Displacements3d(fold.clone())),
                &mut Stream::default(),
            )
            .expect("the frame is answered");
        (out, rig.session.summary().diagonal)
    };
    let strict = DeformOptions {
        stall_tolerance: DeformOptions::default().tolerance,
        ..DeformOptions::default()
    };
    let (capped, _) = solve(strict);
    assert_eq!(
        capped.frame.stats.settled,
        Settled::Capped,
        "{:?}",
        capped.frame.stats
    );
    let (out, diagonal) = solve(DeformOptions::default());
    let s = out.frame.stats;
    assert_eq!(s.settled, Settled::Stalled, "{s:?}");
    assert!(s.converged);
    assert!(
        s.max_move < DeformOptions::default().stall_tolerance * diagonal,
        "{s:?}"
    );
    assert!(s.iterations < capped.frame.stats.iterations, "{s:?}");
    assert!(out.frame.positions.iter().flatten().all(|v| v.is_finite()));
}
