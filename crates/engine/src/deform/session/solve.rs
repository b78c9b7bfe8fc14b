//! Solving a frame: the fixed-point iteration of the dual Laplacian's
//! rotated targets (spec §3), Anderson-accelerated, warm-started along the
//! stream's recent motion, stopped by a bound on the distance to the fixed
//! point.

use super::missing::MissingCorrection;
use super::rows::{ResidualTerms, add_gt_b};
use super::workspace::Workspace;
use super::{DeformationSession, Shape};
use crate::deform::anderson::Anderson;
use crate::deform::{ConstraintKind, DeformError, Frame, FrameStats, Settled, WarmStart};
use crate::geom::{add, norm, normalize_or, scale, sub};
use crate::index::{FreeUnknown, HandleId};
use crate::laplacian::cotan::apply;
use std::sync::Arc;
use std::time::Instant;

impl DeformationSession {
    /// Evaluates the iteration map at the full solve state `ws.full` (free
    /// unknowns `x`, flattened row-major): writes the new free unknowns into
    /// `ws.g`. With an f32 factor `M̃` this is `x + M̃⁻¹(b − M x)`, whose
    /// fixed points are exactly those of `M⁻¹ b`.
    pub(super) fn phi(&self, x: &[f64], handle_targets: &[[f64; 3]], ws: &mut Workspace) {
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
    pub(super) fn scatter(&self, x: &[f64], targets: &[[f64; 3]], full: &mut Vec<[f64; 3]>) {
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
}
