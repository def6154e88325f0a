//! The packed f32 linear kernel `y (+)= x·Wᵀ + b` over rows of tokens, written once for every
//! SIMD level: the weight packing, the bounds checks, the loop over register blocks of outputs
//! and of rows (tails included) and the register-block microkernel live here, generic over a
//! [`LinearLevel`], which contributes only its vector type (lane width), its register-block
//! sizes and its `#[target_feature]` entry.
//!
//! The attention projections (`in_proj`, `out_proj`) and the fusion's 1×1 conv (`merge.0`)
//! all have 128 inputs. Through the `gemm` crate each call repacks the weight and first copies
//! the bias into the output; here the weight is packed once, in blocks of [`BLOCK`] = 16
//! outputs stored input-major (`[out/16][in][16]`), and a register block of `ROWS` tokens ×
//! `VECS` vectors of outputs runs down the inputs, adding the bias as it stores. One register
//! block's slice of the weight stays in L1 while every token of the call goes through it.
//!
//! # The packing is common to the levels
//! The 16-output blocks do not depend on the level: 16 is a whole number of 4-, 8- and 16-lane
//! vectors, so vector `v` of a register block (outputs `v·LANES..`) is a contiguous run of one
//! packed block at every lane width, and the one packed copy a [`crate::linear::Linear`] keeps
//! serves whichever level its `Isa` names (changing the level never repacks). A level's
//! register block covers a whole number of packed blocks (`VECS·LANES` a multiple of 16).
//!
//! # Order of the sums
//! Each output sums its products from zero in input order (one FMA chain), then adds the bias
//! (and, when accumulating, the old value): the order the `gemm` crate uses at these depths, and
//! the same at every level, so every level gives the same outputs (the KITTI disparity came out
//! bit-identical to the `gemm` path's).
//!
//! # bf16: the same driver with a pair-dot step
//! A level's product step is a [`DotStep`]: for f32, the level's vector itself (one input per
//! packed element, `acc = x·w + acc` by FMA); for bf16 (levels with a bf16 dot product, see
//! [`crate::bf16`] for the rounding contract), a pair of inputs per packed element
//! (`u32` = two bf16, the even input low), `acc += x₂ᵢ·w₂ᵢ + x₂ᵢ₊₁·w₂ᵢ₊₁` by one `vdpbf16ps`
//! (AVX512-BF16) or `bfdot` (Arm FEAT_BF16) per vector. The packed layout is the same with
//! pairs for inputs (`[out/16][in/2][16]` pairs: 16 outputs' pair `i` is one 64-byte row, the
//! form `vdpbf16ps` takes), made once by [`PackedWeight::bf16`]; [`linear_bf16_on`] rounds the
//! rows of `x` into pairs ([`Bf16Linear::round_rows`]) in chunks and runs the same loops and
//! microkernel. A bf16 level is a [`LinearLevel`] with `Step` a bf16 pair type and a
//! [`Bf16Linear`] impl.
//!
//! # Adding a level
//! Implement [`LinearLevel`] in the level's module (`x86_64/<level>/linear.rs`,
//! `aarch64/<level>/linear.rs`): `type V`, `ROWS` (≤ [`MAX_ROWS`]) and `VECS` (≤ [`MAX_VECS`])
//! so that `ROWS·VECS` accumulators, `VECS` weight vectors and a broadcast fit the level's
//! registers, `available()`, and `run`, the level's `#[target_feature]` function calling
//! [`drive`]; then add its arm to `Linear::forward_block`'s dispatch.

use std::ops::Range;

use crate::gemm::Accumulate;
use crate::isa::{Bf16Dot, Isa, Level};
use crate::simd::F32Vector;

/// Outputs per packed block of the weight, at every level.
pub const BLOCK: usize = 16;
/// The most tokens per register block a level may ask for (the microkernel's dispatch).
pub(crate) const MAX_ROWS: usize = 6;
/// The most output vectors per register block a level may ask for.
pub(crate) const MAX_VECS: usize = 4;

/// Whether a call may use the packed kernel for `outputs` (whole packed blocks of outputs).
pub fn takes_outputs(outputs: &Range<usize>) -> bool {
    outputs.start.is_multiple_of(BLOCK) && outputs.len().is_multiple_of(BLOCK)
}

/// A `[out, in]` weight in blocks of 16 outputs, input-major: element (o, i) at
/// `data[(o/16)·in·16 + i·16 + o%16]`; for bf16 (`E = u32`), `in` counts pairs of inputs.
#[derive(Debug, Clone)]
pub struct PackedWeight<E = f32> {
    data: Vec<E>,
    /// Packed elements per output: inputs (f32) or pairs of inputs (bf16).
    in_dim: usize,
    out_dim: usize,
    /// The inputs of the layer (`in_dim`, or `2·in_dim` or one less for bf16).
    inputs: usize,
}

impl PackedWeight<u32> {
    /// The weight rounded to bf16 ([`crate::bf16::to_bf16`]) and packed in pairs of inputs (an
    /// odd last input pairs with zero); `None` unless `out_dim` is whole blocks.
    pub fn bf16(weight: &[f32], out_dim: usize, in_dim: usize) -> Option<Self> {
        assert_eq!(weight.len(), out_dim * in_dim, "linear weight size");
        if !out_dim.is_multiple_of(BLOCK) || in_dim == 0 {
            return None;
        }
        let pairs = in_dim.div_ceil(2);
        let input = |o: usize, i: usize| if i < in_dim { weight[o * in_dim + i] } else { 0.0 };
        let mut data = vec![0u32; out_dim * pairs];
        for (b, block) in data.chunks_exact_mut(pairs * BLOCK).enumerate() {
            for (p, lanes) in block.chunks_exact_mut(BLOCK).enumerate() {
                for (lane, v) in lanes.iter_mut().enumerate() {
                    let o = b * BLOCK + lane;
                    *v = crate::bf16::pair(input(o, 2 * p), input(o, 2 * p + 1));
                }
            }
        }
        Some(Self { data, in_dim: pairs, out_dim, inputs: in_dim })
    }
}

impl<E> PackedWeight<E> {
    /// The layer's inputs.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    pub fn outputs(&self) -> usize {
        self.out_dim
    }
}

impl PackedWeight {
    /// `None` unless `out_dim` is whole blocks.
    pub fn new(weight: &[f32], out_dim: usize, in_dim: usize) -> Option<Self> {
        assert_eq!(weight.len(), out_dim * in_dim, "linear weight size");
        if !out_dim.is_multiple_of(BLOCK) || in_dim == 0 {
            return None;
        }
        let mut data = vec![0f32; out_dim * in_dim];
        for (b, block) in data.chunks_exact_mut(in_dim * BLOCK).enumerate() {
            for (i, lanes) in block.chunks_exact_mut(BLOCK).enumerate() {
                for (lane, v) in lanes.iter_mut().enumerate() {
                    *v = weight[(b * BLOCK + lane) * in_dim + i];
                }
            }
        }
        Some(Self { data, in_dim, out_dim, inputs: in_dim })
    }
}

/// One product step of the microkernel: what one packed element holds and how a broadcast
/// token element meets a vector of packed weight elements.
///
/// # Safety
/// As [`F32Vector`]: every method needs the CPU features of its level and is reached from
/// its `#[target_feature]` entry.
pub(crate) trait DotStep {
    /// The accumulator vector (f32 lanes along the outputs).
    type Acc: F32Vector;
    /// One packed element: an f32 input, or a pair of bf16 inputs in a `u32`.
    type E: Copy;
    /// A vector of `Acc::LANES` elements.
    type W: Copy;

    /// `Acc::LANES` packed elements from `p`.
    unsafe fn load_w(p: *const Self::E) -> Self::W;
    /// One token element in every lane.
    unsafe fn splat_x(x: Self::E) -> Self::W;
    /// `acc` plus the lane-wise products of `x` and `w` (an FMA; a pair dot product).
    unsafe fn dot(acc: Self::Acc, x: Self::W, w: Self::W) -> Self::Acc;
}

/// The f32 step: one input per element, one FMA per vector.
impl<V: F32Vector> DotStep for V {
    type Acc = V;
    type E = f32;
    type W = V;

    #[inline(always)]
    unsafe fn load_w(p: *const f32) -> V {
        // SAFETY: the trait's contract.
        unsafe { V::load(p) }
    }

    #[inline(always)]
    unsafe fn splat_x(x: f32) -> V {
        // SAFETY: the trait's contract.
        unsafe { V::splat(x) }
    }

    #[inline(always)]
    unsafe fn dot(acc: V, x: V, w: V) -> V {
        // SAFETY: the trait's contract.
        unsafe { V::mul_add(x, w, acc) }
    }
}

/// A level's packed element type.
pub(crate) type Elem<L> = <<L as LinearLevel>::Step as DotStep>::E;

/// One level's half of the packed linear kernel.
pub(crate) trait LinearLevel: Sized {
    /// The level's f32 vector; its lanes run along the outputs.
    type V: F32Vector;
    /// The product step: `V` itself for f32, a bf16 pair type for a bf16 level.
    type Step: DotStep<Acc = Self::V>;
    /// Tokens per register block (1 ..= [`MAX_ROWS`]).
    const ROWS: usize;
    /// Output vectors per register block (1 ..= [`MAX_VECS`]), `VECS·LANES` a multiple of
    /// [`BLOCK`].
    const VECS: usize;

    /// The level, whose presence on this CPU is the soundness check of [`linear_on`].
    const LEVEL: Level;

    /// Whether this CPU runs the level's kernel: the level, and a bf16 level's dot product.
    fn available() -> bool {
        Isa::detected().has(Self::LEVEL)
    }

    /// [`drive`] compiled with the level's CPU features.
    ///
    /// # Safety
    /// The level's CPU features; [`drive`]'s contract.
    unsafe fn run(call: &Call<'_, Elem<Self>>);

    /// The products of one register block: `R` rows of `x` (`x_stride` apart) times the `V`
    /// weight vectors of the packed block at `w` (see [`weight_offset`]), over `k` inputs, each
    /// sum from zero in input order. The default is the generic loop [`products`]; a level
    /// overrides it where its instructions have a better form for the same sums.
    ///
    /// # Safety
    /// The level's CPU features; R rows of k values at `x`, the V vectors of k inputs at `w`.
    #[inline(always)]
    unsafe fn products<const R: usize, const V: usize>(
        x: *const Elem<Self>,
        x_stride: usize,
        w: *const Elem<Self>,
        k: usize,
    ) -> [[Self::V; V]; R] {
        // SAFETY: forwarded contract.
        unsafe { products::<Self, R, V>(x, x_stride, w, k) }
    }
}

/// A bf16 level's rounding of token rows into pairs (its [`LinearLevel::Step`] takes `u32`
/// pairs of bf16).
pub(crate) trait Bf16Linear: LinearLevel<Step: DotStep<E = u32>> {
    /// Rounds `rows` rows of `k` values of `x` (`x_stride` apart) to bf16 pairs
    /// ([`crate::bf16`]'s contract) into `dst`, rows `k.div_ceil(2)` pairs long, an odd last
    /// input paired with zero.
    fn round_rows(x: &[f32], x_stride: usize, rows: usize, k: usize, dst: &mut [u32]);
}

/// The checked buffers of one [`linear_on`] call (`E`: the packed element).
pub(crate) struct Call<'a, E = f32> {
    p: &'a PackedWeight<E>,
    /// The first packed block of the call's outputs.
    first: usize,
    bias: *const f32,
    outputs: usize,
    rows: usize,
    x: *const E,
    x_stride: usize,
    y: *mut f32,
    y_stride: usize,
    add: bool,
}

/// For `rows` rows of `x` (row stride `x_stride`, in packed elements: inputs for f32, pairs
/// for bf16), writes or adds outputs `outputs` (plus their `bias`) into `y` (row stride
/// `y_stride`) at level `L`. Single-threaded.
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_on<L: LinearLevel>(
    p: &PackedWeight<Elem<L>>,
    outputs: Range<usize>,
    bias: &[f32],
    x: &[Elem<L>],
    x_stride: usize,
    rows: usize,
    y: &mut [f32],
    y_stride: usize,
    acc: Accumulate,
) {
    let (k, n) = (p.in_dim, outputs.len());
    assert!(
        L::available() && takes_outputs(&outputs) && outputs.end <= p.out_dim && bias.len() == n,
        "linear kernel outputs"
    );
    if rows == 0 || n == 0 {
        return;
    }
    assert!(
        x_stride >= k && y_stride >= n && x.len() >= (rows - 1) * x_stride + k && y.len() >= (rows - 1) * y_stride + n,
        "linear kernel buffers"
    );
    let call = Call {
        p,
        first: outputs.start / BLOCK,
        bias: bias.as_ptr(),
        outputs: n,
        rows,
        x: x.as_ptr(),
        x_stride,
        y: y.as_mut_ptr(),
        y_stride,
        add: acc == Accumulate::Add,
    };
    // SAFETY: the level's features checked (`L::available()`); the call's buffers were checked
    // against its outputs and rows just above.
    unsafe { L::run(&call) }
}

/// The signature of [`linear_bf16_on`] at one level.
pub(crate) type LinearBf16Fn =
    fn(&PackedWeight<u32>, Range<usize>, &[f32], &[f32], usize, usize, &mut [f32], usize, Accumulate);

/// The bf16 dispatch point: the pair-dot kernel of a bf16 dot product, where this build has one
/// (AMX has its own tile kernel, `x86_64::amx::linear`).
pub(crate) fn bf16_kernel(dot: Bf16Dot) -> Option<LinearBf16Fn> {
    match dot {
        #[cfg(target_arch = "x86_64")]
        Bf16Dot::Avx512Bf16 => Some(linear_bf16_on::<crate::x86_64::avx512::linear::Avx512Bf16>),
        #[cfg(target_arch = "aarch64")]
        Bf16Dot::NeonBf16 => Some(linear_bf16_on::<crate::aarch64::neon::linear::NeonBf16>),
        _ => None,
    }
}

/// Token rows per chunk of [`linear_bf16_on`]: their pairs (64 KiB at 128 inputs) stay in L2
/// while every output block goes through them.
const BF16_CHUNK: usize = 128;

thread_local! {
    /// The rounded rows of one chunk of [`linear_bf16_on`].
    static PAIRS: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// [`linear_on`] in bf16: rows of f32 `x` (`x_stride` apart, `p.inputs()` values each) rounded
/// to pairs of bf16 in chunks, times the bf16 packed weight, summed in f32. Single-threaded.
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_bf16_on<L: Bf16Linear>(
    p: &PackedWeight<u32>,
    outputs: Range<usize>,
    bias: &[f32],
    x: &[f32],
    x_stride: usize,
    rows: usize,
    y: &mut [f32],
    y_stride: usize,
    acc: Accumulate,
) {
    let (k, pairs, n) = (p.inputs, p.in_dim, outputs.len());
    if rows == 0 || n == 0 {
        return;
    }
    assert!(
        x_stride >= k && y_stride >= n && x.len() >= (rows - 1) * x_stride + k && y.len() >= (rows - 1) * y_stride + n,
        "linear kernel buffers"
    );
    PAIRS.with_borrow_mut(|rounded| {
        rounded.resize(BF16_CHUNK.min(rows) * pairs, 0);
        for r0 in (0..rows).step_by(BF16_CHUNK) {
            let chunk = (rows - r0).min(BF16_CHUNK);
            L::round_rows(&x[r0 * x_stride..], x_stride, chunk, k, &mut rounded[..chunk * pairs]);
            let y = &mut y[r0 * y_stride..];
            linear_on::<L>(p, outputs.clone(), bias, rounded, pairs, chunk, y, y_stride, acc);
        }
    });
}

/// The loops of one call over register blocks: `VECS` output vectors outermost (the weight
/// slice stays in L1), then `ROWS` tokens; the last blocks take what is left of each.
///
/// # Safety
/// The level's CPU features (reached from its `run`); `call` as built by [`linear_on`].
#[inline(always)]
pub(crate) unsafe fn drive<L: LinearLevel>(call: &Call<'_, Elem<L>>) {
    let lanes = <L::V as F32Vector>::LANES;
    let (k, vectors) = (call.p.in_dim, call.outputs / lanes);
    for v0 in (0..vectors).step_by(L::VECS) {
        let vecs = (vectors - v0).min(L::VECS);
        // v0·LANES is a multiple of BLOCK (VECS·LANES is): the start of a packed block.
        let w = call.p.data[(call.first + v0 * lanes / BLOCK) * k * BLOCK..].as_ptr();
        for r0 in (0..call.rows).step_by(L::ROWS) {
            let r = (call.rows - r0).min(L::ROWS);
            // SAFETY: `vecs` vectors of the weight from block first + v0·LANES/16 lie inside the
            // packed data (outputs ≤ out_dim); the bias holds them; rows r0..r0 + r of x and of
            // y columns v0·LANES..(v0 + vecs)·LANES are inside the buffers (checked by
            // `linear_on`); the level's features are the caller's.
            unsafe { dispatch::<L>(call, r, vecs, w, r0, v0 * lanes) };
        }
    }
}

macro_rules! dispatch_rows {
    ($r:expr, $vecs:literal, $args:tt) => {
        match $r {
            1 => block::<L, 1, $vecs> $args,
            2 => block::<L, 2, $vecs> $args,
            3 => block::<L, 3, $vecs> $args,
            4 => block::<L, 4, $vecs> $args,
            5 => block::<L, 5, $vecs> $args,
            6 => block::<L, 6, $vecs> $args,
            _ => unreachable!("register blocks hold 1 to {MAX_ROWS} rows"),
        }
    };
}

/// The register block of `r` rows × `vecs` vectors, with both as constants.
///
/// # Safety
/// As [`block`], with `r ≤ MAX_ROWS` and `vecs ≤ MAX_VECS`.
#[inline(always)]
unsafe fn dispatch<L: LinearLevel>(
    call: &Call<'_, Elem<L>>,
    r: usize,
    vecs: usize,
    w: *const Elem<L>,
    r0: usize,
    col: usize,
) {
    // SAFETY: forwarded contract.
    unsafe {
        match vecs {
            4 => dispatch_rows!(r, 4, (call, w, r0, col)),
            3 => dispatch_rows!(r, 3, (call, w, r0, col)),
            2 => dispatch_rows!(r, 2, (call, w, r0, col)),
            1 => dispatch_rows!(r, 1, (call, w, r0, col)),
            _ => unreachable!("register blocks hold 1 to {MAX_VECS} output vectors"),
        }
    }
}

/// Where input `i` of vector `v` of a register block lies, from the packed block holding the
/// register block's first output (`k` inputs): vector v holds outputs v·LANES.. of the register
/// block, in packed block v·LANES/16 at lane offset v·LANES%16.
#[inline(always)]
pub(crate) fn weight_offset<L: LinearLevel>(v: usize, i: usize, k: usize) -> usize {
    let lanes = <L::V as F32Vector>::LANES;
    (v * lanes / BLOCK * k + i) * BLOCK + v * lanes % BLOCK
}

/// One packed element `i` of a register block's products: `acc[r][v] += x[r][i] · w[v][i]`
/// (one input, or a pair of inputs), the token element broadcast.
///
/// # Safety
/// The level's CPU features; value i of R rows of `x` (`x_stride` apart) and input i of the
/// V weight vectors at `w` (see [`weight_offset`]) inside their buffers.
#[inline(always)]
pub(crate) unsafe fn product_step<L: LinearLevel, const R: usize, const V: usize>(
    acc: &mut [[L::V; V]; R],
    x: *const Elem<L>,
    x_stride: usize,
    w: *const Elem<L>,
    k: usize,
    i: usize,
) {
    // SAFETY: input i of the block's vectors, inside the packed data (the caller's contract).
    let wv: [<L::Step as DotStep>::W; V] =
        std::array::from_fn(|v| unsafe { L::Step::load_w(w.add(weight_offset::<L>(v, i, k))) });
    for (r, acc) in acc.iter_mut().enumerate() {
        // SAFETY: value i of row r < R of `x`, inside the buffer (the caller's contract).
        let xb = unsafe { L::Step::splat_x(*x.add(r * x_stride + i)) };
        for (a, &wv) in acc.iter_mut().zip(&wv) {
            // SAFETY: the level's features.
            *a = unsafe { L::Step::dot(*a, xb, wv) };
        }
    }
}

/// The products of a register block ([`LinearLevel::products`]'s default): from zero, one
/// [`product_step`] per input in input order.
///
/// # Safety
/// As [`LinearLevel::products`].
#[inline(always)]
pub(crate) unsafe fn products<L: LinearLevel, const R: usize, const V: usize>(
    x: *const Elem<L>,
    x_stride: usize,
    w: *const Elem<L>,
    k: usize,
) -> [[L::V; V]; R] {
    // SAFETY: the level's features (the caller's contract).
    let mut acc = [[unsafe { L::V::zero() }; V]; R];
    for i in 0..k {
        // SAFETY: input i < k (the caller's contract).
        unsafe { product_step::<L, R, V>(&mut acc, x, x_stride, w, k, i) };
    }
    acc
}

/// The microkernel: rows `r0..r0 + R` × outputs `col..col + V·LANES` (of `y`, and of the
/// call's bias); `w` points at the packed block holding output `col` of the call.
///
/// # Safety
/// The level's CPU features; the weight vectors, the biases and those rows of `x` (k values)
/// and `y` (columns `col..col + V·LANES`) must lie inside their buffers.
#[inline(always)]
unsafe fn block<L: LinearLevel, const R: usize, const V: usize>(
    call: &Call<'_, Elem<L>>,
    w: *const Elem<L>,
    r0: usize,
    col: usize,
) {
    let lanes = <L::V as F32Vector>::LANES;
    // SAFETY: rows r0.. of `x` and `y` (from column `col`) and biases col.. lie inside their
    // buffers (the caller's contract), so these offsets stay inside them.
    let (x, y, bias) =
        unsafe { (call.x.add(r0 * call.x_stride), call.y.add(r0 * call.y_stride + col), call.bias.add(col)) };
    // SAFETY: `bias` points at the block's V·LANES biases (the caller's contract).
    let b: [L::V; V] = std::array::from_fn(|v| unsafe { L::V::load(bias.add(v * lanes)) });
    // SAFETY: R rows of k values of `x`, the block's V vectors of k inputs at `w` (the
    // caller's contract); the level's features.
    let acc = unsafe { L::products::<R, V>(x, call.x_stride, w, call.p.in_dim) };
    for (r, acc) in acc.iter().enumerate() {
        for (v, &a) in acc.iter().enumerate() {
            // SAFETY: columns col + v·LANES.. of row r < R of `y`, inside the buffer (the
            // caller's contract); the level's features.
            unsafe {
                let out = y.add(r * call.y_stride + v * lanes);
                let base = if call.add { L::V::load(out).add(b[v]) } else { b[v] };
                base.add(a).store(out);
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::testing::noise;

    /// `y (+)= x·Wᵀ + b` in f64.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        weight: &[f32],
        in_dim: usize,
        outputs: Range<usize>,
        bias: &[f32],
        x: &[f32],
        x_stride: usize,
        rows: usize,
        y: &mut [f64],
        y_stride: usize,
    ) {
        for r in 0..rows {
            for (j, o) in outputs.clone().enumerate() {
                let dot: f64 = (0..in_dim).map(|i| x[r * x_stride + i] as f64 * weight[o * in_dim + i] as f64).sum();
                y[r * y_stride + j] += dot + bias[j] as f64;
            }
        }
    }

    /// The signature of [`linear_on`] at one level.
    pub(crate) type LinearFn =
        fn(&PackedWeight, Range<usize>, &[f32], &[f32], usize, usize, &mut [f32], usize, Accumulate);

    /// One random case of the kernel tests, its inputs made from `seed`.
    pub(crate) struct Case {
        out_dim: usize,
        in_dim: usize,
        outputs: Range<usize>,
        rows: usize,
        x_stride: usize,
        y_stride: usize,
        weight: Vec<f32>,
        bias: Vec<f32>,
        x: Vec<f32>,
        /// `y` before the call
        start: Vec<f32>,
    }

    /// (out, in, outputs, rows, x padding, y padding): whole and partial register blocks of
    /// rows (1 to 6 rows left) and of output vectors (1 to 4 of 16 lanes, one 16-output block
    /// of 4 or 8 lanes), strided rows, output ranges not at 0, one input, odd depths, several
    /// chunks of rows in bf16.
    pub(crate) fn cases() -> Vec<Case> {
        let shapes = [
            (384, 128, 0..384, 640, 0, 0),
            (384, 128, 128..384, 13, 128, 128),
            (128, 128, 0..128, 156, 0, 5),
            (48, 7, 16..48, 5, 3, 0),
            (16, 1, 0..16, 1, 0, 0),
            (80, 33, 0..80, 7, 2, 16),
            (32, 3, 16..32, 11, 1, 1),
            (48, 2, 32..48, 2, 0, 0),
            (64, 5, 0..48, 3, 1, 0),
            (112, 9, 16..112, 4, 0, 2),
            (16, 4, 0..16, 17, 0, 0),
        ];
        let case = |(seed, (out_dim, in_dim, outputs, rows, x_pad, y_pad)): (usize, (_, _, Range<usize>, _, _, _))| {
            let seed = seed as u64 * 10;
            let (x_stride, y_stride) = (in_dim + x_pad, outputs.len() + y_pad);
            Case {
                weight: noise(out_dim * in_dim, seed),
                bias: noise(outputs.len(), seed + 1),
                x: noise(rows * x_stride, seed + 2),
                start: noise(rows * y_stride, seed + 3),
                out_dim,
                in_dim,
                outputs,
                rows,
                x_stride,
                y_stride,
            }
        };
        shapes.into_iter().enumerate().map(case).collect()
    }

    /// A level's kernel against the f64 naive sums on random shapes, both accumulation modes.
    pub(crate) fn check_against_naive(linear: LinearFn) {
        for Case { out_dim, in_dim, outputs, rows, x_stride, y_stride, weight, bias, x, start } in cases() {
            let packed = PackedWeight::new(&weight, out_dim, in_dim).expect("whole blocks");
            for acc in [Accumulate::Overwrite, Accumulate::Add] {
                let mut got = start.clone();
                linear(&packed, outputs.clone(), &bias, &x, x_stride, rows, &mut got, y_stride, acc);
                let mut want: Vec<f64> = match acc {
                    Accumulate::Add => start.iter().map(|&v| v as f64).collect(),
                    Accumulate::Overwrite => start
                        .iter()
                        .enumerate()
                        .map(|(i, &v)| if i % y_stride < outputs.len() { 0.0 } else { v as f64 })
                        .collect(),
                };
                naive(&weight, in_dim, outputs.clone(), &bias, &x, x_stride, rows, &mut want, y_stride);
                for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
                    // in_dim products of |x|, |w| ≤ 1 rounded in f32: ≤ in_dim · 2⁻²³ each
                    assert!(
                        (g as f64 - w).abs() <= 1e-6 * (in_dim as f64 + 2.0),
                        "{out_dim}x{in_dim} {outputs:?} {acc:?}: [{i}] {g} vs {w}"
                    );
                }
            }
        }
    }

    /// A bf16 level's kernel against its naive twin (inputs and weights rounded with
    /// [`crate::bf16::round`], f64 sums) on the f32 test's shapes (odd depths, one input, tails
    /// of rows and vectors, strided rows), within [`crate::bf16::sum_tolerance`].
    pub(crate) fn check_bf16_against_naive(linear: LinearBf16Fn) {
        use crate::bf16::{round, sum_tolerance};
        for Case { out_dim, in_dim, outputs, rows, x_stride, y_stride, weight, bias, x, start } in cases() {
            let packed = PackedWeight::bf16(&weight, out_dim, in_dim).expect("whole blocks");
            assert_eq!((packed.inputs(), packed.outputs()), (in_dim, out_dim));
            for acc in [Accumulate::Overwrite, Accumulate::Add] {
                let mut got = start.clone();
                linear(&packed, outputs.clone(), &bias, &x, x_stride, rows, &mut got, y_stride, acc);
                for (i, &g) in got.iter().enumerate() {
                    let (r, j) = (i / y_stride, i % y_stride);
                    if j >= outputs.len() {
                        assert_eq!(g.to_bits(), start[i].to_bits(), "{out_dim}x{in_dim}: column {j} past the outputs");
                        continue;
                    }
                    let o = outputs.start + j;
                    let terms =
                        (0..in_dim).map(|t| round(x[r * x_stride + t]) as f64 * round(weight[o * in_dim + t]) as f64);
                    let old = if acc == Accumulate::Add { start[i] as f64 } else { 0.0 };
                    let (sum, abs) = terms
                        .fold((bias[j] as f64 + old, bias[j].abs() as f64 + old.abs()), |(s, a), t| {
                            (s + t, a + t.abs())
                        });
                    assert!(
                        (g as f64 - sum).abs() <= sum_tolerance(in_dim, abs),
                        "{out_dim}x{in_dim} {outputs:?} {acc:?}: ({r}, {o}) {g} vs {sum}"
                    );
                }
            }
        }
    }

    #[test]
    fn every_bf16_level_matches_its_naive_twin_on_random_shapes() {
        let mut ran = 0;
        for isa in Isa::available() {
            if let Some(linear) = isa.bf16_dot().and_then(bf16_kernel) {
                check_bf16_against_naive(linear);
                ran += 1;
            }
        }
        if ran == 0 {
            eprintln!("skipped: no pair-dot bf16 kernel on this CPU (AVX512-BF16 or FEAT_BF16)");
        }
    }

    #[test]
    fn bf16_packing_pairs_inputs_and_pads_an_odd_one_with_zero() {
        let (out_dim, in_dim) = (16, 3);
        let weight: Vec<f32> = (0..out_dim * in_dim).map(|v| v as f32).collect();
        let p = PackedWeight::bf16(&weight, out_dim, in_dim).expect("whole blocks");
        for o in 0..out_dim {
            assert_eq!(p.data[o], crate::bf16::pair(weight[o * 3], weight[o * 3 + 1]));
            assert_eq!(p.data[16 + o], crate::bf16::pair(weight[o * 3 + 2], 0.0));
        }
        assert!(PackedWeight::bf16(&[0.0; 24], 12, 2).is_none());
    }

    /// Every level of this architecture: its name, whether this CPU runs it, its kernel.
    fn levels() -> Vec<(&'static str, bool, LinearFn)> {
        vec![
            #[cfg(target_arch = "x86_64")]
            ("avx2", crate::x86_64::avx2::available(), linear_on::<crate::x86_64::avx2::linear::Avx2>),
            #[cfg(target_arch = "x86_64")]
            ("avx512", crate::x86_64::avx512::available(), linear_on::<crate::x86_64::avx512::linear::Avx512>),
            #[cfg(target_arch = "aarch64")]
            ("neon", crate::aarch64::neon::available(), linear_on::<crate::aarch64::neon::linear::Neon>),
        ]
    }

    #[test]
    fn every_level_matches_naive_sums_on_random_shapes() {
        for (name, available, linear) in levels() {
            if !available {
                eprintln!("skipped: the {name} level (this CPU lacks it)");
                continue;
            }
            check_against_naive(linear);
        }
    }

    #[test]
    fn every_level_gives_the_same_bits() {
        let (out_dim, in_dim, rows) = (128, 128, 23);
        let weight = noise(out_dim * in_dim, 91);
        let (bias, x) = (noise(out_dim, 92), noise(rows * in_dim, 93));
        let packed = PackedWeight::new(&weight, out_dim, in_dim).expect("whole blocks");
        let mut first: Option<(&str, Vec<f32>)> = None;
        for (name, _, linear) in levels().into_iter().filter(|level| level.1) {
            let mut got = vec![0f32; rows * out_dim];
            linear(&packed, 0..out_dim, &bias, &x, in_dim, rows, &mut got, out_dim, Accumulate::Overwrite);
            match &first {
                None => first = Some((name, got)),
                Some((base, want)) => {
                    assert!(got.iter().zip(want).all(|(g, w)| g.to_bits() == w.to_bits()), "{name} differs from {base}")
                }
            }
        }
    }

    #[test]
    fn refuses_partial_blocks() {
        assert!(PackedWeight::new(&[0.0; 24], 12, 2).is_none());
        assert!(!takes_outputs(&(8..24)) && !takes_outputs(&(0..20)) && takes_outputs(&(16..48)));
    }

    #[test]
    fn packs_blocks_input_major() {
        let (out_dim, in_dim) = (32, 3);
        let weight: Vec<f32> = (0..out_dim * in_dim).map(|v| v as f32).collect();
        let p = PackedWeight::new(&weight, out_dim, in_dim).expect("whole blocks");
        for (o, i) in (0..out_dim).flat_map(|o| (0..in_dim).map(move |i| (o, i))) {
            assert_eq!(p.data[(o / 16) * in_dim * 16 + i * 16 + o % 16], weight[o * in_dim + i], "({o}, {i})");
        }
    }
}
