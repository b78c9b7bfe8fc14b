//! The ICT-FaceKit data the tables share: the neutral and its expressions
//! from `../shared/data`, the 16 features' attachments, and the fidelity
//! measure (mean vertex error over the narrow face area, vertices 0–6705).

use super::{ICT_FEATURES, load_file};
use nalgebra::Vector3;
use std::path::Path;
use visage::engine::deform::Attachment;
use visage::engine::geom::{norm, sub};
use visage::engine::landmarks;
use visage::engine::mesh::Mesh;

/// Narrow face area of ICT-FaceKit.
pub(super) const FACE_AREA: usize = 6706;

pub(crate) struct Ict {
    pub(crate) neutral: Mesh,
    pub(crate) expressions: Vec<(String, Mesh)>,
    ibug68: Vec<usize>,
}

pub(crate) fn load_ict(data: &Path) -> Result<Ict, String> {
    let dir = data.join("ict-facekit");
    let (neutral, _) = load_file(&dir.join("face_neutral_tri.obj"))?;
    let entries = super::obj_files(&dir.join("expressions"))?;
    let mut expressions = Vec::new();
    for p in entries {
        let (m, _) = load_file(&p)?;
        if m.positions.len() == neutral.positions.len() {
            let name = p
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            expressions.push((name, m));
        }
    }
    let json: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("vertex_indices.json")).map_err(|e| e.to_string())?,
    )
    .map_err(|e| e.to_string())?;
    let ibug68: Vec<usize> = json["idx_to_landmark_verts"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_u64())
                .map(|v| v as usize)
                .collect()
        })
        .unwrap_or_default();
    Ok(Ict {
        neutral,
        expressions,
        ibug68,
    })
}

/// A scheme's attachments on the ICT face.
pub(crate) fn attachments(
    ict: &Ict,
    scheme: &str,
) -> Result<(Vec<Option<Attachment>>, String), String> {
    Ok(match scheme {
        "16 features" => (
            ICT_FEATURES
                .iter()
                .map(|&v| Some(Attachment::Vertex(v)))
                .collect(),
            String::new(),
        ),
        "iBUG 68" => (
            ict.ibug68
                .iter()
                .map(|&v| Some(Attachment::Vertex(v)))
                .collect(),
            String::new(),
        ),
        _ => {
            let c = landmarks::correspond_mediapipe(&ict.neutral, &ICT_FEATURES)
                .map_err(|e| e.to_string())?;
            let kept = c.attachments.iter().filter(|a| a.is_some()).count();
            let note = format!(
                "correspondence {:.1} ms, {kept} of 468 attached, fit residual {:.3} (alignment {:.3}) mesh units",
                c.ms, c.residual_rms, c.alignment_rms
            );
            (c.attachments, note)
        }
    })
}

/// An attachment's point on `p` (the bench's attachments are on the ICT
/// face, so every id is in range).
pub(crate) fn point_at(a: &Attachment, p: &[[f64; 3]]) -> [f64; 3] {
    a.point(p).unwrap_or([0.0; 3])
}

/// The centre of the face area's bounding box (the synthetic poses turn
/// about it), mesh units.
pub(super) fn face_centre(ict: &Ict) -> Vector3<f64> {
    let (lo, hi) = visage::engine::mesh::bounds(&ict.neutral.positions[..FACE_AREA]);
    Vector3::new(
        0.5 * (lo[0] + hi[0]),
        0.5 * (lo[1] + hi[1]),
        0.5 * (lo[2] + hi[2]),
    )
}

pub(super) fn face_error(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    (0..FACE_AREA).map(|i| norm(sub(a[i], b[i]))).sum::<f64>() / FACE_AREA as f64
}
