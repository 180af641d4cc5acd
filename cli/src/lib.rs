//! The `failpatch` command line's library part: latency statistics and their plots, and
//! the benchmark harnesses that `failpatch bench` and the criterion benches share.
//! libfailpatch itself (the `failpatch` crate) depends on none of this.

pub mod fma_peak;
pub mod latency;
pub mod latency_plot;
pub mod png_input;
