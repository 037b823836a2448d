//! PopArt value normalisation (van Hasselt et al. 2016, "Learning values across many orders of
//! magnitude"; docs/spec.md §8.1 b), a stabiliser for the critic, off by default: the critic
//! learns normalised values `ñ = (Q − μ)/σ` where `μ` and `σ` are running statistics of its
//! targets ("ART", adaptively rescaling targets), and whenever they change its output layer is
//! rescaled so that the unnormalised outputs `σ·ñ + μ` stay exactly what they were ("POP",
//! preserving outputs precisely). Chosen over a plain running return scale because the scale of
//! the PI variants' targets moves by orders of magnitude while learning, and without POP every
//! move of the scale would silently change what the critic already learnt.
//!
//! The statistics are f64 in either learner precision; the operations on the learner's values
//! (targets, critic outputs, output-layer parameters) are in its precision `F`, with `μ` and `σ`
//! rounded to `F` (nothing is rounded for f64).

use serde::{Deserialize, Serialize};

use crate::nn::{Float, Mlp};

/// The smallest `σ`, so that a batch of equal targets never divides by zero.
pub const SIGMA_MIN: f64 = 1e-6;

/// The running statistics of the critic targets. Part of the learner, hence of every checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PopArt {
    /// Step size `β` of the running moments (`critic.popart_beta`).
    pub beta: f64,
    /// Running first moment `μ` of the targets.
    pub mean: f64,
    /// Running second moment `ν` of the targets.
    pub second_moment: f64,
    /// Whether a batch has been seen: the first batch sets the moments (as if `β = 1`), so the
    /// scale fits from the first update instead of creeping up from `σ = 1`.
    pub started: bool,
}

impl PopArt {
    /// Identity statistics (`μ = 0`, `σ = 1`): a fresh critic's outputs are taken as they are.
    pub fn new(beta: f64) -> PopArt {
        PopArt { beta, mean: 0.0, second_moment: 1.0, started: false }
    }

    /// `σ = sqrt(max(ν − μ², SIGMA_MIN²))` (`f64::sqrt` is correctly rounded by IEEE 754).
    pub fn sigma(&self) -> f64 {
        let var = self.second_moment - self.mean * self.mean;
        var.max(SIGMA_MIN * SIGMA_MIN).sqrt()
    }

    /// Unnormalised values from normalised critic outputs, in place: `σ·ñ + μ`, one fused
    /// multiply-add each.
    pub fn denormalise<F: Float>(&self, values: &mut [F]) {
        let (mean, sigma) = (F::from_f64(self.mean), F::from_f64(self.sigma()));
        for v in values {
            *v = sigma.mul_add(*v, mean);
        }
    }

    /// Fold one batch of unnormalised targets into the moments: `μ ← (1 − β)·μ + β·mean(y)`,
    /// `ν ← (1 − β)·ν + β·mean(y²)`, the batch sums taken in sample order. Returns the previous
    /// `(μ, σ)` for [`PopArt::preserve`]. The sums are f64 (each target widened exactly).
    pub fn update<F: Float>(&mut self, targets: &[F]) -> (f64, f64) {
        let old = (self.mean, self.sigma());
        let n = targets.len() as f64;
        let (mut sum, mut sum_sq) = (0.0f64, 0.0f64);
        for y in targets {
            let y = y.to_f64();
            sum += y;
            sum_sq = y.mul_add(y, sum_sq);
        }
        let (batch_mean, batch_sq) = (sum / n, sum_sq / n);
        if self.started {
            let keep = 1.0 - self.beta;
            self.mean = keep.mul_add(self.mean, self.beta * batch_mean);
            self.second_moment = keep.mul_add(self.second_moment, self.beta * batch_sq);
        } else {
            (self.mean, self.second_moment) = (batch_mean, batch_sq);
            self.started = true;
        }
        old
    }

    /// Rescale the output layer of `critic` (one output) from the statistics `old = (μ, σ)` to
    /// the current ones, so that `σ'·ñ'(x) + μ' = σ·ñ(x) + μ` for every input: weights
    /// `w ← w·(σ/σ')`, bias `b ← (σ·b + μ − μ')/σ'` (the ratio and the new bias computed in f64,
    /// then rounded to `F`).
    pub fn preserve<F: Float>(&self, critic: &mut Mlp<F>, old: (f64, f64)) {
        let (old_mean, old_sigma) = old;
        let sigma = self.sigma();
        let ratio = F::from_f64(old_sigma / sigma);
        let hidden = critic.sizes[critic.sizes.len() - 2];
        debug_assert_eq!(critic.n_out(), 1, "PopArt rescales a one-output critic");
        let p = critic.params.as_mut_slice();
        let start = p.len() - hidden - 1;
        let (w, b) = p[start..].split_at_mut(hidden);
        for w in w {
            *w *= ratio;
        }
        b[0] = F::from_f64(old_sigma.mul_add(b[0].to_f64(), old_mean - self.mean) / sigma);
    }

    /// Targets in the critic's normalised units, in place: `(y − μ)/σ`.
    pub fn normalise<F: Float>(&self, targets: &mut [F]) {
        let (mean, sigma) = (F::from_f64(self.mean), F::from_f64(self.sigma()));
        for y in targets {
            *y = (*y - mean) / sigma;
        }
    }
}
