//! The One-Euro filter (Casiez, Roussel and Vogel, CHI 2012) for point and
//! landmark streams: a first-order low-pass whose cutoff rises with speed,
//! so still points stop jittering and fast motion keeps little lag.
//!
//! Per coordinate: `α(fc) = 1 / (1 + 1/(2π·fc·dt))`; the derivative is
//! low-passed at `d_cutoff`, then `fc = min_cutoff + beta·|ẋ|`. Units:
//! cutoffs in Hz, `beta` in 1/pixel (pixels per second of speed add
//! `beta` Hz), `dt` in seconds.
//!
//! Recommended for live landmark streams (30 fps, pixels): `min_cutoff =
//! 1.0`, `beta = 0.01`, `d_cutoff = 1.0`; the bench ("Smoothing") reports
//! the jitter and lag these give. Off by default, so that a frame is a
//! pure function of its input.

use serde::{Deserialize, Serialize};

/// Filter settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OneEuro {
    /// Cutoff at rest, Hz (default 1.0).
    #[serde(default = "one")]
    pub min_cutoff: f64,
    /// Speed coefficient, Hz per (pixel/second) (default 0.01).
    #[serde(default = "beta")]
    pub beta: f64,
    /// Cutoff of the derivative, Hz (default 1.0).
    #[serde(default = "one")]
    pub d_cutoff: f64,
    /// Frame rate assumed when frames carry no time, Hz (default 30).
    #[serde(default = "rate")]
    pub rate: f64,
}

fn one() -> f64 {
    1.0
}
fn beta() -> f64 {
    0.01
}
fn rate() -> f64 {
    30.0
}

impl Default for OneEuro {
    fn default() -> Self {
        Self {
            min_cutoff: 1.0,
            beta: 0.01,
            d_cutoff: 1.0,
            rate: 30.0,
        }
    }
}

impl OneEuro {
    /// Checks ranges; the message names the field.
    ///
    /// # Errors
    /// A description of the first bad field.
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        if !ok(self.min_cutoff, 1e-3, 1e3) || self.min_cutoff <= 0.0 {
            return Err(format!(
                "min_cutoff = {} must be in [0.001, 1000] Hz",
                self.min_cutoff
            ));
        }
        if !ok(self.beta, 0.0, 100.0) {
            return Err(format!("beta = {} must be in [0, 100]", self.beta));
        }
        if !ok(self.d_cutoff, 1e-3, 1e3) {
            return Err(format!(
                "d_cutoff = {} must be in [0.001, 1000] Hz",
                self.d_cutoff
            ));
        }
        if !ok(self.rate, 1e-3, 1e4) {
            return Err(format!("rate = {} must be in [0.001, 10000] Hz", self.rate));
        }
        Ok(())
    }
}

fn alpha(cutoff: f64, dt: f64) -> f64 {
    let tau = 1.0 / (2.0 * std::f64::consts::PI * cutoff);
    1.0 / (1.0 + tau / dt)
}

/// The state of one filtered stream of fixed-length coordinate vectors.
#[derive(Debug, Clone, Default)]
pub struct OneEuroState {
    x: Vec<f64>,
    dx: Vec<f64>,
    /// Whether each coordinate has a value yet (a missing point restarts).
    seen: Vec<bool>,
    t: Option<f64>,
}

impl OneEuroState {
    /// Filters `values` (`None` = missing this frame: its state is kept) at
    /// time `t` seconds (`None`: one frame after the last at `rate`).
    pub fn filter(&mut self, settings: &OneEuro, values: &mut [Option<f64>], t: Option<f64>) {
        let n = values.len();
        if self.x.len() != n {
            *self = OneEuroState {
                x: vec![0.0; n],
                dx: vec![0.0; n],
                seen: vec![false; n],
                t: None,
            };
        }
        let now = match (t, self.t) {
            (Some(t), _) => t,
            (None, Some(last)) => last + 1.0 / settings.rate,
            (None, None) => 0.0,
        };
        let dt = match self.t {
            Some(last) if now > last => now - last,
            _ => 1.0 / settings.rate,
        };
        self.t = Some(now);
        let ad = alpha(settings.d_cutoff, dt);
        for (i, v) in values.iter_mut().enumerate() {
            let Some(x) = *v else { continue };
            if !self.seen[i] {
                self.seen[i] = true;
                self.x[i] = x;
                self.dx[i] = 0.0;
                continue;
            }
            let dx = (x - self.x[i]) / dt;
            self.dx[i] += ad * (dx - self.dx[i]);
            let fc = settings.min_cutoff + settings.beta * self.dx[i].abs();
            self.x[i] += alpha(fc, dt) * (x - self.x[i]);
            *v = Some(self.x[i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_passes_and_jitter_shrinks() {
        let s = OneEuro::default();
        let mut st = OneEuroState::default();
        let mut raw_var = 0.0;
        let mut out_var = 0.0;
        let mut rng = 12345u64;
        for k in 0..300 {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let noise = ((rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0;
            let mut v = [Some(100.0 + noise)];
            st.filter(&s, &mut v, None);
            if k > 50 {
                raw_var += noise * noise;
                out_var += (v[0].unwrap_or(0.0) - 100.0).powi(2);
            }
        }
        assert!(out_var < 0.2 * raw_var, "{out_var} vs {raw_var}");
    }

    #[test]
    fn missing_values_keep_state() {
        let s = OneEuro::default();
        let mut st = OneEuroState::default();
        let mut v = [Some(1.0), None];
        st.filter(&s, &mut v, Some(0.0));
        let mut w = [Some(1.0), Some(5.0)];
        st.filter(&s, &mut w, Some(0.1));
        assert_eq!(w, [Some(1.0), Some(5.0)]);
    }
}
