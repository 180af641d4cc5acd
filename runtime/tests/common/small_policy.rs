//! The small generated test policy (H = 8, 6 robot dims) and a deterministic observation
//! for it, shared by the controller tests.

use failpatch::backend::BackendKind;
use failpatch::policy::{Observation, Policy, TensorData};
use failpatch_testkit::{write_test_policy, TestPolicyOptions};

/// Writes the small test policy into `dir` and loads it on tract.
pub fn small_policy(dir: &std::path::Path) -> Policy {
    write_test_policy(dir, &TestPolicyOptions::small()).unwrap();
    Policy::load(dir, BackendKind::Tract).unwrap()
}

/// Fills an observation deterministically (masks stay as they are).
pub fn fill(obs: &mut Observation) {
    fill_with_tokens(obs, 0);
}

/// Like [`fill`], with `tokens` added to every token id (far outside the vocabulary
/// when huge).
pub fn fill_with_tokens(obs: &mut Observation, tokens: i64) {
    for t in &mut obs.tensors {
        match &mut t.data {
            TensorData::F32(v) => v
                .iter_mut()
                .enumerate()
                .for_each(|(i, x)| *x = ((i % 17) as f32 - 8.0) / 8.0),
            TensorData::I64(v) => v
                .iter_mut()
                .enumerate()
                .for_each(|(i, x)| *x = (i as i64 * 7) % 256 + tokens),
            _ => {}
        }
    }
}
