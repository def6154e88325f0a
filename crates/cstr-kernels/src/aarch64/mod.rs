//! The aarch64 kernels, one module per instruction-set level above `portable`. Each family's
//! safe wrapper (in the crate root's modules) picks one of them from its `Isa`.

pub mod neon;
