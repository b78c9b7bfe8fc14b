//! A neutral that is neutral (issue 21's measure): the reference frame is a
//! talking face (a blend of two or three ICT expressions at 0.3–0.7), the
//! frames are the other expressions alone, sent as landmarks in pixels
//! through [`Rig::run`] with pose removal on. Per frame: the mesh error ÷
//! the size of the frame's own expression (both mean distances over the
//! face area, mesh units); the reference frame's own mesh ÷ the size of the
//! reference's expression. `neutral: reference` (the paper's: the reference
//! is the neutral) beside `neutral: estimate`.

use super::expression::{HELD_OUT, Scheme, measure, measure_points, scheme_points};
use super::ict::{Ict, face_centre, face_error};
use nalgebra::{Rotation3, Vector3};
use std::fmt::Write as _;
use visage::engine::deform::DeformOptions;
use visage::engine::pipeline::{FrameInput, Measurement, NeutralMode, Rig, RigConfig, Stream};

/// The talking references: expression weights. The last is made of
/// held-out expressions only, and reported apart.
const REFERENCES: [&[(&str, f64)]; 4] = [
    &[("mouthStretch_R", 0.6), ("mouthUpperUp_R", 0.5)],
    &[("jawLeft", 0.5), ("mouthFrown_L", 0.4), ("browDown_L", 0.3)],
    &[("mouthRollLower", 0.7), ("cheekPuff_L", 0.4)],
    &[("mouthPucker", 0.6), ("browOuterUp_R", 0.4)],
];

/// `neutral + Σ w·(expression − neutral)` over the named expressions.
fn blend(ict: &Ict, weights: &[(&str, f64)]) -> Result<Vec<[f64; 3]>, String> {
    let mut p = ict.neutral.positions.clone();
    for (name, w) in weights {
        let (_, e) = ict
            .expressions
            .iter()
            .find(|(n, _)| n == name)
            .ok_or_else(|| format!("no ICT expression {name}"))?;
        for (q, (x, y)) in p
            .iter_mut()
            .zip(e.positions.iter().zip(&ict.neutral.positions))
        {
            for k in 0..3 {
                q[k] += w * (x[k] - y[k]);
            }
        }
    }
    Ok(p)
}

/// One row: a scheme, 2D or 3D, a neutral mode.
struct Row {
    label: &'static str,
    scheme: Scheme,
    depth: bool,
}

const ROWS: [Row; 3] = [
    Row {
        label: "MediaPipe 478, 3D",
        scheme: Scheme::MediaPipe,
        depth: true,
    },
    Row {
        label: "MediaPipe 478, X–Y",
        scheme: Scheme::MediaPipe,
        depth: false,
    },
    Row {
        label: "16 features, X–Y",
        scheme: Scheme::Features16,
        depth: false,
    },
];

/// A rig on the ICT face for the row's points with `reference` (mesh
/// positions) as its reference frame.
fn row_rig(
    ict: &Ict,
    row: &Row,
    reference: &[[f64; 3]],
    mode: NeutralMode,
) -> Result<(Rig, Vec<Option<visage::engine::deform::Attachment>>), String> {
    let (atts, mouth) = scheme_points(ict, row.scheme)?;
    let still = (Rotation3::identity(), 1.0, [0.0; 2]);
    let c = face_centre(ict);
    let points = as_lists(measure(&atts, reference, c, &still, row.depth));
    let config = RigConfig {
        neutral: Some(mode),
        ..Default::default()
    };
    let rig = super::megamind::ict_rig_with(
        ict,
        "landmarks",
        atts.clone(),
        points,
        mouth,
        DeformOptions::default(),
        config,
    )?;
    Ok((rig, atts))
}

/// The mesh the rig gives for a face whose vertices are at `positions`.
fn run(
    rig: &Rig,
    atts: &[Option<visage::engine::deform::Attachment>],
    positions: &[[f64; 3]],
    depth: bool,
    c: Vector3<f64>,
) -> Result<Vec<[f64; 3]>, String> {
    let still = (Rotation3::identity(), 1.0, [0.0; 2]);
    let m = measure(atts, positions, c, &still, depth);
    rig.run(&FrameInput::new(m), &mut Stream::default())
        .map(|f| f.frame.positions)
        .map_err(|e| e.to_string())
}

/// Per reference: (mean over dev frames, mean over held-out frames, the
/// reference's own ratio) for one row and mode.
fn row_figures(
    ict: &Ict,
    row: &Row,
    mode: NeutralMode,
) -> Result<Vec<(f64, f64, f64, f64)>, String> {
    let c = face_centre(ict);
    let mut out = Vec::new();
    for weights in REFERENCES {
        let reference = blend(ict, weights)?;
        let (rig, atts) = row_rig(ict, row, &reference, mode)?;
        let (mut dev, mut held) = (Vec::new(), Vec::new());
        for (name, e) in &ict.expressions {
            if weights.iter().any(|(n, _)| n == name) {
                continue;
            }
            let size = face_error(&ict.neutral.positions, &e.positions).max(1e-300);
            let got = run(&rig, &atts, &e.positions, row.depth, c)?;
            let ratio = face_error(&got, &e.positions) / size;
            if HELD_OUT.contains(&name.as_str()) {
                held.push(ratio);
            } else {
                dev.push(ratio);
            }
        }
        let size = face_error(&ict.neutral.positions, &reference).max(1e-300);
        let own = face_error(&run(&rig, &atts, &reference, row.depth, c)?, &reference) / size;
        let neutral = run(&rig, &atts, &ict.neutral.positions, row.depth, c)?;
        let at_rest = face_error(&neutral, &ict.neutral.positions) / size;
        out.push((mean(&dev), mean(&held), own, at_rest));
    }
    Ok(out)
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// With the neutral face as the reference: the mean error ÷ do-nothing over
/// all expressions (the fidelity measure), so `estimate` can be seen to
/// lose nothing against `reference` there.
fn neutral_reference(ict: &Ict, row: &Row, mode: NeutralMode) -> Result<f64, String> {
    let c = face_centre(ict);
    let (rig, atts) = row_rig(ict, row, &ict.neutral.positions, mode)?;
    let mut v = Vec::new();
    for (_, e) in &ict.expressions {
        let nothing = face_error(&ict.neutral.positions, &e.positions).max(1e-300);
        let got = run(&rig, &atts, &e.positions, row.depth, c)?;
        v.push(face_error(&got, &e.positions) / nothing);
    }
    Ok(mean(&v))
}

/// Another person's neutral face at the row's points: MediaPipe's canonical face (its landmark
/// `i` is point `i`; the 16 features are its [`MEDIAPIPE_FEATURES`]), moved and scaled onto the
/// ICT points (both look down +Z with y up), mesh units.
fn canonical_person(
    row: &Row,
    ict: &Ict,
    atts: &[Option<visage::engine::deform::Attachment>],
) -> Result<Vec<Option<[f64; 3]>>, String> {
    use visage::engine::landmarks::{MEDIAPIPE_FEATURES, canonical};
    let canon = canonical().map_err(|e| e.to_string())?;
    let id = |k: usize| match row.scheme {
        Scheme::Features16 => MEDIAPIPE_FEATURES.get(k).copied(),
        _ => Some(k),
    };
    let (mut keys, mut from, mut to) = (Vec::new(), Vec::new(), Vec::new());
    for (k, a) in atts.iter().enumerate() {
        if let (Some(a), Some(c)) = (a, id(k).and_then(|i| canon.positions.get(i))) {
            keys.push(k);
            from.push(*c);
            to.push(super::ict::point_at(a, &ict.neutral.positions));
        }
    }
    let centre = |v: &[[f64; 3]]| {
        let n = v.len().max(1) as f64;
        v.iter()
            .fold([0.0; 3], |m, p| [0, 1, 2].map(|d| m[d] + p[d] / n))
    };
    let spread = |v: &[[f64; 3]], m: [f64; 3]| {
        v.iter()
            .map(|p| visage::engine::geom::norm(visage::engine::geom::sub(*p, m)))
            .sum::<f64>()
    };
    let (mc, mi) = (centre(&from), centre(&to));
    let scale = spread(&to, mi) / spread(&from, mc).max(1e-300);
    let mut out = vec![None; atts.len()];
    for (k, c) in keys.iter().zip(&from) {
        out[*k] = Some([0, 1, 2].map(|d| mi[d] + scale * (c[d] - mc[d])));
    }
    Ok(out)
}

/// With another person (MediaPipe's canonical face, neutral) as the reference, and the ICT
/// expressions' motions at the points added to that face as the frames: the mean error ÷
/// do-nothing over all expressions. The person's shape is not the mesh's, so what `estimate`
/// takes for the reference's expression is the shape it should have kept.
fn other_person(ict: &Ict, row: &Row, mode: NeutralMode) -> Result<(f64, f64), String> {
    let (atts, mouth) = scheme_points(ict, row.scheme)?;
    let person = canonical_person(row, ict, &atts)?;
    let still = (Rotation3::identity(), 1.0, [0.0; 2]);
    let c = face_centre(ict);
    let reference = as_lists(measure_points(&person, c, &still, row.depth));
    let config = RigConfig {
        neutral: Some(mode),
        ..Default::default()
    };
    let rig = super::megamind::ict_rig_with(
        ict,
        "landmarks",
        atts.clone(),
        reference,
        mouth,
        DeformOptions::default(),
        config,
    )?;
    let mut v = Vec::new();
    for (_, e) in &ict.expressions {
        let frame: Vec<Option<[f64; 3]>> = atts
            .iter()
            .zip(&person)
            .map(|(a, p)| {
                let (a, p) = ((*a)?, (*p)?);
                let d = visage::engine::geom::sub(
                    super::ict::point_at(&a, &e.positions),
                    super::ict::point_at(&a, &ict.neutral.positions),
                );
                Some(visage::engine::geom::add(p, d))
            })
            .collect();
        let m = measure_points(&frame, c, &still, row.depth);
        let got = rig
            .run(&FrameInput::new(m), &mut Stream::default())
            .map_err(|e| e.to_string())?
            .frame
            .positions;
        let nothing = face_error(&ict.neutral.positions, &e.positions).max(1e-300);
        v.push(face_error(&got, &e.positions) / nothing);
    }
    let size = rig.reference().expression().map_or(0.0, |e| e.size);
    Ok((mean(&v), size))
}

/// The table.
pub(super) fn neutral_table(ict: &Ict) -> String {
    let mut s = String::new();
    let names: Vec<String> = REFERENCES
        .iter()
        .map(|r| {
            r.iter()
                .map(|(n, w)| format!("{w} {n}"))
                .collect::<Vec<_>>()
                .join(" + ")
        })
        .collect();
    let _ = writeln!(
        s,
        "\nA neutral that is neutral: the reference is a talking face, the frames the other ICT expressions alone, as landmarks in pixels through the client's path (pose removal on). frames = mean over frames of mesh error ÷ the frame's own expression size (dev / held-out frames); own = the reference frame's mesh error ÷ its expression; rest = a neutral frame's mesh error ÷ the reference's expression. References: A = {}; B = {}; C = {}; H (held out) = {}. Last columns: error ÷ do-nothing over all 12 expressions with the neutral itself as the reference, and with another person's neutral face (MediaPipe's canonical face at the points) as the reference and the expressions' motions added to it as the frames (with the expression size `estimate` took away from that neutral reference, mesh units)\n",
        names[0], names[1], names[2], names[3]
    );
    let _ = writeln!(
        s,
        "| input | neutral | dev refs: frames dev / held-out | own | rest | H: frames dev / held-out | H own | neutral reference | another person's neutral reference (size taken) |"
    );
    let _ = writeln!(s, "|---|---|---:|---:|---:|---:|---:|---:|---:|");
    for row in &ROWS {
        for (mode, label) in [
            (NeutralMode::Reference, "reference"),
            (NeutralMode::Estimate, "estimate"),
        ] {
            let figures = match row_figures(ict, row, mode) {
                Ok(f) => f,
                Err(e) => {
                    let _ = writeln!(s, "| {} | {label} | (failed: {e}) |", row.label);
                    continue;
                }
            };
            let dev_refs = &figures[..REFERENCES.len() - 1];
            let avg = |f: fn(&(f64, f64, f64, f64)) -> f64| {
                mean(&dev_refs.iter().map(f).collect::<Vec<_>>())
            };
            let h = figures[REFERENCES.len() - 1];
            let fidelity = neutral_reference(ict, row, mode)
                .map_or_else(|e| format!("(failed: {e})"), |v| format!("{v:.3}"));
            let other = other_person(ict, row, mode).map_or_else(
                |e| format!("(failed: {e})"),
                |(v, size)| format!("{v:.3} ({size:.3})"),
            );
            let _ = writeln!(
                s,
                "| {} | {label} | {:.2} / {:.2} | {:.2} | {:.2} | {:.2} / {:.2} | {:.2} | {fidelity} | {other} |",
                row.label,
                avg(|f| f.0),
                avg(|f| f.1),
                avg(|f| f.2),
                avg(|f| f.3),
                h.0,
                h.1,
                h.2,
            );
        }
    }
    s
}

/// A measurement's points as the lists a session's `reference` takes
/// (absent points `None`; displacements give none).
fn as_lists(m: Measurement) -> Vec<Option<Vec<f64>>> {
    match m {
        Measurement::Points3d(p) => p.iter().map(|q| q.map(|q| q.to_vec())).collect(),
        Measurement::Points2d(p) => p.iter().map(|q| q.map(|q| q.to_vec())).collect(),
        _ => Vec::new(),
    }
}
