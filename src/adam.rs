//! Adam (Kingma & Ba 2015) with bias correction from an explicit step counter, in PyTorch's
//! arithmetic order, plus global gradient-norm clipping.

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// Moments and step counter of one parameter vector.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Updates taken so far (the `t` of bias correction).
    pub step: u64,
    pub m: Vec<f64>,
    pub v: Vec<f64>,
}

impl Adam {
    /// The well-known defaults: β1 = 0.9, β2 = 0.999, ε = 1e-8.
    pub fn new(n_params: usize) -> Adam {
        Adam { beta1: 0.9, beta2: 0.999, eps: 1e-8, step: 0, m: vec![0.0; n_params], v: vec![0.0; n_params] }
    }

    /// One update of `params` with gradient `grad` at learning rate `lr`:
    /// `p ← p − (lr / (1 − β1ᵗ))·m / (√v / √(1 − β2ᵗ) + ε)`.
    pub fn step(&mut self, params: &mut DVector<f64>, grad: &[f64], lr: f64) {
        self.step += 1;
        let t = self.step as f64;
        let bias1 = 1.0 - libm::pow(self.beta1, t);
        let bias2 = 1.0 - libm::pow(self.beta2, t);
        let step_size = lr / bias1;
        let bias2_sqrt = libm::sqrt(bias2);
        let (b1, b2) = (self.beta1, self.beta2);
        for (((p, &g), m), v) in params.iter_mut().zip(grad).zip(&mut self.m).zip(&mut self.v) {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * (g * g);
            let denom = libm::sqrt(*v) / bias2_sqrt + self.eps;
            *p -= step_size * (*m / denom);
        }
    }
}

/// Scale `grad` so that its Euclidean norm is at most `max_norm` (0 = off); returns the norm
/// before clipping.
pub fn clip_grad_norm(grad: &mut [f64], max_norm: f64) -> f64 {
    let norm = libm::sqrt(grad.iter().map(|g| g * g).sum::<f64>());
    if max_norm > 0.0 && norm > max_norm {
        let scale = max_norm / (norm + 1e-12);
        for g in grad.iter_mut() {
            *g *= scale;
        }
    }
    norm
}
