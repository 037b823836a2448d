//! Adam (Kingma & Ba 2015) with bias correction from an explicit step counter, in PyTorch's
//! arithmetic order, plus global gradient-norm clipping; in the learner's precision `F` (the
//! hyper-parameters and the bias corrections are f64 scalars, rounded to `F` once per step, as
//! PyTorch computes them in Python floats).

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use crate::nn::Float;

/// Moments and step counter of one parameter vector.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "F: Float")]
pub struct Adam<F: Float = f64> {
    /// Decay rate of the first moment `m` per step, in (0, 1) (0.9 from [`Adam::new`]).
    pub beta1: f64,
    /// Decay rate of the second moment `v` per step, in (0, 1) (0.999 from [`Adam::new`]).
    pub beta2: f64,
    /// Added to the bias-corrected `√v` in the step's denominator, so a parameter with `v = 0`
    /// moves by at most `lr·m/ε` (1e-8 from [`Adam::new`]).
    pub eps: f64,
    /// Updates taken so far (the `t` of bias correction).
    pub step: u64,
    /// First moment per parameter: the decaying mean of the gradient, without bias correction.
    pub m: Vec<F>,
    /// Second moment per parameter: the decaying mean of the squared gradient, without bias
    /// correction (≥ 0).
    pub v: Vec<F>,
}

impl<F: Float> Adam<F> {
    /// The well-known defaults: β1 = 0.9, β2 = 0.999, ε = 1e-8.
    pub fn new(n_params: usize) -> Adam<F> {
        Adam { beta1: 0.9, beta2: 0.999, eps: 1e-8, step: 0, m: vec![F::ZERO; n_params], v: vec![F::ZERO; n_params] }
    }

    /// One update of `params` with gradient `grad` at learning rate `lr`:
    /// `p ← p − (lr / (1 − β1ᵗ))·m / (√v / √(1 − β2ᵗ) + ε)`.
    ///
    /// The moments keep PyTorch's separately rounded products (`β1·m + (1 − β1)·g`): fused, they
    /// drift from the numpy transcription of PyTorch (3e-15 relative on a cancelling element
    /// after 20 steps, `tests/adam.rs`) and save nothing measurable, since the loop is bound by
    /// the divider (the division and the square root).
    ///
    /// `f64::sqrt` is IEEE 754's exactly rounded square root, the same bits on every CPU (and
    /// the same as `libm::sqrt`, which the reference test checks); unlike a `libm` call it
    /// vectorises, as do the divisions, so the loop runs at the vector units' rate. The division
    /// by `√(1 − β2ᵗ)`, the same for every element, is [`div_by_constant`]: the division's bits
    /// from its correctly rounded reciprocal and two fused multiply-adds, off the divider.
    ///
    /// In f32 the scalars `lr/(1 − β1ᵗ)`, `√(1 − β2ᵗ)`, `β1`, `1 − β1`, `β2`, `1 − β2` and `ε`
    /// are computed in f64 as above and rounded to f32; the element-wise loop is the same
    /// sequence of operations in f32 (for f64 nothing is rounded: the same bits as before).
    ///
    /// A moment that ends a step subnormal is set to +0, in both precisions. The first moment of
    /// a parameter whose gradient has become exactly zero (a dead ReLU unit) decays by `β1` a step
    /// into the subnormal range (after a few hundred steps in f32, about 6,600 in f64) and then
    /// stays at the smallest subnormals (`0.9 × 2⁻¹⁰⁷⁴` rounds back to `2⁻¹⁰⁷⁴`); every operation
    /// on a subnormal costs a microcode assist, which made Adam up to 20 times slower on such
    /// elements and a default f64 training run 1.42× slower (docs/performance.md). Such a moment
    /// changes its parameter by less than `lr·2⁻¹²⁶/ε` (f32) or `lr·2⁻¹⁰²²/ε` (f64), which rounds
    /// away against any normal parameter: the flush left every f64 digest in `snapshots/` as it
    /// was. XLA's CPU backend (the JAX peer) flushes every subnormal; here only these two stores do.
    pub fn step(&mut self, params: &mut DVector<F>, grad: &[F], lr: f64) {
        self.step_scaled(params, grad, F::ONE, lr);
    }

    /// [`Adam::step`] with the gradient `scale·grad` (each element rounded once, as
    /// [`clip_grad_norm`] scales it in place; `scale = 1` changes no bit), and whether every
    /// updated parameter is finite: the clipping's scaling pass and the learner's finiteness
    /// pass folded into the divider-bound loop, where they cost nothing
    /// ([`clip_scale`] gives the scale).
    pub fn step_scaled(&mut self, params: &mut DVector<F>, grad: &[F], scale: F, lr: f64) -> bool {
        self.step_impl(params, grad, scale, lr, None)
    }

    /// [`Adam::step_scaled`], and then Polyak averaging of `target` towards the updated
    /// parameters, `target ← (1 − τ)·target + τ·params` element by element exactly as
    /// [`crate::nn::Mlp::polyak_from`] computes it (τ rounded to `F`, `1 − τ` in `F`), in the same
    /// loop instead of another pass over both vectors. (If an updated parameter is not finite the
    /// target has taken it in too; the learner then stops with an error either way.)
    pub fn step_scaled_polyak(
        &mut self,
        params: &mut DVector<F>,
        grad: &[F],
        scale: F,
        lr: f64,
        target: &mut [F],
        tau: f64,
    ) -> bool {
        assert_eq!(target.len(), params.len(), "Polyak target of the parameters' length");
        self.step_impl(params, grad, scale, lr, Some((target, tau)))
    }

    fn step_impl(
        &mut self,
        params: &mut DVector<F>,
        grad: &[F],
        scale: F,
        lr: f64,
        polyak: Option<(&mut [F], f64)>,
    ) -> bool {
        self.step += 1;
        let t = self.step as f64;
        let bias1 = 1.0 - libm::pow(self.beta1, t);
        let bias2 = 1.0 - libm::pow(self.beta2, t);
        let step_size = F::from_f64(lr / bias1);
        let bias2_sqrt = F::from_f64(bias2.sqrt());
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let (c1, c2) = (F::from_f64(1.0 - b1), F::from_f64(1.0 - b2));
        let k = Constants {
            b1: F::from_f64(b1),
            b2: F::from_f64(b2),
            c1,
            c2,
            eps: F::from_f64(eps),
            step_size,
            scale,
            bias2_sqrt,
            inv: F::ONE / bias2_sqrt,
        };
        let n = params.len();
        assert!(grad.len() == n && self.m.len() == n && self.v.len() == n, "Adam: lengths differ");
        // Plain slices: nalgebra's element iterator is strided and does not vectorise.
        let (p, m, v) = (params.as_mut_slice(), &mut self.m[..], &mut self.v[..]);
        // Once `β2ᵗ` is below half an ulp of 1 (t ≳ 37,000 in f64, ≳ 16,600 in f32) the bias
        // correction is exactly 1, and `x / 1 = x` exactly: the same bits without computing it.
        match (bias2_sqrt == F::ONE, polyak) {
            (true, None) => adam_loop::<F, true, false>(p, grad, m, v, &k, &mut [], F::ZERO),
            (false, None) => adam_loop::<F, false, false>(p, grad, m, v, &k, &mut [], F::ZERO),
            (true, Some((target, tau))) => adam_loop::<F, true, true>(p, grad, m, v, &k, target, F::from_f64(tau)),
            (false, Some((target, tau))) => adam_loop::<F, false, true>(p, grad, m, v, &k, target, F::from_f64(tau)),
        }
    }
}

/// One step's scalars in `F`.
struct Constants<F> {
    b1: F,
    b2: F,
    c1: F,
    c2: F,
    eps: F,
    step_size: F,
    scale: F,
    bias2_sqrt: F,
    inv: F,
}

/// The element-wise loop of [`Adam::step_scaled`]: `ONE` when the second moment's bias
/// correction is exactly 1, `POLYAK` to average `target` towards the updated parameters.
/// Returns whether every updated parameter is finite (folded without an early exit, so that the
/// loop vectorises).
#[inline(always)]
fn adam_loop<F: Float, const ONE: bool, const POLYAK: bool>(
    params: &mut [F],
    grad: &[F],
    m: &mut [F],
    v: &mut [F],
    k: &Constants<F>,
    target: &mut [F],
    tau: F,
) -> bool {
    let keep = F::ONE - tau;
    let mut bad = false;
    let mut step = |p: &mut F, g: F, m: &mut F, v: &mut F| {
        let g = g * k.scale;
        *m = k.b1 * *m + k.c1 * g;
        *v = k.b2 * *v + k.c2 * (g * g);
        *m = flush_subnormal(*m);
        *v = flush_subnormal(*v);
        let root = if ONE { v.sqrt() } else { div_by_constant(v.sqrt(), k.bias2_sqrt, k.inv) };
        let denom = root + k.eps;
        *p -= k.step_size * (*m / denom);
        bad |= !p.is_finite();
    };
    if POLYAK {
        let elements = params.iter_mut().zip(grad).zip(m.iter_mut()).zip(v.iter_mut()).zip(target.iter_mut());
        for ((((p, &g), m), v), t) in elements {
            step(p, g, m, v);
            *t = keep * *t + tau * *p;
        }
    } else {
        for (((p, &g), m), v) in params.iter_mut().zip(grad).zip(m.iter_mut()).zip(v.iter_mut()) {
            step(p, g, m, v);
        }
    }
    !bad
}

/// `a / c`, correctly rounded (the same bits as the division), from `inv` = `1 / c` correctly
/// rounded, with two fused multiply-adds instead of the divider: `q0 = a·inv`, whose residual
/// `a − q0·c` one fused multiply-add computes exactly, and `q = q0 + residual·inv`, rounded once.
/// By Markstein's theorem on division (P. Markstein, *IA-64 and Elementary Functions*, 2000),
/// if `inv` is the correctly rounded reciprocal and `q0` is within one ulp of `a / c`, this `q`
/// is the correctly rounded quotient, in any binary format with round to
/// nearest, barring overflow and underflow. Here `a = √v ≥ 0` with `v` zero or normal, and
/// `c = √(1 − β2ᵗ)` in `[√(1 − β2), 1)`, so neither happens (a non-finite `a` is returned as the
/// division would return it); `tests/adam.rs` compares it with the
/// division bit for bit on random and binade-edge operands in both precisions (and 2·10⁹
/// random f64 cases and every f32 significand of [1, 2) against 300 corrections were checked
/// once, docs/performance.md). Adam's loop is bound by the divider (two divisions and a square
/// root per element before this), so this took about a third of its time away.
#[inline(always)]
pub fn div_by_constant<F: Float>(a: F, c: F, inv: F) -> F {
    let q0 = a * inv;
    let residual = (-q0).mul_add(c, a);
    let q = residual.mul_add(inv, q0);
    // An overflowed moment (`a` = +∞, or NaN) divided by a positive finite `c` is `a` itself; the
    // residual would be NaN. A select, not a branch: the loop stays vectorised.
    if a.is_finite() {
        q
    } else {
        a
    }
}

/// `x`, or +0 if `x` is subnormal (or ±0).
#[inline(always)]
fn flush_subnormal<F: Float>(x: F) -> F {
    if x.abs() < F::MIN_POSITIVE {
        F::ZERO
    } else {
        x
    }
}

/// Lanes of the gradient norm's sum of squares: element `i` goes to partial sum `i mod NORM_LANES`
/// (ascending `i`, one fused multiply-add each), and the partial sums are then added in ascending
/// lane order. A documented order like every other sum (docs/spec.md §9), with enough independent sums
/// to keep the vector units busy instead of one chain of dependent additions.
pub const NORM_LANES: usize = 32;

/// `Σ g²` in the order [`NORM_LANES`] documents.
pub fn sum_of_squares<F: Float>(grad: &[F]) -> F {
    let mut lanes = [F::ZERO; NORM_LANES];
    let mut chunks = grad.chunks_exact(NORM_LANES);
    for c in &mut chunks {
        for (l, &g) in lanes.iter_mut().zip(c) {
            *l = g.mul_add(g, *l);
        }
    }
    for (l, &g) in lanes.iter_mut().zip(chunks.remainder()) {
        *l = g.mul_add(g, *l);
    }
    lanes.iter().fold(F::ZERO, |s, &l| s + l)
}

/// Scale `grad` so that its Euclidean norm is at most `max_norm` (0 = off); returns the norm
/// before clipping, `√(sum_of_squares(grad))`. In `F` throughout (`max_norm` and the 1e-12 guard
/// rounded to `F`).
pub fn clip_grad_norm<F: Float>(grad: &mut [F], max_norm: f64) -> F {
    let (norm, scale) = clip_scale(grad, max_norm);
    if let Some(scale) = scale {
        for g in grad.iter_mut() {
            *g *= scale;
        }
    }
    norm
}

/// The norm [`clip_grad_norm`] returns and the factor it would scale `grad` by (`None`: it
/// leaves `grad` alone), without scaling: [`Adam::step_scaled`] applies it.
pub fn clip_scale<F: Float>(grad: &[F], max_norm: f64) -> (F, Option<F>) {
    let norm = sum_of_squares(grad).sqrt();
    let max = F::from_f64(max_norm);
    let scale = (max_norm > 0.0 && norm > max).then(|| max / (norm + F::from_f64(1e-12)));
    (norm, scale)
}
