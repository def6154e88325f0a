//! Sets `cfg(amx)` where the bf16 AMX kernel can be built: x86-64 Linux (it asks the kernel
//! for the tile state with `arch_prctl`). Whether the CPU has AMX is checked at run time.
fn main() {
    println!("cargo::rustc-check-cfg=cfg(amx)");
    let target = |key: &str| std::env::var(key).unwrap_or_default();
    if target("CARGO_CFG_TARGET_ARCH") == "x86_64" && target("CARGO_CFG_TARGET_OS") == "linux" {
        println!("cargo::rustc-cfg=amx");
    }
}
