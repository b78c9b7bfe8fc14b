//! One frame's fixed-point iteration (spec §3): Anderson-accelerated steps of the rotated
//! targets' map, the guard against divergence, and the bound on the distance to the fixed point
//! that stops it.

use super::DeformationSession;
use super::guard::{Guard, STALL_AFTER};
use super::workspace::Workspace;
use crate::deform::Settled;
use crate::deform::anderson::{Anderson, Estimate};
use crate::geom::norm;

/// Which point a converged iteration returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Answer {
    /// `Φ(x)`, the plain iteration's next state.
    Mapped,
    /// Anderson's extrapolation `Φ(x) − ΔG γ`.
    Extrapolated,
}

/// Where the iteration ended.
pub(super) struct Iterated {
    pub(super) iterations: usize,
    pub(super) max_move: f64,
    pub(super) distance: f64,
    pub(super) converged: bool,
    pub(super) settled: Settled,
}

impl DeformationSession {
    /// The accelerated fixed-point loop from `ws.x`; leaves the answer in
    /// `ws.g` (`Φ(x)` or Anderson's extrapolation when the bound held, else
    /// the best sane iterate). With `probe`, exactly `steps` plain steps,
    /// each step's largest move recorded.
    ///
    /// The guard: a step that is not finite, leaves the bound, or grows
    /// [`DIVERGING_GROWTH`]-fold over the frame's smallest restarts the
    /// frame once from its best iterate (or rest) with the plain map, no
    /// Anderson and no slow-region block; growth after that ends the frame
    /// on the best iterate. `None`: no sane iterate at all.
    pub(super) fn iterate(
        &self,
        targets: &[[f64; 3]],
        aa: &mut Anderson,
        full: &mut Vec<[f64; 3]>,
        ws: &mut Workspace,
        mut probe: Option<(&mut Vec<f64>, usize)>,
    ) -> Option<Iterated> {
        let mut it = Iterated {
            iterations: 0,
            max_move: 0.0,
            distance: 0.0,
            converged: false,
            settled: Settled::Capped,
        };
        let stall_tolerance = self.options.stall_tolerance * self.summary.diagonal;
        let mut guard = Guard::new(self.summary.diagonal);
        let mut x = std::mem::take(&mut ws.x);
        loop {
            self.scatter(&x, targets, full);
            ws.full = std::mem::take(full);
            self.phi(&x, targets, ws);
            *full = std::mem::take(&mut ws.full);
            it.iterations += 1;
            let max_move = self.step_into(&x, guard.limit, ws);
            it.max_move = max_move;
            if let Some((residuals, steps)) = probe.as_mut() {
                residuals.push(max_move);
                if it.iterations >= *steps {
                    it.distance = f64::INFINITY;
                    break;
                }
                x.copy_from_slice(&ws.g);
                continue;
            }
            if !max_move.is_finite() || guard.growing(max_move) {
                if guard.restarted || it.iterations >= self.options.max_iterations {
                    break;
                }
                // the safe iteration: the plain map from the best iterate
                guard.restarted = true;
                guard.last_move = f64::INFINITY;
                guard.growth_run = 0;
                ws.slow_off = true;
                aa.reset();
                if guard.has_best {
                    x.copy_from_slice(&ws.best);
                } else {
                    self.gather(&self.v0, &mut x);
                }
                continue;
            }
            guard.observe(&ws.g, &mut ws.best, max_move, it.iterations);
            let estimate = if guard.restarted {
                ws.next.clear();
                ws.next.extend_from_slice(&ws.g);
                None
            } else {
                aa.step(&ws.g, &ws.f, &mut ws.next)
            };
            if self.slow.is_some()
                && !ws.slow_off
                && aa.rate_seen() > self.summary.plain_contraction_rate
            {
                // the block is a Newton step at rest; far from it the map
                // with it can be slower than without: the rest of the frame
                // iterates the plain map (same fixed point) from Φ(x)
                ws.slow_off = true;
                aa.reset();
                x.copy_from_slice(&ws.g);
                if it.iterations >= self.options.max_iterations {
                    break;
                }
                continue;
            }
            let rate = if ws.slow_off {
                self.summary.plain_contraction_rate
            } else {
                self.contraction
            };
            let rate = rate.max(aa.rate_seen());
            let (distance, answer) = self.distance_bound(max_move, estimate, rate);
            it.distance = distance;
            if max_move < self.tolerance && distance < self.tolerance {
                if answer == Answer::Extrapolated {
                    std::mem::swap(&mut ws.g, &mut ws.next);
                }
                it.converged = true;
                it.settled = Settled::FixedPoint;
                break;
            }
            let not_contracting =
                (rate >= 1.0 && it.iterations >= STALL_AFTER) || guard.stagnant(it.iterations);
            if not_contracting && guard.best_move < stall_tolerance {
                it.converged = true;
                it.settled = Settled::Stalled;
                break;
            }
            if it.iterations >= self.options.max_iterations {
                break;
            }
            std::mem::swap(&mut x, &mut ws.next);
        }
        ws.x = x;
        if probe.is_some() || it.settled == Settled::FixedPoint {
            return Some(it);
        }
        // not at a bounded fixed point: answer the best sane iterate
        if !guard.has_best {
            return None;
        }
        std::mem::swap(&mut ws.g, &mut ws.best);
        it.max_move = guard.best_move;
        it.distance = f64::INFINITY;
        if guard.restarted && it.settled == Settled::Capped {
            it.settled = Settled::Recovered;
        }
        Some(it)
    }

    /// `ws.f = ws.g − x` (the step, flattened) and its largest vertex norm,
    /// mesh units; NaN when a coordinate of `ws.g` is not finite or farther
    /// than `limit` from the centre (the guard's bound).
    fn step_into(&self, x: &[f64], limit: f64, ws: &mut Workspace) -> f64 {
        let n = self.n_free;
        ws.f.resize(3 * n, 0.0);
        let mut max_move = 0.0f64;
        for i in 0..n {
            let g = [ws.g[3 * i], ws.g[3 * i + 1], ws.g[3 * i + 2]];
            let d = [g[0] - x[3 * i], g[1] - x[3 * i + 1], g[2] - x[3 * i + 2]];
            ws.f[3 * i..3 * i + 3].copy_from_slice(&d);
            let m = norm(d);
            // false for NaN too
            if !(m.is_finite() && g.iter().all(|v| v.abs() <= limit)) {
                return f64::NAN;
            }
            max_move = max_move.max(m);
        }
        max_move
    }

    /// A bound on the distance to the fixed point of the better of two
    /// answers, and which one it is.
    ///
    /// With `Φ` contracting at rate ρ (measured at build), `g = Φ(x)` is
    /// within `ρ/(1−ρ)·‖Φ(x) − x‖` of it; the rate varies a little with the
    /// frame, so the bound carries a safety factor of 2. `rho` is the
    /// build's rate of the map the frame iterates, or the secant pairs'
    /// where they show the map slower here (the largest gain `‖Δg‖/‖Δx‖`
    /// of any pair this frame made or kept, a lower bound on the local
    /// rate: [`Anderson::rate_seen`]): on the Megamind clip this is what
    /// keeps the answers of frames in slow states within the tolerance
    /// (docs/performance.md). The Anderson
    /// history splits the residual `f = ΔF γ + r`: for a locally linear map
    /// the explained part of `g`'s error is `ΔG γ` exactly, so only `r`
    /// needs the rate's bound, and the extrapolated point `g − ΔG γ` is
    /// within that bound of `r` alone. The extrapolation is trusted only
    /// when its step stays inside the plain bound (the secant model may not
    /// contradict the rate). Either way the stopping test bounds the
    /// distance to the fixed point, not only the last step: the same input
    /// gives the same answer within the tolerance whatever the start.
    fn distance_bound(&self, max_move: f64, estimate: Option<Estimate>, rho: f64) -> (f64, Answer) {
        let amplify = |m: f64| {
            if m == 0.0 {
                0.0
            } else if rho < 1.0 {
                2.0 * m * rho / (1.0 - rho)
            } else {
                f64::INFINITY
            }
        };
        let plain = amplify(max_move);
        let Some(e) = estimate else {
            return (plain, Answer::Mapped);
        };
        let mapped = plain.min(e.explained + amplify(e.unexplained));
        let extrapolated = amplify(e.unexplained);
        if e.explained <= plain && extrapolated < mapped {
            (extrapolated, Answer::Extrapolated)
        } else {
            (mapped, Answer::Mapped)
        }
    }
}
