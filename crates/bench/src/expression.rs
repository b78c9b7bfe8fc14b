//! Pose apart from expression (issue 20's measure): the ICT expressions
//! sent the way a client sends them, as absolute landmarks in pixels with
//! the neutral face as the reference, through [`Rig::run`] with the
//! client's defaults (pose removal on). Error ÷ do-nothing per expression
//! (0 exact, 1 no better than not moving), the development expressions and
//! the held-out ones ([`HELD_OUT`]) apart.

use super::ICT_FEATURES;
use super::ict::{FACE_AREA, Ict, attachments, face_centre, face_error, point_at};
use nalgebra::{Rotation3, Vector3};
use std::fmt::Write as _;
use visage::engine::deform::Attachment;
use visage::engine::pipeline::{
    FrameInput, HeadPoseMode, Measurement, Rig, RigConfig, RigidityPrior, Stream,
};

/// Expressions no prior or basis may be fitted to; reported apart.
pub(crate) const HELD_OUT: [&str; 4] =
    ["browOuterUp_R", "eyeSquint_R", "mouthPucker", "noseSneer_L"];

/// The mean of `ratios` (one per expression of `names`) over the held-out
/// expressions (`held`) or the development ones; 0 for none.
fn split_mean(names: &[&str], ratios: &[f64], held: bool) -> f64 {
    let v: Vec<f64> = names
        .iter()
        .zip(ratios)
        .filter(|(n, _)| HELD_OUT.contains(n) == held)
        .map(|(_, r)| *r)
        .collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Pixels per mesh unit of the synthetic camera (a face about 330 px wide).
const PX: f64 = 23.3;
/// Image centre, pixels.
const CENTRE: [f64; 2] = [360.0, 264.0];

/// MediaPipe-convention 3D image point (pixels, y down, z negative toward
/// the camera) of a mesh point turned by `r` about `c` (mesh units, y up,
/// the face looking down +Z).
fn shoot3(p: [f64; 3], c: Vector3<f64>, r: &Rotation3<f64>, scale: f64, t: [f64; 2]) -> [f64; 3] {
    let q = r * (Vector3::from(p) - c);
    let s = PX * scale;
    [
        CENTRE[0] + t[0] + s * q.x,
        CENTRE[1] + t[1] - s * q.y,
        -s * q.z,
    ]
}

/// The poses of the head-motion rows: yaw ±30°, pitch ±20°, roll ±15°,
/// with scale and shifts (as the synthetic pose table).
pub(super) fn poses() -> Vec<(Rotation3<f64>, f64, [f64; 2])> {
    let mut v = Vec::new();
    for yaw in [-30.0f64, 0.0, 30.0] {
        for pitch in [-20.0f64, 20.0] {
            for roll in [-15.0f64, 0.0, 15.0] {
                if yaw == 0.0 && roll == 0.0 && pitch < 0.0 {
                    continue;
                }
                let r = Rotation3::from_euler_angles(
                    pitch.to_radians(),
                    yaw.to_radians(),
                    roll.to_radians(),
                );
                v.push((r, 1.0 + yaw / 300.0, [pitch, roll]));
            }
        }
    }
    v
}

/// The angle between a fitted head pose's rotation and the truth, degrees.
pub(super) fn rotation_error(
    hp: &visage::engine::pipeline::HeadPose,
    truth: &Rotation3<f64>,
) -> f64 {
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        hp.rotation[3],
        hp.rotation[0],
        hp.rotation[1],
        hp.rotation[2],
    ));
    visage::engine::pose::rotation_angle(&(q.to_rotation_matrix().inverse() * truth)).to_degrees()
}

/// One row's input: which points, in 2D or 3D, and the head's motion.
struct Case {
    label: &'static str,
    scheme: Scheme,
    depth: bool,
    mode: HeadPoseMode,
    moving: bool,
    prior: Prior,
}

impl Case {
    fn new(
        label: &'static str,
        scheme: Scheme,
        depth: bool,
        mode: HeadPoseMode,
        moving: bool,
        prior: Prior,
    ) -> Case {
        Case {
            label,
            scheme,
            depth,
            mode,
            moving,
            prior,
        }
    }
}

/// The rigidity prior of a case's pose fit.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Prior {
    /// The rig's own (learned from the expression model's motion, for
    /// dense schemes).
    Rig,
    /// MediaPipe's Procrustes basis alone: its 33 points at their weights
    /// (scaled so the largest is 1), every other point 0.
    Procrustes,
    /// The rig's own plus MediaPipe's (scaled so its largest is 1).
    RigPlusProcrustes,
}

impl Prior {
    fn label(self) -> &'static str {
        match self {
            Prior::Rig => "learned",
            Prior::Procrustes => "MediaPipe Procrustes",
            Prior::RigPlusProcrustes => "learned + Procrustes",
        }
    }

    /// The prior as a rig's setting (MediaPipe's weights scaled to a top of 1).
    fn rigidity(self) -> RigidityPrior {
        let weights = mediapipe_procrustes_weights();
        let top = weights.iter().map(|w| w.1).fold(0.0, f64::max).max(1e-300);
        let scaled: Vec<(usize, f64)> = weights.iter().map(|&(id, w)| (id, w / top)).collect();
        match self {
            Prior::Rig => RigidityPrior::Learned,
            Prior::Procrustes => RigidityPrior::Given(scaled),
            Prior::RigPlusProcrustes => RigidityPrior::LearnedPlus(scaled),
        }
    }
}

#[derive(Clone, Copy)]
pub(super) enum Scheme {
    MediaPipe,
    /// 468 vertices spread over the face area, as a custom scheme.
    Spread,
    /// ICT-FaceKit's own iBUG 68 vertices (the `ibug68` scheme).
    Ibug68,
    Features16,
}

/// Every 14th vertex of the narrow face area: 468 points spread over the
/// face, attached as vertices (a `custom` scheme's shape).
fn spread() -> Vec<Option<Attachment>> {
    (0..FACE_AREA)
        .step_by(FACE_AREA / 468 + 1)
        .take(468)
        .map(|v| Some(Attachment::Vertex(v)))
        .collect()
}

pub(super) fn scheme_points(
    ict: &Ict,
    scheme: Scheme,
) -> Result<(Vec<Option<Attachment>>, [usize; 2]), String> {
    Ok(match scheme {
        Scheme::MediaPipe => {
            let (mut a, _) = attachments(ict, "468 MediaPipe (automatic)")?;
            a.resize(visage::engine::landmarks::MEDIAPIPE_POINTS, None);
            (a, [61, 291])
        }
        Scheme::Spread => {
            let a = spread();
            // the spread points nearest the ICT mouth corners
            let corner = |v: usize| {
                let p = ict.neutral.positions[v];
                (0..a.len())
                    .min_by(|&i, &j| {
                        let d = |k: usize| {
                            let q = a[k].map_or([1e9; 3], |x| point_at(&x, &ict.neutral.positions));
                            visage::engine::geom::norm(visage::engine::geom::sub(p, q))
                        };
                        d(i).total_cmp(&d(j))
                    })
                    .unwrap_or(0)
            };
            let m = [corner(ICT_FEATURES[12]), corner(ICT_FEATURES[13])];
            (a, m)
        }
        Scheme::Ibug68 => (attachments(ict, "iBUG 68")?.0, [48, 54]),
        Scheme::Features16 => (
            ICT_FEATURES
                .iter()
                .map(|&v| Some(Attachment::Vertex(v)))
                .collect(),
            [12, 13],
        ),
    })
}

/// The measurement of `positions` (a mesh's vertices) at the scheme's
/// points under a head pose.
pub(super) fn measure(
    atts: &[Option<Attachment>],
    positions: &[[f64; 3]],
    c: Vector3<f64>,
    pose: &(Rotation3<f64>, f64, [f64; 2]),
    depth: bool,
) -> Measurement {
    let pts: Vec<Option<[f64; 3]>> = atts
        .iter()
        .map(|a| a.map(|a| point_at(&a, positions)))
        .collect();
    measure_points(&pts, c, pose, depth)
}

/// The measurement of points (mesh units) under a head pose.
pub(super) fn measure_points(
    points: &[Option<[f64; 3]>],
    c: Vector3<f64>,
    pose: &(Rotation3<f64>, f64, [f64; 2]),
    depth: bool,
) -> Measurement {
    let pts: Vec<Option<[f64; 3]>> = points
        .iter()
        .map(|p| p.map(|p| shoot3(p, c, &pose.0, pose.1, pose.2)))
        .collect();
    if depth {
        Measurement::Points3d(pts)
    } else {
        Measurement::Points2d(pts.iter().map(|p| p.map(|q| [q[0], q[1]])).collect())
    }
}

/// The MediaPipe-scheme rig with a 3D reference and a frame maker for a
/// head turn of `yaw` radians (the cost table's 3D row).
pub(super) fn mediapipe_3d(ict: &Ict) -> Result<(Rig, impl Fn(f64) -> Measurement + '_), String> {
    let (atts, mouth) = scheme_points(ict, Scheme::MediaPipe)?;
    let c = Vector3::zeros();
    let rig = case_rig(
        ict,
        &atts,
        mouth,
        c,
        true,
        HeadPoseMode::Remove,
        RigidityPrior::Learned,
    )?;
    let frame = move |yaw: f64| {
        let pose = (Rotation3::from_euler_angles(0.0, yaw, 0.0), 1.0, [0.0; 2]);
        measure(&atts, &ict.neutral.positions, c, &pose, true)
    };
    Ok((rig, frame))
}

fn case_rig(
    ict: &Ict,
    atts: &[Option<Attachment>],
    mouth: [usize; 2],
    c: Vector3<f64>,
    depth: bool,
    mode: HeadPoseMode,
    rigidity: RigidityPrior,
) -> Result<Rig, String> {
    let still = (Rotation3::identity(), 1.0, [0.0; 2]);
    let reference = match measure(atts, &ict.neutral.positions, c, &still, depth) {
        Measurement::Points3d(p) => p.iter().map(|q| q.map(|q| q.to_vec())).collect(),
        Measurement::Points2d(p) => p.iter().map(|q| q.map(|q| q.to_vec())).collect(),
        _ => Vec::new(),
    };
    let config = RigConfig {
        head_pose: mode,
        rigidity,
        ..RigConfig::default()
    };
    let options = visage::engine::deform::DeformOptions::default();
    super::megamind::ict_rig_with(
        ict,
        "landmarks",
        atts.to_vec(),
        reference,
        mouth,
        options,
        config,
    )
}

/// Per expression, error ÷ do-nothing of the case (the mean over poses
/// when the head moves), and the rotation errors, degrees.
fn run_case(ict: &Ict, case: &Case, c: Vector3<f64>) -> Result<(Vec<f64>, Vec<f64>), String> {
    let (atts, mouth) = scheme_points(ict, case.scheme)?;
    let rig = case_rig(
        ict,
        &atts,
        mouth,
        c,
        case.depth,
        case.mode,
        case.prior.rigidity(),
    )?;
    let poses = if case.moving {
        poses()
    } else {
        vec![(Rotation3::identity(), 1.0, [0.0; 2])]
    };
    let mut ratios = Vec::new();
    let mut rotation = Vec::new();
    for (_, expr) in &ict.expressions {
        let nothing = face_error(&ict.neutral.positions, &expr.positions);
        let mut sum = 0.0;
        for pose in &poses {
            let m = measure(&atts, &expr.positions, c, pose, case.depth);
            let out = rig
                .run(&FrameInput::new(m), &mut Stream::default())
                .map_err(|e| e.to_string())?;
            sum += face_error(&out.frame.positions, &expr.positions) / nothing.max(1e-300);
            if let Some(hp) = out.head_pose {
                rotation.push(rotation_error(&hp, &pose.0));
            }
        }
        ratios.push(sum / poses.len() as f64);
    }
    Ok((ratios, rotation))
}

/// The table: rows of schemes × depth × head-pose mode × head motion.
pub(super) fn expression_table(ict: &Ict) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nPose apart from expression: ICT expressions sent as landmarks in pixels (reference = the neutral's), through the client's path; error ÷ do-nothing over the face area per expression (dev = fitted on, held out = {}); moving = {} poses (yaw ±30°, pitch ±20°, roll ±15°, scale, shifts; orthographic), mean over poses\n",
        HELD_OUT.join(", "),
        poses().len()
    );
    let names: Vec<&str> = ict.expressions.iter().map(|(n, _)| n.as_str()).collect();
    let _ = write!(
        s,
        "| input | head_pose | head | rigidity prior | dev mean | held-out mean | max | rotation error mean / max ° |"
    );
    for n in &names {
        let _ = write!(s, " {n} |");
    }
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "|---|---|---|---|---:|---:|---:|---:|{}",
        "---:|".repeat(names.len())
    );
    use HeadPoseMode::{Ignore, Remove};
    use Prior::{Procrustes as Mp, Rig as Own, RigPlusProcrustes as Both};
    use Scheme::{Features16, Ibug68, MediaPipe, Spread};
    const MP3: &str = "MediaPipe 478, 3D";
    const MP2: &str = "MediaPipe 478, X–Y";
    const SPREAD3: &str = "custom 468 spread, 3D";
    const F16: &str = "16 features, X–Y";
    const IBUG3: &str = "iBUG 68, 3D";
    const IBUG2: &str = "iBUG 68, X–Y";
    let cases = [
        Case::new(MP3, MediaPipe, true, Remove, false, Own),
        Case::new(MP3, MediaPipe, true, Ignore, false, Own),
        Case::new(MP3, MediaPipe, true, Remove, true, Own),
        Case::new(MP3, MediaPipe, true, Remove, false, Mp),
        Case::new(MP3, MediaPipe, true, Remove, false, Both),
        Case::new(MP3, MediaPipe, true, Remove, true, Mp),
        Case::new(MP3, MediaPipe, true, Remove, true, Both),
        Case::new(SPREAD3, Spread, true, Remove, false, Own),
        Case::new(IBUG3, Ibug68, true, Remove, false, Own),
        Case::new(IBUG3, Ibug68, true, Ignore, false, Own),
        Case::new(IBUG3, Ibug68, true, Remove, true, Own),
        Case::new(MP2, MediaPipe, false, Remove, false, Own),
        Case::new(MP2, MediaPipe, false, Remove, false, Mp),
        Case::new(MP2, MediaPipe, false, Remove, false, Both),
        Case::new(IBUG2, Ibug68, false, Remove, false, Own),
        Case::new(F16, Features16, false, Remove, false, Own),
    ];
    let centre = face_centre(ict);
    for case in &cases {
        if std::env::var("VISAGE_BENCH_QUICK").is_ok() && case.moving {
            continue;
        }
        let (ratios, rotation) = match run_case(ict, case, centre) {
            Ok(r) => r,
            Err(e) => {
                let _ = writeln!(s, "| {} | (failed: {e}) |", case.label);
                continue;
            }
        };
        let split = |held: bool| split_mean(&names, &ratios, held);
        let max = ratios.iter().copied().fold(0.0, f64::max);
        let rot = if rotation.is_empty() {
            "–".to_string()
        } else {
            format!(
                "{:.2} / {:.2}",
                rotation.iter().sum::<f64>() / rotation.len() as f64,
                rotation.iter().copied().fold(0.0, f64::max)
            )
        };
        let mode = match case.mode {
            HeadPoseMode::Remove => "remove",
            HeadPoseMode::Ignore => "ignore",
        };
        let head = if case.moving { "moving" } else { "still" };
        let _ = write!(
            s,
            "| {} | {mode} | {head} | {} | {:.3} | {:.3} | {max:.3} | {rot} |",
            case.label,
            case.prior.label(),
            split(false),
            split(true)
        );
        for r in &ratios {
            let _ = write!(s, " {r:.2} |");
        }
        let _ = writeln!(s);
    }
    s
}

/// Frames of one expression's clip in [`motion_table`] (1.5 s at 30 frames/s).
const MOTION_FRAMES: usize = 45;

/// The expression's weight at frame `t` of its clip: rest for 6 frames, a
/// smooth rise over 8, held for 16, a smooth fall over 8, rest.
fn motion_weight(t: usize) -> f64 {
    let ease = |x: f64| {
        let x = x.clamp(0.0, 1.0);
        x * x * (3.0 - 2.0 * x)
    };
    let t = t as f64;
    ease((t - 6.0) / 8.0) - ease((t - 30.0) / 8.0)
}

/// The head at frame `t`: a slow turn (yaw ±15°, pitch ±5°).
fn motion_pose(t: usize) -> (Rotation3<f64>, f64, [f64; 2]) {
    let tau = std::f64::consts::TAU;
    let yaw = 15f64.to_radians() * (tau * t as f64 / MOTION_FRAMES as f64).sin();
    let pitch = 5f64.to_radians() * (tau * t as f64 / 30.0).sin();
    (Rotation3::from_euler_angles(pitch, yaw, 0.0), 1.0, [0.0; 2])
}

/// Deterministic Gaussian noise (splitmix64 and Box–Muller), pixels.
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn gauss(&mut self, sigma: f64) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        sigma * (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// One motion row's figures: per expression the clip's error ÷ do-nothing
/// (summed over its frames), and the mean per-frame change of the face
/// while the expression is held (mesh units).
fn motion_case(
    ict: &Ict,
    scheme: Scheme,
    noise_px: f64,
    drift: Option<f64>,
    c: Vector3<f64>,
) -> Result<(Vec<f64>, f64), String> {
    let (atts, mouth) = scheme_points(ict, scheme)?;
    let rig = case_rig(
        ict,
        &atts,
        mouth,
        c,
        false,
        HeadPoseMode::Remove,
        RigidityPrior::Learned,
    )?;
    let rest = &ict.neutral.positions;
    let mut ratios = Vec::new();
    let mut hold = Vec::new();
    for (e, (_, expr)) in ict.expressions.iter().enumerate() {
        let mut stream = Stream::default();
        let mut noise = Noise(0x5EED + e as u64);
        let (mut err, mut nothing) = (0.0, 0.0);
        let mut prev: Option<Vec<[f64; 3]>> = None;
        for t in 0..MOTION_FRAMES {
            let w = motion_weight(t);
            let truth: Vec<[f64; 3]> = rest
                .iter()
                .zip(&expr.positions)
                .map(|(a, b)| std::array::from_fn(|d| a[d] + w * (b[d] - a[d])))
                .collect();
            let mut m = measure(&atts, &truth, c, &motion_pose(t), false);
            if let Measurement::Points2d(p) = &mut m {
                for q in p.iter_mut().flatten() {
                    q[0] += noise.gauss(noise_px);
                    q[1] += noise.gauss(noise_px);
                }
            }
            let mut input = FrameInput::new(m);
            input.expression_drift = Some(drift);
            input.time = Some(t as f64 / 30.0);
            let out = rig.run(&input, &mut stream).map_err(|e| e.to_string())?;
            err += face_error(&out.frame.positions, &truth);
            nothing += face_error(rest, &truth);
            if (16..30).contains(&t) {
                if let Some(p) = &prev {
                    hold.push(face_error(&out.frame.positions, p));
                }
                prev = Some(out.frame.positions.clone());
            }
        }
        ratios.push(err / nothing.max(1e-300));
    }
    let jitter = hold.iter().sum::<f64>() / hold.len().max(1) as f64;
    Ok((ratios, jitter))
}

/// Expressions in motion through one stream, with ground truth: each ICT
/// expression rises, holds and falls over a 1.5 s clip under a slow head
/// turn, sent as X–Y landmarks with detector-like noise, by the client's
/// path; the stream's expression prior (`expression_drift`) off and on.
pub(super) fn motion_table(ict: &Ict) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nExpressions in motion: each ICT expression rises (8 frames), holds (16) and falls (8) in a {MOTION_FRAMES}-frame clip at 30 frames/s under a slow head turn (yaw ±15°, pitch ±5°), X–Y landmarks with Gaussian noise, one stream per clip, pose removed; error ÷ do-nothing summed over the clip's frames (dev = fitted on, held out = {}), and the face's mean per-frame change while the expression is held (mesh units; 0 for a perfect answer)\n",
        HELD_OUT.join(", ")
    );
    let _ = writeln!(
        s,
        "| input | noise px | expression_drift | dev mean | held-out mean | max | held-face jitter |"
    );
    let _ = writeln!(s, "|---|---:|---|---:|---:|---:|---:|");
    let names: Vec<&str> = ict.expressions.iter().map(|(n, _)| n.as_str()).collect();
    let centre = face_centre(ict);
    let default = Some(visage::engine::pipeline::DEFAULT_EXPRESSION_DRIFT);
    let rows: Vec<(&str, Scheme, f64, Option<f64>)> = vec![
        ("MediaPipe 478, X–Y", Scheme::MediaPipe, 0.0, None),
        ("MediaPipe 478, X–Y", Scheme::MediaPipe, 0.0, default),
        ("MediaPipe 478, X–Y", Scheme::MediaPipe, 1.0, None),
        ("MediaPipe 478, X–Y", Scheme::MediaPipe, 1.0, Some(0.03)),
        ("MediaPipe 478, X–Y", Scheme::MediaPipe, 1.0, default),
        ("MediaPipe 478, X–Y", Scheme::MediaPipe, 1.0, Some(0.3)),
        ("iBUG 68, X–Y", Scheme::Ibug68, 1.0, None),
        ("iBUG 68, X–Y", Scheme::Ibug68, 1.0, default),
    ];
    for (label, scheme, noise, drift) in rows {
        let (ratios, jitter) = match motion_case(ict, scheme, noise, drift, centre) {
            Ok(r) => r,
            Err(e) => {
                let _ = writeln!(s, "| {label} | (failed: {e}) |");
                continue;
            }
        };
        let split = |held: bool| split_mean(&names, &ratios, held);
        let max = ratios.iter().copied().fold(0.0, f64::max);
        let drift = drift.map_or("off".to_string(), |d| {
            let tag = if Some(d) == default { " (default)" } else { "" };
            format!("{d}{tag}")
        });
        let _ = writeln!(
            s,
            "| {label} | {noise} | {drift} | {:.3} | {:.3} | {max:.3} | {jitter:.4} |",
            split(false),
            split(true)
        );
    }
    s
}

/// MediaPipe's Procrustes landmark basis (the rigid points of its
/// face-geometry pose fit), pbtxt text with its licence header.
const PROCRUSTES_PBTXT: &str =
    include_str!("../../../assets/mediapipe/procrustes_landmark_basis.pbtxt");

/// MediaPipe's own rigid points and their weights (summing to about 1), as
/// its face-geometry module weighs them in its Procrustes pose fit:
/// `(landmark id, weight)`, 33 points on the forehead, nose bridge, eye
/// corners and cheekbones.
pub(crate) fn mediapipe_procrustes_weights() -> Vec<(usize, f64)> {
    PROCRUSTES_PBTXT
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .filter_map(|l| {
            let mut words = l.split_whitespace();
            let mut id = None;
            let mut weight = None;
            while let Some(w) = words.next() {
                match w {
                    "landmark_id:" => id = words.next().and_then(|v| v.parse().ok()),
                    "weight:" => weight = words.next().and_then(|v| v.parse().ok()),
                    _ => {}
                }
            }
            Some((id?, weight?))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use visage::engine::landmarks::MEDIAPIPE_FACE_POINTS;

    #[test]
    fn mediapipe_procrustes_weights_are_the_33_symmetric_points() {
        let w = mediapipe_procrustes_weights();
        assert_eq!(w.len(), 33);
        let total: f64 = w.iter().map(|p| p.1).sum();
        assert!((total - 1.0).abs() < 0.1, "{total}");
        assert!(
            w.iter()
                .all(|&(id, x)| id < MEDIAPIPE_FACE_POINTS && x > 0.0)
        );
        // the alae (129, 358) weigh the same and the most
        let of = |id: usize| w.iter().find(|p| p.0 == id).map(|p| p.1);
        assert_eq!(of(129), of(358));
        assert!(of(129).is_some_and(|x| w.iter().all(|p| p.1 <= x)));
    }
}
