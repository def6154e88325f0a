//! Optimal transport (10 log-domain Sinkhorn rounds with dustbins) plus the raw disparity
//! regression, over all rows at KITTI 375×1242 (94 rows of 311×311 logits): the native engine's
//! at every level, and the burn engine's optimal transport on flex in both forms of its custom
//! operation (host kernel, burn ops).

use std::hint::black_box;

use burn::tensor::Device;
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use cstr_benches::noise;
use cstr_core::Isa;
use cstr_core::burn_engine::load::tensor;
use cstr_core::burn_engine::ops::{CustomOps, optimal_transport};
use cstr_core::model::regression_head::regress;

const ROWS: usize = 94;
const WIDTH: usize = 311;

/// `[ROWS, WIDTH, WIDTH]` logits with the last layer's mask: right index > left index is −inf.
fn masked_logits() -> Vec<f32> {
    let (h, w) = (ROWS, WIDTH);
    let mut logits = noise(h * w * w, 7);
    for (k, v) in logits.iter_mut().enumerate() {
        if k % w > (k / w) % w {
            *v = f32::NEG_INFINITY;
        }
    }
    logits
}

fn bench_sinkhorn(c: &mut Criterion) {
    let (h, w) = (ROWS, WIDTH);
    let logits = masked_logits();
    let mut group = c.benchmark_group("sinkhorn");
    group.sample_size(10);
    // elements: entries of the bordered [w+1, w+1] matrix, per row
    group.throughput(Throughput::Elements((h * (w + 1) * (w + 1)) as u64));
    let top = Isa::from_env().expect("CSTR_ISA");
    for isa in Isa::available() {
        let name = if isa == top { "kitti_94x311".to_string() } else { format!("kitti_94x311_{isa}") };
        group.bench_function(name, |b| b.iter(|| black_box(regress(isa, &logits, h, w, 0.37, false))));
    }
    group.finish();
}

fn bench_burn_transport(c: &mut Criterion) {
    let (h, w) = (ROWS, WIDTH);
    let device = Device::flex();
    let logits = tensor(masked_logits(), [h, w, w], &device);
    let mut group = c.benchmark_group("sinkhorn_burn");
    group.sample_size(10);
    group.throughput(Throughput::Elements((h * (w + 1) * (w + 1)) as u64));
    for (name, ops) in [("flex_host", CustomOps::Host(Isa::detected())), ("flex_burn_ops", CustomOps::BurnOps)] {
        group.bench_function(format!("kitti_94x311_{name}"), |b| {
            b.iter(|| black_box(optimal_transport(ops, logits.clone(), 0.37).into_data()))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_sinkhorn, bench_burn_transport);
criterion_main!(benches);
