//! Temporary instruction-set cap, read once from `CSTR_ISA`: `avx2` turns the AVX-512 and AMX
//! kernels off so that the AVX2+FMA kernels can be run and timed on an AVX-512 machine;
//! `portable` turns the AVX2 ones off too. Unset or any other value: everything the CPU has.
//! (The kernel crate's `Isa` value replaces this, with its error on a misspelt level.)

use std::sync::OnceLock;

/// How far the kernels may go, lowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Cap {
    Portable,
    Avx2,
    Any,
}

/// The cap in force for this process.
pub fn cap() -> Cap {
    static CAP: OnceLock<Cap> = OnceLock::new();
    *CAP.get_or_init(|| match std::env::var("CSTR_ISA").as_deref() {
        Ok("portable") => Cap::Portable,
        Ok("avx2") => Cap::Avx2,
        _ => Cap::Any,
    })
}

/// Whether the AVX-512 (and AMX) kernels may run; each still checks the CPU itself.
pub fn avx512_allowed() -> bool {
    cap() == Cap::Any
}

/// Whether the AVX2+FMA kernels may run: the CPU has both and the cap allows them.
pub fn avx2_available() -> bool {
    cap() >= Cap::Avx2 && std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}
