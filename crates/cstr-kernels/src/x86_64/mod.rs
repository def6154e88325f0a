//! The x86-64 kernels, one module per instruction-set level above `portable`. Each family's
//! safe wrapper (in the crate root's modules) picks one of them from its `Isa`.

#[cfg(amx)]
pub mod amx;
pub mod avx2;
pub mod avx512;
