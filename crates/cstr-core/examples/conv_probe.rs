use std::time::Instant;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use cstr_core::model::blocks::{tensor, to_vec};
fn main() {
    let d = burn::tensor::Device::flex();
    for (cin, cout, h, w) in [(17usize, 64usize, 375usize, 1242usize), (64, 16, 375, 1242), (128, 128, 188, 311), (256,128,188,311)] {
        let k = if cin == 256 { 1 } else { 3 };
        let x = tensor(vec![0.5; cin * h * w], [1, cin, h, w], &d);
        let wt = tensor(vec![0.01; cout * cin * k * k], [cout, cin, k, k], &d);
        let opts = ConvOptions::new([1, 1], [k / 2, k / 2], [1, 1], 1);
        let _ = to_vec(conv2d(x.clone(), wt.clone(), None, opts.clone()));
        let t = Instant::now();
        let n = 3;
        for _ in 0..n { let _ = to_vec(conv2d(x.clone(), wt.clone(), None, opts.clone())); }
        let s = t.elapsed().as_secs_f64() / n as f64;
        let flops = 2.0 * (cin * cout * k * k * h * w) as f64;
        println!("{cin}->{cout} k{k} {h}x{w}: {:.1} ms, {:.1} GFLOP/s", s * 1e3, flops / s / 1e9);
    }
}
