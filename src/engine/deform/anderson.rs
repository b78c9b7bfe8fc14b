//! Anderson acceleration (type II, Walker & Ni 2011) of a fixed-point map.
//!
//! Given the last `m` evaluations `g_i = Φ(x_i)` with residuals
//! `f_i = g_i − x_i`, the next point is `x = g_k − ΔG γ` with
//! `γ = argmin ‖f_k − ΔF γ‖₂` over the differences of consecutive pairs.
//! The small least-squares problem is solved by ridge-regularised normal
//! equations. The history is dropped whenever the residual grows, which
//! falls back to the plain step.

use nalgebra::{DMatrix, DVector};

/// History and scratch of one accelerated iteration.
#[derive(Debug, Default)]
pub struct Anderson {
    memory: usize,
    df: Vec<Vec<f64>>,
    dg: Vec<Vec<f64>>,
    last_f: Vec<f64>,
    last_g: Vec<f64>,
    last_norm: f64,
    have_last: bool,
}

impl Anderson {
    /// A new history of `memory` difference pairs (0 = plain iteration).
    pub fn new(memory: usize) -> Anderson {
        Anderson {
            memory,
            ..Default::default()
        }
    }

    /// The memory this history was made with.
    pub fn memory(&self) -> usize {
        self.memory
    }

    /// Starts a new frame: keeps the difference pairs (they are secant pairs
    /// of the same map family, because a frame's targets only add a constant
    /// to the map) but forgets the last residual.
    pub fn new_frame(&mut self) {
        self.have_last = false;
    }

    /// Clears the history (reuses allocations).
    pub fn reset(&mut self) {
        self.df.clear();
        self.dg.clear();
        self.have_last = false;
    }

    /// Given `g = Φ(x)` and `f = g − x`, writes the next point into `next`.
    pub fn step(&mut self, g: &[f64], f: &[f64], next: &mut Vec<f64>) {
        next.clear();
        next.extend_from_slice(g);
        if self.memory == 0 {
            return;
        }
        let norm = dot(f, f).sqrt();
        if self.have_last && norm > self.last_norm {
            // the residual grew: restart from the plain step
            self.df.clear();
            self.dg.clear();
        } else if self.have_last {
            let mut dfv: Vec<f64> = if self.df.len() >= self.memory {
                self.df.remove(0)
            } else {
                Vec::new()
            };
            let mut dgv: Vec<f64> = if self.dg.len() >= self.memory {
                self.dg.remove(0)
            } else {
                Vec::new()
            };
            dfv.clear();
            dgv.clear();
            dfv.extend(f.iter().zip(&self.last_f).map(|(a, b)| a - b));
            dgv.extend(g.iter().zip(&self.last_g).map(|(a, b)| a - b));
            self.df.push(dfv);
            self.dg.push(dgv);
        }
        self.last_f.clear();
        self.last_f.extend_from_slice(f);
        self.last_g.clear();
        self.last_g.extend_from_slice(g);
        self.last_norm = norm;
        self.have_last = true;
        let m = self.df.len();
        if m == 0 {
            return;
        }
        let mut a = DMatrix::<f64>::zeros(m, m);
        let mut b = DVector::<f64>::zeros(m);
        for i in 0..m {
            for j in i..m {
                let s = dot(&self.df[i], &self.df[j]);
                a[(i, j)] = s;
                a[(j, i)] = s;
            }
            b[i] = dot(&self.df[i], f);
        }
        let trace: f64 = (0..m).map(|i| a[(i, i)]).sum();
        if !(trace > 0.0) || !trace.is_finite() {
            return;
        }
        for i in 0..m {
            a[(i, i)] += 1e-10 * trace / m as f64;
        }
        let Some(gamma) = a.cholesky().map(|c| c.solve(&b)) else {
            return;
        };
        if gamma.iter().any(|x| !x.is_finite()) {
            return;
        }
        for (i, dg) in self.dg.iter().enumerate() {
            let gi = gamma[i];
            for (n, d) in next.iter_mut().zip(dg) {
                *n -= gi * d;
            }
        }
    }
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
            aa.step(&g, &f, &mut next);
            x.clone_from(&next);
            assert!(steps < 30, "did not converge");
        }
    }
}
