//! The failpatch plugin ABI (contract 5): `#[repr(C)]` types shared by the host and plugins.
//!
//! Version 1 is specified in DESIGN.md, contract 5; the types land with the plugin issue.
//! Only the version constants exist so far.

/// Major version of the plugin ABI; a host refuses a plugin with a different major version.
pub const FP_PLUGIN_ABI_MAJOR: u32 = 1;
/// Minor version of the plugin ABI; minor versions only append fields.
pub const FP_PLUGIN_ABI_MINOR: u32 = 0;
