//! Shared code of the fuzz targets. [`harness`] holds one function per target (the
//! targets in fuzz_targets/ are one-line wrappers); [`common`] the fixtures and helpers.
//! The stable regression test (../tests/fuzz_regressions.rs) includes both files with
//! `#[path]`, so a regression input runs through exactly the code the fuzzer ran.

pub mod common;
pub mod harness;
pub mod seeds;
