//! For the README examples: runs one in a scratch folder holding the committed fixture under the
//! names the README uses (`cstr.safetensors`, `left.png`, `right.png`), removed afterwards.

use std::error::Error;
use std::path::Path;

pub fn run_in_fixture(example: fn() -> Result<(), Box<dyn Error>>) -> Result<(), Box<dyn Error>> {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/syn-136x212-L2");
    let dir = std::env::temp_dir().join(format!("cstr-readme-example-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    for (from, to) in
        [("weights.safetensors", "cstr.safetensors"), ("left.png", "left.png"), ("right.png", "right.png")]
    {
        std::fs::copy(fixture.join(from), dir.join(to))?;
    }
    let back = std::env::current_dir()?;
    std::env::set_current_dir(&dir)?;
    let result = example();
    std::env::set_current_dir(back)?;
    std::fs::remove_dir_all(&dir)?;
    result
}
