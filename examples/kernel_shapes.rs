//! Profiling aid (docs/performance.md): the learner's kernel calls one shape at a time at the
//! bench's sizes (ACC, batch 128, hidden [64, 64], f64), plus Adam and the actor's tanh.
//!
//! ```text
//! cargo build --release --example kernel_shapes
//! bench/window.sh 120 target/release/examples/kernel_shapes [FILTER]
//! ```
//!
//! Prints the best of 15 timings of 2,000 calls each per shape, in ns per call and GFLOP/s (a
//! multiply-add counted as 2). `BATCH=N` changes the batch. The "cold" rows rotate through eight
//! sets of operands, so that they come from L2 as inside an update rather than from L1.
#![allow(clippy::disallowed_methods)] // a timing tool: it reads the clock, the library never does

use pireward::adam::Adam;
use pireward::nn::{
    dense_backward_input, dense_backward_input_relu, dense_backward_params, dense_forward, dense_forward_relu, GradInit,
};
use std::hint::black_box;
use std::time::Instant;

// The allocator `pireward` runs with (large buffers on cache lines), so that this measures it.
#[path = "../harness/src/line_aligned.rs"]
#[allow(unsafe_code, dead_code)]
mod line_aligned;
#[global_allocator]
static ALLOCATOR: line_aligned::LineAligned = line_aligned::LineAligned;

fn time(name: &str, macs: usize, mut f: impl FnMut()) {
    if let Some(filter) = std::env::args().nth(1) {
        if !name.contains(&filter) {
            return;
        }
    }
    for _ in 0..200 {
        f();
    }
    let mut best = f64::INFINITY;
    for _ in 0..15 {
        let n = 2000;
        let t = Instant::now();
        for _ in 0..n {
            f();
        }
        best = best.min(t.elapsed().as_secs_f64() / n as f64);
    }
    println!("{name:<34} {:8.0} ns  {:6.1} GFLOP/s", best * 1e9, 2.0 * macs as f64 / best / 1e9);
}

fn main() {
    let b: usize = std::env::var("BATCH").ok().and_then(|v| v.parse().ok()).unwrap_or(128);
    let v = |n: usize| -> Vec<f64> { (0..n).map(|i| ((i * 7919 % 1000) as f64 - 500.0) / 700.0).collect() };
    for &(i, o) in &[(3usize, 64usize), (4, 64), (64, 64), (64, 1)] {
        let (w, bias, x) = (v(i * o), v(o), v(i * b));
        let mut y = vec![0.0; o * b];
        time(&format!("forward_relu {i}->{o}"), i * o * b, || {
            dense_forward_relu(black_box(&w), &bias, &x, &mut y, i, o, b)
        });
        time(&format!("forward {i}->{o}"), i * o * b, || dense_forward(black_box(&w), &bias, &x, &mut y, i, o, b));
        let dy = v(o * b);
        let (mut dw, mut db) = (vec![0.0; i * o], vec![0.0; o]);
        time(&format!("backward_params {i}->{o}"), i * o * b, || {
            dense_backward_params(GradInit::Overwrite, black_box(&x), &dy, &mut dw, &mut db, i, o, b)
        });
        // The input gradient of a layer `i -> o` (`wt` is its transposed weights).
        let mut dx = vec![0.0; i * b];
        time(&format!("backward_input_relu {i}<-{o}"), i * o * b, || {
            dense_backward_input_relu(black_box(&w), &dy, &x, &mut dx, i, o, b)
        });
        time(&format!("backward_input {i}<-{o}"), i * o * b, || {
            dense_backward_input(black_box(&w), &dy, &mut dx, i, o, b)
        });
    }
    {
        // Eight sets of 64 -> 64 operands used in turn: from L2, as inside an update.
        let sets: Vec<_> = (0..8).map(|_| (v(64 * 64), v(64), v(64 * b), v(64 * b))).collect();
        let mut ys: Vec<Vec<f64>> = (0..8).map(|_| vec![0.0; 64 * b]).collect();
        let mut dws: Vec<Vec<f64>> = (0..8).map(|_| vec![0.0; 64 * 64]).collect();
        let mut dbs: Vec<Vec<f64>> = (0..8).map(|_| vec![0.0; 64]).collect();
        let mut c = 0;
        time("cold forward_relu 64->64", 64 * 64 * b, || {
            c = (c + 1) % 8;
            let (w, bias, x, _) = &sets[c];
            dense_forward_relu(black_box(w), bias, x, &mut ys[c], 64, 64, b)
        });
        time("cold backward_params 64->64", 64 * 64 * b, || {
            c = (c + 1) % 8;
            let (_, _, x, dy) = &sets[c];
            dense_backward_params(GradInit::Overwrite, black_box(x), dy, &mut dws[c], &mut dbs[c], 64, 64, b)
        });
        time("cold backward_input_relu 64<-64", 64 * 64 * b, || {
            c = (c + 1) % 8;
            let (w, _, x, dy) = &sets[c];
            dense_backward_input_relu(black_box(w), dy, x, &mut ys[c], 64, 64, b)
        });
    }
    {
        // One network's Adam step (the critic's 4,545 parameters), before and after the bias
        // correction of the second moment rounds to 1; the actor's output activation.
        let n = 4545;
        let g = v(n);
        let mut params = nalgebra::DVector::from_vec(v(n));
        let mut a = Adam::<f64>::new(n);
        time("adam early (t = 10)", 0, || {
            a.step = 10;
            a.step(&mut params, black_box(&g), 1e-9)
        });
        time("adam late (t = 100,000)", 0, || {
            a.step = 100_000;
            a.step(&mut params, black_box(&g), 1e-9)
        });
        let pre = v(b);
        let mut out = pre.clone();
        time("tanh over the batch (vtanh)", 0, || {
            out.copy_from_slice(black_box(&pre));
            pireward::vtanh::tanh_in_place(&mut out)
        });
        time("tanh over the batch (libm, scalar)", 0, || {
            for (o, &p) in out.iter_mut().zip(black_box(&pre)) {
                *o = libm::tanh(p);
            }
        });
    }
}
