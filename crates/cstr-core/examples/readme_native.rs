//! The README's native-engine example, verbatim between the `README` markers (the README test,
//! `scripts/readme-test.py`, checks that it is, and runs this binary). It runs in a scratch
//! folder holding the committed fixture under the README's names; the weights are random.
use std::error::Error;

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[path = "support/readme_fixture.rs"]
mod readme_fixture;

fn readme() -> Result<(), Box<dyn Error>> {
    // README begin
    use cstr_core::{Backend, Model};

    let model = Model::load("cstr.safetensors", Backend::Native)?;
    let out = model.predict(&image::open("left.png")?, &image::open("right.png")?)?;
    println!("disparity at the centre: {} px", out.disparity[out.disparity.len() / 2]); // row-major [h × w]
    // README end
    assert_eq!(out.disparity.len(), 136 * 212);
    Ok(())
}

fn main() -> Result<(), Box<dyn Error>> {
    readme_fixture::run_in_fixture(readme)
}
