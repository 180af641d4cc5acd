//! Empty: this crate exists for its `Cargo.toml`, which gives every workspace member the
//! same features of the shared dependencies (see the comment there).
