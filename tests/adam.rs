//! Adam against a reference implementation of PyTorch's formula, and gradient-norm clipping in
//! its documented summation order.

use nalgebra::DVector;
use pireward::adam::{clip_grad_norm, clip_scale, div_by_constant, sum_of_squares, Adam, NORM_LANES};
use pireward::nn::{Float, Mlp, OutputActivation};
use pireward::rng::Stream;

// The reference values below were produced by this numpy script (numpy 2.4.6, float64) with
// `python3 adam_ref.py`; its output is pasted underneath.
//
// # PyTorch's Adam (torch.optim.Adam, single-tensor path, amsgrad=False, weight_decay=0,
// # maximize=False) written out in numpy float64, one operation per PyTorch call:
// #   exp_avg.mul_(beta1).add_(grad, alpha=1 - beta1)
// #   exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
// #   step_size = lr / (1 - beta1 ** t); bias_correction2_sqrt = sqrt(1 - beta2 ** t)
// #   denom = (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(eps)
// #   param.addcdiv_(exp_avg, denom, value=-step_size)
// import numpy as np
//
// def adam(p, grads, lr, beta1=0.9, beta2=0.999, eps=1e-8):
//     p = np.array(p, dtype=np.float64)
//     m = np.zeros_like(p)
//     v = np.zeros_like(p)
//     for t, g in enumerate(grads, start=1):
//         g = np.array(g, dtype=np.float64)
//         m = m * beta1 + (1 - beta1) * g
//         v = v * beta2 + (1 - beta2) * (g * g)
//         step_size = lr / (1 - beta1 ** t)
//         bc2_sqrt = np.sqrt(1 - beta2 ** t)
//         denom = np.sqrt(v) / bc2_sqrt + eps
//         p = p + (-step_size) * (m / denom)
//     return p, m, v
//
// # Gradients exactly representable in binary: g_t[i] = ((7 i + 3 t) mod 11 - 5) / 4.
// def grads(n, steps):
//     return [[((7 * i + 3 * t) % 11 - 5) / 4 for i in range(n)] for t in range(1, steps + 1)]
//
// p0 = [0.5, -1.25, 2.0, 0.0, 3.75, -0.125]
// for (lr, b1, b2, eps, steps) in [(1e-3, 0.9, 0.999, 1e-8, 5), (0.1, 0.8, 0.99, 1e-6, 20)]:
//     p, m, v = adam(p0, grads(len(p0), steps), lr, b1, b2, eps)
//     print(f"lr={lr} beta1={b1} beta2={b2} eps={eps} steps={steps}")
//     print("p =", [repr(float(x)) for x in p])
//     print("m =", [repr(float(x)) for x in m])
//     print("v =", [repr(float(x)) for x in v])
//
// Output:
// lr=0.001 beta1=0.9 beta2=0.999 eps=1e-08 steps=5
// p = ['0.5010812740519811', '-1.251633579185995', '1.9980060837392644', '0.0024628585908035056', '3.74873461515663', '-0.12487537342027775']
// m = ['-0.04858', '-0.03016249999999998', '0.03580249999999999', '-0.15095749999999997', '0.14245999999999998', '-0.066575']
// v = ['0.002370815186437752', '0.004241511055689066', '0.002369691873750064', '0.002932566435250565', '0.003867634057501003', '0.002432440749437502']
// lr=0.1 beta1=0.8 beta2=0.99 eps=1e-06 steps=20
// p = ['0.5269424157662624', '-1.3546967875614806', '1.6984895109073284', '0.3188110309951609', '3.5851304075537627', '-0.08182381665773955']
// m = ['0.03828150924133531', '-0.10266766604453803', '0.18177812889767506', '-0.13501643659714754', '-0.1051539576341633', '-0.006283767020807782']
// v = ['0.10602147743824683', '0.1221751598752521', '0.10854149531987127', '0.10879861237654286', '0.12256988853067431', '0.105609899728793']

/// The gradient of step `t` (1-based): `((7 i + 3 t) mod 11 − 5) / 4`, exact in binary.
fn grad(n: usize, t: usize) -> Vec<f64> {
    (0..n).map(|i| ((7 * i + 3 * t) % 11) as f64 / 4.0 - 1.25).collect()
}

const P0: [f64; 6] = [0.5, -1.25, 2.0, 0.0, 3.75, -0.125];

fn run(lr: f64, beta1: f64, beta2: f64, eps: f64, steps: usize) -> (Vec<f64>, Adam) {
    let mut opt = Adam::<f64>::new(P0.len());
    opt.beta1 = beta1;
    opt.beta2 = beta2;
    opt.eps = eps;
    let mut p = DVector::from_column_slice(&P0);
    for t in 1..=steps {
        opt.step(&mut p, &grad(P0.len(), t), lr);
    }
    assert_eq!(opt.step, steps as u64);
    (p.as_slice().to_vec(), opt)
}

fn assert_rel(what: &str, got: &[f64], want: &[f64], tol: f64) {
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let rel = (g - w).abs() / w.abs().max(1e-300);
        assert!(rel <= tol, "{what}[{i}]: {g:e} vs reference {w:e} (relative {rel:.1e})");
    }
}

#[test]
fn gradient_formula_matches_the_script() {
    // `(7 i + 3 t) mod 11 / 4 − 1.25` is the script's `((7 i + 3 t) mod 11 − 5) / 4`, exactly.
    assert_eq!(grad(6, 1), vec![-0.5, 1.25, 0.25, -0.75, 1.0, 0.0]);
}

#[test]
fn adam_defaults_match_pytorch_reference() {
    let (p, opt) = run(1e-3, 0.9, 0.999, 1e-8, 5);
    let fresh = Adam::<f64>::new(1);
    assert_eq!((fresh.beta1, fresh.beta2, fresh.eps), (0.9, 0.999, 1e-8), "PyTorch's defaults");
    assert_rel(
        "p",
        &p,
        &[
            0.5010812740519811,
            -1.251633579185995,
            1.9980060837392644,
            0.0024628585908035056,
            3.74873461515663,
            -0.12487537342027775,
        ],
        1e-15,
    );
    assert_rel(
        "m",
        &opt.m,
        &[-0.04858, -0.03016249999999998, 0.03580249999999999, -0.15095749999999997, 0.14245999999999998, -0.066575],
        1e-15,
    );
    assert_rel(
        "v",
        &opt.v,
        &[
            0.002370815186437752,
            0.004241511055689066,
            0.002369691873750064,
            0.002932566435250565,
            0.003867634057501003,
            0.002432440749437502,
        ],
        1e-15,
    );
}

#[test]
fn adam_other_hyperparameters_match_pytorch_reference() {
    let (p, opt) = run(0.1, 0.8, 0.99, 1e-6, 20);
    assert_rel(
        "p",
        &p,
        &[
            0.5269424157662624,
            -1.3546967875614806,
            1.6984895109073284,
            0.3188110309951609,
            3.5851304075537627,
            -0.08182381665773955,
        ],
        1e-15,
    );
    assert_rel(
        "m",
        &opt.m,
        &[
            0.03828150924133531,
            -0.10266766604453803,
            0.18177812889767506,
            -0.13501643659714754,
            -0.1051539576341633,
            -0.006283767020807782,
        ],
        1e-15,
    );
    assert_rel(
        "v",
        &opt.v,
        &[
            0.10602147743824683,
            0.1221751598752521,
            0.10854149531987127,
            0.10879861237654286,
            0.12256988853067431,
            0.105609899728793,
        ],
        1e-15,
    );
}

fn norm(g: &[f64]) -> f64 {
    g.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// The norm's documented order written out naively: partial sum `i mod NORM_LANES` takes
/// `fma(g_i, g_i, ·)` in ascending `i`, then the partial sums are added in ascending lane order.
fn naive_sum_of_squares(g: &[f64]) -> f64 {
    let mut lanes = vec![0.0f64; NORM_LANES];
    for (i, &x) in g.iter().enumerate() {
        lanes[i % NORM_LANES] = x.mul_add(x, lanes[i % NORM_LANES]);
    }
    let mut s = 0.0;
    for l in lanes {
        s += l;
    }
    s
}

#[test]
fn sum_of_squares_follows_the_documented_order() {
    for n in [0, 1, 5, 31, 32, 33, 64, 100, 4481] {
        let g: Vec<f64> = (0..n).map(|i| (i as f64 * 0.731).sin() * libm::exp2((i % 13) as f64 - 6.0)).collect();
        assert_eq!(sum_of_squares(&g).to_bits(), naive_sum_of_squares(&g).to_bits(), "length {n}");
    }
}

#[test]
fn clipping_caps_the_norm_and_keeps_the_direction() {
    let g0: Vec<f64> = (0..50).map(|i| (i as f64 * 0.37).sin() * 3.0).collect();
    let n0 = norm(&g0);
    assert!(n0 > 10.0);
    for max in [0.5, 1.0, 7.5] {
        let mut g = g0.clone();
        let before = clip_grad_norm(&mut g, max);
        assert_eq!(before.to_bits(), libm::sqrt(naive_sum_of_squares(&g0)).to_bits());
        let after = norm(&g);
        assert!(after <= max, "max {max}: norm {after} after clipping");
        assert!(after > max * (1.0 - 1e-9), "max {max}: clipped to {after}, far below the cap");
        for (a, b) in g.iter().zip(&g0) {
            assert!((a - b * max / n0).abs() <= 1e-12 * b.abs().max(1.0), "direction changed: {a} vs {b}");
        }
    }
}

#[test]
fn clipping_leaves_small_gradients_alone_and_zero_means_off() {
    let g0: Vec<f64> = (0..20).map(|i| i as f64 * 0.01 - 0.1).collect();
    for max in [0.0, norm(&g0) * 1.01, 1e6] {
        let mut g = g0.clone();
        let before = clip_grad_norm(&mut g, max);
        assert!((before - norm(&g0)).abs() < 1e-15);
        assert_eq!(g, g0, "max {max} must not touch a gradient of norm {before}");
    }
    let mut big = vec![1e3; 4];
    clip_grad_norm(&mut big, 0.0);
    assert_eq!(big, vec![1e3; 4], "0 = clipping off");
}

/// One Adam step transcribed naively in precision `F`, as `Adam::step` documents it: the scalars
/// in f64, rounded to `F`, the element-wise loop in `F` with the division by `√(1 − β2ᵗ)` always
/// taken, subnormal moments flushed to +0.
fn naive_step<F: Float>(p: &mut [F], m: &mut [F], v: &mut [F], g: &[F], lr: f64, t: u64) {
    let (beta1, beta2, eps) = (0.9f64, 0.999f64, 1e-8f64);
    let bias1 = 1.0 - libm::pow(beta1, t as f64);
    let bias2 = 1.0 - libm::pow(beta2, t as f64);
    let step_size = F::from_f64(lr / bias1);
    let bias2_sqrt = F::from_f64(bias2.sqrt());
    let (c1, c2) = (F::from_f64(1.0 - beta1), F::from_f64(1.0 - beta2));
    let (b1, b2, eps) = (F::from_f64(beta1), F::from_f64(beta2), F::from_f64(eps));
    let flush = |x: F| if x.abs() < F::MIN_POSITIVE { F::ZERO } else { x };
    for i in 0..p.len() {
        m[i] = flush(b1 * m[i] + c1 * g[i]);
        v[i] = flush(b2 * v[i] + c2 * (g[i] * g[i]));
        let denom = v[i].sqrt() / bias2_sqrt + eps;
        p[i] -= step_size * (m[i] / denom);
    }
}

/// In both precisions and at step counts before and after the bias correction rounds to exactly
/// 1 (where `Adam::step` leaves the division out), the same bits as the naive transcription.
fn adam_matches_the_naive_transcription<F: Float>() {
    let n = 77;
    // The last step count is past the point where the correction is exactly 1 in both precisions.
    assert_eq!(F::from_f64((1.0 - libm::pow(0.999, 40_001.0)).sqrt()), F::ONE);
    assert!(F::from_f64((1.0 - libm::pow(0.999, 1.0)).sqrt()) != F::ONE);
    for t0 in [0u64, 16_000, 17_000, 36_000, 40_000] {
        let mut rng = Stream::new(t0, 5000);
        let mut v = |scale: f64| -> Vec<F> { (0..n).map(|_| F::from_f64(rng.uniform_in(-scale, scale))).collect() };
        let mut adam = Adam::<F>::new(n);
        adam.step = t0;
        let mut params = nalgebra::DVector::from_vec(v(1.0));
        let (mut p, mut m, mut vv) = (params.as_slice().to_vec(), adam.m.clone(), adam.v.clone());
        for k in 0..5 {
            let g = v(0.1);
            adam.step(&mut params, &g, 1e-3);
            naive_step(&mut p, &mut m, &mut vv, &g, 1e-3, t0 + k + 1);
            let bits = |x: &[F]| x.iter().map(|y| y.to_f64().to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(params.as_slice()), bits(&p), "{:?} step {}", F::PRECISION, t0 + k + 1);
            assert_eq!(bits(&adam.m), bits(&m));
            assert_eq!(bits(&adam.v), bits(&vv));
        }
    }
}

#[test]
fn adam_matches_the_naive_transcription_in_f64_and_f32() {
    adam_matches_the_naive_transcription::<f64>();
    adam_matches_the_naive_transcription::<f32>();
}

/// A parameter whose gradient becomes exactly zero: its first moment decays by β1 a step until
/// it would enter the subnormal range, and is then flushed to +0 (in both precisions), while the
/// second moment (decaying by β2) stays normal; the parameter itself stops moving.
#[test]
fn a_decaying_moment_is_flushed_to_zero_instead_of_going_subnormal() {
    fn decay<F: Float>(steps: usize) -> (F, F, F) {
        let mut adam = Adam::<F>::new(1);
        let mut p = DVector::from_element(1, F::ONE);
        adam.step(&mut p, &[F::from_f64(0.1)], 1e-3);
        for _ in 0..steps {
            adam.step(&mut p, &[F::ZERO], 1e-3);
        }
        (adam.m[0], adam.v[0], p[0])
    }
    // f64: 0.01·0.9ᵏ is normal up to k ≈ 6,680; before that the moment is still there.
    let (m, _, _) = decay::<f64>(6000);
    assert!(m > 0.0 && !m.is_subnormal(), "f64 after 6,000 steps: m = {m:e}");
    let (m, v, p) = decay::<f64>(8000);
    assert_eq!(m.to_bits(), 0, "f64: m = {m:e} flushed to +0");
    assert!(v > 0.0 && !v.is_subnormal());
    assert_eq!(decay::<f64>(9000).2, p, "f64: the parameter no longer moves");
    let (m, v, _) = decay::<f32>(1000);
    assert_eq!(m.to_bits(), 0, "f32: m = {m:e} flushed to +0");
    assert!(v > 0.0 && !v.is_subnormal());
}

/// `div_by_constant` (Adam's division by `√(1 − β2ᵗ)` through the correctly rounded reciprocal
/// and two fused multiply-adds) gives the division's bits: for every bias correction a run meets
/// (t = 1..40,000) with square roots of moments across the whole normal exponent range, for
/// random operands, and for significands at both edges of their binades, in both precisions.
fn div_by_constant_is_the_division<F: Float>() {
    let corrections: Vec<F> = (1..=40_000u64).map(|t| F::from_f64((1.0 - libm::pow(0.999, t as f64)).sqrt())).collect();
    let mut rng = Stream::new(3, 5001);
    let check = |a: F, c: F| {
        let got = div_by_constant(a, c, F::ONE / c);
        assert_eq!(
            got.to_f64().to_bits(),
            (a / c).to_f64().to_bits(),
            "{:?}: {:e} / {:e}",
            F::PRECISION,
            a.to_f64(),
            c.to_f64()
        );
    };
    let max_exp = if F::PRECISION == pireward::config::Precision::F64 { 1000.0 } else { 120.0 };
    for (i, &c) in corrections.iter().enumerate().cycle().take(400_000) {
        let v = F::from_f64(rng.uniform_in(1.0, 2.0) * libm::exp2(rng.uniform_in(-max_exp, max_exp).floor()));
        check(v.sqrt(), c);
        if i % 4 == 0 {
            check(F::from_f64(rng.uniform_in(0.0, 1e3)), F::from_f64(rng.uniform_in(0.03, 1.0)));
        }
    }
    // Significands next to 1 and next to 2, for both operands (c halved into [0.5, 1)).
    let ulp =
        F::from_f64(if F::PRECISION == pireward::config::Precision::F64 { f64::EPSILON } else { f32::EPSILON as f64 });
    for ka in 0..200 {
        for kc in 0..200 {
            let (ka, kc) = (F::from_f64(ka as f64), F::from_f64(kc as f64));
            for (a, c) in [
                (F::ONE + ka * ulp, F::ONE + kc * ulp),
                (F::from_f64(2.0) - ka * ulp, F::ONE + kc * ulp),
                (F::ONE + ka * ulp, F::from_f64(2.0) - kc * ulp),
                (F::from_f64(2.0) - ka * ulp, F::from_f64(2.0) - kc * ulp),
            ] {
                check(a, c * F::from_f64(0.5));
            }
        }
    }
    check(F::ZERO, corrections[0]);
    // An overflowed second moment passes through as the division passes it.
    let inf = F::from_f64(f64::INFINITY);
    check(inf, corrections[0]);
    let nan = F::from_f64(f64::NAN).sqrt();
    assert_eq!(
        div_by_constant(nan, corrections[7], F::ONE / corrections[7]).to_f64().to_bits(),
        (nan / corrections[7]).to_f64().to_bits()
    );
}

#[test]
fn division_by_the_bias_correction_keeps_the_division_bits() {
    div_by_constant_is_the_division::<f64>();
    div_by_constant_is_the_division::<f32>();
}

/// `Adam::step_scaled` with `clip_scale`'s factor is `clip_grad_norm` followed by `Adam::step`,
/// bit for bit, with clipping active and not, in both precisions; it reports a non-finite update.
fn scaled_step_is_clip_then_step<F: Float>() {
    let n = 301;
    let mut rng = Stream::new(4, 5002);
    let mut v = |scale: f64| -> Vec<F> { (0..n).map(|_| F::from_f64(rng.uniform_in(-scale, scale))).collect() };
    for (t0, grad_scale) in [(0u64, 0.01), (10, 1.0), (40_000, 1.0)] {
        let mut a = Adam::<F>::new(n);
        a.step = t0;
        let mut b = a.clone();
        let mut pa = DVector::from_vec(v(1.0));
        let mut pb = pa.clone();
        for _ in 0..4 {
            let g = v(grad_scale);
            let (_, scale) = clip_scale(&g, 1.0);
            assert_eq!(scale.is_some(), grad_scale == 1.0, "a norm of about 10 is clipped, 0.1 is not");
            assert!(a.step_scaled(&mut pa, &g, scale.unwrap_or(F::ONE), 1e-3));
            let mut g2 = g.clone();
            clip_grad_norm(&mut g2, 1.0);
            b.step(&mut pb, &g2, 1e-3);
            let bits = |x: &[F]| x.iter().map(|y| y.to_f64().to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(pa.as_slice()), bits(pb.as_slice()), "{:?} t0 {t0}", F::PRECISION);
            assert_eq!((bits(&a.m), bits(&a.v)), (bits(&b.m), bits(&b.v)));
        }
    }
    // The Polyak-averaging variant: the same step, then `Mlp::polyak_from` (a 300 → 1 network
    // has the 301 parameters).
    let net = |params: DVector<F>| Mlp { sizes: vec![300, 1], output: OutputActivation::Identity, params };
    let (mut a, mut b) = (Adam::<F>::new(n), Adam::<F>::new(n));
    let (mut pa, mut ta) = (DVector::from_vec(v(1.0)), v(1.0));
    let (mut pb, mut target) = (pa.clone(), net(DVector::from_vec(ta.clone())));
    for _ in 0..4 {
        let g = v(0.5);
        assert!(a.step_scaled_polyak(&mut pa, &g, F::from_f64(0.75), 1e-3, &mut ta, 0.005));
        assert!(b.step_scaled(&mut pb, &g, F::from_f64(0.75), 1e-3));
        target.polyak_from(&net(pb.clone()), 0.005);
        let bits = |x: &[F]| x.iter().map(|y| y.to_f64().to_bits()).collect::<Vec<_>>();
        let want = (bits(pb.as_slice()), bits(target.params.as_slice()));
        assert_eq!((bits(pa.as_slice()), bits(&ta)), want, "{:?}", F::PRECISION);
    }
    let mut a = Adam::<F>::new(2);
    let mut p = DVector::from_vec(vec![F::ONE, F::from_f64(f64::INFINITY)]);
    assert!(!a.step_scaled(&mut p, &[F::ZERO, F::ZERO], F::ONE, 1e-3), "an infinite parameter is reported");
}

#[test]
fn a_scaled_step_is_clipping_then_a_step() {
    scaled_step_is_clip_then_step::<f64>();
    scaled_step_is_clip_then_step::<f32>();
}
