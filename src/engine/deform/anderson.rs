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
        let norm = f.iter().map(|x| x * x).sum::<f64>().sqrt();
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
                let s: f64 = self.df[i].iter().zip(&self.df[j]).map(|(x, y)| x * y).sum();
                a[(i, j)] = s;
                a[(j, i)] = s;
            }
            b[i] = self.df[i].iter().zip(f).map(|(x, y)| x * y).sum();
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

#[cfg(test)]
mod tests {
    use super::*;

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
