//! The failpatch plugin ABI (contract 5): `#[repr(C)]` types shared by the host and plugins.
//!
//! A plugin is a shared library (`.so`, `.dylib`, `.dll`) that replaces the engine running
//! the frozen policy graphs, while failpatch keeps the REB, the flow loop, the controller
//! and the sidecar. Version 1 defines one plugin kind, a **policy backend**. C and C++
//! authors use `include/failpatch_plugin.h`, generated from this file by cbindgen.
//!
//! # The rules (version 1.0)
//! - **One exported data symbol**, `fp_plugin_entry_v1` ([`FP_PLUGIN_ENTRY_SYMBOL`]), of
//!   type [`fp_plugin_entry`]. (The type is not called `fp_plugin_entry_v1` because in C a
//!   typedef and a variable of the same name cannot coexist.)
//! - The entry **begins with `abi_major`, `abi_minor`, `struct_size`**
//!   ([`fp_plugin_entry_header`]). The host reads these three first, refuses a different
//!   major version or a `struct_size` below the size of the v1 entry, and only then reads
//!   the rest; it **never reads past `struct_size`**. A plugin sets `struct_size` to
//!   `sizeof(fp_plugin_entry)` of the header it was compiled against.
//! - **New capabilities are appended** at the end of the entry in later minor versions; a
//!   host treats entries missing from a shorter (older) struct as NULL. Optional function
//!   pointers (`run_prefix`) may be NULL; required ones (`create`, `destroy`, `describe`,
//!   `run_step`) may not, and the host refuses such a plugin naming the function.
//! - **Status codes**: every fallible function returns `int32_t`, 0 ([`FP_PLUGIN_OK`]) on
//!   success and any other value on failure. On failure the plugin writes a message into
//!   the caller's `err` buffer: at most `err_len` bytes including the terminating NUL
//!   (truncate, never overflow). The host NUL-terminates the buffer itself and never reads
//!   past `err_len`, so a message without a NUL is cut, not overrun. Outputs are only
//!   meaningful on success.
//! - **Tensors** cross as [`fp_plugin_tensor`] descriptors (name, dtype, shape, data,
//!   byte length). **The caller owns every buffer**: descriptors and data are valid only
//!   for the duration of the call; a plugin that needs them later copies them.
//! - **No exception or panic crosses the boundary**: C++ plugins catch everything in each
//!   function, Rust plugins wrap each `extern "C"` body in `catch_unwind`.
//! - **Threading**, per function: `create` and `destroy` may be called from any thread (and
//!   concurrently for different instances); `describe`, `run_prefix` and `run_step` are
//!   called by one thread at a time per instance, though not always the same thread
//!   (an instance may move between threads), and concurrently for different instances.
//!   Plugins must not use thread-local state tied to an instance.
//! - **Lifetime**: the host keeps the library loaded as long as any instance from it
//!   lives; it calls `destroy` exactly once per successful `create`, and unloads the
//!   library afterwards. Nothing the plugin returns is freed by the host.
//!
//! # The policy backend (contract 2 semantics)
//! Per chunk the host calls `run_prefix` once (when non-NULL) with the observation
//! tensors, then `run_step` N times with `x_t` (`H * A` floats, row-major `[1, H, A]`) and
//! the flow time `t` (1 -> 0); the step writes the action hidden states Z (`H * d` floats,
//! `[1, H, d]`, the input of `action_out_proj`) into `hidden_out`. The observation tensors
//! are passed to every `run_step` as well (just pointers), so a plugin without a prefix
//! needs nothing else; a plugin with a prefix keeps its prefix outputs internally.
//! `describe` states H, A and d; the host checks them against the policy manifest.
#![allow(non_camel_case_types)]

use std::ffi::{c_char, c_void};

/// Major version of the plugin ABI; a host refuses a plugin with a different major version.
pub const FP_PLUGIN_ABI_MAJOR: u32 = 1;
/// Minor version of the plugin ABI; minor versions only append fields.
pub const FP_PLUGIN_ABI_MINOR: u32 = 0;

/// The name of the one exported data symbol, NUL-terminated (for `dlsym`).
pub const FP_PLUGIN_ENTRY_SYMBOL: &[u8] = b"fp_plugin_entry_v1\0";

/// Success.
pub const FP_PLUGIN_OK: i32 = 0;
/// A generic failure (any non-zero value is a failure; the message says what).
pub const FP_PLUGIN_ERROR: i32 = 1;

/// Element type of a tensor (the same numbers as `fp_dtype` in `failpatch.h`).
pub type fp_plugin_dtype = u32;
/// `float`.
pub const FP_PLUGIN_DTYPE_F32: fp_plugin_dtype = 0;
/// IEEE half, as its bits in a `uint16_t`.
pub const FP_PLUGIN_DTYPE_F16: fp_plugin_dtype = 1;
/// `int64_t`.
pub const FP_PLUGIN_DTYPE_I64: fp_plugin_dtype = 2;
/// `int32_t`.
pub const FP_PLUGIN_DTYPE_I32: fp_plugin_dtype = 3;
/// `bool` as one byte, 0 or 1.
pub const FP_PLUGIN_DTYPE_BOOL: fp_plugin_dtype = 4;

/// A borrowed tensor: the caller owns the name, the shape and the data, which are valid
/// only during the call that receives the descriptor.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_plugin_tensor {
    /// Name, NUL-terminated (the observation name of the policy manifest).
    pub name: *const c_char,
    /// Element type (`FP_PLUGIN_DTYPE_*`).
    pub dtype: fp_plugin_dtype,
    /// Dimensions, `rank` values.
    pub shape: *const i64,
    /// Number of dimensions.
    pub rank: usize,
    /// Row-major data, suitably aligned for `dtype`.
    pub data: *const c_void,
    /// Size of `data` in bytes (the product of `shape` times the element size).
    pub byte_len: usize,
}

/// What a policy-backend instance produces; filled in by `describe`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct fp_plugin_desc {
    /// Set by the host to `sizeof(fp_plugin_desc)` before the call: the plugin writes no
    /// field that does not fit (later minor versions append fields).
    pub struct_size: usize,
    /// H: rows of `x_t` and of the hidden states.
    pub horizon: usize,
    /// A: model action width (columns of `x_t`).
    pub action_dim: usize,
    /// d: action hidden width (columns of `hidden_out`).
    pub hidden_dim: usize,
}

/// `create(config, out, err, err_len)`: creates an instance from a NUL-terminated config
/// string (its meaning is the plugin's: a path, `key=value;...`); on success writes the
/// instance into `*out` and returns 0. Any thread.
pub type fp_plugin_create_fn = Option<
    unsafe extern "C" fn(
        config: *const c_char,
        out: *mut *mut c_void,
        err: *mut c_char,
        err_len: usize,
    ) -> i32,
>;

/// `destroy(instance)`: frees an instance; called exactly once per successful `create`,
/// never concurrently with another call on that instance. Any thread.
pub type fp_plugin_destroy_fn = Option<unsafe extern "C" fn(instance: *mut c_void)>;

/// `describe(instance, out, err, err_len)`: writes H, A and d into `*out` (whose
/// `struct_size` the host has set). One thread at a time per instance.
pub type fp_plugin_describe_fn = Option<
    unsafe extern "C" fn(
        instance: *mut c_void,
        out: *mut fp_plugin_desc,
        err: *mut c_char,
        err_len: usize,
    ) -> i32,
>;

/// `run_prefix(instance, inputs, num_inputs, err, err_len)`: runs the once-per-chunk part
/// on the observation tensors and keeps what the steps need inside the instance. One
/// thread at a time per instance.
pub type fp_plugin_run_prefix_fn = Option<
    unsafe extern "C" fn(
        instance: *mut c_void,
        inputs: *const fp_plugin_tensor,
        num_inputs: usize,
        err: *mut c_char,
        err_len: usize,
    ) -> i32,
>;

/// `run_step(instance, inputs, num_inputs, x_t, x_len, timestep, hidden_out, hidden_len,
/// err, err_len)`: one denoising step. `x_t` holds `x_len = H * A` floats, `hidden_out`
/// has room for exactly `hidden_len = H * d` floats and must be filled completely on
/// success. `inputs` are the observation tensors (also given to `run_prefix`). One thread
/// at a time per instance; must not allocate or block if the host is real-time.
pub type fp_plugin_run_step_fn = Option<
    unsafe extern "C" fn(
        instance: *mut c_void,
        inputs: *const fp_plugin_tensor,
        num_inputs: usize,
        x_t: *const f32,
        x_len: usize,
        timestep: f32,
        hidden_out: *mut f32,
        hidden_len: usize,
        err: *mut c_char,
        err_len: usize,
    ) -> i32,
>;

/// The first three fields of every entry, whatever its version: the host reads these
/// before anything else.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct fp_plugin_entry_header {
    /// `FP_PLUGIN_ABI_MAJOR` of the header the plugin was built against.
    pub abi_major: u32,
    /// `FP_PLUGIN_ABI_MINOR` of the header the plugin was built against.
    pub abi_minor: u32,
    /// `sizeof(fp_plugin_entry)` of the header the plugin was built against.
    pub struct_size: usize,
}

/// The entry of a version-1 plugin, exported as the data symbol `fp_plugin_entry_v1`.
/// Fields after `struct_size` are only read when they lie within `struct_size`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_plugin_entry {
    /// `FP_PLUGIN_ABI_MAJOR` (1).
    pub abi_major: u32,
    /// `FP_PLUGIN_ABI_MINOR`.
    pub abi_minor: u32,
    /// `sizeof(fp_plugin_entry)`.
    pub struct_size: usize,
    /// A short NUL-terminated name for logs ("tensorrt-pi05"); may be NULL.
    pub name: *const c_char,
    /// Required: creates an instance. Any thread.
    pub create: fp_plugin_create_fn,
    /// Required: destroys an instance. Any thread.
    pub destroy: fp_plugin_destroy_fn,
    /// Required: states H, A, d. One thread at a time per instance.
    pub describe: fp_plugin_describe_fn,
    /// Optional (NULL = no prefix): once per chunk. One thread at a time per instance.
    pub run_prefix: fp_plugin_run_prefix_fn,
    /// Required: one denoising step. One thread at a time per instance.
    pub run_step: fp_plugin_run_step_fn,
}

// SAFETY: the entry is an immutable table of function pointers and a pointer to a static
// string; sharing it between threads is what a plugin's exported static needs.
unsafe impl Sync for fp_plugin_entry {}
unsafe impl Send for fp_plugin_entry {}

/// The size of the v1 entry: a plugin's `struct_size` must be at least this.
pub const FP_PLUGIN_ENTRY_V1_SIZE: usize = std::mem::size_of::<fp_plugin_entry>();

/// Writes `message` into a caller's error buffer of `err_len` bytes, truncated (at a UTF-8
/// character boundary) and NUL-terminated. Does nothing when `err` is NULL or `err_len`
/// is 0. For Rust plugins.
///
/// # Safety
/// `err` must be NULL or valid for writes of `err_len` bytes.
pub unsafe fn write_message(err: *mut c_char, err_len: usize, message: &str) {
    if err.is_null() || err_len == 0 {
        return;
    }
    let mut n = message.len().min(err_len - 1);
    while !message.is_char_boundary(n) {
        n -= 1;
    }
    // SAFETY: n < err_len, and the caller guarantees err_len writable bytes.
    unsafe {
        std::ptr::copy_nonoverlapping(message.as_ptr().cast::<c_char>(), err, n);
        *err.add(n) = 0;
    }
}

/// Reads a message a plugin wrote into `buffer`: up to the first NUL, or the whole buffer
/// when the plugin wrote none (never past its end); invalid UTF-8 is replaced.
pub fn read_message(buffer: &[c_char]) -> String {
    // c_char is i8 or u8 depending on the target; reinterpret the bytes.
    let bytes: Vec<u8> = buffer
        .iter()
        .take_while(|&&c| c != 0)
        .map(|&c| c as u8)
        .collect();
    String::from_utf8_lossy(&bytes).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_entry_begins_with_the_header() {
        assert_eq!(std::mem::offset_of!(fp_plugin_entry, abi_major), 0);
        assert_eq!(std::mem::offset_of!(fp_plugin_entry, abi_minor), 4);
        assert_eq!(std::mem::offset_of!(fp_plugin_entry, struct_size), 8);
        assert_eq!(
            std::mem::size_of::<fp_plugin_entry_header>(),
            std::mem::offset_of!(fp_plugin_entry, name)
        );
        assert_eq!(FP_PLUGIN_ENTRY_SYMBOL.last(), Some(&0));
    }

    #[test]
    fn messages_are_truncated_and_terminated() {
        let mut buf = [0x7f as c_char; 6];
        unsafe { write_message(buf.as_mut_ptr(), buf.len(), "héllo world") };
        // Five of the six bytes fit: "h", "é" (2 bytes), "l", "l".
        assert_eq!(read_message(&buf), "héll");
        let unterminated = [b'x' as c_char; 4];
        assert_eq!(read_message(&unterminated), "xxxx");
        unsafe { write_message(std::ptr::null_mut(), 10, "ignored") };
        let mut one = [1 as c_char; 1];
        unsafe { write_message(one.as_mut_ptr(), 1, "abc") };
        assert_eq!(one[0], 0);
    }
}
