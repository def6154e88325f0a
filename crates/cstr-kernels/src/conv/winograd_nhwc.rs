//! Channels-last twin of [`super::winograd`]: Winograd F(2×2, 3×3) for the path-fusion
//! convolution (`merge.1`, 128 → 128 channels on the `[2h, w, C]` token plane of every layer),
//! whose products ran as nine shifted GEMMs. Same transforms (`Bᵀ d B`, `G g Gᵀ`, `Aᵀ M A`),
//! but the vector lanes run along the channels, so no lane shuffles are needed.
//!
//! A task is one pair of output rows × a chunk of `CHUNK_TILES` column tiles: transform
//! the chunk's 4×4 input patches (`[ξ][tile][cin]`), sixteen `[tiles × cin] · [cin × cout]`
//! products in the level's register blocks (`[ξ][tile][cout]`), inverse transform into the
//! output with the bias.
//!
//! # A level's half (`Kernel`)
//! The task split, the transforms and the product loops around the register blocks are this
//! module's, for every level. A level gives its vector (lanes along the channels), its
//! register block (`TILE_ROWS` tiles × `CO_VECS` vectors of output channels), the channel
//! multiples it takes, the `#[target_feature]` entry that compiles `task` with its features,
//! and the register-block microkernel: `x86_64::avx512` (6 × 4 vectors of 16), `x86_64::avx2`
//! (6 × 2 of 8; the same channel multiples as AVX-512, so both take the same convolutions and
//! give the same bits), `aarch64::neon` (4 × 4 of 4, lane-indexed `fmla`). To add a level:
//! implement `Kernel` in its module and add its arm to [`kernel`].

use rayon::prelude::*;

use crate::par;

use super::winograd::{XI, XI_PAD, input_transform, output_transform, transform_filters};
use crate::gemm::SharedMut;
use crate::isa::{Isa, Level};
use crate::simd::F32Vector;

/// Column tiles per task: the transformed chunk and its products (192 KiB each at 128
/// channels) stay in L2. A multiple of every level's `TILE_ROWS`.
pub(crate) const CHUNK_TILES: usize = 24;

/// `G g Gᵀ` of every filter as `[ξ][cin][cout]`: one right-hand matrix per frequency.
#[derive(Debug, Clone)]
pub struct Filters {
    cin: usize,
    cout: usize,
    u: Vec<f32>,
}

impl Filters {
    /// From PyTorch `[cout, cin, 3, 3]` weights.
    pub fn new(weight: &[f32], cin: usize, cout: usize) -> Self {
        let u = transform_filters(weight, cin, cout, XI * cin * cout, |xi, co, ci| (xi * cin + ci) * cout + co);
        Self { cin, cout, u }
    }
}

/// A level's channels-last convolution: `conv(x, filters, bias, batch, h, w, out)`, as
/// `conv2d_same_on` computes it.
pub type ConvFn = fn(&[f32], &Filters, &[f32], usize, usize, usize, &mut [f32]);

/// The channels-last kernel of `isa`'s level where it takes `cin → cout` channels (`avx2` and
/// above on x86-64, `neon` on aarch64): the one dispatch point of this family's NHWC kernels.
#[cfg_attr(not(any(target_arch = "x86_64", target_arch = "aarch64")), allow(unused_variables))]
pub fn kernel(isa: Isa, cin: usize, cout: usize) -> Option<ConvFn> {
    #[cfg(target_arch = "x86_64")]
    {
        use crate::x86_64::{avx2, avx512};
        if isa.has(Level::Avx512) {
            return level_kernel::<avx512::winograd_nhwc::Avx512>(cin, cout);
        }
        if isa.has(Level::Avx2) {
            return level_kernel::<avx2::winograd_nhwc::Avx2>(cin, cout);
        }
    }
    #[cfg(target_arch = "aarch64")]
    if isa.has(Level::Neon) {
        return level_kernel::<crate::aarch64::neon::winograd_nhwc::Neon>(cin, cout);
    }
    None
}

/// Level `K`'s kernel where it takes `cin → cout` channels on this CPU.
#[cfg_attr(not(any(target_arch = "x86_64", target_arch = "aarch64")), allow(dead_code))]
fn level_kernel<K: Kernel>(cin: usize, cout: usize) -> Option<ConvFn> {
    K::takes(cin, cout).then_some(conv2d_same_on::<K>)
}

/// One level's half of the channels-last kernel: its vector, register block, channel
/// multiples and microkernel, and the `#[target_feature]` entry under which `task` runs.
pub(crate) trait Kernel {
    /// The level's f32 vector; its lanes run along the channels.
    type V: F32Vector;
    /// Tiles per register block: a divisor of `CHUNK_TILES`.
    const TILE_ROWS: usize;
    /// Output vectors per register block.
    const CO_VECS: usize;
    /// Output channels per register block.
    const CO_BLOCK: usize = Self::CO_VECS * <Self::V as F32Vector>::LANES;
    /// Input channels the level takes: multiples of this (of the lanes at least).
    const CIN_MULTIPLE: usize;
    /// Output channels the level takes: multiples of this (of `CO_BLOCK` at least).
    const COUT_MULTIPLE: usize;

    /// The level, whose presence on this CPU is the soundness check of `conv2d_same_on`.
    const LEVEL: Level;

    /// Whether this CPU has the level's features.
    fn available() -> bool {
        Isa::detected().has(Self::LEVEL)
    }

    /// Whether this level's kernel takes these channels on this CPU (the CPU check of
    /// `conv2d_same_on`).
    fn takes(cin: usize, cout: usize) -> bool {
        cin.is_multiple_of(Self::CIN_MULTIPLE) && cout.is_multiple_of(Self::COUT_MULTIPLE) && Self::available()
    }

    /// `task` compiled with the level's CPU features.
    ///
    /// # Safety
    /// The level's CPU features; `task`'s contract.
    unsafe fn task(t: Task<'_>);

    /// `m[r][c] = Σ_ci v[r][ci] · u[ci][c]` for `TILE_ROWS` tiles r × `CO_BLOCK` output channels
    /// c of one frequency: `v` rows `cin` apart, `u` and `m` rows `cout` apart. Sums over `ci`
    /// in order, from zero.
    ///
    /// # Safety
    /// The level's CPU features; `TILE_ROWS` rows of `cin` values at `v`, `cin` rows of
    /// `CO_BLOCK` at `u`, `TILE_ROWS` rows of `CO_BLOCK` at `m`; `cin` a multiple of
    /// `CIN_MULTIPLE`.
    unsafe fn register_block(v: *const f32, u: *const f32, cin: usize, cout: usize, m: *mut f32);
}

/// The x86 levels' register block: `ROWS` tiles × `VECS` vectors of output channels, each
/// input value broadcast to a vector and multiplied into every filter vector.
///
/// # Safety
/// The CPU features of `V`'s level; [`Kernel::register_block`]'s contract.
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) unsafe fn broadcast_block<V: F32Vector, const ROWS: usize, const VECS: usize>(
    v: *const f32,
    u: *const f32,
    cin: usize,
    cout: usize,
    m: *mut f32,
) {
    // SAFETY: V's level (the caller's contract).
    let zero = unsafe { V::zero() };
    let mut acc = [[zero; VECS]; ROWS];
    for ci in 0..cin {
        let mut w = [zero; VECS];
        for (k, w) in w.iter_mut().enumerate() {
            // SAFETY: row ci of u, LANES·VECS values (the caller's contract).
            *w = unsafe { V::load(u.add(ci * cout + k * V::LANES)) };
        }
        for (r, acc) in acc.iter_mut().enumerate() {
            // SAFETY: value ci of tile row r (the caller's contract).
            let x = unsafe { V::splat(*v.add(r * cin + ci)) };
            for (a, &w) in acc.iter_mut().zip(&w) {
                // SAFETY: V's level.
                *a = unsafe { V::mul_add(x, w, *a) };
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        for (k, &a) in acc.iter().enumerate() {
            // SAFETY: tile row r, LANES·VECS values (the caller's contract).
            unsafe { a.store(m.add(r * cout + k * V::LANES)) };
        }
    }
}

thread_local! {
    /// Each thread's transformed patches and products, kept across tasks and calls.
    static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> = std::cell::RefCell::default();
}

/// The 3×3 "same" convolution of `x` `[batch, h, w, cin]` into `out` `[batch, h, w, cout]`,
/// plus `bias`, with level `K`'s register blocks (its [`ConvFn`]).
pub(crate) fn conv2d_same_on<K: Kernel>(
    x: &[f32],
    filters: &Filters,
    bias: &[f32],
    batch: usize,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    const {
        assert!(
            CHUNK_TILES.is_multiple_of(K::TILE_ROWS)
                && K::CIN_MULTIPLE.is_multiple_of(K::V::LANES)
                && K::COUT_MULTIPLE.is_multiple_of(K::CO_BLOCK)
        )
    };
    let (cin, cout) = (filters.cin, filters.cout);
    assert!(K::takes(cin, cout), "channels-last Winograd on unsupported channels or CPU");
    assert!(x.len() == batch * h * w * cin && out.len() == batch * h * w * cout && bias.len() == cout, "conv buffers");
    let tiles = w.div_ceil(2);
    let tasks: Vec<(usize, usize, usize)> = (0..batch)
        .flat_map(|n| (0..h).step_by(2).flat_map(move |r| (0..tiles).step_by(CHUNK_TILES).map(move |t| (n, r, t))))
        .collect();
    let out_ptr = SharedMut(out.as_mut_ptr());
    let (v_stride, m_stride) = (CHUNK_TILES * cin + XI_PAD, CHUNK_TILES * cout + XI_PAD);
    par::for_each("conv.winograd_nhwc", tasks.par_iter(), |&(n, r0, t0)| {
        SCRATCH.with(|s| {
            let (v, m) = &mut *s.borrow_mut();
            v.resize(XI * v_stride, 0.0);
            m.resize(XI * m_stride, 0.0);
            let image = &x[n * h * w * cin..][..h * w * cin];
            let count = CHUNK_TILES.min(tiles - t0).next_multiple_of(K::TILE_ROWS);
            let shape = Shape { h, w, cin, cout };
            // SAFETY: the level's CPU features checked by `K::takes`; the scratch holds XI
            // frequencies of CHUNK_TILES ≥ count tiles; the task writes output rows r0, r0 + 1
            // (below h), columns 2·t0 .. 2·(t0 + count) (below w) of image n, which no other
            // task writes.
            unsafe {
                let out = std::slice::from_raw_parts_mut(out_ptr.get().add(n * h * w * cout), h * w * cout);
                K::task(Task { image, filters, bias, shape, r0, t0, count, v, v_stride, m, m_stride, out });
            }
        });
    });
}

#[derive(Debug, Clone, Copy)]
struct Shape {
    h: usize,
    w: usize,
    cin: usize,
    cout: usize,
}

/// One task of `conv2d_same_on`: output rows r0, r0 + 1 × the `count` column tiles from t0
/// of one image (`image` `[h, w, cin]` into `out` `[h, w, cout]`), through the thread's
/// transformed patches `v` and products `m` (frequencies `v_stride`, `m_stride` apart).
pub(crate) struct Task<'a> {
    image: &'a [f32],
    filters: &'a Filters,
    bias: &'a [f32],
    shape: Shape,
    r0: usize,
    t0: usize,
    count: usize,
    v: &'a mut [f32],
    v_stride: usize,
    m: &'a mut [f32],
    m_stride: usize,
    out: &'a mut [f32],
}

/// Transform the task's patches, their products with the filters, the inverse transform into
/// the output.
///
/// # Safety
/// The CPU features of level `K`; `count ≤ CHUNK_TILES` a multiple of `K::TILE_ROWS`, the
/// scratch as `conv2d_same_on` sizes it.
#[inline(always)]
pub(crate) unsafe fn task<K: Kernel>(t: Task<'_>) {
    let Task { image, filters, bias, shape, r0, t0, count, v, v_stride, m, m_stride, out } = t;
    // SAFETY: the caller's contract.
    unsafe {
        transform_input::<K::V>(image, shape, r0, t0, count, v, v_stride);
        products::<K>(filters, v, v_stride, m, m_stride, count);
        transform_output::<K::V>(m, m_stride, shape, r0, t0, count, bias, out);
    }
}

/// `Bᵀ d B` of the 4×4 patches (input rows r0 − 1 ..= r0 + 2, columns 2t − 1 ..= 2t + 2, zero
/// outside the image) of tiles t0 .. t0 + count: `v[ξ·v_stride + t·cin + c]`.
///
/// # Safety
/// The CPU features of `V`'s level; `v` must hold `XI·v_stride` values with `v_stride ≥ count·cin`.
#[inline(always)]
unsafe fn transform_input<V: F32Vector>(
    x: &[f32],
    s: Shape,
    r0: usize,
    t0: usize,
    count: usize,
    v: &mut [f32],
    v_stride: usize,
) {
    assert!(
        v.len() >= XI * v_stride
            && v_stride >= count * s.cin
            && x.len() == s.h * s.w * s.cin
            && s.cin.is_multiple_of(V::LANES),
        "Winograd input transform bounds"
    );
    let pixel = |row: isize, col: isize| -> Option<usize> {
        (row >= 0 && col >= 0 && (row as usize) < s.h && (col as usize) < s.w)
            .then(|| (row as usize * s.w + col as usize) * s.cin)
    };
    // SAFETY: V's level (the caller's contract).
    let zero = unsafe { V::zero() };
    for t in 0..count {
        let offsets: [[Option<usize>; 4]; 4] = std::array::from_fn(|a| {
            std::array::from_fn(|b| pixel(r0 as isize - 1 + a as isize, 2 * (t0 + t) as isize - 1 + b as isize))
        });
        for c in (0..s.cin).step_by(V::LANES) {
            // Loops, not closures, here and below: see `input_transform`.
            let mut d = [[zero; 4]; 4];
            for (d, offsets) in d.iter_mut().zip(&offsets) {
                for (d, at) in d.iter_mut().zip(offsets) {
                    *d = match at {
                        // SAFETY: V's level (the caller's contract); every offset is a pixel of
                        // the image, c + LANES ≤ cin.
                        Some(at) => unsafe { V::load(x.as_ptr().add(at + c)) },
                        None => zero,
                    };
                }
            }
            // SAFETY: V's level (the caller's contract).
            let frequencies = unsafe { input_transform(d) };
            for (xi, value) in frequencies.into_iter().enumerate() {
                // SAFETY: ξ·v_stride + t·cin + c + LANES ≤ XI·v_stride (checked above).
                unsafe { value.store(v.as_mut_ptr().add(xi * v_stride + t * s.cin + c)) };
            }
        }
    }
}

/// `m[ξ][t][co] = Σ_ci v[ξ][t][ci] · u[ξ][ci][co]` for the chunk's `count` tiles (a multiple of
/// `K::TILE_ROWS`), in level `K`'s register blocks.
///
/// # Safety
/// The CPU features of level `K`; `v`, `m` as in `conv2d_same_on`.
#[inline(always)]
unsafe fn products<K: Kernel>(f: &Filters, v: &[f32], v_stride: usize, m: &mut [f32], m_stride: usize, count: usize) {
    let (cin, cout) = (f.cin, f.cout);
    assert!(
        count.is_multiple_of(K::TILE_ROWS)
            && cout.is_multiple_of(K::CO_BLOCK)
            && cin.is_multiple_of(K::CIN_MULTIPLE)
            && v.len() >= XI * v_stride
            && v_stride >= count * cin
            && m.len() >= XI * m_stride
            && m_stride >= count * cout
            && f.u.len() >= XI * cin * cout,
        "Winograd product bounds"
    );
    for xi in 0..XI {
        for co in (0..cout).step_by(K::CO_BLOCK) {
            for t in (0..count).step_by(K::TILE_ROWS) {
                // SAFETY: the level's CPU features (the caller's contract); rows t..t+TILE_ROWS
                // of frequency ξ's [count, cin] and [count, cout] blocks, columns
                // co..co+CO_BLOCK of its [cin, cout] filter matrix (checked above).
                unsafe {
                    K::register_block(
                        v.as_ptr().add(xi * v_stride + t * cin),
                        f.u.as_ptr().add(xi * cin * cout + co),
                        cin,
                        cout,
                        m.as_mut_ptr().add(xi * m_stride + t * cout + co),
                    )
                };
            }
        }
    }
}

/// `Aᵀ M A + bias` of the chunk's tiles into output rows r0, r0 + 1 and columns 2t, 2t + 1,
/// where those are inside the image.
///
/// # Safety
/// The CPU features of `V`'s level; `m` as in `conv2d_same_on`; `out` is the image's
/// `[h, w, cout]`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn transform_output<V: F32Vector>(
    m: &[f32],
    m_stride: usize,
    s: Shape,
    r0: usize,
    t0: usize,
    count: usize,
    bias: &[f32],
    out: &mut [f32],
) {
    assert!(
        m.len() >= XI * m_stride
            && m_stride >= count * s.cout
            && out.len() == s.h * s.w * s.cout
            && bias.len() == s.cout
            && s.cout.is_multiple_of(V::LANES),
        "Winograd output transform bounds"
    );
    // SAFETY: V's level (the caller's contract).
    let zero = unsafe { V::zero() };
    for t in 0..count {
        let col = 2 * (t0 + t);
        if col >= s.w {
            break;
        }
        for c in (0..s.cout).step_by(V::LANES) {
            let mut f = [zero; XI];
            for (xi, f) in f.iter_mut().enumerate() {
                // SAFETY: V's level (the caller's contract); ξ·m_stride + t·cout + c + LANES ≤
                // XI·m_stride (checked above).
                *f = unsafe { V::load(m.as_ptr().add(xi * m_stride + t * s.cout + c)) };
            }
            // SAFETY: as above; c + LANES ≤ cout = bias.len().
            let (y, b) = unsafe { (output_transform(&f), V::load(bias.as_ptr().add(c))) };
            for (r, y) in y.into_iter().enumerate().filter(|&(r, _)| r0 + r < s.h) {
                for (k, y) in y.into_iter().enumerate().filter(|&(k, _)| col + k < s.w) {
                    // SAFETY: as above; pixel (r0 + r, col + k) is inside the image, c + LANES ≤ cout.
                    unsafe { y.add(b).store(out.as_mut_ptr().add(((r0 + r) * s.w + col + k) * s.cout + c)) };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::{ConvShape, reference};
    use crate::testing::noise;

    fn channels_last(x: &[f32], batch: usize, c: usize, hw: usize) -> Vec<f32> {
        (0..batch * hw * c).map(|i| x[(i / (hw * c)) * c * hw + (i % c) * hw + (i / c) % hw]).collect()
    }

    /// Every level's kernel on random images against the naive convolution, on each shape it
    /// takes; every level above portable must take some.
    #[test]
    fn matches_the_naive_convolution_on_random_shapes() {
        // Batch > 1, odd heights and widths, a width past one chunk, one-pixel images; channel
        // counts at the x86 multiples (16 in, 64 out) and at the 4-lane/16-channel edges of
        // the neon blocking (4 in, 16 out; 20 → 48), with widths one tile past a register
        // block of 4 tiles.
        let shapes = [
            (2, 16, 64, 5, 7),
            (1, 32, 128, 6, 61),
            (1, 16, 64, 1, 1),
            (1, 128, 128, 9, 50),
            (1, 48, 64, 2, 13),
            (1, 4, 16, 3, 9),
            (2, 20, 48, 1, 2),
            (1, 8, 32, 7, 49),
            (1, 4, 16, 1, 1),
        ];
        for isa in Isa::available() {
            let mut taken = 0;
            for (seed, (batch, cin, cout, h, w)) in shapes.into_iter().enumerate() {
                let Some(conv2d_same) = kernel(isa, cin, cout) else { continue };
                taken += 1;
                let seed = 4 + seed as u64 * 10;
                let (x, weight, bias) =
                    (noise(batch * cin * h * w, seed), noise(cout * cin * 9, seed + 1), noise(cout, seed + 2));
                let want = channels_last(
                    &reference(&x, &weight, Some(&bias), ConvShape { batch, cin, cout, h, w, kernel: 3 }),
                    batch,
                    cout,
                    h * w,
                );
                let mut got = vec![f32::NAN; want.len()];
                let filters = Filters::new(&weight, cin, cout);
                conv2d_same(&channels_last(&x, batch, cin, h * w), &filters, &bias, batch, h, w, &mut got);
                // The output starts as NaN: a pixel left unwritten fails.
                assert!(got.iter().all(|v| v.is_finite()), "{isa} {batch}x{cin}->{cout} {h}x{w}: unwritten outputs");
                let worst = got.iter().zip(&want).map(|(g, e)| (g - e).abs() / (1.0 + e.abs())).fold(0f32, f32::max);
                assert!(worst < 2e-5, "{isa} {batch}x{cin}->{cout} {h}x{w}: max relative |Δ| {worst}");
            }
            eprintln!("{isa}: {taken} of {} shapes through the channels-last Winograd kernel", shapes.len());
            assert!(isa.level() == Level::Portable || taken > 0, "{isa} has no channels-last Winograd kernel");
        }
    }
}
