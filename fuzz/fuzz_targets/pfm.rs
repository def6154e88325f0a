//! The `pfm` target: one input through `cstr_fuzz::pfm` (fuzz/src/lib.rs, which says what it
//! reads), the function the test suite replays findings through.
#![no_main]

libfuzzer_sys::fuzz_target!(|bytes: &[u8]| cstr_fuzz::pfm(bytes));
