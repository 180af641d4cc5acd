//! failpatch-trainer: trains a Residual Expert Bank with the Preserve-Redirect-Trust objective.
//!
//! Pipeline: cached hidden states ([`data`]) -> offline preparation of H+, H- and the
//! success prototypes ([`prep`]) -> the objective ([`loss`]) on the candle model
//! ([`model`]) in the training loop ([`train`]) -> a contract-1 REB file the runtime loads.
//! [`synth`] generates a benchmark with a planted failure region and correction, and
//! [`eval`] measures what a trained REB does on it through the runtime's own patcher;
//! [`sim`] is the closed-loop benchmark (`failpatch synth-bench`): success rates over
//! seeded episodes for the base policy and every ablation.

pub mod annotate;
pub mod cache;
pub mod data;
pub mod eval;
pub mod loss;
pub mod model;
pub mod plot;
pub mod prep;
pub mod probe;
pub mod sim;
pub mod synth;
pub mod train;
