//! Times forward passes at a given size on synthetic input:
//! `time_forward WEIGHTS H W [backend] [precision] [runs] [max_memory_mib]` (one run unless told;
//! each printed; the memory limit also sizes the burn engine's chunks).
use std::time::Instant;

// The CLI and the wheel run on mimalloc (see `cstr-cli`); time what they run.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use cstr_core::{Backend, Model, NormalizedImage, Precision};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (h, w): (usize, usize) = (args[2].parse()?, args[3].parse()?);
    let backend: Backend = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or_default();
    let precision: Precision = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or_default();
    let max_memory: Option<u64> = args.get(7).map(|s| s.parse::<u64>()).transpose()?.map(|mib| mib << 20);
    let model = Model::load(&args[1], backend)?.with_precision(precision)?.with_max_memory(max_memory);
    let img = |shift: usize| {
        let data = (0..3 * h * w).map(|i| (((i % w + shift) * 7 + i / w) % 23) as f32 / 11.0 - 1.0).collect();
        NormalizedImage::from_normalized(data, w, h)
    };
    let runs: usize = args.get(6).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let (l, r) = (img(0)?, img(5)?);
    for _ in 0..runs {
        let t = Instant::now();
        let p = model.predict_normalized(&l, &r)?;
        println!(
            "{h}x{w} {} layers on {backend}, {precision}: {:.3} s (disp[0] = {})",
            model.num_layers(),
            t.elapsed().as_secs_f64(),
            p.disparity[0]
        );
    }
    Ok(())
}
