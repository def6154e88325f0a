//! Relative-position multi-head attention (projections, fused kernel, output projection) at the
//! KITTI 375×1242 shapes: the main path's row attention (188 sequences of 311: 94 rows of each
//! image) and the context path's (188 sequences of 155); in f32 and, where the CPU has
//! AMX-BF16, with the projections in bf16 (`_bf16`). Also the q|k|v projection alone
//! (`projection/…`: one task's 640 tokens, 128 → 384) in both precisions. The f32 benches
//! also run at each instruction-set level below the detected one (suffix `_<level>`, e.g.
//! `_avx2`); `CSTR_ISA` caps them all.
//!
//! Throughput is reported as elements/s where one element is one FLOP of the attention
//! formula (see `attention_flops`), so "Gelem/s" reads as GFLOP/s.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use cstr_benches::noise;
use cstr_core::model::attention::{Accumulate, Axis, MultiheadAttentionRelative, Sequences};
use cstr_core::model::blocks::Linear;
use cstr_core::model::position_encoding::relative_sine_encoding;
use cstr_core::{Isa, Precision};

/// The (level, precision) pairs this CPU runs, with their bench-name suffixes: f32 at every
/// level (no suffix at the level in use), bf16 at `amx`.
fn variants() -> Vec<(Isa, Precision, String)> {
    let top = Isa::from_env().expect("CSTR_ISA");
    let mut all: Vec<_> = Isa::available()
        .into_iter()
        .map(|isa| (isa, Precision::F32, if isa == top { String::new() } else { format!("_{isa}") }))
        .collect();
    if Precision::Bf16.runs_at(top) {
        all.push((top, Precision::Bf16, "_bf16".to_string()));
    }
    all
}

const DIM: usize = 128;
const HEADS: usize = 4;

/// FLOPs of one call on `batch` sequences of `len`: q/k/v and output projections, the two
/// positional projections of the 2L−1 encodings, and per head the four `L×L×D` products the
/// formula needs (content logits, the two positional terms, the value product). This is the
/// official module's arithmetic without its redundant `L×L×C` positional projections, so
/// FLOP/s compare across implementations.
fn attention_flops(batch: usize, len: usize) -> u64 {
    let (b, l, c) = (batch as u64, len as u64, DIM as u64);
    let projections = 4 * 2 * b * l * c * c + 2 * 2 * (2 * l - 1) * c * c;
    let per_sequence = 4 * 2 * l * l * c;
    projections + b * per_sequence
}

fn bench_attention(c: &mut Criterion) {
    let weights = (noise(3 * DIM * DIM, 1), noise(3 * DIM, 2), noise(DIM * DIM, 3), noise(DIM, 4));
    let scale = |v: Vec<f32>| v.into_iter().map(|x| x * 0.1).collect::<Vec<_>>();
    let mut attn =
        MultiheadAttentionRelative::from_parts(scale(weights.0), weights.1, scale(weights.2), weights.3, DIM, HEADS);
    let mut group = c.benchmark_group("attention");
    group.sample_size(10);
    for (isa, precision, suffix) in variants() {
        attn.set_precision(Precision::F32);
        attn.set_isa(isa);
        attn.set_precision(precision);
        for (name, batch, len) in [("kitti_main_311x188", 188, 311), ("kitti_context_155x188", 188, 155)] {
            // one image of `batch` rows of `len` tokens, attended along its rows
            let rows = Sequences { images: 1, h: batch, w: len, axis: Axis::Rows };
            let x = noise(batch * len * DIM, 5);
            // projected once, as the model keeps them per input size
            let pos = attn.project_positions(&relative_sine_encoding(len, DIM), len);
            let mut out = vec![0f32; x.len()];
            group.throughput(Throughput::Elements(attention_flops(batch, len)));
            group.bench_function(format!("{name}{suffix}"), |b| {
                b.iter(|| attn.forward(rows, black_box(&x), None, &pos, black_box(&mut out), Accumulate::Overwrite))
            });
        }
    }
    group.finish();
}

fn bench_projection(c: &mut Criterion) {
    const TOKENS: usize = 640;
    let mut linear = Linear::from_parts(noise(3 * DIM * DIM, 6), noise(3 * DIM, 7), 3 * DIM, DIM);
    let x = noise(TOKENS * DIM, 8);
    let mut y = vec![0f32; TOKENS * 3 * DIM];
    let mut group = c.benchmark_group("projection");
    group.throughput(Throughput::Elements((2 * TOKENS * DIM * 3 * DIM) as u64));
    for (isa, precision, suffix) in variants() {
        linear.set_bf16(false);
        linear.set_isa(isa);
        linear.set_bf16(precision == Precision::Bf16);
        group.bench_function(format!("qkv_640x128x384{suffix}"), |b| {
            b.iter(|| {
                linear.forward_block(
                    0..3 * DIM,
                    black_box(&x),
                    DIM,
                    TOKENS,
                    black_box(&mut y),
                    3 * DIM,
                    Accumulate::Overwrite,
                )
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_attention, bench_projection);
criterion_main!(benches);
