//! Solving a frame: the fixed-point iteration of the dual Laplacian's
//! rotated targets (spec §3), Anderson-accelerated, warm-started along the
//! stream's recent motion, stopped by a bound on the distance to the fixed
//! point.

use super::guard::{Guard, STALL_AFTER};
use super::missing::MissingCorrection;
use super::rows::{ResidualTerms, add_gt_b};
use super::start::Motion;
use super::{DeformationSession, Shape};
use crate::deform::anderson::{Anderson, Estimate};
use crate::deform::factor::Solve3Scratch;
use crate::deform::{ConstraintKind, DeformError, Frame, FrameStats, Settled, WarmStart};
use crate::geom::{add, norm, normalize_or, scale, sub};
use crate::index::{FreeUnknown, HandleId};
use crate::laplacian::cotan::apply;
use std::sync::Arc;
use std::time::Instant;

/// Per-thread scratch for solving frames; reuse it across frames.
#[derive(Debug, Default)]
pub struct Workspace {
    pub(super) scratch: Solve3Scratch,
    pub(super) frame_rhs: Vec<[f64; 3]>,
    pub(super) b: Vec<[f64; 3]>,
    pub(super) targets: Vec<[f64; 3]>,
    pub(super) centroids: Vec<[f64; 3]>,
    pub(super) full: Vec<[f64; 3]>,
    pub(super) x: Vec<f64>,
    pub(super) g: Vec<f64>,
    pub(super) f: Vec<f64>,
    pub(super) next: Vec<f64>,
    /// The slow region's Newton step of the current iteration.
    pub(super) slow_step: Vec<f64>,
    /// The frame's best sane iterate so far (the guard's; see `Guard`).
    pub(super) best: Vec<f64>,
    /// The current frame iterates the plain map: the slow region's block,
    /// made at rest, was slower than the plain map here.
    pub(super) slow_off: bool,
    pub(super) anderson: Option<Anderson>,
    pub(super) motion: Motion,
    /// The low-rank correction for the current frame's missing handles,
    /// kept while the next frames miss the same ones.
    pub(super) missing: Option<MissingCorrection>,
}

impl Workspace {
    /// Bytes held beyond the per-frame vectors (the missing-point
    /// correction), for memory accounting.
    pub fn extra_bytes(&self) -> usize {
        self.missing.as_ref().map_or(0, MissingCorrection::bytes)
    }

    /// The last step `Φ(x) − x` of the latest frame, flattened free unknowns.
    pub(super) fn take_last_step(&mut self) -> Vec<f64> {
        std::mem::take(&mut self.f)
    }

    /// Forgets what the stream carried into the next frame (Anderson's
    /// secants, the motion model's pairs and last state): after a frame
    /// with no sane answer, the next starts clean.
    pub(super) fn forget_stream(&mut self) {
        self.anderson = None;
        self.motion = Motion::default();
    }

    /// Whether handle `k` is missing in the current frame.
    pub(super) fn is_missing(&self, k: usize) -> bool {
        self.missing.as_ref().is_some_and(|m| m.is_missing(k))
    }
}

/// Which point a converged iteration returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Answer {
    /// `Φ(x)`, the plain iteration's next state.
    Mapped,
    /// Anderson's extrapolation `Φ(x) − ΔG γ`.
    Extrapolated,
}

/// Where the iteration ended.
struct Iterated {
    iterations: usize,
    max_move: f64,
    distance: f64,
    converged: bool,
    settled: Settled,
}

impl DeformationSession {
    /// Evaluates the iteration map at the full solve state `ws.full` (free
    /// unknowns `x`, flattened row-major): writes the new free unknowns into
    /// `ws.g`. With an f32 factor `M̃` this is `x + M̃⁻¹(b − M x)`, whose
    /// fixed points are exactly those of `M⁻¹ b`.
    fn phi(&self, x: &[f64], handle_targets: &[[f64; 3]], ws: &mut Workspace) {
        let Workspace {
            scratch,
            frame_rhs,
            targets,
            centroids,
            full,
            g,
            b,
            missing,
            slow_step,
            slow_off,
            ..
        } = ws;
        let slow = self.slow.as_ref().filter(|_| !*slow_off);
        let missing = missing.as_ref().filter(|m| !m.handles.is_empty());
        targets.resize(self.shape.rest().len(), [0.0; 3]);
        self.shape_targets(full, centroids, targets);
        match &self.residual {
            Some(terms) => {
                // b − M x, then x + M̃⁻¹(b − M x).
                self.residual_into(terms, targets, handle_targets, missing, full, b);
                // Ψ(x) = x + U s + M̃⁻¹(r − A_S s) (`slow.rs`)
                if let Some(slow) = slow {
                    slow.correct(b, slow_step);
                }
                self.factor.solve3(b, scratch);
                if let Some(m) = missing {
                    m.apply(b);
                }
                g.clear();
                g.extend(b.iter().flatten().zip(x).map(|(d, x)| x + d));
                if let Some(slow) = slow {
                    slow.shift(slow_step, g);
                }
            }
            None => {
                b.clear();
                b.extend_from_slice(frame_rhs);
                add_gt_b(self.shape.rows(), targets, 1.0, self.free_map(), b);
                self.factor.solve3(b, scratch);
                if let Some(m) = missing {
                    m.apply(b);
                }
                g.clear();
                g.extend(b.iter().flatten());
            }
        }
    }

    /// The shape rows' targets at the state `full`: each rest Laplacian
    /// coordinate turned with the surface, its length kept.
    fn shape_targets(
        &self,
        full: &[[f64; 3]],
        centroids: &mut Vec<[f64; 3]>,
        targets: &mut [[f64; 3]],
    ) {
        match &self.shape {
            Shape::Dual(d) => d.update_targets(full, &self.triangles, centroids, targets),
            Shape::Primal { rows, rest } => {
                let u = apply(rows, full);
                for (r, t) in targets.iter_mut().enumerate() {
                    let l = norm(rest[r]);
                    *t = if norm(u[r]) > 1e-300 {
                        scale(normalize_or(u[r], rest[r]), l)
                    } else {
                        rest[r]
                    };
                }
            }
        }
    }

    /// The handle and anchor terms of `b − M x` (the f64 residual path):
    /// `w²(target − v)` at each constrained free unknown.
    fn add_pulls(
        &self,
        handle_targets: &[[f64; 3]],
        missing: Option<&MissingCorrection>,
        anchors: &[crate::index::SolveVertex],
        anchor_w2: f64,
        full: &[[f64; 3]],
        b: &mut [[f64; 3]],
    ) {
        let mut pull = |s: usize, w2: f64, to: [f64; 3]| {
            if let Some(f) = self.free_of[s] {
                let (o, v) = (&mut b[f.get()], full[s]);
                for a in 0..3 {
                    o[a] += w2 * (to[a] - v[a]);
                }
            }
        };
        if self.options.constraints == ConstraintKind::Soft {
            let wh2 = self.options.handle_weight * self.options.handle_weight;
            for (k, (h, &c)) in self.handles.iter().zip(handle_targets).enumerate() {
                if missing.is_some_and(|m| m.is_missing(k)) {
                    continue;
                }
                let r = sub(c, h.at(full));
                for j in 0..3 {
                    if h.w[j] != 0.0 {
                        let s = h.v[j].get();
                        pull(s, wh2 * h.w[j], add(full[s], r));
                    }
                }
            }
        }
        for &a in anchors {
            pull(a.get(), anchor_w2, self.v0[a.get()]);
        }
    }

    /// The free unknown of each solve vertex, or `None` when every vertex is
    /// free (the unknowns are then the solve vertices in order).
    fn free_map(&self) -> Option<&[Option<FreeUnknown>]> {
        (self.n_free != self.v0.len()).then_some(&self.free_of[..])
    }

    /// `b − M x` at the state `full` into `b` (the f64 residual path's
    /// pre-solve vector), with `targets` the shape rows' targets at `full`.
    fn residual_into(
        &self,
        terms: &ResidualTerms,
        targets: &[[f64; 3]],
        handle_targets: &[[f64; 3]],
        missing: Option<&MissingCorrection>,
        full: &[[f64; 3]],
        b: &mut Vec<[f64; 3]>,
    ) {
        b.clear();
        b.resize(self.n_free, [0.0; 3]);
        terms.shape.add_gt_residual(targets, 1.0, full, b);
        if let Some((l, eps, lv0)) = &terms.regularizer {
            l.add_gt_residual(lv0, *eps, full, b);
        }
        self.add_pulls(
            handle_targets,
            missing,
            &terms.anchors,
            terms.anchor_w2,
            full,
            b,
        );
    }

    /// `F(x) = b(x) − M x` at the free unknowns `x` (flattened), the
    /// residual path's pre-solve vector (for the slow region's tests).
    #[cfg(test)]
    pub(super) fn residual_at(&self, x: &[f64], displacements: &[[f64; 3]]) -> Vec<f64> {
        let mut ws = Workspace::default();
        let ht = self.handle_targets(displacements, &ws);
        let mut full = Vec::new();
        self.scatter(x, &ht, &mut full);
        let Some(terms) = &self.residual else {
            return Vec::new();
        };
        ws.targets.resize(self.shape.rest().len(), [0.0; 3]);
        self.shape_targets(&full, &mut ws.centroids, &mut ws.targets);
        let mut b = Vec::new();
        self.residual_into(terms, &ws.targets, &ht, None, &full, &mut b);
        b.into_iter().flatten().collect()
    }

    /// The free unknowns of the full solve state `full` into `x`, flattened
    /// (the inverse of [`Self::scatter`]).
    pub(super) fn gather(&self, full: &[[f64; 3]], x: &mut Vec<f64>) {
        x.clear();
        x.resize(3 * self.n_free, 0.0);
        for (s, f) in self.free_of.iter().enumerate() {
            if let Some(f) = f.map(FreeUnknown::get) {
                x[3 * f..3 * f + 3].copy_from_slice(&full[s]);
            }
        }
    }

    /// Writes free unknowns `x` (and handle targets in hard mode) into `full`.
    fn scatter(&self, x: &[f64], targets: &[[f64; 3]], full: &mut Vec<[f64; 3]>) {
        full.resize(self.v0.len(), [0.0; 3]);
        for (s, f) in self.free_of.iter().enumerate() {
            if let Some(f) = f {
                let f = f.get();
                full[s] = [x[3 * f], x[3 * f + 1], x[3 * f + 2]];
            }
        }
        if self.options.constraints == ConstraintKind::Hard {
            for (k, h) in self.handles.iter().enumerate() {
                full[h.v[0].get()] = targets[k];
            }
        }
    }

    /// Solves one frame.
    ///
    /// `displacements` are per-feature 3D displacements from rest, mesh
    /// units, in feature order. `warm` starts from a previous frame's state
    /// (same stream); a zero-displacement frame always starts cold, so rest
    /// comes back exactly.
    ///
    /// # Errors
    /// [`DeformError::TargetCount`] or [`DeformError::NonFinite`].
    pub fn solve(
        &self,
        displacements: &[[f64; 3]],
        warm: Option<&WarmStart>,
        ws: &mut Workspace,
    ) -> Result<Frame, DeformError> {
        self.solve_masked(displacements, None, warm, ws)
    }

    /// Solves one frame in which only the handles with `present[k]` take
    /// part (`None`: all do). A missing handle has no influence at all: the
    /// answer is that of the system without its row, obtained from the one
    /// factor by a low-rank (Woodbury) correction `(M − w²UUᵀ)⁻¹ = M⁻¹ +
    /// Z(w⁻²I − UᵀZ)⁻¹Zᵀ`, `Z = M⁻¹U`, with `Z` and the small Cholesky
    /// factor cached in the workspace while the missing set stays the same.
    /// Its displacement is ignored.
    ///
    /// # Errors
    /// As [`DeformationSession::solve`]; [`DeformError::MissingHard`] with
    /// hard constraints, [`DeformError::TooFewPresent`] when the remaining
    /// handles leave the system singular.
    pub fn solve_masked(
        &self,
        displacements: &[[f64; 3]],
        present: Option<&[bool]>,
        warm: Option<&WarmStart>,
        ws: &mut Workspace,
    ) -> Result<Frame, DeformError> {
        self.solve_inner(displacements, present, warm, ws, None)
    }

    /// The solve; with `probe = Some((residuals, steps))` it runs exactly
    /// `steps` plain (unaccelerated) iterations and records each step's
    /// largest vertex move.
    pub(super) fn solve_inner(
        &self,
        displacements: &[[f64; 3]],
        present: Option<&[bool]>,
        warm: Option<&WarmStart>,
        ws: &mut Workspace,
        probe: Option<(&mut Vec<f64>, usize)>,
    ) -> Result<Frame, DeformError> {
        let t0 = Instant::now();
        let same_missing = self.update_missing(present, ws)?;
        self.check_displacements(displacements)?;
        let targets = self.handle_targets(displacements, ws);
        if self.residual.is_none() {
            self.frame_rhs(&targets, ws);
        }
        let start = self.start_point(displacements, &targets, warm, same_missing, ws);
        let mut aa = ws.anderson.take().unwrap_or_default();
        if aa.memory() != self.options.anderson_memory {
            aa = Anderson::new(self.options.anderson_memory);
        }
        if warm.is_some() && !start.zero && same_missing {
            aa.new_frame();
        } else {
            aa.reset();
        }
        let mut full = std::mem::take(&mut ws.full);
        ws.slow_off = false;
        let Some(it) = self.iterate(&targets, &mut aa, &mut full, ws, probe) else {
            // nothing sane to answer: the stream starts clean next frame
            ws.full = full;
            let step = ws.f.iter().fold(0.0f64, |a, v| a.max(v.abs()));
            ws.forget_stream();
            return Err(DeformError::Diverged { step });
        };
        // a frame that did not settle at its fixed point leaves no secants
        // for the next: they would extrapolate along the modes that grew
        // (keeping a stalled frame's changed Megamind's solves a frame by
        // under 1 %, and let one stalled answer lie 96 tolerances from its
        // fixed point)
        let settled = it.settled == Settled::FixedPoint;
        ws.anderson = settled.then_some(aa);
        // Result: Φ(x), the state the plain iteration would return.
        let g = std::mem::take(&mut ws.g);
        self.scatter(&g, &targets, &mut full);
        ws.g = g;
        let max_feature_error = self
            .handles
            .iter()
            .zip(&targets)
            .enumerate()
            .filter(|(k, _)| !ws.is_missing(*k))
            .map(|(_, (h, t))| norm(sub(h.at(&full), *t)))
            .fold(0.0, f64::max);
        let positions = self.to_upload(&full);
        let state = Arc::new(full.clone());
        self.remember_motion(&start, settled, &full, &state, targets, ws);
        ws.full = full;
        Ok(Frame {
            positions,
            stats: FrameStats {
                iterations: it.iterations,
                max_move: it.max_move,
                fixed_point_distance: it.distance,
                max_feature_error,
                converged: it.converged,
                settled: it.settled,
                solve_ms: t0.elapsed().as_secs_f64() * 1e3,
            },
            warm: WarmStart { state },
        })
    }

    /// Makes `ws.missing` the correction for the frame's missing handles;
    /// whether the missing set is the workspace's previous one.
    fn update_missing(
        &self,
        present: Option<&[bool]>,
        ws: &mut Workspace,
    ) -> Result<bool, DeformError> {
        let missing_list: Vec<HandleId> = match present {
            Some(p) if p.len() != self.handles.len() => {
                return Err(DeformError::TargetCount {
                    field: "presence",
                    expected: self.handles.len(),
                    got: p.len(),
                });
            }
            Some(p) => (0..p.len()).filter(|&k| !p[k]).map(HandleId::new).collect(),
            None => Vec::new(),
        };
        if !missing_list.is_empty() && self.options.constraints == ConstraintKind::Hard {
            return Err(DeformError::MissingHard);
        }
        let same_missing = ws
            .missing
            .as_ref()
            .map_or(missing_list.is_empty(), |m| m.handles == missing_list);
        if !same_missing {
            ws.missing = if missing_list.is_empty() {
                None
            } else {
                Some(self.missing_correction(missing_list, &mut ws.scratch)?)
            };
        }
        Ok(same_missing)
    }

    /// One finite displacement per handle.
    fn check_displacements(&self, displacements: &[[f64; 3]]) -> Result<(), DeformError> {
        if displacements.len() != self.handles.len() {
            return Err(DeformError::TargetCount {
                field: "displacements",
                expected: self.handles.len(),
                got: displacements.len(),
            });
        }
        if let Some(index) = displacements
            .iter()
            .position(|d| d.iter().any(|x| !x.is_finite()))
        {
            return Err(DeformError::NonFinite {
                field: "displacements",
                index,
            });
        }
        Ok(())
    }

    /// Each handle's target, centred mesh units (missing handles at rest).
    fn handle_targets(&self, displacements: &[[f64; 3]], ws: &Workspace) -> Vec<[f64; 3]> {
        self.handles
            .iter()
            .zip(displacements)
            .enumerate()
            .map(|(k, (h, d))| {
                let rest = h.at(&self.v0);
                if ws.is_missing(k) {
                    rest
                } else {
                    add(rest, *d)
                }
            })
            .collect()
    }

    /// The frame's constant right-hand side (the f64-factor path; the
    /// residual path computes `b − M x` from the operator rows instead).
    fn frame_rhs(&self, targets: &[[f64; 3]], ws: &mut Workspace) {
        ws.frame_rhs.clear();
        ws.frame_rhs.extend_from_slice(&self.const_rhs);
        match self.options.constraints {
            ConstraintKind::Soft => {
                let wh2 = self.options.handle_weight * self.options.handle_weight;
                for (k, h) in self.handles.iter().enumerate() {
                    if ws.missing.as_ref().is_some_and(|m| m.is_missing(k)) {
                        continue;
                    }
                    for j in 0..3 {
                        if h.w[j] == 0.0 {
                            continue;
                        }
                        let Some(f) = self.free_of[h.v[j].get()] else {
                            continue;
                        };
                        let r = &mut ws.frame_rhs[f.get()];
                        for a in 0..3 {
                            r[a] += wh2 * h.w[j] * targets[k][a];
                        }
                    }
                }
            }
            ConstraintKind::Hard => {
                for (k, col) in self.coupling.iter().enumerate() {
                    for &(r, v) in col {
                        let o = &mut ws.frame_rhs[r.get()];
                        for a in 0..3 {
                            o[a] -= v * targets[k][a];
                        }
                    }
                }
            }
        }
    }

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
    fn iterate(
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
