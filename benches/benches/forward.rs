//! The whole forward pass (6 layers, as the released checkpoint) at KITTI half and full size,
//! in f32 and, where the CPU has AMX-BF16, in bf16 precision (`_bf16`), on the native engine;
//! and the burn engine on flex at half size (`_flex`).

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use cstr_benches::{six_layer_weights, synthetic_pair};
use cstr_core::{Backend, Model, Precision};

fn bench_forward(c: &mut Criterion) {
    let f32_model = Model::from_state_dict(&six_layer_weights(), Backend::Native).expect("model");
    let mut group = c.benchmark_group("forward");
    group.sample_size(10).measurement_time(Duration::from_secs(20));
    for (precision, suffix) in [(Precision::F32, ""), (Precision::Bf16, "_bf16")] {
        if !precision.is_supported() {
            continue;
        }
        let model = f32_model.clone().with_precision(precision).expect("supported precision");
        for (name, h, w) in [("kitti_half_188x621", 188, 621), ("kitti_375x1242", 375, 1242)] {
            let (left, right) = synthetic_pair(h, w, 9);
            group.bench_function(format!("{name}{suffix}"), |b| {
                b.iter(|| black_box(model.predict_normalized(&left, &right).expect("forward")))
            });
        }
    }
    // The burn engine on flex: at half size only (a KITTI run takes tens of seconds).
    let flex_model = Model::from_state_dict(&six_layer_weights(), Backend::Flex).expect("model");
    let (left, right) = synthetic_pair(188, 621, 9);
    group.bench_function("kitti_half_188x621_flex", |b| {
        b.iter(|| black_box(flex_model.predict_normalized(&left, &right).expect("forward")))
    });
    group.finish();
}

criterion_group!(benches, bench_forward);
criterion_main!(benches);
