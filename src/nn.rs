//! A dense multi-layer perceptron on nalgebra storage with owned numeric kernels.
//!
//! All parameters of a network live in one `DVector<F>` (layer by layer: the weight matrix
//! `out × in` in column-major order, then the bias), so that the optimiser, Polyak averaging,
//! digests, checkpoints and shared-memory transfer all see one flat slice. Activations are
//! `features × batch` column-major: one sample is one contiguous column.
//!
//! Every product goes through the kernels below. Each output element is a sum in one fixed order
//! (bias first, then the input index ascending, or the batch index ascending for weight
//! gradients), and every term is one explicit fused multiply-add (`f64::mul_add`: exactly
//! rounded, so the same bits with a hardware FMA or the software routine of a CPU without one).
//! The inner loops run over independent output elements (outputs, samples or input rows of one
//! tile), which the compiler may vectorise at any width without changing a bit. No implicit
//! contraction, no runtime CPU-feature dispatch (docs/spec.md §9). The kernels and the network are
//! generic over [`Float`] (`f64`, the default, and `f32`: `ddpg.precision`, docs/spec.md §9.1);
//! `tests/nn.rs` checks every kernel bit for bit against naive `mul_add` loops in this order, in
//! both precisions. Observations come in and actions go out as f64 ([`Mlp::forward_one`]): the
//! environments are f64 whatever the learner's precision.

use nalgebra::DVector;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::config::Precision;
use crate::rng::Stream;

/// The output layer's activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum OutputActivation {
    /// `tanh`, for the actor (outputs in [-1, 1]).
    Tanh,
    /// None, for the critic.
    Identity,
}

/// Layer sizes, activation and the flat parameter vector, in precision `F`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "F: Float")]
pub struct Mlp<F: Float = f64> {
    /// `[n_in, hidden..., n_out]`.
    pub sizes: Vec<usize>,
    /// The output layer's activation (hidden layers are ReLU).
    pub output: OutputActivation,
    /// Every layer's weights (`out × in`, column-major) then bias, layer by layer
    /// ([`param_count`] values).
    pub params: DVector<F>,
}

/// The forward pass's record: the input and every layer's post-activation output.
#[derive(Clone, Debug)]
pub struct Tape<F = f64> {
    /// Samples in the batch: the columns of every activation.
    pub batch: usize,
    /// `acts[0]` is the input, `acts[l + 1]` the output of layer `l`; each `features × batch`.
    pub acts: Vec<Vec<F>>,
}

impl<F> Default for Tape<F> {
    fn default() -> Tape<F> {
        Tape { batch: 0, acts: Vec::new() }
    }
}

impl<F: Float> Tape<F> {
    /// The network output, `n_out × batch` column-major.
    pub fn output(&self) -> &[F] {
        self.acts.last().expect("a tape has at least the input")
    }
}

/// Which input gradient a backward pass computes.
#[derive(Clone, Copy)]
enum InputGrad {
    None,
    All,
    /// One row (one input feature) for every sample.
    Row(usize),
}

/// Buffers of one backward pass, kept between calls so that repeated passes allocate nothing.
/// One input-gradient buffer per layer, so that each keeps its length from pass to pass (two
/// buffers swapped between layers of different widths were zero-filled on every growth).
#[derive(Clone, Debug)]
pub struct BackwardScratch<F = f64> {
    /// The gradient at the output (after the output activation).
    dy: Vec<F>,
    /// `dx[l]`: the gradient at layer `l`'s input, `n_in(l) × batch`.
    dx: Vec<Vec<F>>,
    /// One input row of the first layer ([`Mlp::backward_input_row_into`]).
    row: Vec<F>,
    wt: Vec<F>,
}

impl<F> Default for BackwardScratch<F> {
    fn default() -> BackwardScratch<F> {
        BackwardScratch { dy: Vec::new(), dx: Vec::new(), row: Vec::new(), wt: Vec::new() }
    }
}

/// The element types the kernels and the learner run in: `f64` and `f32` (`ddpg.precision`).
/// IEEE arithmetic (`+ − × ÷`, each exactly rounded), an exactly rounded fused multiply-add
/// (`f64::mul_add` / `f32::mul_add`), the exactly rounded square root, `tanh` from `libm`
/// (`tanh` / `tanhf`, never the platform's), and conversions to and from f64 (`as`: exact
/// widening, round-to-nearest-even narrowing): every operation has one result on every CPU.
pub trait Float:
    Copy
    + Default
    + PartialOrd
    + PartialEq
    + std::fmt::Debug
    + std::fmt::Display
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
    + std::ops::AddAssign
    + std::ops::SubAssign
    + std::ops::MulAssign
    + std::iter::Sum
    + Serialize
    + DeserializeOwned
    + Send
    + Sync
    + 'static
{
    /// `+0`.
    const ZERO: Self;
    /// `1`.
    const ONE: Self;
    /// Whether tiles are twice as many elements wide (f32: twice the lanes per register).
    const WIDE: bool;
    /// The `ddpg.precision` value this type implements.
    const PRECISION: Precision;
    /// The smallest positive normal value.
    const MIN_POSITIVE: Self;
    /// Little-endian bytes (8 for f64, 4 for f32), for digests.
    type Bytes: AsRef<[u8]>;
    /// `self·a + b`, exactly rounded (IEEE 754 fusedMultiplyAdd).
    fn mul_add(self, a: Self, b: Self) -> Self;
    /// `max` as `f64::max` computes it (`max(NaN, 0) = 0`).
    fn max(self, other: Self) -> Self;
    /// `min` as `f64::min` computes it.
    fn min(self, other: Self) -> Self;
    /// `clamp` as `f64::clamp` computes it.
    fn clamp(self, lo: Self, hi: Self) -> Self;
    /// The magnitude, sign bit cleared (exact).
    fn abs(self) -> Self;
    /// The exactly rounded square root (IEEE 754 squareRoot).
    fn sqrt(self) -> Self;
    /// `libm`'s `tanh` (f64) or `tanhf` (f32).
    fn tanh(self) -> Self;
    /// [`Float::tanh`] of every element in place, the same bits (f64: [`crate::vtanh`], which
    /// vectorises; f32: element by element).
    fn tanh_in_place(v: &mut [Self]);
    /// Neither infinite nor NaN.
    fn is_finite(self) -> bool;
    /// `v as Self`: exact for f64, rounded to nearest (ties to even) for f32.
    fn from_f64(v: f64) -> Self;
    /// `self as f64`: always exact.
    fn to_f64(self) -> f64;
    /// The IEEE bit pattern as little-endian bytes (what the params digest hashes).
    fn to_le_bytes(self) -> Self::Bytes;
}

macro_rules! float_impl {
    ($t:ty, $wide:expr, $precision:expr, $tanh:path, $tanh_in_place:expr, $n:expr) => {
        impl Float for $t {
            const ZERO: $t = 0.0;
            const ONE: $t = 1.0;
            const WIDE: bool = $wide;
            const PRECISION: Precision = $precision;
            const MIN_POSITIVE: $t = <$t>::MIN_POSITIVE;
            type Bytes = [u8; $n];
            #[inline(always)]
            fn mul_add(self, a: $t, b: $t) -> $t {
                <$t>::mul_add(self, a, b)
            }
            #[inline(always)]
            fn max(self, other: $t) -> $t {
                <$t>::max(self, other)
            }
            #[inline(always)]
            fn min(self, other: $t) -> $t {
                <$t>::min(self, other)
            }
            #[inline(always)]
            fn clamp(self, lo: $t, hi: $t) -> $t {
                <$t>::clamp(self, lo, hi)
            }
            #[inline(always)]
            fn abs(self) -> $t {
                <$t>::abs(self)
            }
            #[inline(always)]
            fn sqrt(self) -> $t {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn tanh(self) -> $t {
                $tanh(self)
            }
            fn tanh_in_place(v: &mut [$t]) {
                $tanh_in_place(v)
            }
            #[inline(always)]
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
            #[inline(always)]
            fn from_f64(v: f64) -> $t {
                v as $t
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn to_le_bytes(self) -> [u8; $n] {
                <$t>::to_le_bytes(self)
            }
        }
    };
}

float_impl!(f64, false, Precision::F64, libm::tanh, crate::vtanh::tanh_in_place, 8);
float_impl!(f32, true, Precision::F32, libm::tanhf, |v: &mut [f32]| v.iter_mut().for_each(|x| *x = libm::tanhf(*x)), 4);

// Tile sizes, chosen at compile time for the vector registers the build targets (never at run
// time: docs/spec.md §9 forbids runtime CPU-feature dispatch). They decide only which output
// elements are computed together, never the order of one element's sum, so every choice gives
// the same bits; CI's qemu gates run a no-AVX-512 build against these digests. Sizes by
// measurement (docs/performance.md, session 9): an AVX-512 CPU has 32 vector registers of 8 f64,
// an AVX2 CPU 16 registers of 4 f64, and a tile sized for the first spilled its accumulators on
// the second (the learner ran at 61 % of its speed there). `--cfg pireward_avx512_tiles` selects
// the AVX-512 set on any CPU (slower there, the same bits), so that CI runs both sets whatever
// its machine has (.ci/run).
#[cfg(any(target_feature = "avx512f", pireward_avx512_tiles))]
mod tiles {
    pub const TILE_OUT: usize = 32;
    pub const TILE_ROWS: usize = 6;
    pub const PARAMS_ROWS: usize = 8;
    pub const PARAMS_OUT: usize = 16;
    pub const WIDE_ROWS: usize = 6;
    pub const WIDE_OUT: usize = 32;
    pub const TILE_MIN: usize = 16;
    pub const NARROW_ROWS: usize = 64;
    pub const PARAMS_FEW_OUT: usize = 64;
}
#[cfg(not(any(target_feature = "avx512f", pireward_avx512_tiles)))]
mod tiles {
    pub const TILE_OUT: usize = 8;
    pub const TILE_ROWS: usize = 6;
    pub const PARAMS_ROWS: usize = 4;
    pub const PARAMS_OUT: usize = 8;
    pub const WIDE_ROWS: usize = 6;
    pub const WIDE_OUT: usize = 8;
    pub const TILE_MIN: usize = 4;
    pub const NARROW_ROWS: usize = 32;
    pub const PARAMS_FEW_OUT: usize = 16;
}
/// Output elements per tile of the product kernel (four AVX-512 registers of f64, or two AVX2
/// ones; for f32 the tiles are twice as wide, the same registers).
const TILE_OUT: usize = tiles::TILE_OUT;
/// Samples per tile of the product kernel: each loaded weight vector is used this many times.
const TILE_ROWS: usize = tiles::TILE_ROWS;
/// Input rows per tile of the weight gradient, and its output elements per tile.
const PARAMS_ROWS: usize = tiles::PARAMS_ROWS;
const PARAMS_OUT: usize = tiles::PARAMS_OUT;
/// The f64 weight gradient's wider tile: rows and outputs.
const WIDE_ROWS: usize = tiles::WIDE_ROWS;
const WIDE_OUT: usize = tiles::WIDE_OUT;
/// Samples per block of the weight gradient (by measurement: 64 a little faster than 32 or the
/// whole batch of 128, docs/performance.md).
const PARAMS_SAMPLES: usize = 64;
/// The narrowest tile: outputs past the last one are the narrow path's.
const TILE_MIN: usize = tiles::TILE_MIN;
/// Input rows of the narrow weight gradient computed together (`NARROW_ROWS / lanes` vector
/// sums in flight).
const NARROW_ROWS: usize = tiles::NARROW_ROWS;
/// Output elements of a one- or two-row weight-gradient tile.
const PARAMS_FEW_OUT: usize = tiles::PARAMS_FEW_OUT;

/// Samples computed together for the outputs past the last full tile (all outputs of a narrow
/// layer such as the critic's last).
const NARROW_SAMPLES: usize = 16;

/// What a product's store does to each finished sum (a const parameter, so that each kernel is
/// compiled for one of them): nothing, the hidden layers' ReLU, or the backward pass's ReLU mask
/// (zero where `mask`, the layer's input laid out like the output, is ≤ 0). Applied while the
/// tile is still in registers, instead of another pass over the output.
const POST_NONE: u8 = 0;
const POST_RELU: u8 = 1;
const POST_MASK: u8 = 2;

/// Stores `vals` at `y[o..o + N]` through `P`.
#[inline(always)]
fn store<F: Float, const P: u8, const N: usize>(y: &mut [F], o: usize, vals: &[F; N], mask: &[F]) {
    let dst: &mut [F; N] = (&mut y[o..o + N]).try_into().expect("tile");
    match P {
        POST_RELU => {
            for (d, &v) in dst.iter_mut().zip(vals) {
                *d = v.max(F::ZERO);
            }
        }
        POST_MASK => {
            let mk: &[F; N] = mask[o..o + N].try_into().expect("tile");
            for ((d, &v), &a) in dst.iter_mut().zip(vals).zip(mk) {
                *d = if a <= F::ZERO { F::ZERO } else { v };
            }
        }
        _ => dst.copy_from_slice(vals),
    }
}

/// The inner loop of the product tiles: for `i` in `0..len` ascending and every lane,
/// `acc[r][t] = fma(rows[r][i], b[i·b_step + t], acc[r][t])`. Each accumulator is one output
/// element, so its terms are added in ascending `i` whatever `R` and `T` are; the lanes `t` are
/// independent, which is what the compiler vectorises.
///
/// The one place the core allows `unsafe` (ARCHITECTURE.md, invariants): the loop reads
/// without bounds checks, after asserting once that every read is in bounds. With checks, the
/// loop carried three compare-and-branch pairs beside 12 FMAs on an AVX2 CPU, and the product
/// kernel ran 14 % slower (docs/performance.md, session 9); no safe formulation tried removed
/// them. Unchecked reads change which instructions run, never a value or an order.
#[inline(always)]
#[allow(unsafe_code)]
fn fma_tile<F: Float, const R: usize, const T: usize>(rows: [&[F]; R], b: &[F], b_step: usize, acc: &mut [[F; T]; R]) {
    let len = rows[0].len();
    if len == 0 {
        return;
    }
    // Every row has `len` values, and the last weight vector read, b[(len − 1)·b_step ..][..T],
    // lies inside `b` (checked arithmetic: an overflow fails the assertion instead of wrapping).
    assert!(rows.iter().all(|r| r.len() == len));
    let last = (len - 1).checked_mul(b_step).and_then(|o| o.checked_add(T));
    assert!(last.is_some_and(|end| end <= b.len()));
    for i in 0..len {
        // SAFETY: i < len, so i·b_step + T ≤ (len − 1)·b_step + T ≤ b.len() (asserted above),
        // and i < rows[r].len() for every r (asserted above). `[F; T]` has the alignment of `F`.
        let bv: &[F; T] = unsafe { &*b.as_ptr().add(i * b_step).cast::<[F; T]>() };
        // Each row's scalar is read inside the row loop: reading the `R` scalars as one array
        // lets LLVM vectorise across rows with gathers, which is much slower.
        for (row, xs) in acc.iter_mut().zip(&rows) {
            // SAFETY: as above, i < len = xs.len().
            let av = unsafe { *xs.get_unchecked(i) };
            for (acc_v, &bv) in row.iter_mut().zip(bv) {
                *acc_v = av.mul_add(bv, *acc_v);
            }
        }
    }
}

/// The fixed operands of one product: `m` (`n_out × n_in` column-major), the initial values of
/// the sums (the bias, or none for zero) and the store's mask (empty unless `P` is `POST_MASK`).
#[derive(Clone, Copy)]
struct Product<'a, F> {
    m: &'a [F],
    init: Option<&'a [F]>,
    mask: &'a [F],
    n_in: usize,
    n_out: usize,
}

/// One `R × T` block of the product: samples `s0..s0 + R`, outputs `j0..j0 + T`.
#[inline(always)]
fn product_tile<F: Float, const P: u8, const R: usize, const T: usize>(
    p: Product<'_, F>,
    x: &[F],
    y: &mut [F],
    s0: usize,
    j0: usize,
) {
    let Product { m, init, mask, n_in, n_out } = p;
    let mut acc = [[F::ZERO; T]; R];
    if let Some(b) = init {
        for row in acc.iter_mut() {
            row.copy_from_slice(&b[j0..j0 + T]);
        }
    }
    let rows: [&[F]; R] = std::array::from_fn(|r| &x[(s0 + r) * n_in..(s0 + r + 1) * n_in]);
    fma_tile(rows, &m[j0..], n_out, &mut acc);
    for (r, row) in acc.iter().enumerate() {
        store::<F, P, T>(y, (s0 + r) * n_out + j0, row, mask);
    }
}

/// Samples `s0..s0 + R` of the product for every output in full tiles (`T` wide, then
/// `TILE_MIN` wide); returns the first output past them.
#[inline(always)]
fn product_rows<F: Float, const P: u8, const R: usize>(p: Product<'_, F>, x: &[F], y: &mut [F], s0: usize) -> usize {
    let n_out = p.n_out;
    let mut j0 = 0;
    if F::WIDE {
        while j0 + 2 * TILE_OUT <= n_out {
            product_tile::<F, P, R, { 2 * TILE_OUT }>(p, x, y, s0, j0);
            j0 += 2 * TILE_OUT;
        }
    }
    while j0 + TILE_OUT <= n_out {
        product_tile::<F, P, R, TILE_OUT>(p, x, y, s0, j0);
        j0 += TILE_OUT;
    }
    while j0 + TILE_MIN <= n_out {
        product_tile::<F, P, R, TILE_MIN>(p, x, y, s0, j0);
        j0 += TILE_MIN;
    }
    j0
}

/// The one product kernel: `y[:, s] = init + Σ_k x[k, s]·m[:, k]` for each sample `s`, with
/// `m` an `n_out × n_in` column-major matrix and `init` the bias (or zero). Each output element
/// starts from `init` and takes one fused multiply-add per term, in ascending `k`; tiles only
/// decide which elements are computed together, never the order of one element's sum.
// Never inlined: inlined into `Mlp::backward_impl` beside the weight gradient, LLVM spilled the
// tiles' accumulators (the learner ran at 40 % of its speed).
#[inline(never)]
#[allow(clippy::too_many_arguments)]
fn product_kernel<F: Float, const P: u8>(
    m: &[F],
    init: Option<&[F]>,
    mask: &[F],
    x: &[F],
    y: &mut [F],
    n_in: usize,
    n_out: usize,
    batch: usize,
) {
    assert_eq!(m.len(), n_in * n_out);
    assert_eq!(x.len(), n_in * batch);
    assert_eq!(y.len(), n_out * batch);
    if let Some(b) = init {
        assert_eq!(b.len(), n_out);
    }
    let p = Product { m, init, mask, n_in, n_out };
    let mut full_j = 0;
    let mut s0 = 0;
    while s0 < batch {
        let left = batch - s0;
        let ns = if left >= TILE_ROWS { TILE_ROWS } else { 1 << left.ilog2() };
        full_j = match ns {
            TILE_ROWS => product_rows::<F, P, TILE_ROWS>(p, x, y, s0),
            4 => product_rows::<F, P, 4>(p, x, y, s0),
            2 => product_rows::<F, P, 2>(p, x, y, s0),
            _ => product_rows::<F, P, 1>(p, x, y, s0),
        };
        s0 += ns;
    }
    if full_j == n_out {
        return;
    }
    narrow_outputs::<F, P>(p, x, y, full_j, batch);
}

/// Outputs `full_j..n_out` of [`product_kernel`] (fewer than `TILE_MIN`), in the same order:
/// `NARROW_SAMPLES` samples at a time as independent scalar sums, enough to keep both FMA units
/// busy. (Transposing the inputs so that one weight multiplies a vector of samples was slower:
/// the transposition cost more than the arithmetic, docs/performance.md.)
fn narrow_outputs<F: Float, const P: u8>(p: Product<'_, F>, x: &[F], y: &mut [F], full_j: usize, batch: usize) {
    let Product { m, init, mask, n_in, n_out } = p;
    let mut s0 = 0;
    while s0 + NARROW_SAMPLES <= batch {
        let xs: [&[F]; NARROW_SAMPLES] = std::array::from_fn(|r| &x[(s0 + r) * n_in..(s0 + r + 1) * n_in]);
        for j in full_j..n_out {
            let mut acc = [init.map_or(F::ZERO, |b| b[j]); NARROW_SAMPLES];
            for k in 0..n_in {
                let wv = m[k * n_out + j];
                for (a, xr) in acc.iter_mut().zip(&xs) {
                    *a = xr[k].mul_add(wv, *a);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                store::<F, P, 1>(y, (s0 + r) * n_out + j, &[*a], mask);
            }
        }
        s0 += NARROW_SAMPLES;
    }
    for s in s0..batch {
        let xr = &x[s * n_in..(s + 1) * n_in];
        for j in full_j..n_out {
            let mut a = init.map_or(F::ZERO, |b| b[j]);
            for (k, &xv) in xr.iter().enumerate() {
                a = xv.mul_add(m[k * n_out + j], a);
            }
            store::<F, P, 1>(y, s * n_out + j, &[a], mask);
        }
    }
}

/// `target ← (1 − τ)·target + τ·source`, element by element, in `F` (`τ` rounded to `F` first,
/// then `1 − τ` in `F`): the Polyak step of [`Mlp::polyak_from`], for any parameter vector (the
/// trainer's average of the actor uses it too).
pub fn polyak<F: Float>(target: &mut [F], source: &[F], tau: f64) {
    let tau = F::from_f64(tau);
    let keep = F::ONE - tau;
    for (t, &s) in target.iter_mut().zip(source) {
        *t = keep * *t + tau * s;
    }
}

/// `y[:, s] = b + Σ_k x[k, s]·W[:, k]` for each sample `s`: from `b`, one fused multiply-add per
/// input, ascending `k`.
pub fn dense_forward<F: Float>(w: &[F], b: &[F], x: &[F], y: &mut [F], n_in: usize, n_out: usize, batch: usize) {
    product_kernel::<F, POST_NONE>(w, Some(b), &[], x, y, n_in, n_out, batch);
}

/// [`dense_forward`] followed by `max(·, 0)` on every output (the hidden layers).
pub fn dense_forward_relu<F: Float>(w: &[F], b: &[F], x: &[F], y: &mut [F], n_in: usize, n_out: usize, batch: usize) {
    product_kernel::<F, POST_RELU>(w, Some(b), &[], x, y, n_in, n_out, batch);
}

/// One `R × T` block of the weight gradient: input rows `k0..k0 + R`, outputs `j0..j0 + T`, each
/// element starting from what `dw` holds (`add`) or +0 and taking one fused multiply-add per
/// sample, ascending. With `BIAS`, the block also sums the same outputs' bias gradient
/// `db[j0..j0 + T] (+)= Σ_s dy[j, s]` (plain additions, ascending `s`) from the `dy` values it
/// has loaded anyway: the callers pass it for one row block per output block.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn params_tile<F: Float, const R: usize, const T: usize, const BIAS: bool>(
    add: bool,
    x: &[F],
    dy: &[F],
    dw: &mut [F],
    db: &mut [F],
    k0: usize,
    j0: usize,
    n_in: usize,
    n_out: usize,
    batch: usize,
) {
    let mut acc = [[F::ZERO; T]; R];
    let mut bacc = [F::ZERO; T];
    if add {
        for (r, row) in acc.iter_mut().enumerate() {
            row.copy_from_slice(&dw[(k0 + r) * n_out + j0..(k0 + r) * n_out + j0 + T]);
        }
        if BIAS {
            bacc.copy_from_slice(&db[j0..j0 + T]);
        }
    }
    // One sample at a time: its inputs and output gradient sliced once (to fixed-size arrays), so
    // that the loop has no bounds checks; indexed per row, not iterated (see `fma_tile`).
    for (xs, ds) in x.chunks_exact(n_in).zip(dy.chunks_exact(n_out)).take(batch) {
        let d: &[F; T] = ds[j0..j0 + T].try_into().expect("tile");
        let xs: &[F; R] = xs[k0..k0 + R].try_into().expect("tile");
        for (r, row) in acc.iter_mut().enumerate() {
            let xv = xs[r];
            for (a, &dv) in row.iter_mut().zip(d) {
                *a = xv.mul_add(dv, *a);
            }
        }
        if BIAS {
            for (b, &dv) in bacc.iter_mut().zip(d) {
                *b += dv;
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        dw[(k0 + r) * n_out + j0..(k0 + r) * n_out + j0 + T].copy_from_slice(row);
    }
    if BIAS {
        db[j0..j0 + T].copy_from_slice(&bacc);
    }
}

/// [`params_tile`] with `BIAS` chosen at run time (one call per block, not per sample).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn params_tile_bias<F: Float, const R: usize, const T: usize>(
    bias: bool,
    add: bool,
    x: &[F],
    dy: &[F],
    dw: &mut [F],
    db: &mut [F],
    k0: usize,
    j0: usize,
    n_in: usize,
    n_out: usize,
    batch: usize,
) {
    if bias {
        params_tile::<F, R, T, true>(add, x, dy, dw, db, k0, j0, n_in, n_out, batch);
    } else {
        params_tile::<F, R, T, false>(add, x, dy, dw, db, k0, j0, n_in, n_out, batch);
    }
}

/// Input rows `k0..k0 + R` of the weight gradient for every output in full tiles, and with
/// `bias` the full tiles' bias gradient.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn params_rows<F: Float, const R: usize>(
    bias: bool,
    add: bool,
    x: &[F],
    dy: &[F],
    dw: &mut [F],
    db: &mut [F],
    k0: usize,
    n_in: usize,
    n_out: usize,
    batch: usize,
) {
    let mut j0 = 0;
    // One or two rows: `PARAMS_FEW_OUT` outputs at a time (64 on AVX-512, 16 on AVX2), so that
    // at least eight vector sums are in flight without spilling (on AVX2, 64 outputs of two rows
    // needed all 16 registers for the sums alone: the actor's 3 → 64 weight gradient took 4.4
    // µs, 2.7 with 16).
    if R <= 2 {
        while j0 + PARAMS_FEW_OUT <= n_out {
            params_tile_bias::<F, R, { PARAMS_FEW_OUT }>(bias, add, x, dy, dw, db, k0, j0, n_in, n_out, batch);
            j0 += PARAMS_FEW_OUT;
        }
    }
    // f32: the same registers hold twice the elements.
    if F::WIDE {
        while j0 + 2 * PARAMS_OUT <= n_out {
            params_tile_bias::<F, R, { 2 * PARAMS_OUT }>(bias, add, x, dy, dw, db, k0, j0, n_in, n_out, batch);
            j0 += 2 * PARAMS_OUT;
        }
    }
    while j0 + PARAMS_OUT <= n_out {
        params_tile_bias::<F, R, PARAMS_OUT>(bias, add, x, dy, dw, db, k0, j0, n_in, n_out, batch);
        j0 += PARAMS_OUT;
    }
}

/// Outputs `j0..j0 + T` of the weight gradient for every input row, `R` rows at a time (fewer
/// for the last rows, whose block, having registers to spare, also sums the bias gradient).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn params_cols<F: Float, const R: usize, const T: usize>(
    add: bool,
    x: &[F],
    dy: &[F],
    dw: &mut [F],
    db: &mut [F],
    j0: usize,
    n_in: usize,
    n_out: usize,
    batch: usize,
) {
    let mut k0 = 0;
    while k0 < n_in {
        let left = n_in - k0;
        let nk = if left >= R { R } else { 1 << left.ilog2() };
        let last = k0 + nk == n_in;
        match nk {
            _ if nk == R => params_tile_bias::<F, R, T>(last, add, x, dy, dw, db, k0, j0, n_in, n_out, batch),
            4 => params_tile_bias::<F, 4, T>(last, add, x, dy, dw, db, k0, j0, n_in, n_out, batch),
            2 => params_tile_bias::<F, 2, T>(last, add, x, dy, dw, db, k0, j0, n_in, n_out, batch),
            _ => params_tile_bias::<F, 1, T>(last, add, x, dy, dw, db, k0, j0, n_in, n_out, batch),
        }
        k0 += nk;
    }
}

/// Where the weight-gradient sums start.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GradInit {
    /// From what the buffers hold: the gradient is added to them.
    Add,
    /// From +0.0, whatever the buffers hold: the same bits as zeroing them first and adding,
    /// without the zeroing pass.
    Overwrite,
}

/// Weight and bias gradients: `dW[j, k] (+)= Σ_s x[k, s]·dy[j, s]` (one fused multiply-add per
/// sample, ascending `s`) and `db (+)= Σ_s dy[:, s]` (plain additions, ascending `s`), each sum
/// starting from what `dw`/`db` hold or from +0.0 as `init` says.
#[inline(never)]
#[allow(clippy::too_many_arguments)]
pub fn dense_backward_params<F: Float>(
    init: GradInit,
    x: &[F],
    dy: &[F],
    dw: &mut [F],
    db: &mut [F],
    n_in: usize,
    n_out: usize,
    batch: usize,
) {
    assert_eq!(x.len(), n_in * batch);
    assert_eq!(dy.len(), n_out * batch);
    assert_eq!(dw.len(), n_in * n_out);
    assert_eq!(db.len(), n_out);
    let add = init == GradInit::Add;
    let full_j = n_out - n_out % PARAMS_OUT;
    if n_in >= PARAMS_ROWS {
        // In blocks of `PARAMS_SAMPLES` samples, each sum continuing from what the block before
        // left in `dw`/`db` (so still ascending `s`); within a block one output tile at a time
        // across every input row, so that the tile's `dy` columns stay in L1 while the row
        // tiles stream `x` past them (row tiles outer re-read all of `dy` from L2 for every row
        // tile, and the loads, not the FMAs, bounded the loop).
        let mut s0 = 0;
        while s0 < batch {
            let nb = PARAMS_SAMPLES.min(batch - s0);
            let (xb, dyb) = (&x[s0 * n_in..(s0 + nb) * n_in], &dy[s0 * n_out..(s0 + nb) * n_out]);
            let add = add || s0 > 0;
            let mut j0 = 0;
            if F::WIDE {
                while j0 + 2 * PARAMS_OUT <= n_out {
                    params_cols::<F, PARAMS_ROWS, { 2 * PARAMS_OUT }>(add, xb, dyb, dw, db, j0, n_in, n_out, nb);
                    j0 += 2 * PARAMS_OUT;
                }
            } else {
                while j0 + WIDE_OUT <= n_out {
                    params_cols::<F, WIDE_ROWS, WIDE_OUT>(add, xb, dyb, dw, db, j0, n_in, n_out, nb);
                    j0 += WIDE_OUT;
                }
            }
            while j0 + PARAMS_OUT <= n_out {
                params_cols::<F, PARAMS_ROWS, PARAMS_OUT>(add, xb, dyb, dw, db, j0, n_in, n_out, nb);
                j0 += PARAMS_OUT;
            }
            s0 += nb;
        }
    } else {
        // Full output tiles, PARAMS_ROWS input rows at a time (fewer for the last rows).
        let mut k0 = 0;
        while k0 < n_in {
            let left = n_in - k0;
            let nk = if left >= PARAMS_ROWS { PARAMS_ROWS } else { 1 << left.ilog2() };
            let last = k0 + nk == n_in;
            match nk {
                8 => params_rows::<F, 8>(last, add, x, dy, dw, db, k0, n_in, n_out, batch),
                4 => params_rows::<F, 4>(last, add, x, dy, dw, db, k0, n_in, n_out, batch),
                2 => params_rows::<F, 2>(last, add, x, dy, dw, db, k0, n_in, n_out, batch),
                _ => params_rows::<F, 1>(last, add, x, dy, dw, db, k0, n_in, n_out, batch),
            }
            k0 += nk;
        }
    }
    // The outputs past the last full tile (all of them for a narrow layer): computed together
    // across up to NARROW_ROWS input rows, whose values are contiguous within a sample, so that a
    // full block keeps NARROW_ROWS / lanes independent vector sums in flight.
    for j in full_j..n_out {
        let mut k0 = 0;
        while k0 < n_in {
            let nk = NARROW_ROWS.min(n_in - k0);
            let mut acc = [F::ZERO; NARROW_ROWS];
            if add {
                for (r, a) in acc[..nk].iter_mut().enumerate() {
                    *a = dw[(k0 + r) * n_out + j];
                }
            }
            if nk == NARROW_ROWS {
                for s in 0..batch {
                    let dv = dy[s * n_out + j];
                    let xs: &[F; NARROW_ROWS] = x[s * n_in + k0..s * n_in + k0 + NARROW_ROWS].try_into().expect("tile");
                    for (a, &xv) in acc.iter_mut().zip(xs) {
                        *a = xv.mul_add(dv, *a);
                    }
                }
            } else {
                for s in 0..batch {
                    let dv = dy[s * n_out + j];
                    for (a, &xv) in acc[..nk].iter_mut().zip(&x[s * n_in + k0..s * n_in + k0 + nk]) {
                        *a = xv.mul_add(dv, *a);
                    }
                }
            }
            for (r, a) in acc[..nk].iter().enumerate() {
                dw[(k0 + r) * n_out + j] = *a;
            }
            k0 += nk;
        }
    }
    // The bias gradient of the outputs the tiles did not cover (all of them without input rows).
    let bias_from = if n_in == 0 { 0 } else { full_j };
    bias_columns(add, dy, db, bias_from, n_out, batch);
}

/// `db[j] (+)= Σ_s dy[j, s]` for the outputs `j_from..n_out`: plain additions in ascending `s`,
/// from what `db` holds (`add`) or +0.
fn bias_columns<F: Float>(add: bool, dy: &[F], db: &mut [F], j_from: usize, n_out: usize, batch: usize) {
    let rest = &mut db[j_from..];
    if !add {
        rest.fill(F::ZERO);
    }
    for ds in dy.chunks_exact(n_out).take(batch) {
        for (g, &v) in rest.iter_mut().zip(&ds[j_from..]) {
            *g += v;
        }
    }
}

/// Input gradient `dx[:, s] = Σ_j dy[j, s]·Wᵀ[:, j]`: from 0, one fused multiply-add per output
/// `j`, ascending; `wt` is `W` transposed (`in × out` column-major, i.e. row `j` of `W`
/// contiguous).
pub fn dense_backward_input<F: Float>(wt: &[F], dy: &[F], dx: &mut [F], n_in: usize, n_out: usize, batch: usize) {
    product_kernel::<F, POST_NONE>(wt, None, &[], dy, dx, n_out, n_in, batch);
}

/// [`dense_backward_input`] through the ReLU below: `dx` is set to 0 wherever `x` (the layer's
/// input, `n_in × batch`, the ReLU's output) is ≤ 0.
pub fn dense_backward_input_relu<F: Float>(
    wt: &[F],
    dy: &[F],
    x: &[F],
    dx: &mut [F],
    n_in: usize,
    n_out: usize,
    batch: usize,
) {
    assert_eq!(x.len(), n_in * batch);
    product_kernel::<F, POST_MASK>(wt, None, x, dy, dx, n_out, n_in, batch);
}

/// One row `k` of the input gradient, `dx[k, s] = Σ_j dy[j, s]·W[j, k]`, in the same order as
/// [`dense_backward_input`] (so the same bits as its row `k`): `w_col` is column `k` of `W`,
/// contiguous in the column-major weights.
pub fn dense_backward_input_row<F: Float>(w_col: &[F], dy: &[F], dx_row: &mut [F], n_out: usize, batch: usize) {
    product_kernel::<F, POST_NONE>(w_col, None, &[], dy, dx_row, n_out, 1, batch);
}

/// `dst.extend_from_slice(src)` for the short runs of the learner's glue (an observation, an
/// action: a few floats per sample), copied inline for up to 8 floats: `extend_from_slice` of a
/// run whose length is not known at compile time calls `memcpy`, and hundreds of such calls per
/// update cost more than the copies (docs/performance.md).
#[inline(always)]
pub fn extend_short<F: Copy>(dst: &mut Vec<F>, src: &[F]) {
    fn fixed<F: Copy, const N: usize>(dst: &mut Vec<F>, src: &[F]) {
        let a: &[F; N] = src.try_into().expect("length matched");
        dst.extend_from_slice(a);
    }
    match src.len() {
        1 => dst.push(src[0]),
        2 => fixed::<F, 2>(dst, src),
        3 => fixed::<F, 3>(dst, src),
        4 => fixed::<F, 4>(dst, src),
        5 => fixed::<F, 5>(dst, src),
        6 => fixed::<F, 6>(dst, src),
        7 => fixed::<F, 7>(dst, src),
        8 => fixed::<F, 8>(dst, src),
        _ => dst.extend_from_slice(src),
    }
}

/// Number of parameters of a network with these sizes (whatever its precision).
pub fn param_count(sizes: &[usize]) -> usize {
    sizes.windows(2).map(|p| p[0] * p[1] + p[1]).sum()
}

impl Mlp {
    /// Number of parameters of a network with these sizes ([`param_count`]).
    pub fn param_count(sizes: &[usize]) -> usize {
        param_count(sizes)
    }
}

impl<F: Float> Mlp<F> {
    /// A network initialised from its own stream: hidden layers `U(±1/√fan_in)` (weights and
    /// biases), the output layer `U(±3e-3)` as in Lillicrap et al. (2016); each draw is an f64,
    /// rounded to `F`.
    pub fn new(sizes: Vec<usize>, output: OutputActivation, rng: &mut Stream) -> Mlp<F> {
        assert!(sizes.len() >= 2, "an MLP needs an input and an output size");
        let mut params = Vec::with_capacity(param_count(&sizes));
        let n_layers = sizes.len() - 1;
        for l in 0..n_layers {
            let (n_in, n_out) = (sizes[l], sizes[l + 1]);
            let bound = if l + 1 == n_layers { 3e-3 } else { 1.0 / libm::sqrt(n_in as f64) };
            for _ in 0..(n_in * n_out + n_out) {
                params.push(F::from_f64(rng.uniform_in(-bound, bound)));
            }
        }
        Mlp { sizes, output, params: DVector::from_vec(params) }
    }

    /// Floats per input sample (`sizes[0]`).
    pub fn n_in(&self) -> usize {
        self.sizes[0]
    }

    /// Floats per output sample (the last of `sizes`).
    pub fn n_out(&self) -> usize {
        *self.sizes.last().expect("non-empty")
    }

    /// Offset of layer `l`'s weights in `params`.
    fn offset(&self, l: usize) -> usize {
        self.sizes[..l + 1].windows(2).map(|p| p[0] * p[1] + p[1]).sum()
    }

    /// Forward a batch (`n_in × batch` column-major) and keep the tape for backward.
    pub fn forward(&self, x: &[F], batch: usize) -> Tape<F> {
        let mut tape = Tape::default();
        self.forward_into(x, batch, &mut tape);
        tape
    }

    /// [`Mlp::forward`] into an existing tape, reusing its buffers (the same numbers).
    pub fn forward_into(&self, x: &[F], batch: usize, tape: &mut Tape<F>) {
        let p = self.params.as_slice();
        let n_layers = self.sizes.len() - 1;
        tape.batch = batch;
        tape.acts.resize_with(n_layers + 1, Vec::new);
        tape.acts[0].clear();
        tape.acts[0].extend_from_slice(x);
        let mut off = 0;
        for l in 0..n_layers {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let w = &p[off..off + n_in * n_out];
            let b = &p[off + n_in * n_out..off + n_in * n_out + n_out];
            off += n_in * n_out + n_out;
            let (done, rest) = tape.acts.split_at_mut(l + 1);
            let y = &mut rest[0];
            // Every element is overwritten by the kernel.
            y.resize(n_out * batch, F::ZERO);
            if l + 1 < n_layers {
                dense_forward_relu(w, b, &done[l], y, n_in, n_out, batch);
            } else {
                dense_forward(w, b, &done[l], y, n_in, n_out, batch);
            }
            if l + 1 == n_layers && self.output == OutputActivation::Tanh {
                F::tanh_in_place(y);
            }
        }
    }

    /// Forward one observation and return the first output. The environments' side of the
    /// network: the observation is f64 and rounded to `F` (nothing changes for f64), the output
    /// widened back to f64 (exact).
    pub fn forward_one(&self, x: &[f64]) -> f64 {
        self.forward_one_outputs(x)[0]
    }

    /// [`Mlp::forward_one`] with every output (IASA's actor has two), widened to f64.
    pub fn forward_one_outputs(&self, x: &[f64]) -> Vec<f64> {
        let x: Vec<F> = x.iter().map(|&v| F::from_f64(v)).collect();
        self.forward(&x, 1).output().iter().map(|v| v.to_f64()).collect()
    }

    /// Backpropagate `d_out` (gradient of the loss w.r.t. the network output, `n_out × batch`)
    /// through the tape: adds the parameter gradient to `grad` (if given) and, if asked, returns
    /// the input gradient (`n_in × batch`).
    pub fn backward(
        &self,
        tape: &Tape<F>,
        d_out: &[F],
        grad: Option<&mut [F]>,
        want_input_grad: bool,
    ) -> Option<Vec<F>> {
        let mut scratch = BackwardScratch::default();
        self.backward_into(tape, d_out, grad, want_input_grad, &mut scratch).map(<[F]>::to_vec)
    }

    /// [`Mlp::backward`] with reused buffers; the input gradient, if asked, lives in `scratch`.
    pub fn backward_into<'s>(
        &self,
        tape: &Tape<F>,
        d_out: &[F],
        grad: Option<&mut [F]>,
        want_input_grad: bool,
        scratch: &'s mut BackwardScratch<F>,
    ) -> Option<&'s [F]> {
        let input = if want_input_grad { InputGrad::All } else { InputGrad::None };
        self.backward_impl(tape, d_out, grad, true, input, scratch)
    }

    /// The parameter gradient alone, written into `grad` (`params.len()` long; what it held is
    /// ignored): the same bits as [`Mlp::backward_into`] into a zeroed buffer, without zeroing.
    pub fn backward_params_into(&self, tape: &Tape<F>, d_out: &[F], grad: &mut [F], scratch: &mut BackwardScratch<F>) {
        assert_eq!(grad.len(), self.params.len(), "a gradient buffer of the network's length");
        self.backward_impl(tape, d_out, Some(grad), false, InputGrad::None, scratch);
    }

    /// Only row `k` of the input gradient (`batch` values, the same bits as row `k` of
    /// [`Mlp::backward_into`]'s), without parameter gradients: what the actor step needs of the
    /// critic (the action's row), at a fraction of the first layer's cost.
    pub fn backward_input_row_into<'s>(
        &self,
        tape: &Tape<F>,
        d_out: &[F],
        k: usize,
        scratch: &'s mut BackwardScratch<F>,
    ) -> &'s [F] {
        assert!(k < self.n_in(), "input row {k} of a network with {} inputs", self.n_in());
        self.backward_impl(tape, d_out, None, true, InputGrad::Row(k), scratch).expect("an input row was asked for")
    }

    fn backward_impl<'s>(
        &self,
        tape: &Tape<F>,
        d_out: &[F],
        mut grad: Option<&mut [F]>,
        add: bool,
        input: InputGrad,
        scratch: &'s mut BackwardScratch<F>,
    ) -> Option<&'s [F]> {
        let p = self.params.as_slice();
        let n_layers = self.sizes.len() - 1;
        let batch = tape.batch;
        let BackwardScratch { dy: top, dx: grads, row, wt } = scratch;
        top.clear();
        top.extend_from_slice(d_out);
        if self.output == OutputActivation::Tanh {
            for (d, &y) in top.iter_mut().zip(tape.output()) {
                *d *= F::ONE - y * y;
            }
        }
        grads.resize_with(n_layers, Vec::new);
        for l in (0..n_layers).rev() {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            // `dx` is this layer's input gradient, `dy` the one above (the output's at the top).
            let (below, above) = grads.split_at_mut(l + 1);
            let dx = &mut below[l];
            let dy: &[F] = if l + 1 == n_layers { top } else { &above[0] };
            let off = self.offset(l);
            if let Some(g) = grad.as_deref_mut() {
                let (gw, gb) = g[off..off + n_in * n_out + n_out].split_at_mut(n_in * n_out);
                let init = if add { GradInit::Add } else { GradInit::Overwrite };
                dense_backward_params(init, &tape.acts[l], dy, gw, gb, n_in, n_out, batch);
            }
            let w = &p[off..off + n_in * n_out];
            if l == 0 {
                match input {
                    InputGrad::None => return None,
                    InputGrad::Row(k) => {
                        row.resize(batch, F::ZERO);
                        dense_backward_input_row(&w[k * n_out..(k + 1) * n_out], dy, row, n_out, batch);
                        return Some(&scratch.row);
                    }
                    InputGrad::All => {}
                }
            }
            wt.resize(n_in * n_out, F::ZERO);
            // Contiguous writes, strided reads (faster here than the other way round).
            for (j, row) in wt.chunks_exact_mut(n_in).enumerate() {
                for (k, v) in row.iter_mut().enumerate() {
                    *v = w[k * n_out + j];
                }
            }
            // Every element is overwritten by the kernel.
            dx.resize(n_in * batch, F::ZERO);
            if l > 0 {
                // Through the ReLU of the layer below: its output is this layer's input.
                dense_backward_input_relu(wt, dy, &tape.acts[l], dx, n_in, n_out, batch);
            } else {
                dense_backward_input(wt, dy, dx, n_in, n_out, batch);
            }
        }
        Some(&scratch.dx[0])
    }

    /// `self ← (1 − τ)·self + τ·source`, element by element, in `F` (`τ` rounded to `F` first,
    /// then `1 − τ` in `F`). The learner does this inside Adam's loop
    /// ([`crate::adam::Adam::step_scaled_polyak`]); this is the separate pass it is tested against.
    pub fn polyak_from(&mut self, source: &Mlp<F>, tau: f64) {
        polyak(self.params.as_mut_slice(), source.params.as_slice(), tau);
    }

    /// The same network in precision `G`, every parameter converted through f64 (exact when
    /// widening, rounded to nearest when narrowing).
    pub fn to_precision<G: Float>(&self) -> Mlp<G> {
        Mlp {
            sizes: self.sizes.clone(),
            output: self.output,
            params: DVector::from_iterator(self.params.len(), self.params.iter().map(|&v| G::from_f64(v.to_f64()))),
        }
    }
}
