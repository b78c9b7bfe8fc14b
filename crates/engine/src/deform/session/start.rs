//! Where a frame's iteration starts: the warm state, the start response to
//! the handles' motion, and the stream's recent motion extrapolated (the
//! motion model fitted to the last frames' target changes and steps).

use super::{DeformationSession, Workspace};
use crate::deform::WarmStart;
use crate::geom::sub;
use crate::index::FreeUnknown;
use std::sync::Arc;

/// How a frame starts and what the stream's motion model can add.
pub(super) struct Start {
    /// The warm state was the stream's last answer with the same missing
    /// set: the motion model applies.
    pub(super) chained: bool,
    /// Every present handle is at rest (the frame starts cold).
    pub(super) zero: bool,
    /// Target changes since the last frame, flattened (when chained).
    pub(super) dc: Vec<f64>,
}

/// What a frame's handle motion is measured from, for the start response.
#[derive(Clone, Copy)]
pub(super) enum Since<'a> {
    /// The stream's last frame: the flattened target changes.
    Last(&'a [f64]),
    /// The start state (rest, or a warm state outside the chain).
    Start(&'a [[f64; 3]]),
}

/// Recent frame-to-frame motion of one stream: pairs of target changes and
/// converged-state changes. A new frame's start point extrapolates along
/// them (`x₀ = V_prev + Σ γ_k ΔV_k` with `ΔC ≈ Σ γ_k ΔC_k`), a secant
/// estimate of the response to the new targets; the iteration then only
/// removes what the extrapolation missed.
#[derive(Debug, Default)]
pub(super) struct Motion {
    pub(super) last_state: Option<Arc<Vec<[f64; 3]>>>,
    pub(super) last_c: Vec<[f64; 3]>,
    pub(super) dc: std::collections::VecDeque<Vec<f64>>,
    pub(super) dv: std::collections::VecDeque<Vec<f64>>,
}

impl Motion {
    /// Pairs kept: on the sample clip 2–3 extrapolate best (warm solves
    /// per frame 2.10 / 2.13 / 2.20 / 2.26 for 2 / 3 / 4 / 8 pairs; over
    /// HTTP 3.26 / 3.18 / 3.54 / 3.62); older motion misleads more than
    /// it adds.
    const MEMORY: usize = 3;

    /// Least-squares coefficients of `dc` on the stored target changes, when
    /// they explain most of it.
    pub(super) fn fit(&self, dc: &[f64]) -> Option<Vec<f64>> {
        let m = self.dc.len();
        if m == 0 {
            return None;
        }
        let mut a = nalgebra::DMatrix::<f64>::zeros(m, m);
        let mut b = nalgebra::DVector::<f64>::zeros(m);
        for i in 0..m {
            for j in i..m {
                let v: f64 = self.dc[i].iter().zip(&self.dc[j]).map(|(x, y)| x * y).sum();
                a[(i, j)] = v;
                a[(j, i)] = v;
            }
            b[i] = self.dc[i].iter().zip(dc).map(|(x, y)| x * y).sum();
        }
        let tr: f64 = (0..m).map(|i| a[(i, i)]).sum();
        if !(tr > 0.0) {
            return None;
        }
        for i in 0..m {
            a[(i, i)] += 1e-9 * tr / m as f64;
        }
        let g = a.cholesky()?.solve(&b);
        let total: f64 = dc.iter().map(|x| x * x).sum();
        let mut res = dc.to_vec();
        for i in 0..m {
            for (r, d) in res.iter_mut().zip(&self.dc[i]) {
                *r -= g[i] * d;
            }
        }
        let left: f64 = res.iter().map(|x| x * x).sum();
        (g.iter().all(|x| x.is_finite()) && left < 0.25 * total)
            .then(|| g.iter().copied().collect())
    }
}

impl DeformationSession {
    /// Fills `ws.x` with the start point: rest, the warm state, plus the
    /// stream's secant extrapolation when the frame continues its chain,
    /// plus the start response for what that leaves (sparse handle sets).
    pub(super) fn start_point(
        &self,
        displacements: &[[f64; 3]],
        targets: &[[f64; 3]],
        warm: Option<&WarmStart>,
        same_missing: bool,
        ws: &mut Workspace,
    ) -> Start {
        let zero = displacements
            .iter()
            .enumerate()
            .all(|(k, d)| ws.is_missing(k) || d.iter().all(|&x| x == 0.0));
        let start: &[[f64; 3]] = match warm {
            Some(w) if !zero && w.state.len() == self.v0.len() => &w.state,
            _ => &self.v0,
        };
        self.gather(start, &mut ws.x);
        let chained = match (warm, &ws.motion.last_state) {
            (Some(w), Some(last)) => {
                same_missing
                    && Arc::ptr_eq(&w.state, last)
                    && ws.motion.last_c.len() == targets.len()
            }
            _ => false,
        };
        if !chained {
            ws.motion.dc.clear();
            ws.motion.dv.clear();
        }
        let dc: Vec<f64> = if chained {
            targets
                .iter()
                .zip(&ws.motion.last_c)
                .flat_map(|(a, b)| sub(*a, *b))
                .collect()
        } else {
            Vec::new()
        };
        let gamma = if chained && !zero {
            ws.motion.fit(&dc)
        } else {
            None
        };
        if let Some(gamma) = &gamma {
            self.extrapolate(gamma, ws);
        }
        let complete = ws.missing.as_ref().is_none_or(|m| m.handles.is_empty());
        if !zero && complete {
            let since = if chained {
                Since::Last(&dc)
            } else {
                Since::Start(start)
            };
            self.respond(displacements, targets, since, gamma.as_deref(), ws);
        }
        Start { chained, zero, dc }
    }

    /// Adds the start response (`response.rs`) for the handles' motion
    /// `since` the start that the stream's secants (`gamma`, when they
    /// extrapolated) do not predict; not for frames beyond its reach.
    pub(super) fn respond(
        &self,
        displacements: &[[f64; 3]],
        targets: &[[f64; 3]],
        since: Since<'_>,
        gamma: Option<&[f64]>,
        ws: &mut Workspace,
    ) {
        let Some(r) = &self.response else { return };
        let mut left: Vec<f64> = match since {
            Since::Last(dc) => dc.to_vec(),
            Since::Start(start) => self
                .handles
                .iter()
                .zip(targets)
                .flat_map(|(h, t)| sub(*t, h.at(start)))
                .collect(),
        };
        if let Some(gamma) = gamma {
            for (g, d) in gamma.iter().zip(&ws.motion.dc) {
                left.iter_mut().zip(d).for_each(|(l, d)| *l -= g * d);
            }
        }
        // the tangent at rest: far from rest it would throw the start off,
        // so such frames start without it
        let motion = displacements
            .iter()
            .flatten()
            .chain(&left)
            .fold(0.0f64, |a, v| a.max(v.abs()));
        if motion <= r.reach() {
            r.add_to(&mut ws.x, &left);
        }
    }

    /// `x += Σ γ_k ΔV_k` over the free unknowns.
    pub(super) fn extrapolate(&self, gamma: &[f64], ws: &mut Workspace) {
        let all_free = self.n_free == self.v0.len();
        for (g, dv) in gamma.iter().zip(&ws.motion.dv) {
            if all_free {
                // all vertices free: the unknowns are the solve vertices in order
                ws.x.iter_mut().zip(dv).for_each(|(x, d)| *x += g * d);
            } else {
                for (s, f) in self.free_of.iter().enumerate() {
                    if let Some(f) = f.map(FreeUnknown::get) {
                        for a in 0..3 {
                            ws.x[3 * f + a] += g * dv[3 * s + a];
                        }
                    }
                }
            }
        }
    }

    /// Records the frame's target and state changes in the stream's motion
    /// model (or, for a frame that did not settle at its fixed point,
    /// forgets the model's pairs), and the frame as the chain's last.
    pub(super) fn remember_motion(
        &self,
        start: &Start,
        settled: bool,
        full: &[[f64; 3]],
        state: &Arc<Vec<[f64; 3]>>,
        targets: Vec<[f64; 3]>,
        ws: &mut Workspace,
    ) {
        if !settled {
            ws.motion.dc.clear();
            ws.motion.dv.clear();
        } else if start.chained && !start.zero {
            if ws.motion.dc.len() >= Motion::MEMORY {
                ws.motion.dc.pop_front();
                ws.motion.dv.pop_front();
            }
            let prev = ws
                .motion
                .last_state
                .as_deref()
                .map(|v| v.as_slice())
                .unwrap_or(&self.v0);
            ws.motion.dv.push_back(
                full.iter()
                    .zip(prev)
                    .flat_map(|(a, b)| sub(*a, *b))
                    .collect(),
            );
            ws.motion.dc.push_back(start.dc.clone());
        }
        ws.motion.last_state = Some(state.clone());
        ws.motion.last_c = targets;
    }
}
