//! Test data for failpatch, in one place for the tests, the benches and the CLI's
//! `export-test-policy`, `demo` and `bench`: the generated pi0.5-shaped test policy
//! ([`test_policy`], `tests/reference/TEST_POLICY.md`) and the analytic policy, the ONNX
//! twin of the C plugin `examples/plugins/analytic_policy.c` ([`analytic`]). Its ONNX protobuf builders are
//! the library's own ([`failpatch::onnx_proto`]), which the REB's ONNX export uses too.

pub mod analytic;
pub mod lerobot_fixture;
pub mod test_policy;

pub use test_policy::{write_test_policy, TestPolicyError, TestPolicyOptions, TestPolicyVariant};
