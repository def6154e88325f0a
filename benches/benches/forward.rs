//! The whole forward pass (6 layers, as the released checkpoint) at KITTI half and full size.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use cstr_benches::{six_layer_weights, synthetic_pair};
use cstr_core::{Backend, Model};

fn bench_forward(c: &mut Criterion) {
    let model = Model::from_state_dict(&six_layer_weights(), Backend::Flex).expect("model");
    let mut group = c.benchmark_group("forward");
    group.sample_size(10).measurement_time(Duration::from_secs(20));
    for (name, h, w) in [("kitti_half_188x621", 188, 621), ("kitti_375x1242", 375, 1242)] {
        let (left, right) = synthetic_pair(h, w, 9);
        group.bench_function(name, |b| b.iter(|| black_box(model.predict_normalized(&left, &right).expect("forward"))));
    }
    group.finish();
}

criterion_group!(benches, bench_forward);
criterion_main!(benches);
