//! Landmark schemes: where a detector's points (MediaPipe's 478, dlib's
//! iBUG 68, or any list) sit on the uploaded mesh.
//!
//! For `mediapipe` without explicit vertices the place of every landmark
//! is found automatically from MediaPipe's canonical face model (shipped in
//! `assets/mediapipe/`, Apache-2.0; its vertex `i` is landmark `i`):
//! 1. a similarity (Umeyama) aligns the model's 16 feature landmarks
//!    ([`MEDIAPIPE_FEATURES`]) to the session's 16 feature vertices;
//! 2. a 3D thin-plate warp (`φ(r) = r` plus an affine part) carries the 16
//!    residuals to every model vertex, so proportions follow the mesh;
//! 3. the warped model is deformed once with our own Laplacian engine
//!    ([`DeformationSession`] on the model's 468 vertices, every vertex a
//!    soft handle toward its closest point on the mesh, weight 1), which
//!    keeps the model's shape while it settles onto the surface;
//! 4. each landmark attaches to its closest surface point: a vertex (a
//!    barycentric weight within 1e-6 of 1) or a triangle with barycentric
//!    weights. A landmark is dropped when that point is farther than
//!    [`DROP_DISTANCE`] mouth widths from the warped model (it falls off the
//!    mesh: past a boundary, into a hole) or when the surface there faces
//!    away from the model's normal.
//!
//! Coordinates: mesh units, y up, the face looking down +Z.

use crate::deform::{Attachment, DeformOptions, DeformationSession, Workspace};
use crate::geom::{add, dot, norm, scale, sub};
use crate::mesh::Mesh;
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// MediaPipe's canonical face model (OBJ text; vertex `i` is landmark `i`).
pub const CANONICAL_OBJ: &str = include_str!("../../../assets/mediapipe/canonical_face_model.obj");

/// MediaPipe landmark ids of the 16 features, in feature order (brows R
/// outer/inner, L inner/outer; eyes R outer/inner, L inner/outer; nose tip,
/// R/L ala, subnasale; mouth R/L corner, upper/lower lip centre).
pub const MEDIAPIPE_FEATURES: [usize; 16] = [
    70, 107, 336, 300, 33, 133, 362, 263, 1, 129, 358, 2, 61, 291, 0, 17,
];

/// Landmarks of the MediaPipe scheme (468 face points and 10 iris points).
pub const MEDIAPIPE_POINTS: usize = 478;
/// Face points of the MediaPipe scheme (the irises, 468–477, are ignored).
pub const MEDIAPIPE_FACE_POINTS: usize = 468;

/// Largest distance from the warped model to the attachment point, in
/// mouth widths, before a landmark counts as off the mesh.
pub(crate) const DROP_DISTANCE: f64 = 0.25;

/// Which detector's points a session takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scheme {
    /// MediaPipe Face Landmarker: 478 points (468 face + 10 iris).
    Mediapipe,
    /// The iBUG 300-W / dlib 68 points.
    Ibug68,
    /// Any list of points with explicit vertices.
    Custom,
}

impl Scheme {
    /// Number of points a frame gives, when fixed by the scheme.
    pub fn points(self) -> Option<usize> {
        match self {
            Scheme::Mediapipe => Some(MEDIAPIPE_POINTS),
            Scheme::Ibug68 => Some(68),
            Scheme::Custom => None,
        }
    }

    /// Mouth corners as point ids, when the scheme defines them.
    pub fn mouth_corners(self) -> Option<[usize; 2]> {
        match self {
            Scheme::Mediapipe => Some([61, 291]),
            Scheme::Ibug68 => Some([48, 54]),
            Scheme::Custom => None,
        }
    }

    /// Whether point `i` is one the scheme ignores (MediaPipe's irises).
    pub fn ignored(self, i: usize) -> bool {
        self == Scheme::Mediapipe && i >= MEDIAPIPE_FACE_POINTS
    }
}

/// Why a correspondence could not be found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LandmarkError {
    /// The automatic correspondence needs the 16 standard features.
    #[error(
        "landmarks.vertices is required here: the automatic MediaPipe correspondence aligns the canonical face from the 16 standard features (brow, eye, nose and mouth corners, in the documented order), but this session has {0} features"
    )]
    NeedsSixteenFeatures(usize),
    /// The alignment failed (degenerate features).
    #[error(
        "the 16 features are degenerate (coincident or collinear), so the canonical face cannot be aligned to them"
    )]
    Degenerate,
    /// The canonical model failed to load (a build defect).
    #[error("the canonical face model could not be read: {0}")]
    Canonical(String),
}

/// The automatic correspondence of a scheme's points with the mesh.
#[derive(Debug, Clone)]
pub struct Correspondence {
    /// Per scheme point: its place on the mesh, or `None` when dropped.
    pub attachments: Vec<Option<Attachment>>,
    /// RMS distance between the fitted model and its attachment points,
    /// mesh units (attached landmarks only).
    pub residual_rms: f64,
    /// RMS distance of the 16 features after the similarity alone, mesh
    /// units (how far the mesh's proportions are from the model's).
    pub alignment_rms: f64,
    /// Milliseconds spent.
    pub ms: f64,
}

/// The canonical face model as a mesh (cached).
///
/// # Errors
/// [`LandmarkError::Canonical`] if the shipped OBJ does not parse.
pub fn canonical() -> Result<&'static Mesh, LandmarkError> {
    static MODEL: std::sync::OnceLock<Result<Mesh, String>> = std::sync::OnceLock::new();
    MODEL
        .get_or_init(|| {
            crate::mesh::obj::parse(
                CANONICAL_OBJ.as_bytes(),
                &crate::mesh::MeshLimits::default(),
            )
            .map_err(|e| e.to_string())
        })
        .as_ref()
        .map_err(|e| LandmarkError::Canonical(e.clone()))
}

/// Closest point to `p` on triangle `(a, b, c)`: the point and its
/// barycentric weights (Ericson, *Real-Time Collision Detection* §5.1.5).
pub(crate) fn closest_on_triangle(
    p: [f64; 3],
    a: [f64; 3],
    b: [f64; 3],
    c: [f64; 3],
) -> ([f64; 3], [f64; 3]) {
    let ab = sub(b, a);
    let ac = sub(c, a);
    let ap = sub(p, a);
    let d1 = dot(ab, ap);
    let d2 = dot(ac, ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, [1.0, 0.0, 0.0]);
    }
    let bp = sub(p, b);
    let d3 = dot(ab, bp);
    let d4 = dot(ac, bp);
    if d3 >= 0.0 && d4 <= d3 {
        return (b, [0.0, 1.0, 0.0]);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (add(a, scale(ab, v)), [1.0 - v, v, 0.0]);
    }
    let cp = sub(p, c);
    let d5 = dot(ab, cp);
    let d6 = dot(ac, cp);
    if d6 >= 0.0 && d5 <= d6 {
        return (c, [0.0, 0.0, 1.0]);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (add(a, scale(ac, w)), [1.0 - w, 0.0, w]);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (add(b, scale(sub(c, b), w)), [0.0, 1.0 - w, w]);
    }
    let denom = va + vb + vc;
    if !(denom.abs() > 0.0) {
        return (a, [1.0, 0.0, 0.0]);
    }
    let v = vb / denom;
    let w = vc / denom;
    (add(a, add(scale(ab, v), scale(ac, w))), [1.0 - v - w, v, w])
}

/// Closest-point queries on a region of a mesh.
struct Surface<'a> {
    mesh: &'a Mesh,
    /// Candidate vertices (those inside the region box).
    candidates: Vec<u32>,
    /// Triangles incident to each vertex (CSR over all vertices).
    ptr: Vec<u32>,
    tris: Vec<u32>,
}

/// A closest-point hit.
#[derive(Debug, Clone, Copy)]
struct Hit {
    point: [f64; 3],
    triangle: usize,
    weights: [f64; 3],
    distance: f64,
}

impl<'a> Surface<'a> {
    fn new(mesh: &'a Mesh, lo: [f64; 3], hi: [f64; 3]) -> Surface<'a> {
        let n = mesh.positions.len();
        let mut count = vec![0u32; n + 1];
        for t in &mesh.triangles {
            for &v in t {
                count[v as usize + 1] += 1;
            }
        }
        for i in 0..n {
            count[i + 1] += count[i];
        }
        let mut fill = count.clone();
        let mut tris = vec![0u32; count[n] as usize];
        for (k, t) in mesh.triangles.iter().enumerate() {
            for &v in t {
                tris[fill[v as usize] as usize] = k as u32;
                fill[v as usize] += 1;
            }
        }
        let candidates = (0..n as u32)
            .filter(|&i| {
                let p = mesh.positions[i as usize];
                count[i as usize + 1] > count[i as usize]
                    && (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a])
            })
            .collect();
        Surface {
            mesh,
            candidates,
            ptr: count,
            tris,
        }
    }

    /// The closest point among the triangles around the 4 nearest
    /// candidate vertices.
    fn closest(&self, p: [f64; 3]) -> Option<Hit> {
        const K: usize = 4;
        let mut near: [(f64, u32); K] = [(f64::INFINITY, u32::MAX); K];
        for &v in &self.candidates {
            let q = self.mesh.positions[v as usize];
            let d = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2);
            if d < near[K - 1].0 {
                let mut k = K - 1;
                while k > 0 && near[k - 1].0 > d {
                    near[k] = near[k - 1];
                    k -= 1;
                }
                near[k] = (d, v);
            }
        }
        let mut best: Option<Hit> = None;
        for &(_, v) in near.iter().filter(|n| n.1 != u32::MAX) {
            for &t in &self.tris[self.ptr[v as usize] as usize..self.ptr[v as usize + 1] as usize] {
                let tri = self.mesh.triangles[t as usize];
                let [a, b, c] = tri.map(|i| self.mesh.positions[i as usize]);
                let (q, w) = closest_on_triangle(p, a, b, c);
                let d = norm(sub(q, p));
                if best.is_none_or(|h| d < h.distance) {
                    best = Some(Hit {
                        point: q,
                        triangle: t as usize,
                        weights: w,
                        distance: d,
                    });
                }
            }
        }
        best
    }
}

/// Weighted similarity `y ≈ s·R·x + t` (Umeyama), unit weights.
fn similarity(x: &[[f64; 3]], y: &[[f64; 3]]) -> Option<(f64, Matrix3<f64>, Vector3<f64>)> {
    let n = x.len() as f64;
    let xm = x
        .iter()
        .fold(Vector3::zeros(), |a, p| a + Vector3::from(*p))
        / n;
    let ym = y
        .iter()
        .fold(Vector3::zeros(), |a, p| a + Vector3::from(*p))
        / n;
    let mut cov = Matrix3::zeros();
    let mut var = 0.0;
    for (p, q) in x.iter().zip(y) {
        let a = Vector3::from(*p) - xm;
        let b = Vector3::from(*q) - ym;
        cov += b * a.transpose();
        var += a.norm_squared();
    }
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    let sv = svd.singular_values;
    let s = (sv[0] + sv[1] + d[(2, 2)] * sv[2]) / var;
    (s.is_finite() && s > 0.0).then(|| (s, r, ym - s * r * xm))
}

/// A 3D thin-plate warp (`φ(r) = r`, affine part) through `(from → to)`.
struct Warp {
    centres: Vec<[f64; 3]>,
    coef: DMatrix<f64>,
}

impl Warp {
    fn new(from: &[[f64; 3]], to: &[[f64; 3]]) -> Option<Warp> {
        let n = from.len();
        let m = n + 4;
        let mut a = DMatrix::<f64>::zeros(m, m);
        let mut b = DMatrix::<f64>::zeros(m, 3);
        for i in 0..n {
            for j in 0..n {
                a[(i, j)] = norm(sub(from[i], from[j]));
            }
            for k in 0..3 {
                a[(i, n + k)] = from[i][k];
                a[(n + k, i)] = from[i][k];
            }
            a[(i, n + 3)] = 1.0;
            a[(n + 3, i)] = 1.0;
            for k in 0..3 {
                b[(i, k)] = to[i][k] - from[i][k];
            }
        }
        let coef = a.lu().solve(&b)?;
        Some(Warp {
            centres: from.to_vec(),
            coef,
        })
    }

    fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let n = self.centres.len();
        let mut basis = DVector::<f64>::zeros(n + 4);
        for (i, c) in self.centres.iter().enumerate() {
            basis[i] = norm(sub(p, *c));
        }
        for k in 0..3 {
            basis[n + k] = p[k];
        }
        basis[n + 3] = 1.0;
        let d = self.coef.transpose() * basis;
        [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
    }
}

fn face_normals(mesh: &Mesh, positions: &[[f64; 3]]) -> Vec<[f64; 3]> {
    mesh.vertex_normals(positions)
        .iter()
        .map(|n| [f64::from(n[0]), f64::from(n[1]), f64::from(n[2])])
        .collect()
}

/// Finds where MediaPipe's 468 face landmarks sit on `mesh`, from its 16
/// feature vertices (upload order, in the documented feature order).
///
/// # Errors
/// [`LandmarkError`] when there are not 16 features or they are degenerate.
pub fn correspond_mediapipe(
    mesh: &Mesh,
    features: &[usize],
) -> Result<Correspondence, LandmarkError> {
    let t0 = std::time::Instant::now();
    if features.len() != 16 || features.iter().any(|&f| f >= mesh.positions.len()) {
        return Err(LandmarkError::NeedsSixteenFeatures(features.len()));
    }
    let model = canonical()?;
    let src: Vec<[f64; 3]> = MEDIAPIPE_FEATURES
        .iter()
        .map(|&i| model.positions[i])
        .collect();
    let dst: Vec<[f64; 3]> = features.iter().map(|&i| mesh.positions[i]).collect();
    let (s, r, t) = similarity(&src, &dst).ok_or(LandmarkError::Degenerate)?;
    let sim = |p: [f64; 3]| {
        let q = s * (r * Vector3::from(p)) + t;
        [q.x, q.y, q.z]
    };
    let aligned: Vec<[f64; 3]> = model.positions.iter().map(|&p| sim(p)).collect();
    let alignment_rms = (MEDIAPIPE_FEATURES
        .iter()
        .zip(&dst)
        .map(|(&i, d)| norm(sub(aligned[i], *d)).powi(2))
        .sum::<f64>()
        / 16.0)
        .sqrt();
    let from: Vec<[f64; 3]> = MEDIAPIPE_FEATURES.iter().map(|&i| aligned[i]).collect();
    let warp = Warp::new(&from, &dst).ok_or(LandmarkError::Degenerate)?;
    let warped: Vec<[f64; 3]> = aligned.iter().map(|&p| warp.apply(p)).collect();
    let mouth = norm(sub(dst[12], dst[13])).max(f64::MIN_POSITIVE);
    // the region the model covers, with a margin
    let (mut lo, mut hi) = crate::mesh::bounds(&warped);
    for a in 0..3 {
        let m = 0.15 * (hi[a] - lo[a]) + 0.5 * mouth;
        lo[a] -= m;
        hi[a] += m;
    }
    let surface = Surface::new(mesh, lo, hi);
    // settle the warped model onto the surface with the Laplacian engine
    let first: Vec<Option<Hit>> = warped.iter().map(|&p| surface.closest(p)).collect();
    let fitted = settle(model, &warped, &first).unwrap_or_else(|| warped.clone());
    let model_normals = face_normals(model, &warped);
    let mesh_normals = face_normals(mesh, &mesh.positions);
    let surface_normal = |h: &Hit| {
        let tri = mesh.triangles[h.triangle];
        let mut n = [0.0; 3];
        for j in 0..3 {
            n = add(n, scale(mesh_normals[tri[j] as usize], h.weights[j]));
        }
        n
    };
    let mut attachments = Vec::with_capacity(MEDIAPIPE_POINTS);
    let (mut sq, mut k) = (0.0, 0usize);
    for i in 0..MEDIAPIPE_FACE_POINTS {
        let hit = surface.closest(fitted[i]);
        let keep = hit.filter(|h| {
            norm(sub(h.point, warped[i])) <= DROP_DISTANCE * mouth
                && dot(surface_normal(h), model_normals[i]) > 0.2 * norm(surface_normal(h))
        });
        attachments.push(keep.map(|h| {
            sq += h.distance * h.distance;
            k += 1;
            let tri = mesh.triangles[h.triangle].map(|v| v as usize);
            match h.weights.iter().position(|&w| w > 1.0 - 1e-6) {
                Some(j) => Attachment::Vertex(tri[j]),
                None => Attachment::Triangle {
                    vertices: tri,
                    weights: h.weights,
                },
            }
        }));
    }
    attachments.extend((MEDIAPIPE_FACE_POINTS..MEDIAPIPE_POINTS).map(|_| None));
    Ok(Correspondence {
        attachments,
        residual_rms: (sq / k.max(1) as f64).sqrt(),
        alignment_rms,
        ms: t0.elapsed().as_secs_f64() * 1e3,
    })
}

/// One Laplacian step of the model toward its closest surface points
/// (every vertex a soft handle of weight 1).
fn settle(model: &Mesh, warped: &[[f64; 3]], hits: &[Option<Hit>]) -> Option<Vec<[f64; 3]>> {
    let mut m = model.clone();
    m.positions = warped.to_vec();
    let handles: Vec<usize> = (0..warped.len()).filter(|&i| hits[i].is_some()).collect();
    let opts = DeformOptions {
        handle_weight: 1.0,
        ..Default::default()
    };
    let session = DeformationSession::new(&m, &handles, &[], opts).ok()?;
    let d: Vec<[f64; 3]> = handles
        .iter()
        .filter_map(|&i| hits[i].map(|h| sub(h.point, warped[i])))
        .collect();
    session
        .solve(&d, None, &mut Workspace::default())
        .ok()
        .map(|f| f.positions)
}

/// Prior weight of a handle for the head-pose fit, from its rest position
/// (mesh units): points that move with expression weigh little. `mouth`
/// is the mouth-corner midpoint, `width` the mouth width, `up` and `right`
/// the mesh's up and right directions. Heights `h` and sideways offsets
/// `x` are in mouth widths from the mouth: below `h` 0.38 (lips, chin,
/// jaw) 0.02; the brow band (`h` 1.6–2.15), the lower cheeks (`x` > 1.1,
/// `h` < 1) and the nose wings and nasolabial folds (`x` > 0.25, `h` < 0.8)
/// 0.3; the rest, eye corners, nose bridge and tip, upper cheeks and the
/// forehead above the brows, 1. (Measured on the ICT expressions in
/// `visage-bench`, "Head pose with synthetic truth".)
pub fn rigidity(p: [f64; 3], mouth: [f64; 3], width: f64, up: [f64; 3], right: [f64; 3]) -> f64 {
    let d = sub(p, mouth);
    let h = dot(d, up) / width;
    let x = dot(d, right).abs() / width;
    if h < 0.38 {
        0.02
    } else if h > 2.15 {
        1.0 // forehead
    } else if h > 1.6 || (x > 1.1 && h < 1.0) || (x > 0.25 && h < 0.8) {
        0.3
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_point_regions() {
        let (a, b, c) = ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
        let (q, w) = closest_on_triangle([0.25, 0.25, 1.0], a, b, c);
        assert!(norm(sub(q, [0.25, 0.25, 0.0])) < 1e-12);
        assert!((w[0] - 0.5).abs() < 1e-12);
        let (q, w) = closest_on_triangle([-1.0, -1.0, 0.0], a, b, c);
        assert_eq!((q, w), (a, [1.0, 0.0, 0.0]));
        let (q, _) = closest_on_triangle([1.0, 1.0, 0.0], a, b, c);
        assert!(norm(sub(q, [0.5, 0.5, 0.0])) < 1e-12);
    }

    #[test]
    fn canonical_model_maps_to_itself() {
        let model = canonical().unwrap();
        assert_eq!(model.positions.len(), MEDIAPIPE_FACE_POINTS);
        let c = correspond_mediapipe(model, &MEDIAPIPE_FEATURES).unwrap();
        assert_eq!(c.attachments.len(), MEDIAPIPE_POINTS);
        for (i, a) in c.attachments.iter().take(MEDIAPIPE_FACE_POINTS).enumerate() {
            assert_eq!(*a, Some(Attachment::Vertex(i)), "landmark {i}");
        }
        assert!(c.attachments[470].is_none());
        assert!(c.residual_rms < 1e-9 && c.alignment_rms < 1e-9);
    }

    #[test]
    fn a_scaled_rotated_model_still_corresponds() {
        // the same model, scaled ×3, turned and moved: a similarity away
        let model = canonical().unwrap();
        let mut m = model.clone();
        let r = nalgebra::Rotation3::from_euler_angles(0.1, -0.3, 0.05);
        for p in &mut m.positions {
            let q = 3.0 * (r * Vector3::from(*p)) + Vector3::new(5.0, -2.0, 1.0);
            *p = [q.x, q.y, q.z];
        }
        let c = correspond_mediapipe(&m, &MEDIAPIPE_FEATURES).unwrap();
        let exact = c
            .attachments
            .iter()
            .enumerate()
            .filter(|(i, a)| **a == Some(Attachment::Vertex(*i)))
            .count();
        assert_eq!(exact, MEDIAPIPE_FACE_POINTS);
    }

    #[test]
    fn needs_sixteen_features() {
        let model = canonical().unwrap();
        assert!(matches!(
            correspond_mediapipe(model, &[1, 2, 3]),
            Err(LandmarkError::NeedsSixteenFeatures(3))
        ));
    }
}
