//! Test-only package: owns the workspace-level tests, benches and examples.
