//! `pireward::vtanh::tanh` (branch-free, vectorisable) against `libm::tanh`, bit for bit.

use pireward::rng::Stream;
use pireward::vtanh::{expm1_small, tanh, tanh_in_place};

fn assert_same(x: f64) {
    let (got, want) = (tanh(x), libm::tanh(x));
    assert_eq!(got.to_bits(), want.to_bits(), "tanh({x:e}) [{:016x}]: {got:e} against libm's {want:e}", x.to_bits());
}

/// Arguments a few ulps either side of every threshold `libm::tanh` and its `expm1` compare the
/// high word with (tanh: log(3)/2, log(5/3)/2, 20, 2^-1022; expm1 on 2|x| and −2|x|: 0.5 ln2,
/// 1.5 ln2, 2^-54, 56 ln2), the integers k of expm1's reduction changing (multiples of ln2/2),
/// k = 20 and k = 56, and the special values.
#[test]
fn vtanh_is_libm_tanh_on_every_branch_boundary() {
    let high = |w: u64| f64::from_bits(w << 32);
    let mut edges: Vec<f64> = [0x3fe193eau64, 0x3fd058ae, 0x40340000, 0x00100000].iter().map(|&w| high(w)).collect();
    // expm1's thresholds for u = 2|x| (and u = −2|x|): |x| = threshold / 2.
    for w in [0x3fd62e42u64, 0x3ff0a2b2, 0x3c900000, 0x4043687a] {
        edges.push(high(w) / 2.0);
        edges.push(f64::from_bits((w << 32) | 0xffff_ffff) / 2.0);
    }
    for k in 0..=60 {
        edges.push((k as f64 + 0.5) * std::f64::consts::LN_2 / 2.0);
    }
    for &e in &edges.clone() {
        for d in -40i64..=40 {
            let x = f64::from_bits((e.to_bits() as i64 + d) as u64);
            assert_same(x);
            assert_same(-x);
        }
    }
    for x in [0.0, -0.0, 1e-310, -1e-310, f64::MIN_POSITIVE, 20.0, 19.58, 40.0, 1e300, f64::INFINITY, f64::NEG_INFINITY]
    {
        assert_same(x);
    }
    let nan = f64::NAN;
    assert_eq!(tanh(nan).to_bits(), libm::tanh(nan).to_bits());
    assert_eq!(tanh(-nan).to_bits(), libm::tanh(-nan).to_bits());
}

/// Random arguments: uniform in [−25, 25] (where the actor's pre-activations live, and past 20),
/// and log-uniform magnitudes over the whole exponent range, both signs.
#[test]
fn vtanh_is_libm_tanh_on_random_arguments() {
    let mut rng = Stream::new(11, 6001);
    let mut v: Vec<f64> = Vec::new();
    for _ in 0..200_000 {
        v.push(rng.uniform_in(-25.0, 25.0));
        let mag = libm::exp2(rng.uniform_in(-1074.0, 12.0));
        v.push(if rng.uniform() < 0.5 { mag } else { -mag });
    }
    let mut w = v.clone();
    tanh_in_place(&mut w);
    for (x, y) in v.iter().zip(&w) {
        assert_eq!(y.to_bits(), libm::tanh(*x).to_bits(), "tanh({x:e})");
    }
}

/// The `expm1` inside, against `libm::expm1` on the arguments `tanh` gives it (`[−0.52, 40]`),
/// where its own branches show (in `tanh` several of them round to the same result).
#[test]
fn the_inner_expm1_is_libm_expm1_where_tanh_uses_it() {
    let mut rng = Stream::new(12, 6002);
    let check = |u: f64| assert_eq!(expm1_small(u).to_bits(), libm::expm1(u).to_bits(), "expm1({u:e})");
    for _ in 0..200_000 {
        check(rng.uniform_in(-0.52, 40.0));
        check(-libm::exp2(rng.uniform_in(-1074.0, -1.0)));
        check(libm::exp2(rng.uniform_in(-1074.0, 5.3)));
    }
    for k in 0..=58 {
        let e = (k as f64 + 0.5) * std::f64::consts::LN_2;
        for d in -20i64..=20 {
            check(f64::from_bits((e.to_bits() as i64 + d) as u64));
        }
    }
    for w in [0x3fd62e42u64, 0x3ff0a2b2, 0x3c900000, 0x4043687a] {
        for d in -20i64..=20 {
            let u = f64::from_bits(((w << 32) as i64 + d) as u64);
            check(u);
            if u < 0.52 {
                check(-u);
            }
        }
    }
    check(0.0);
    check(-0.0);
}
