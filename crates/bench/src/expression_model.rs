//! `visage expression-model`: derives the shipped expression model
//! ([`visage::engine::expression`]) from ICT-FaceKit's development
//! expressions (every expression but the bench's held-out ones), through the
//! automatic MediaPipe correspondence on the ICT face.
//!
//! 1. Each attached MediaPipe landmark is a model point, at its face
//!    coordinates on the ICT neutral (mouth-corner midpoint, mouth widths,
//!    ICT's X right, Y up, Z toward the camera).
//! 2. Each development expression gives every point's displacement in face
//!    coordinates; its mirror image (x → −x, each point taking its mirror
//!    partner's displacement) is added, so a left-side action teaches the
//!    right side too.
//! 3. A point's motion is the RMS length of its displacements; the basis is
//!    the singular vectors of the displacement fields (not centred: zero is
//!    the neutral), each with its standard deviation over the fields.

use crate::ICT_FEATURES;
use crate::expression::HELD_OUT;
use crate::ict::{load_ict, point_at};
use nalgebra::DMatrix;
use std::fmt::Write as _;
use std::path::Path;
use visage::engine::expression::{ExpressionModel, FaceFrame};
use visage::engine::geom::{norm, sub};
use visage::engine::landmarks::correspond_mediapipe;

/// Components whose singular value is below this fraction of the largest
/// are dropped.
const KEEP: f64 = 1e-3;

/// Writes the model to `out` and returns a short report.
///
/// # Errors
/// A message when the data cannot be read or the file written.
pub fn run(data: &Path, out: &Path) -> Result<String, String> {
    let ict = load_ict(data)?;
    let c = correspond_mediapipe(&ict.neutral, &ICT_FEATURES).map_err(|e| e.to_string())?;
    let kept: Vec<(usize, visage::engine::deform::Attachment)> = c
        .attachments
        .iter()
        .enumerate()
        .filter_map(|(i, a)| a.map(|a| (i, a)))
        .collect();
    let at = |i: usize, p: &[[f64; 3]]| {
        c.attachments
            .get(i)
            .copied()
            .flatten()
            .map(|a| point_at(&a, p))
    };
    let (Some(a), Some(b)) = (
        at(61, &ict.neutral.positions),
        at(291, &ict.neutral.positions),
    ) else {
        return Err("the mouth corners (landmarks 61, 291) are not attached".into());
    };
    let frame = FaceFrame::new(a, b, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
    let points: Vec<[f64; 3]> = kept
        .iter()
        .map(|(_, a)| frame.to_face(point_at(a, &ict.neutral.positions)))
        .collect();
    let n = points.len();
    let partner: Vec<usize> = points
        .iter()
        .map(|p| {
            let m = [-p[0], p[1], p[2]];
            (0..n)
                .min_by(|&i, &j| norm(sub(points[i], m)).total_cmp(&norm(sub(points[j], m))))
                .unwrap_or(0)
        })
        .collect();
    let mut names = Vec::new();
    let mut fields: Vec<Vec<[f64; 3]>> = Vec::new();
    for (name, expr) in &ict.expressions {
        if HELD_OUT.contains(&name.as_str()) {
            continue;
        }
        names.push(name.clone());
        let field: Vec<[f64; 3]> = kept
            .iter()
            .map(|(_, a)| {
                let d = sub(
                    point_at(a, &expr.positions),
                    point_at(a, &ict.neutral.positions),
                );
                frame
                    .axes
                    .map(|x| visage::engine::geom::dot(d, x) / frame.width)
            })
            .collect();
        let mirror: Vec<[f64; 3]> = partner
            .iter()
            .map(|&j| [-field[j][0], field[j][1], field[j][2]])
            .collect();
        fields.push(field);
        fields.push(mirror);
    }
    let f = fields.len();
    if f == 0 {
        return Err("no development expressions found".into());
    }
    let motion: Vec<f64> = (0..n)
        .map(|i| {
            (fields
                .iter()
                .map(|fl| visage::engine::geom::dot(fl[i], fl[i]))
                .sum::<f64>()
                / f as f64)
                .sqrt()
        })
        .collect();
    let (sigma, basis) = principal_components(&fields, n)?;
    let model = ExpressionModel {
        source: format!(
            "ICT-FaceKit (MIT, USC ICT) expressions {} and their mirror images, at the {n} MediaPipe landmarks the automatic correspondence attaches on ICT's face_neutral_tri.obj; made by `visage-bench expression-model`",
            names.join(", ")
        ),
        expressions: names,
        points: points.iter().map(|p| p.map(round)).collect(),
        motion: motion.into_iter().map(round).collect(),
        sigma,
        basis,
    };
    let json = serde_json::to_string(&model).map_err(|e| e.to_string())?;
    std::fs::write(out, json).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut report = String::new();
    let _ = writeln!(
        report,
        "{}: {n} points, {} fields, {} components (σ {:.4} … {:.4} mouth widths)",
        out.display(),
        f,
        model.basis.len(),
        model.sigma.first().copied().unwrap_or(0.0),
        model.sigma.last().copied().unwrap_or(0.0)
    );
    Ok(report)
}

/// Per component, its scale and its unit direction at each point.
type Components = (Vec<f64>, Vec<Vec<[f64; 3]>>);

/// The components of the `fields` (each `n` points) above `KEEP` of the
/// largest: their scales (per field) and unit directions, rounded.
fn principal_components(fields: &[Vec<[f64; 3]>], n: usize) -> Result<Components, String> {
    let f = fields.len();
    let a = DMatrix::from_fn(3 * n, f, |r, col| fields[col][r / 3][r % 3]);
    let svd = a.svd(true, false);
    let u = svd.u.ok_or("SVD failed")?;
    let top = svd.singular_values.max();
    let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
    order.sort_by(|&i, &j| svd.singular_values[j].total_cmp(&svd.singular_values[i]));
    let mut basis = Vec::new();
    let mut sigma = Vec::new();
    for &k in &order {
        let s = svd.singular_values[k];
        if s < KEEP * top {
            continue;
        }
        sigma.push(round(s / (f as f64).sqrt()));
        basis.push(
            (0..n)
                .map(|i| [0, 1, 2].map(|c| round(u[(3 * i + c, k)])))
                .collect(),
        );
    }
    Ok((sigma, basis))
}

/// Six decimals: the stored model's precision (mouth widths).
fn round(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}
