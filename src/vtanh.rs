//! `libm::tanh` (the actor's output activation in f64) over a whole slice, with the same bits as
//! calling it element by element, written so that the loop vectorises.
//!
//! `libm::tanh` (musl's, as the `libm` crate ports it) picks one of five formulas by the size of
//! `|x|`, four of them through `expm1`, which itself picks its argument reduction and one of six
//! reconstructions by the size of its argument. Element by element those are branches, and a
//! scalar call costs about 20 ns (2 % of a learner update for the actor's two forward passes,
//! docs/performance.md). Here every lane computes every candidate with exactly the operations
//! `libm` performs on that path, in the same order (no fused multiply-add, no reassociation), and
//! then selects the one `libm`'s branches would have taken: the selected value is bit for bit
//! `libm`'s. `tests/vtanh.rs` compares the two on every branch boundary and on millions of
//! random arguments.

// The constants of musl's expm1 (libm 0.2, `src/math/expm1.rs`), from their bit patterns.
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
const INVLN2: f64 = f64::from_bits(0x3ff7_1547_652b_82fe);
const Q1: f64 = f64::from_bits(0xbfa1_1111_1111_10f4);
const Q2: f64 = f64::from_bits(0x3f5a_01a0_19fe_5585);
const Q3: f64 = f64::from_bits(0xbf14_ce19_9eaa_dbb7);
const Q4: f64 = f64::from_bits(0x3ed0_cfca_86e6_5239);
const Q5: f64 = f64::from_bits(0xbe8a_fdb7_6e09_c32d);

/// The high 32 bits of `|x|`, as musl compares them.
#[inline(always)]
fn high_word_abs(x: f64) -> u32 {
    ((x.to_bits() >> 32) & 0x7fff_ffff) as u32
}

/// `libm::expm1(u)` for `|u| ≤ 40` (all that `tanh` passes it: `2|x|` with `|x| ≤ 20`, or
/// `−2|x|` with `|x| ≤ 0.2554`), branch-free. For such `u` musl's first test (huge or non-finite
/// arguments) takes no early return, so it is left out; everything after it is here.
#[inline(always)]
pub fn expm1_small(u: f64) -> f64 {
    let hx = high_word_abs(u);
    let negative = u.is_sign_negative();
    // Argument reduction, both of musl's forms; which one applies is decided below.
    // |u| < 1.5 ln2: k = ±1.
    let (hi1, lo1, k1) = if negative { (u + LN2_HI, -LN2_LO, -1.0) } else { (u - LN2_HI, LN2_LO, 1.0) };
    // Otherwise k = (int)(u/ln2 ± 0.5), truncated toward zero (`as i32` in musl; `trunc` gives
    // the same integer for every |u| ≤ 40).
    let k2 = (INVLN2 * u + if negative { -0.5 } else { 0.5 }).trunc();
    let (hi2, lo2) = (u - k2 * LN2_HI, k2 * LN2_LO);
    let near = hx < 0x3ff0_a2b2;
    let (hi, lo, kr) = if near { (hi1, lo1, k1) } else { (hi2, lo2, k2) };
    let xr = hi - lo;
    let cr = (hi - xr) - lo;
    let reduced = hx > 0x3fd6_2e42;
    let (x, c, k) = if reduced { (xr, cr, kr) } else { (u, 0.0, 0.0) };

    // The primary range.
    let hfx = 0.5 * x;
    let hxs = x * hfx;
    let r1 = 1.0 + hxs * (Q1 + hxs * (Q2 + hxs * (Q3 + hxs * (Q4 + hxs * Q5))));
    let t = 3.0 - r1 * hfx;
    let e0 = hxs * ((r1 - t) / (6.0 - x * t));
    let r_k0 = x - (x * e0 - hxs);
    let e = x * (e0 - c) - c;
    let e = e - hxs;
    let r_km1 = 0.5 * (x - e) - 0.5;
    let r_k1 = if x < -0.25 { -2.0 * (e - (x + 0.5)) } else { 1.0 + 2.0 * (x - e) };
    // 2^k and 2^-k from their exponent bits (k is an integer in [-1, 58] wherever it is used).
    // The biased exponent 1023 ± k is read off the low bits of `1023 ± k + 2^52` (exact: an
    // integer below 2^53), which vectorises where an f64 → integer conversion did not.
    const MAGIC: f64 = 4_503_599_627_370_496.0; // 2^52
    let twopk = f64::from_bits((k + (1023.0 + MAGIC)).to_bits() << 52);
    let uf = f64::from_bits(((1023.0 + MAGIC) - k).to_bits() << 52);
    let r_far = (x - e + 1.0) * twopk - 1.0;
    let r_lt20 = (x - e + (1.0 - uf)) * twopk;
    let r_ge20 = (x - (e + uf) + 1.0) * twopk;
    let r_general = if !(0.0..=56.0).contains(&k) {
        r_far
    } else if k < 20.0 {
        r_lt20
    } else {
        r_ge20
    };
    let r = if k == 0.0 {
        r_k0
    } else if k == -1.0 {
        r_km1
    } else if k == 1.0 {
        r_k1
    } else {
        r_general
    };
    // |u| < 2^-54: u itself.
    if !reduced && hx < 0x3c90_0000 {
        u
    } else {
        r
    }
}

/// `libm::tanh(x)`, the same bits, without branches (see the module's documentation).
#[inline(always)]
pub fn tanh(x: f64) -> f64 {
    let xa = x.abs();
    let w = high_word_abs(x);
    // |x| > log(3)/2 ≈ 0.5493 (below 20): 1 − 2/(expm1(2|x|) + 2); log(5/3)/2 ≈ 0.2554 < |x| ≤
    // log(3)/2: expm1(2|x|)/(expm1(2|x|) + 2); 2^-1022 ≤ |x| ≤ log(5/3)/2: −expm1(−2|x|)/(… + 2).
    let large = w > 0x3fe1_93ea;
    let middle = w > 0x3fd0_58ae;
    let em = expm1_small(if large || middle { 2.0 * xa } else { -2.0 * xa });
    let num = if large {
        2.0
    } else if middle {
        em
    } else {
        -em
    };
    let q = num / (em + 2.0);
    let t = if w > 0x4034_0000 {
        // |x| > 20, or NaN: musl's `1 − 0/|x|`, which is 1 (also for ∞) or the NaN.
        if xa.is_nan() {
            1.0 - xa
        } else {
            1.0
        }
    } else if large {
        1.0 - q
    } else if middle || w >= 0x0010_0000 {
        q
    } else {
        // |x| subnormal or zero.
        xa
    };
    if x.is_sign_negative() {
        -t
    } else {
        t
    }
}

/// [`tanh`] of every element in place.
pub fn tanh_in_place(v: &mut [f64]) {
    for x in v.iter_mut() {
        *x = tanh(*x);
    }
}
