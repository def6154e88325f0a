//! The README's burn-engine example, verbatim between the `README` markers (the README test,
//! `scripts/readme-test.py`, checks that it is, and runs this binary). It runs in a scratch
//! folder holding the committed fixture under the README's names; the weights are random.
use std::error::Error;

use burn::tensor::{Device, Tensor, TensorData};

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[path = "support/readme_fixture.rs"]
mod readme_fixture;

/// What a burn program brings: the pair as normalised `[1, 3, H, W]` tensors on `device`.
fn my_normalised_pair(device: &Device) -> Result<(Tensor<4>, Tensor<4>), Box<dyn Error>> {
    let tensor = |path: &str| -> Result<Tensor<4>, Box<dyn Error>> {
        let image = cstr_core::load_image(std::path::Path::new(path))?;
        let shape = [1, 3, image.height, image.width];
        Ok(Tensor::from_data(TensorData::new(image.data, shape), device))
    };
    Ok((tensor("left.png")?, tensor("right.png")?))
}

fn readme() -> Result<(), Box<dyn Error>> {
    // README begin
    use burn::tensor::{Device, Tensor};
    use cstr_core::burn_engine::Cstr;

    let device = Device::flex(); // or Device::ndarray(), or a wgpu device (`wgpu` feature)
    let model = Cstr::load("cstr.safetensors", &device)?;
    let (left, right): (Tensor<4>, Tensor<4>) = my_normalised_pair(&device)?; // [B, 3, H, W], H, W ≥ 121
    let out = model.forward(left, right)?;
    println!("disparity {:?}, occlusion {:?}", out.disparity.dims(), out.occlusion.dims()); // [B, H, W]
    // README end
    assert_eq!(out.disparity.dims(), [1, 136, 212]);
    Ok(())
}

fn main() -> Result<(), Box<dyn Error>> {
    readme_fixture::run_in_fixture(readme)
}
