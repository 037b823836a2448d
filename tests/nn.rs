//! The network: the tiled kernels bit for bit against naive loops in the documented summation
//! order (each term one explicit `mul_add`), in f64 and f32, and backpropagation (parameter and
//! input gradients, tanh and identity outputs) against central finite differences.

use pireward::nn::{
    dense_backward_input, dense_backward_input_row, dense_backward_params, dense_forward, BackwardScratch, Float,
    GradInit, Mlp, OutputActivation,
};
use pireward::rng::Stream;

/// Values of mixed sign and magnitude (so that a different summation order changes bits).
fn random_vec(rng: &mut Stream, n: usize) -> Vec<f64> {
    (0..n).map(|_| rng.uniform_in(-1.0, 1.0) * libm::exp2(rng.uniform_in(-6.0, 6.0).round())).collect()
}

/// `y[j, s] = fma(x[n−1, s], W[j, n−1], … fma(x[1, s], W[j, 1], fma(x[0, s], W[j, 0], b[j])))`:
/// `b[j]` first, then one fused multiply-add per input, ascending.
fn naive_forward<F: Float>(w: &[F], b: &[F], x: &[F], n_in: usize, n_out: usize, batch: usize) -> Vec<F> {
    let mut y = vec![F::ZERO; n_out * batch];
    for s in 0..batch {
        for j in 0..n_out {
            let mut a = b[j];
            for k in 0..n_in {
                a = x[s * n_in + k].mul_add(w[k * n_out + j], a);
            }
            y[s * n_out + j] = a;
        }
    }
    y
}

/// `dW[j, k]` from what it holds, one fused multiply-add `x[k, s]·dy[j, s]` per sample, ascending;
/// `db[j] = db[j] + dy[j, 0] + …` (plain additions).
fn naive_backward_params<F: Float>(
    x: &[F],
    dy: &[F],
    dw: &mut [F],
    db: &mut [F],
    n_in: usize,
    n_out: usize,
    batch: usize,
) {
    for k in 0..n_in {
        for j in 0..n_out {
            let mut a = dw[k * n_out + j];
            for s in 0..batch {
                a = x[s * n_in + k].mul_add(dy[s * n_out + j], a);
            }
            dw[k * n_out + j] = a;
        }
    }
    for j in 0..n_out {
        let mut a = db[j];
        for s in 0..batch {
            a += dy[s * n_out + j];
        }
        db[j] = a;
    }
}

/// `dx[k, s]` from 0, one fused multiply-add `dy[j, s]·W[j, k]` per output, ascending, with `W`
/// itself (not transposed).
fn naive_backward_input<F: Float>(w: &[F], dy: &[F], n_in: usize, n_out: usize, batch: usize) -> Vec<F> {
    let mut dx = vec![F::ZERO; n_in * batch];
    for s in 0..batch {
        for k in 0..n_in {
            let mut a = F::ZERO;
            for j in 0..n_out {
                a = dy[s * n_out + j].mul_add(w[k * n_out + j], a);
            }
            dx[s * n_in + k] = a;
        }
    }
    dx
}

fn transpose<F: Float>(w: &[F], n_in: usize, n_out: usize) -> Vec<F> {
    let mut wt = vec![F::ZERO; n_in * n_out];
    for k in 0..n_in {
        for j in 0..n_out {
            wt[j * n_in + k] = w[k * n_out + j];
        }
    }
    wt
}

/// Bit for bit, in either precision: widening to f64 is exact and keeps every f32 value apart
/// (including the sign of zero).
fn assert_bits<F: Float + Into<f64>>(what: &str, got: &[F], want: &[F], shape: (usize, usize, usize)) {
    assert_eq!(got.len(), want.len(), "{what} {shape:?}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let (g, w): (f64, f64) = (g.into(), w.into());
        assert_eq!(g.to_bits(), w.to_bits(), "{what} (n_in, n_out, batch) = {shape:?}: element {i}: {g:e} vs {w:e}");
    }
}

const DIMS: [usize; 12] = [1, 2, 3, 4, 5, 7, 8, 15, 16, 17, 48, 64];
const BATCHES: [usize; 7] = [1, 3, 4, 5, 8, 9, 128];

#[test]
fn kernels_equal_the_naive_order_bit_for_bit() {
    check_kernels::<f64>(|v| v, 1000);
}

/// The same kernels in f32 (their tiles twice as wide), against the same naive loops in f32.
#[test]
fn f32_kernels_equal_the_naive_order_bit_for_bit() {
    check_kernels::<f32>(|v| v as f32, 1001);
}

/// Every kernel on every shape of `DIMS × DIMS × BATCHES` and some long ones, in `F`.
fn check_kernels<F: Float + Into<f64>>(from: fn(f64) -> F, stream: u64) {
    let mut rng = Stream::new(7, stream);
    let mut random_vec = |n: usize| -> Vec<F> { random_vec(&mut rng, n).into_iter().map(from).collect() };
    let nan = from(f64::NAN);
    let mut shapes = 0;
    for &n_in in &DIMS {
        for &n_out in &DIMS {
            for &batch in &BATCHES {
                let shape = (n_in, n_out, batch);
                let w = random_vec(n_in * n_out);
                let b = random_vec(n_out);
                let x = random_vec(n_in * batch);
                let dy = random_vec(n_out * batch);

                let mut y = vec![nan; n_out * batch];
                dense_forward(&w, &b, &x, &mut y, n_in, n_out, batch);
                assert_bits("dense_forward", &y, &naive_forward(&w, &b, &x, n_in, n_out, batch), shape);

                // The parameter gradient adds to what the buffers hold.
                let dw0 = random_vec(n_in * n_out);
                let db0 = random_vec(n_out);
                let (mut dw, mut db) = (dw0.clone(), db0.clone());
                dense_backward_params(GradInit::Add, &x, &dy, &mut dw, &mut db, n_in, n_out, batch);
                let (mut dw_ref, mut db_ref) = (dw0, db0);
                naive_backward_params(&x, &dy, &mut dw_ref, &mut db_ref, n_in, n_out, batch);
                assert_bits("dense_backward_params dW", &dw, &dw_ref, shape);
                assert_bits("dense_backward_params db", &db, &db_ref, shape);
                // Overwriting: the same bits as adding to zeros, whatever the buffers held.
                let (mut dw, mut db) = (vec![nan; n_in * n_out], vec![nan; n_out]);
                dense_backward_params(GradInit::Overwrite, &x, &dy, &mut dw, &mut db, n_in, n_out, batch);
                let (mut dw_ref, mut db_ref) = (vec![F::ZERO; n_in * n_out], vec![F::ZERO; n_out]);
                naive_backward_params(&x, &dy, &mut dw_ref, &mut db_ref, n_in, n_out, batch);
                assert_bits("dense_backward_params_overwrite dW", &dw, &dw_ref, shape);
                assert_bits("dense_backward_params_overwrite db", &db, &db_ref, shape);

                let mut dx = vec![nan; n_in * batch];
                dense_backward_input(&transpose(&w, n_in, n_out), &dy, &mut dx, n_in, n_out, batch);
                let dx_ref = naive_backward_input(&w, &dy, n_in, n_out, batch);
                assert_bits("dense_backward_input", &dx, &dx_ref, shape);
                // One row alone: the same bits as that row of the whole input gradient.
                for k in 0..n_in {
                    let mut row = vec![nan; batch];
                    dense_backward_input_row(&w[k * n_out..(k + 1) * n_out], &dy, &mut row, n_out, batch);
                    let want: Vec<F> = (0..batch).map(|s| dx_ref[s * n_in + k]).collect();
                    assert_bits(&format!("dense_backward_input_row {k}"), &row, &want, shape);
                }
                shapes += 1;
            }
        }
    }
    assert_eq!(shapes, DIMS.len() * DIMS.len() * BATCHES.len());
    // Inputs longer than the narrow path's transposition chunk (64) and sample counts that are
    // not multiples of its sample block.
    for (n_in, n_out, batch) in [(65, 1, 37), (130, 3, 64), (200, 17, 33), (129, 16, 70)] {
        let shape = (n_in, n_out, batch);
        let w = random_vec(n_in * n_out);
        let b = random_vec(n_out);
        let x = random_vec(n_in * batch);
        let mut y = vec![nan; n_out * batch];
        dense_forward(&w, &b, &x, &mut y, n_in, n_out, batch);
        assert_bits("dense_forward", &y, &naive_forward(&w, &b, &x, n_in, n_out, batch), shape);
        let dy = random_vec(n_out * batch);
        let (mut dw, mut db) = (vec![from(0.5); n_in * n_out], vec![from(-0.25); n_out]);
        dense_backward_params(GradInit::Add, &x, &dy, &mut dw, &mut db, n_in, n_out, batch);
        let (mut dw_ref, mut db_ref) = (vec![from(0.5); n_in * n_out], vec![from(-0.25); n_out]);
        naive_backward_params(&x, &dy, &mut dw_ref, &mut db_ref, n_in, n_out, batch);
        assert_bits("dense_backward_params dW", &dw, &dw_ref, shape);
        assert_bits("dense_backward_params db", &db, &db_ref, shape);
        // Input gradient with the roles swapped: n_out inputs of the transposed product.
        let dy2 = random_vec(n_in * batch);
        let w2 = random_vec(n_out * n_in);
        let mut dx = vec![nan; n_out * batch];
        dense_backward_input(&transpose(&w2, n_out, n_in), &dy2, &mut dx, n_out, n_in, batch);
        assert_bits("dense_backward_input", &dx, &naive_backward_input(&w2, &dy2, n_out, n_in, batch), shape);
    }
}

/// The reference is sensitive to order and to fusion on these data: the same terms in descending
/// `k`, or in ascending `k` with separately rounded products, change bits somewhere, so the
/// bit-for-bit test above would notice a reordered kernel and one that did not fuse.
#[test]
fn the_bit_test_data_tell_order_and_fusion_apart() {
    let mut rng = Stream::new(7, 1001);
    let (n_in, n_out, batch) = (64, 64, 8);
    let w = random_vec(&mut rng, n_in * n_out);
    let b = random_vec(&mut rng, n_out);
    let x = random_vec(&mut rng, n_in * batch);
    let y = naive_forward(&w, &b, &x, n_in, n_out, batch);
    let (mut reordered, mut unfused) = (0, 0);
    for s in 0..batch {
        for j in 0..n_out {
            let (mut rev, mut sep) = (b[j], b[j]);
            for k in 0..n_in {
                let kr = n_in - 1 - k;
                rev = x[s * n_in + kr].mul_add(w[kr * n_out + j], rev);
                sep += x[s * n_in + k] * w[k * n_out + j];
            }
            reordered += usize::from(rev.to_bits() != y[s * n_out + j].to_bits());
            unfused += usize::from(sep.to_bits() != y[s * n_out + j].to_bits());
        }
    }
    let n = n_out * batch;
    assert!(reordered > n / 4, "only {reordered} of {n} sums depend on the order");
    assert!(unfused > n / 4, "only {unfused} of {n} sums depend on fusion");
}

/// A network with every parameter `U(±scale)`: larger than the default output-layer init, so
/// that `tanh` is well inside its non-linear range and the test sees its derivative.
fn random_net(sizes: &[usize], output: OutputActivation, seed: u64, scale: f64) -> Mlp {
    let mut rng = Stream::new(seed, 2000);
    let mut net = Mlp::new(sizes.to_vec(), output, &mut rng);
    for p in net.params.iter_mut() {
        *p = rng.uniform_in(-scale, scale);
    }
    net
}

/// `L = Σ_{j,s} c[j, s]·out[j, s]`, so `dL/d out = c`.
fn weighted_output(net: &Mlp, x: &[f64], batch: usize, c: &[f64]) -> f64 {
    net.forward(x, batch).output().iter().zip(c).map(|(o, c)| o * c).sum()
}

fn assert_close(what: &str, analytic: &[f64], numeric: &[f64], tol: f64) {
    assert_eq!(analytic.len(), numeric.len());
    let mut worst = 0.0f64;
    for (i, (a, n)) in analytic.iter().zip(numeric).enumerate() {
        let err = (a - n).abs() / (1.0 + a.abs().max(n.abs()));
        assert!(err < tol, "{what}: component {i}: backprop {a:e}, finite difference {n:e}");
        worst = worst.max(err);
    }
    assert!(analytic.iter().any(|a| a.abs() > 1e-3), "{what}: a gradient this small tests nothing");
    eprintln!("{what}: worst relative error {worst:.2e} over {} components", analytic.len());
}

/// Backprop against central differences for parameters and inputs.
fn check_gradients(sizes: &[usize], output: OutputActivation, batch: usize, seed: u64) {
    let what = format!("{sizes:?} {output:?} batch {batch}");
    let net = random_net(sizes, output, seed, 0.8);
    let mut rng = Stream::new(seed, 2001);
    let n_in = sizes[0];
    let n_out = *sizes.last().unwrap();
    let x: Vec<f64> = (0..n_in * batch).map(|_| rng.uniform_in(-1.5, 1.5)).collect();
    let c: Vec<f64> = (0..n_out * batch).map(|_| rng.uniform_in(-1.0, 1.0)).collect();

    let tape = net.forward(&x, batch);
    // `backward` adds to the gradient buffer: start from a known offset and subtract it.
    let offset: Vec<f64> = (0..net.params.len()).map(|i| i as f64 * 0.25).collect();
    let mut grad = offset.clone();
    let dx = net.backward(&tape, &c, Some(&mut grad), true).expect("input gradient requested");
    let grad: Vec<f64> = grad.iter().zip(&offset).map(|(g, o)| g - o).collect();

    let h = 1e-6;
    let numeric: Vec<f64> = (0..net.params.len())
        .map(|i| {
            let mut plus = net.clone();
            plus.params[i] += h;
            let mut minus = net.clone();
            minus.params[i] -= h;
            (weighted_output(&plus, &x, batch, &c) - weighted_output(&minus, &x, batch, &c)) / (2.0 * h)
        })
        .collect();
    assert_close(&format!("{what}: parameter gradient"), &grad, &numeric, 1e-6);

    let numeric_x: Vec<f64> = (0..x.len())
        .map(|i| {
            let mut xp = x.clone();
            xp[i] += h;
            let mut xm = x.clone();
            xm[i] -= h;
            (weighted_output(&net, &xp, batch, &c) - weighted_output(&net, &xm, batch, &c)) / (2.0 * h)
        })
        .collect();
    assert_close(&format!("{what}: input gradient"), &dx, &numeric_x, 1e-6);

    // Written instead of added to (whatever the buffer held): the same bits as into zeros.
    let mut zeroed = vec![0.0; net.params.len()];
    net.backward(&tape, &c, Some(&mut zeroed), false);
    let mut written = vec![f64::NAN; net.params.len()];
    net.backward_params_into(&tape, &c, &mut written, &mut BackwardScratch::default());
    assert_bits(&format!("{what}: written gradient"), &written, &zeroed, (n_in, n_out, batch));

    // Without the input gradient the parameter gradient is the same, bit for bit.
    let mut grad2 = offset.clone();
    assert!(net.backward(&tape, &c, Some(&mut grad2), false).is_none());
    let grad2: Vec<f64> = grad2.iter().zip(&offset).map(|(g, o)| g - o).collect();
    assert_eq!(
        grad.iter().map(|g| g.to_bits()).collect::<Vec<_>>(),
        grad2.iter().map(|g| g.to_bits()).collect::<Vec<_>>()
    );
}

#[test]
fn small_odd_network_gradients_match_finite_differences() {
    for output in [OutputActivation::Tanh, OutputActivation::Identity] {
        check_gradients(&[3, 5, 7, 1], output, 5, 11);
        check_gradients(&[3, 5, 7, 2], output, 3, 12);
    }
}

#[test]
fn default_size_network_gradients_match_finite_differences() {
    for output in [OutputActivation::Tanh, OutputActivation::Identity] {
        check_gradients(&[4, 64, 64, 1], output, 6, 13);
    }
}

/// The actor step's shortcut: one row of a network's input gradient, bit for bit that row of the
/// whole input gradient, for every row and both output activations.
#[test]
fn one_input_row_equals_that_row_of_the_whole_gradient() {
    for output in [OutputActivation::Tanh, OutputActivation::Identity] {
        let net = random_net(&[4, 64, 64, 1], output, 15, 0.5);
        let mut rng = Stream::new(15, 2003);
        let batch = 128;
        let x: Vec<f64> = (0..4 * batch).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        let d_out: Vec<f64> = (0..batch).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        let tape = net.forward(&x, batch);
        let full = net.backward(&tape, &d_out, None, true).expect("input gradient requested");
        let mut scratch = BackwardScratch::default();
        for k in 0..4 {
            let row = net.backward_input_row_into(&tape, &d_out, k, &mut scratch);
            let want: Vec<f64> = full.chunks_exact(4).map(|c| c[k]).collect();
            assert_bits(&format!("{output:?} input row {k}"), row, &want, (4, 1, batch));
        }
    }
}

#[test]
fn batched_forward_equals_one_sample_at_a_time() {
    let net = random_net(&[7, 17, 64, 1], OutputActivation::Tanh, 14, 0.5);
    let mut rng = Stream::new(14, 2002);
    let batch = 37;
    let x: Vec<f64> = (0..7 * batch).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
    let out = net.forward(&x, batch).output().to_vec();
    for s in 0..batch {
        assert_eq!(out[s].to_bits(), net.forward_one(&x[s * 7..(s + 1) * 7]).to_bits(), "sample {s}");
    }
}
