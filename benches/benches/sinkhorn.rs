//! Optimal transport (10 log-domain Sinkhorn rounds with dustbins) plus the raw disparity
//! regression, over all rows at KITTI 375×1242 (94 rows of 311×311 logits).

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use cstr_benches::noise;
use cstr_core::Isa;
use cstr_core::model::regression_head::regress;

fn bench_sinkhorn(c: &mut Criterion) {
    let (h, w) = (94, 311);
    let mut logits = noise(h * w * w, 7);
    // The last layer's mask: right index > left index is −inf.
    for (k, v) in logits.iter_mut().enumerate() {
        if k % w > (k / w) % w {
            *v = f32::NEG_INFINITY;
        }
    }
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

criterion_group!(benches, bench_sinkhorn);
criterion_main!(benches);
