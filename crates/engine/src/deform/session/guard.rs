//! When a frame's iteration stops: divergence, stagnation and stall
//! guards over the sequence of steps, and their constants.

/// Growth of a step over the frame's smallest so far that marks the
/// iteration as diverging, once the steps have also grown
/// [`GROWING_STEPS`] times in a row (Anderson restarts on any growth, so a
/// healthy frame's growth is a transient; the webcam stream's divergence
/// grew about 2.4× a step, every step).
pub(super) const DIVERGING_GROWTH: f64 = 10.0;

/// See [`DIVERGING_GROWTH`]: a single 10× transient is no divergence, and
/// restarting on one trades Anderson and the slow region's block for the
/// plain map's slower contraction.
pub(super) const GROWING_STEPS: usize = 3;

/// How far from the centre any coordinate of an iterate may be, in
/// bounding-box diagonals (centred solve positions): past it the iterate is
/// diverging, whatever its step.
pub(super) const BOUND_DIAGONALS: f64 = 10.0;

/// Steps after which a frame whose smallest step has not halved for
/// [`STAGNANT_STEPS`] steps counts as stalled.
pub(super) const STAGNANT_AFTER: usize = 12;

/// See [`STAGNANT_AFTER`].
pub(super) const STAGNANT_STEPS: usize = 6;

/// Solves a frame takes at least before a non-contracting map (secant gain
/// at least 1) may stop on the stall tolerance.
pub(super) const STALL_AFTER: usize = 6;

/// The frame's guard against an iteration that grows instead of
/// contracting: the best sane iterate `Φ(x)` so far (smallest step,
/// finite, inside the bound), and whether the frame already restarted from
/// it with the plain map.
pub(super) struct Guard {
    pub(super) limit: f64,
    /// Whether `Workspace::best` holds this frame's best iterate.
    pub(super) has_best: bool,
    pub(super) best_move: f64,
    pub(super) best_at: usize,
    pub(super) restarted: bool,
    /// The last sane step and how many steps in a row grew.
    pub(super) last_move: f64,
    pub(super) growth_run: usize,
}

impl Guard {
    pub(super) fn new(diagonal: f64) -> Guard {
        Guard {
            limit: BOUND_DIAGONALS * diagonal,
            has_best: false,
            best_move: f64::INFINITY,
            best_at: 0,
            restarted: false,
            last_move: f64::INFINITY,
            growth_run: 0,
        }
    }

    /// Records a sane iterate `g` with step `max_move` at solve `at`,
    /// keeping it in `best` when its step is the frame's smallest.
    pub(super) fn observe(&mut self, g: &[f64], best: &mut Vec<f64>, max_move: f64, at: usize) {
        self.growth_run = if max_move > self.last_move {
            self.growth_run + 1
        } else {
            0
        };
        self.last_move = max_move;
        if max_move < self.best_move {
            if max_move < 0.5 * self.best_move {
                self.best_at = at;
            }
            self.best_move = max_move;
            self.has_best = true;
            best.clear();
            best.extend_from_slice(g);
        }
    }

    /// Whether a step of `max_move` is growth, not a transient: far over
    /// the smallest, after steps that kept growing.
    pub(super) fn growing(&self, max_move: f64) -> bool {
        max_move > DIVERGING_GROWTH * self.best_move
            && max_move > self.last_move
            && self.growth_run + 1 >= GROWING_STEPS
    }

    /// Whether the smallest step has stopped shrinking.
    pub(super) fn stagnant(&self, iterations: usize) -> bool {
        iterations >= STAGNANT_AFTER && iterations - self.best_at >= STAGNANT_STEPS
    }
}
