//! The fixed point's response to each handle, measured at build: column
//! `3k + a` is how far every free unknown moves, per mesh unit, when handle
//! `k` alone moves along axis `a` from rest. A frame's start point adds the
//! response to whatever part of its handles' motion nothing better predicts
//! (all of it on a cold frame; what the stream's secants leave on a warm
//! one), so the iteration starts with the surface already turned the way
//! the handles turn it, not only carried along by the first linear solve.
//!
//! Each column is a difference quotient of a small probe frame iterated a
//! few plain steps ([`STEPS`]): a start point needs the response to a few
//! per cent, not to the tolerance. It costs [`STEPS`] solves per handle
//! coordinate at build and 2 bytes per free unknown coordinate each, so it is built only for
//! sparse handle sets ([`MAX_COLUMNS`]). Answers are the same fixed point
//! either way: only the start moves.

use super::{DeformationSession, Workspace};
#[cfg(test)]
use crate::geom::{norm, sub};

/// Handle coordinates up to which the response is built: 16 features are
/// 48. MediaPipe's 407 handles would be 1,221 columns (165 MB on the ICT
/// face) and about 5,000 solves at build.
const MAX_COLUMNS: usize = 96;

/// The probe's displacement, as a fraction of the diagonal: the session's
/// tolerance (1e-5 by default) is a per cent of it, and it is small enough
/// for the quotient to be the tangent's.
const STEP: f64 = 1e-3;

/// The response's reach, as a fraction of the face's size (the handles'
/// bounding-box diagonal): it is the tangent at rest, and far from rest it
/// throws the start off. On the Megamind clip with 16 features and the head
/// pose left in (handles up to 32 units from rest on a face 16 units
/// across) an unbounded reach took the solves per frame from 3.81 to 12.46;
/// 0.06 keeps that row at 3.81, while the sample clip's cold frames take
/// 3.82 solves (3.66 at 0.09, 6.08 without the response).
const REACH: f64 = 0.06;

/// Plain steps per probe. Measured on the ICT face with 16 features
/// (`visage-bench --speed-only`, solves per cold / warm frame, build ms):
/// without the response 6.08 / 1.55, 109 ms; 1 step 5.12 / 1.44, 157 ms;
/// 2 steps 4.42 / 1.43; 3 steps 3.93 / 1.44; 4 steps 3.66 / 1.41, 259 ms;
/// 6 steps 3.22 / 1.40, 354 ms; converged probes 3.25 / 1.41, 386 ms.
const STEPS: usize = 4;

/// The free unknowns' response, row-major and quantised: per free unknown
/// coordinate, its response to each handle coordinate as an `i16` times
/// that column's scale (its largest entry over `i16::MAX`). A start point
/// reads it once; at 2 bytes an entry the read is a quarter of `f64`'s, and
/// the rounding (under 2e-5 of the column's largest entry, about 1e-6 of
/// the diagonal per mesh unit of handle motion) is far below the tolerance.
#[derive(Debug)]
pub(super) struct Response {
    /// Per column: the scale of its quantised entries.
    scale: Vec<f32>,
    /// Whether the fixed point of a common translation of the handles is
    /// that translation of the mesh (no anchors): the handles' mean motion
    /// is then added exactly and only the rest goes through the columns,
    /// so a translated frame stays exact (spec F2, 1e-10 of the diagonal).
    translates: bool,
    /// The largest handle coordinate motion (from rest, and left to the
    /// response) a start point takes it for, mesh units ([`REACH`]).
    reach: f64,
    rows: Vec<i16>,
}

impl Response {
    /// Bytes held.
    pub(super) fn bytes(&self) -> usize {
        self.rows.len() * 2 + self.scale.len() * 4
    }

    /// The largest motion of a handle coordinate, from rest or left to the
    /// response, for which a start point takes the response, mesh units.
    pub(super) fn reach(&self) -> f64 {
        self.reach
    }

    /// Handle coordinates (columns).
    pub(super) fn columns(&self) -> usize {
        self.scale.len()
    }

    /// `x += R·c` over the flattened free unknowns `x`, for the flattened
    /// handle motion `c` (3 per handle, mesh units).
    pub(super) fn add_to(&self, x: &mut [f64], c: &[f64]) {
        let m = self.scale.len();
        if m == 0 {
            return;
        }
        let mut c = c.to_vec();
        if self.translates {
            let h = (c.len() / 3).max(1) as f64;
            let mut mean = [0.0; 3];
            for v in c.chunks_exact(3) {
                for a in 0..3 {
                    mean[a] += v[a] / h;
                }
            }
            for v in c.chunks_exact_mut(3) {
                for a in 0..3 {
                    v[a] -= mean[a];
                }
            }
            for v in x.chunks_exact_mut(3) {
                for a in 0..3 {
                    v[a] += mean[a];
                }
            }
        }
        let c: Vec<f32> = c
            .iter()
            .zip(&self.scale)
            .map(|(&v, &s)| v as f32 * s)
            .collect();
        #[cfg(target_arch = "x86_64")]
        if let Some(simd) = pulp::x86::V3::try_new() {
            // the same loop, compiled for AVX2 + FMA
            simd.vectorize(
                #[inline(always)]
                || add_rows(x, &self.rows, &c),
            );
            return;
        }
        add_rows(x, &self.rows, &c);
    }

    /// The response from its columns (each over the flattened free
    /// unknowns, per mesh unit of handle motion).
    fn from_columns(columns: &[Vec<f64>], translates: bool, reach: f64) -> Response {
        let m = columns.len();
        let n = columns.first().map_or(0, Vec::len);
        let scale: Vec<f32> = columns
            .iter()
            .map(|c| (c.iter().fold(0.0f64, |a, v| a.max(v.abs())) / f64::from(i16::MAX)) as f32)
            .collect();
        let mut rows = vec![0i16; n * m];
        for (j, (col, &s)) in columns.iter().zip(&scale).enumerate() {
            if s > 0.0 {
                for (i, &v) in col.iter().enumerate() {
                    // |v / s| ≤ i16::MAX by the scale's definition
                    rows[i * m + j] = (v / f64::from(s)).round() as i16;
                }
            }
        }
        Response {
            scale,
            translates,
            rows,
            reach,
        }
    }
}

/// `xᵢ += rowᵢ · c` for each row of `rows` (row length `c.len()`).
#[inline(always)]
fn add_rows(x: &mut [f64], rows: &[i16], c: &[f32]) {
    for (x, row) in x.iter_mut().zip(rows.chunks_exact(c.len())) {
        *x += f64::from(dot(row, c));
    }
}

/// `Σ aᵢ bᵢ`, eight lanes at a time so the compiler vectorises it.
#[inline(always)]
fn dot(a: &[i16], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, y)| f32::from(x) * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            lanes[k] += f32::from(x[k]) * y[k];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

impl DeformationSession {
    /// The response (see the module doc), its probes on up to `threads`
    /// threads; `None` for a dense handle set or when a probe fails.
    pub(super) fn measure_response(&self, threads: usize) -> Option<Response> {
        let h = self.handles.len();
        if h == 0 || 3 * h > MAX_COLUMNS {
            return None;
        }
        let rest_handles: Vec<[f64; 3]> = self.handles.iter().map(|h| h.at(&self.v0)).collect();
        let (lo, hi) = crate::mesh::bounds(&rest_handles);
        let size = crate::geom::norm(crate::geom::sub(hi, lo));
        let probes: Vec<usize> = (0..3 * h).collect();
        let eps = STEP * self.summary.diagonal;
        let rest = self.free_values(&self.v0);
        let columns = crate::cancel::in_chunks(
            &probes,
            threads,
            |_, chunk| {
                let mut ws = Workspace::default();
                let mut steps = Vec::with_capacity(STEPS);
                chunk
                    .iter()
                    .map(|&j| {
                        let mut d = vec![[0.0; 3]; h];
                        d[j / 3][j % 3] = eps;
                        steps.clear();
                        let f = self
                            .solve_inner(&d, None, None, &mut ws, Some((&mut steps, STEPS)))
                            .map_err(|_| ())?;
                        let moved = self.free_values(&f.warm.state);
                        let col: Vec<f64> = moved
                            .iter()
                            .zip(&rest)
                            .map(|(p, r)| (p - r) / eps)
                            .collect();
                        if col.iter().all(|v| v.is_finite()) {
                            Ok(col)
                        } else {
                            Err(())
                        }
                    })
                    .collect()
            },
            |_| (),
        )
        .ok()?;
        let translates = self.summary.anchors == 0;
        Some(Response::from_columns(&columns, translates, REACH * size))
    }

    /// The free unknowns of the full solve state `full`, flattened.
    fn free_values(&self, full: &[[f64; 3]]) -> Vec<f64> {
        let mut x = Vec::new();
        self.gather(full, &mut x);
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::deform::DeformOptions;
    use crate::mesh::procedural::{ProceduralFace as SampleFace, procedural_face};

    /// The vertices `anchors: "auto"` holds for `face`.
    fn auto_anchors(face: &SampleFace) -> Vec<usize> {
        let rest: Vec<[f64; 3]> = face
            .features
            .iter()
            .map(|&f| face.mesh.positions[f])
            .collect();
        crate::deform::anchors::auto_anchors(
            &face.mesh,
            &face.features,
            &rest,
            crate::deform::anchors::AUTO_ANCHOR_FACTOR,
            DeformOptions::default().weld_tolerance,
        )
    }

    fn sessions(face: &SampleFace) -> [DeformationSession; 2] {
        let anchors = auto_anchors(face);
        [false, true].map(|on| {
            let options = DeformOptions {
                start_response: on,
                ..DeformOptions::default()
            };
            DeformationSession::new(&face.mesh, &face.features, &anchors, options).expect("session")
        })
    }

    /// A smile-like frame: the mouth corners out and up, the brows up, each
    /// handle by up to `size` mesh units.
    fn expression(face: &SampleFace, size: f64) -> Vec<[f64; 3]> {
        let rest: Vec<[f64; 3]> = face
            .features
            .iter()
            .map(|&v| face.mesh.positions[v])
            .collect();
        rest.iter()
            .map(|p| {
                [
                    0.3 * size * p[0].signum(),
                    size * (0.2 * p[1]).sin(),
                    0.2 * size,
                ]
            })
            .collect()
    }

    /// One cold frame of `d` on each session.
    fn cold_pair(
        s: [&DeformationSession; 2],
        d: &[[f64; 3]],
    ) -> (crate::deform::Frame, crate::deform::Frame) {
        let solve =
            |s: &DeformationSession| s.solve(d, None, &mut Workspace::default()).expect("frame");
        (solve(s[0]), solve(s[1]))
    }

    #[test]
    fn the_columns_are_the_fixed_points_derivative() {
        let face = procedural_face(1500);
        let [_, s] = sessions(&face);
        let r = s.response.as_ref().expect("16 features get a response");
        assert_eq!(r.columns(), 48);
        // the response to one handle coordinate against a converged difference quotient
        let eps = 1e-3 * s.summary.diagonal;
        let h = s.handles.len();
        let (k, a) = (5, 1);
        let mut d = vec![[0.0; 3]; h];
        d[k][a] = eps;
        let f = s.solve(&d, None, &mut Workspace::default()).expect("frame");
        let moved = s.free_values(&f.warm.state);
        let rest = s.free_values(&s.v0);
        let exact: Vec<f64> = moved
            .iter()
            .zip(&rest)
            .map(|(p, q)| (p - q) / eps)
            .collect();
        let mut c = vec![0.0; 3 * h];
        c[3 * k + a] = 1.0;
        let mut got = vec![0.0; exact.len()];
        r.add_to(&mut got, &c);
        let scale = exact.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let err = exact
            .iter()
            .zip(&got)
            .fold(0.0f64, |m, (e, g)| m.max((e - g).abs()));
        // four plain steps at the session's rate, and the rounding to i16
        assert!(err < 0.1 * scale, "error {err:.3e} of {scale:.3e}");
        assert!(scale > 0.5, "the handle's own vertex follows it: {scale}");
    }

    #[test]
    fn a_cold_frame_takes_fewer_solves_and_gives_the_same_answer() {
        let face = procedural_face(1500);
        let [off, on] = sessions(&face);
        let (a, b) = cold_pair([&off, &on], &expression(&face, 0.4));
        assert!(a.stats.converged && b.stats.converged);
        assert!(
            b.stats.iterations < a.stats.iterations,
            "with the response {} solves, without {}",
            b.stats.iterations,
            a.stats.iterations
        );
        let far = a
            .positions
            .iter()
            .zip(&b.positions)
            .fold(0.0f64, |m, (p, q)| m.max(norm(sub(*p, *q))));
        // both within the tolerance of one fixed point
        assert!(far < 2.0 * on.tolerance(), "{far:.3e} apart");
    }

    #[test]
    fn a_frame_beyond_the_reach_starts_without_it() {
        let face = procedural_face(1500);
        let [off, on] = sessions(&face);
        let reach = on.response.as_ref().expect("response").reach();
        // every handle far beyond the reach: both sessions start alike
        let (a, b) = cold_pair([&off, &on], &expression(&face, 20.0 * reach));
        assert_eq!(a.stats.iterations, b.stats.iterations);
    }

    #[test]
    fn dense_handle_sets_get_none() {
        let face = procedural_face(1500);
        let anchors = auto_anchors(&face);
        let features: Vec<usize> = (0..face.mesh.positions.len())
            .step_by(40)
            .take(40)
            .collect();
        let s = DeformationSession::new(&face.mesh, &features, &anchors, DeformOptions::default())
            .expect("session");
        assert!(s.response.is_none());
        assert_eq!(s.summary().response_columns, 0);
    }
}
