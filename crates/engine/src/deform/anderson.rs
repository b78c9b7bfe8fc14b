//! Anderson acceleration (type II, Walker & Ni 2011) of a fixed-point map.
//!
//! Given the last `m` evaluations `g_i = Φ(x_i)` with residuals
//! `f_i = g_i − x_i`, the next point is `x = g_k − ΔG γ` with
//! `γ = argmin ‖f_k − ΔF γ‖₂` over the differences of consecutive pairs.
//! The small least-squares problem is solved by ridge-regularised normal
//! equations. The history is dropped whenever the residual grows, which
//! falls back to the plain step.

use nalgebra::{DMatrix, DVector};
use std::collections::VecDeque;

/// What the secant model says about the point just evaluated, `g = Φ(x)`:
/// with `f = ΔF γ + r`, the part of `g`'s error the stored secants explain
/// is `ΔG γ` (for a locally linear map, `Φ(x) − x* = J(J − I)⁻¹ f` and the
/// secants give `J(J − I)⁻¹ ΔF = ΔG`), and `r` is what they do not.
/// Both as largest per-vertex norms (the vectors are vertex-major triples).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Estimate {
    /// `max_i ‖(ΔG γ)_i‖`, mesh units.
    pub explained: f64,
    /// `max_i ‖(f − ΔF γ)_i‖`, mesh units.
    pub unexplained: f64,
}

/// History and scratch of one accelerated iteration.
#[derive(Debug, Default)]
pub(super) struct Anderson {
    memory: usize,
    df: VecDeque<Vec<f64>>,
    dg: VecDeque<Vec<f64>>,
    /// `gram[i][j] = df_i · df_j`, kept in step with `df` so a step costs
    /// `2m` dot products, not `m(m + 1)/2 + m`.
    gram: VecDeque<VecDeque<f64>>,
    last_f: Vec<f64>,
    last_g: Vec<f64>,
    last_norm: f64,
    have_last: bool,
    /// `df_i · f` for the `f` of the last pushed pair, computed with its
    /// Gram row.
    b: Vec<f64>,
    /// `‖dg_i‖ / ‖dg_i − df_i‖` per stored pair (`Δx = Δg − Δf`).
    gains: VecDeque<f64>,
    /// The largest gain of any pair made in this frame (also those since
    /// dropped) or kept from the last one.
    seen: f64,
}

impl Anderson {
    /// A new history of `memory` difference pairs (0 = plain iteration).
    pub(super) fn new(memory: usize) -> Anderson {
        Anderson {
            memory,
            ..Default::default()
        }
    }

    /// The memory this history was made with.
    pub(super) fn memory(&self) -> usize {
        self.memory
    }

    /// Starts a new frame: keeps the difference pairs (they are secant pairs
    /// of the same map family, because a frame's targets only add a constant
    /// to the map) but forgets the last residual.
    pub(super) fn new_frame(&mut self) {
        self.have_last = false;
        self.seen = self.gains.iter().copied().fold(0.0, f64::max);
    }

    /// The largest gain `‖Δg‖₂ / ‖Δx‖₂` of the secant pairs this frame has
    /// made (also those dropped since, by the memory or by a restart) and of
    /// those it kept from the last frame (dimensionless; 0 before the first
    /// pair). Each is a lower bound on the map's local Lipschitz constant
    /// where the iteration has been, so a stopping test must not assume a
    /// lower rate: on the Megamind clip, forgetting a dropped pair's 0.94
    /// (the memory) or 0.71 (a restart) let answers stop 1.6 and 3.1
    /// tolerances from their fixed point (docs/performance.md).
    pub(super) fn rate_seen(&self) -> f64 {
        self.seen
    }

    /// Clears the history (reuses allocations).
    pub(super) fn reset(&mut self) {
        self.df.clear();
        self.dg.clear();
        self.gram.clear();
        self.gains.clear();
        self.seen = 0.0;
        self.have_last = false;
    }

    /// Given `g = Φ(x)` and `f = g − x`, writes the next point into `next`
    /// and returns the secant model's estimate of `g`'s error (`None`
    /// without a usable history).
    pub(super) fn step(&mut self, g: &[f64], f: &[f64], next: &mut Vec<f64>) -> Option<Estimate> {
        next.clear();
        next.extend_from_slice(g);
        if self.memory == 0 {
            return None;
        }
        let norm = dot(f, f).sqrt();
        let pushed = self.have_last && norm <= self.last_norm;
        if self.have_last && norm > self.last_norm {
            // the residual grew: restart from the plain step
            self.df.clear();
            self.dg.clear();
            self.gram.clear();
            self.gains.clear();
        } else if self.have_last {
            self.push_pair(f, g);
        }
        self.last_f.clear();
        self.last_f.extend_from_slice(f);
        self.last_g.clear();
        self.last_g.extend_from_slice(g);
        self.last_norm = norm;
        self.have_last = true;
        let gamma = self.coefficients(f, pushed)?;
        Some(self.extrapolate(&gamma, f, next))
    }

    /// Appends the pair `(f − f_last, g − g_last)`, dropping the oldest when
    /// full, and the new row of the Gram matrix.
    fn push_pair(&mut self, f: &[f64], g: &[f64]) {
        let mut dfv = Vec::new();
        let mut dgv = Vec::new();
        if self.df.len() >= self.memory {
            dfv = self.df.pop_front().unwrap_or_default();
            dgv = self.dg.pop_front().unwrap_or_default();
            self.gram.pop_front();
            self.gains.pop_front();
            for row in &mut self.gram {
                row.pop_front();
            }
        }
        dfv.clear();
        dgv.clear();
        dfv.extend(f.iter().zip(&self.last_f).map(|(a, b)| a - b));
        dgv.extend(g.iter().zip(&self.last_g).map(|(a, b)| a - b));
        let mut row: VecDeque<f64> = VecDeque::with_capacity(self.memory);
        self.b.clear();
        for d in &self.df {
            let (a, b) = dot2(d, &dfv, f);
            row.push_back(a);
            self.b.push(b);
        }
        for (r, &v) in self.gram.iter_mut().zip(&row) {
            r.push_back(v);
        }
        let (a, b) = dot2(&dfv, &dfv, f);
        row.push_back(a);
        self.b.push(b);
        self.gram.push_back(row);
        // ‖dx‖² = ‖dg‖² − 2 dg·df + ‖df‖²
        let (gg, gf) = dot2(&dgv, &dgv, &dfv);
        let dx2 = gg - 2.0 * gf + a;
        let gain = if dx2 > 0.0 { (gg / dx2).sqrt() } else { 0.0 };
        self.seen = self.seen.max(gain);
        self.gains.push_back(gain);
        self.df.push_back(dfv);
        self.dg.push_back(dgv);
    }

    /// `γ = argmin ‖f − ΔF γ‖₂` by ridge-regularised normal equations;
    /// `pushed`: a pair was just pushed for this `f`, so `ΔFᵀf` is in `b`.
    fn coefficients(&self, f: &[f64], pushed: bool) -> Option<DVector<f64>> {
        let m = self.df.len();
        if m == 0 {
            return None;
        }
        let mut a = DMatrix::<f64>::from_fn(m, m, |i, j| self.gram[i][j]);
        let b = if pushed {
            DVector::from_column_slice(&self.b)
        } else {
            DVector::<f64>::from_iterator(m, self.df.iter().map(|d| dot(d, f)))
        };
        let trace: f64 = (0..m).map(|i| a[(i, i)]).sum();
        if !(trace > 0.0) || !trace.is_finite() {
            return None;
        }
        for i in 0..m {
            a[(i, i)] += 1e-10 * trace / m as f64;
        }
        let gamma = a.cholesky()?.solve(&b);
        gamma.iter().all(|x| x.is_finite()).then_some(gamma)
    }

    /// `next = g − ΔG γ` (`next` holds `g` on entry) and the estimate of
    /// `g`'s error, in one blocked pass: per block of vertices, every
    /// stored pair is read once while the block's output stays in cache.
    fn extrapolate(&self, gamma: &DVector<f64>, f: &[f64], next: &mut [f64]) -> Estimate {
        const BLOCK: usize = 3 * 128;
        let (mut explained, mut unexplained) = (0.0f64, 0.0f64);
        let mut r = [0.0f64; BLOCK];
        let mut step = [0.0f64; BLOCK];
        let n = next.len().min(f.len());
        let mut at = 0;
        while at < n {
            let len = BLOCK.min(n - at);
            let (r, step) = (&mut r[..len], &mut step[..len]);
            r.copy_from_slice(&f[at..at + len]);
            step.fill(0.0);
            for ((gi, df), dg) in gamma.iter().zip(&self.df).zip(&self.dg) {
                for ((x, s), (a, b)) in r
                    .iter_mut()
                    .zip(step.iter_mut())
                    .zip(df[at..at + len].iter().zip(&dg[at..at + len]))
                {
                    *x -= gi * a;
                    *s += gi * b;
                }
            }
            for (o, s) in next[at..at + len].iter_mut().zip(step.iter()) {
                *o -= s;
            }
            explained = explained.max(max_vertex_norm2(step));
            unexplained = unexplained.max(max_vertex_norm2(r));
            at += len;
        }
        Estimate {
            explained: explained.sqrt(),
            unexplained: unexplained.sqrt(),
        }
    }
}

/// The largest squared norm of the vertex triples of `v`.
fn max_vertex_norm2(v: &[f64]) -> f64 {
    v.chunks_exact(3)
        .map(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2])
        .fold(0.0, f64::max)
}

/// `(aᵀx, aᵀy)` in one pass over `a`, eight partial sums each.
fn dot2(a: &[f64], x: &[f64], y: &[f64]) -> (f64, f64) {
    let n = a.len().min(x.len()).min(y.len());
    let (a, x, y) = (&a[..n], &x[..n], &y[..n]);
    let (mut lx, mut ly) = ([0.0f64; 8], [0.0f64; 8]);
    let (ca, cx, cy) = (a.chunks_exact(8), x.chunks_exact(8), y.chunks_exact(8));
    let (ra, rx, ry) = (ca.remainder(), cx.remainder(), cy.remainder());
    for ((p, q), r) in ca.zip(cx).zip(cy) {
        for k in 0..8 {
            lx[k] += p[k] * q[k];
            ly[k] += p[k] * r[k];
        }
    }
    let tx: f64 = ra.iter().zip(rx).map(|(p, q)| p * q).sum();
    let ty: f64 = ra.iter().zip(ry).map(|(p, q)| p * q).sum();
    (lx.iter().sum::<f64>() + tx, ly.iter().sum::<f64>() + ty)
}

/// `aᵀb` over the common length, with eight independent partial sums so
/// the loop vectorises (a single running sum is bound by the latency of
/// one addition per element; these vectors have 3·n entries).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut lanes = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            lanes[k] += x[k] * y[k];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    lanes.iter().sum::<f64>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dot_matches_the_plain_sum() {
        for n in [0, 1, 7, 8, 9, 100, 1001] {
            let a: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
            let b: Vec<f64> = (0..n).map(|i| (i as f64 * 1.3).cos()).collect();
            let plain: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!(
                (dot(&a, &b) - plain).abs() <= 1e-12 * (1.0 + plain.abs()),
                "n = {n}"
            );
        }
    }

    #[test]
    fn the_estimate_is_the_distance_to_the_fixed_point_of_a_linear_map() {
        // x ← K x + c in 6 dimensions (two "vertices"), K upper triangular
        // with rates up to 0.9; with 6 secant pairs the history spans the
        // space, so ΔG γ is g's error and nothing is left unexplained.
        let k = |x: &[f64]| -> Vec<f64> {
            let d = [0.9, 0.8, 0.7, 0.5, 0.3, 0.1];
            (0..6)
                .map(|i| d[i] * x[i] + if i + 1 < 6 { 0.05 * x[i + 1] } else { 0.0 } + 1.0)
                .collect()
        };
        // the fixed point by plain iteration
        let mut star = vec![0.0; 6];
        for _ in 0..2000 {
            star = k(&star);
        }
        let mut aa = Anderson::new(6);
        let mut x = vec![0.0; 6];
        let mut next = Vec::new();
        let mut last = None;
        for _ in 0..8 {
            let g = k(&x);
            let f: Vec<f64> = g.iter().zip(&x).map(|(a, b)| a - b).collect();
            last = aa.step(&g, &f, &mut next).map(|e| {
                let err =
                    max_vertex_norm2(&g.iter().zip(&star).map(|(a, b)| a - b).collect::<Vec<_>>())
                        .sqrt();
                (e, err)
            });
            x.clone_from(&next);
        }
        let (e, err) = last.expect("an estimate once the history has pairs");
        assert!(e.unexplained <= 1e-6 * (1.0 + err), "{e:?}");
        assert!(
            (e.explained - err).abs() <= 1e-6 * (1.0 + err),
            "{e:?} vs {err}"
        );
    }

    #[test]
    fn the_rate_seen_outlives_the_pairs_of_its_frame() {
        // Φ(x) = K x + c, K = diag(0.95, 0.1, 0.1), evaluated at chosen
        // points: the first pair moves along the slow axis (gain 0.95), the
        // second along a fast one (gain 0.1), and with memory 1 the second
        // drops the first.
        let phi = |x: [f64; 3]| [0.95 * x[0] + 10.0, 0.1 * x[1] + 10.0, 0.1 * x[2] + 10.0];
        let mut aa = Anderson::new(1);
        let mut next = Vec::new();
        for x in [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]] {
            let g = phi(x);
            let f: Vec<f64> = g.iter().zip(&x).map(|(a, b)| a - b).collect();
            aa.step(&g, &f, &mut next);
        }
        assert_eq!(aa.gains.len(), 1);
        assert!((aa.gains[0] - 0.1).abs() < 1e-12, "{:?}", aa.gains);
        assert!((aa.rate_seen() - 0.95).abs() < 1e-12, "{}", aa.rate_seen());
        // a new frame keeps what its kept pairs show, not what was dropped
        aa.new_frame();
        assert!((aa.rate_seen() - 0.1).abs() < 1e-12, "{}", aa.rate_seen());
        aa.reset();
        assert_eq!(aa.rate_seen(), 0.0);
    }

    #[test]
    fn dot2_matches_two_dots() {
        let a: Vec<f64> = (0..1003).map(|i| (i as f64 * 0.37).sin()).collect();
        let x: Vec<f64> = (0..1003).map(|i| (i as f64 * 1.3).cos()).collect();
        let y: Vec<f64> = (0..1003).map(|i| (i as f64 * 0.11).cos()).collect();
        let (p, q) = dot2(&a, &x, &y);
        assert!((p - dot(&a, &x)).abs() < 1e-9 && (q - dot(&a, &y)).abs() < 1e-9);
    }

    #[test]
    fn accelerates_a_slow_linear_contraction() {
        // x ← K x + c with spectral radius 0.95: plain needs ~300 steps for 1e-8.
        let k = [[0.95, 0.01], [0.0, 0.5]];
        let c = [1.0, 2.0];
        let phi = |x: &[f64]| {
            vec![
                k[0][0] * x[0] + k[0][1] * x[1] + c[0],
                k[1][0] * x[0] + k[1][1] * x[1] + c[1],
            ]
        };
        let mut aa = Anderson::new(3);
        let mut x = vec![0.0, 0.0];
        let mut next = Vec::new();
        let mut steps = 0;
        loop {
            let g = phi(&x);
            let f: Vec<f64> = g.iter().zip(&x).map(|(a, b)| a - b).collect();
            steps += 1;
            if f.iter().map(|v| v.abs()).fold(0.0, f64::max) < 1e-10 {
                break;
            }
            let _ = aa.step(&g, &f, &mut next);
            x.clone_from(&next);
            assert!(steps < 30, "did not converge");
        }
    }
}
