//! The native forward pass gives the same bytes whatever the thread count: the loops' task
//! counts follow the pool's size (`cstr_kernels::par::threads`), and a split only divides
//! independent outputs, never a sum. One input, pools of 1, 3 and 7 threads and the split for
//! 64 (on one), every level this CPU has.

use std::path::Path;

use cstr_core::model::{Cstr, RawOutput};
use cstr_core::{Isa, StateDict};
use cstr_kernels::par;

/// Wide enough for several 478-column strips and 1024-pixel tiles, tall enough for several
/// row bands at 1/4 and 1/8 resolution.
const H: usize = 128;
const W: usize = 620;

fn image(shift: usize) -> Vec<f32> {
    (0..3 * H * W)
        .map(|i| {
            let (c, y, x) = (i / (H * W), (i / W) % H, i % W + shift);
            (((x * 7 + y * 3 + c * 5) % 23) as f32 / 11.0 - 1.0) * 0.8
        })
        .collect()
}

fn bytes(out: &RawOutput) -> Vec<u32> {
    [&out.disparity, &out.occlusion, &out.disparity_low_res].into_iter().flatten().map(|v| v.to_bits()).collect()
}

#[test]
fn outputs_are_the_same_bytes_on_1_3_7_and_64_threads() {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/syn-136x212-L2/weights.safetensors");
    let dict = StateDict::from_safetensors_file(&weights).expect("fixture weights");
    let (left, right) = (image(9), image(0));
    for isa in Isa::available() {
        let model = Cstr::from_state_dict(&dict, isa).expect("model");
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            bytes(&pool.install(|| model.forward(&left, &right, H, W, None)))
        };
        let one = run(1);
        assert!(one.iter().any(|&b| b != 0), "{}: a real output", isa.name());
        for threads in [3, 7] {
            let other = run(threads);
            let first = one.iter().zip(&other).position(|(a, b)| a != b);
            assert_eq!(first, None, "{}: {threads} threads differ from 1 at value {first:?}", isa.name());
        }
        // Split as for 64 threads (fewer sequences than tasks wanted: the attentions split
        // their heads), run on one.
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
        let (out, _) = pool.install(|| par::record(64, || model.forward(&left, &right, H, W, None)));
        let first = one.iter().zip(&bytes(&out)).position(|(a, b)| a != b);
        assert_eq!(first, None, "{}: split for 64 threads differs from 1 at value {first:?}", isa.name());
    }
}
