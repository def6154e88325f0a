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
    image_of(H, W, shift)
}

fn image_of(h: usize, w: usize, shift: usize) -> Vec<f32> {
    (0..3 * h * w)
        .map(|i| {
            let (c, y, x) = (i / (h * w), (i / w) % h, i % w + shift);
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

/// The position encodings and their projections depend only on the input size: built in the
/// first pass of a size, read from the model's cache in the next ones, the same bytes either way.
#[test]
fn a_second_pass_of_one_size_reads_the_cached_position_encodings() {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/syn-136x212-L2/weights.safetensors");
    let dict = StateDict::from_safetensors_file(&weights).expect("fixture weights");
    let model = Cstr::from_state_dict(&dict, Isa::detected()).expect("model");
    let run =
        |model: &Cstr, h: usize, w: usize| bytes(&model.forward(&image_of(h, w, 9), &image_of(h, w, 0), h, w, None));
    assert_eq!(model.position_builds(), 0);
    let first = run(&model, 124, 160);
    assert_eq!(model.position_builds(), 1, "built in the first pass");
    assert!(first.iter().any(|&b| b != 0), "a real output");
    assert_eq!(run(&model, 124, 160), first, "cached encodings give the same bytes");
    assert_eq!(model.position_builds(), 1, "the second pass of that size reads the cache");
    // A clone starts with an empty cache: built afresh, the same bytes.
    let fresh = model.clone();
    assert_eq!(run(&fresh, 124, 160), first);
    assert_eq!(fresh.position_builds(), 1);
    // Another 1/4-resolution size (32 rows instead of 31) is built once more.
    run(&model, 128, 160);
    assert_eq!(model.position_builds(), 2);
}
