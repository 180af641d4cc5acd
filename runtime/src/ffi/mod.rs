//! The C ABI (contract 4, `include/failpatch.h`): every `extern "C"` item of
//! libfailpatch, and nothing else. This layer only translates: it checks pointers and
//! sizes, calls the Rust API, maps errors to stable status codes ([`crate::status`]),
//! stores the message for `fp_last_error()`, and catches every panic at one boundary
//! ([`boundary`]).
//!
//! Conventions (rustls-ffi, ONNX Runtime): opaque handles with `_load`/`_new` and
//! `_free` (`_free(NULL)` is a no-op); every fallible function returns `fp_status` and
//! writes its outputs only on success. Thread safety: `fp_reb` is immutable and may be
//! shared between threads; `fp_patcher`, `fp_policy` and `fp_controller` hold scratch
//! buffers and belong to one thread at a time, and so do the shared-memory handles
//! `fp_shm_client` and `fp_shm_chunk_subscriber` (iceoryx2 ports): a call made while
//! another thread is inside the same handle returns `FP_STATUS_BUSY` ([`Exclusive`]).
//! `fp_controller` is the exception built for robot stacks: one thread ticks it while
//! others push observations and read its stats.
//!
//! ABI evolution: option and info structs start with `struct_size`, the size the caller
//! was compiled with ([`read_sized`], [`write_sized`]); a later library reads and writes
//! only the bytes that size covers, so a program keeps working when fields are added at
//! the end. `FP_ABI_VERSION` changes when a layout or a meaning changes incompatibly.
#![allow(non_camel_case_types)]
#![allow(clippy::missing_safety_doc)]

mod controller;
mod observation;
mod policy;
mod reb;
mod shm;

pub use crate::status::fp_status;
pub use controller::*;
pub use observation::*;
pub use policy::*;
pub use reb::*;
pub use shm::*;

use std::cell::{RefCell, UnsafeCell};
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};

/// The C ABI's version: a program compiled against a header whose `FP_ABI_VERSION`
/// differs from `fp_abi_version()` must not run against this library. 2 added the
/// leading `struct_size` of the option, stats and info structs.
pub const FP_ABI_VERSION: u32 = 2;
/// The library's major version (`fp_version()`).
pub const FP_VERSION_MAJOR: u32 = 0;
/// The library's minor version.
pub const FP_VERSION_MINOR: u32 = 1;
/// The library's patch version.
pub const FP_VERSION_PATCH: u32 = 0;

/// The last failure's message: a static text (set without allocating, for failures that
/// are part of normal real-time operation, such as a missed deadline) or a formatted one.
enum LastError {
    Static(&'static CStr),
    Owned(CString),
}

thread_local! {
    static LAST_ERROR: RefCell<LastError> = const { RefCell::new(LastError::Static(c"")) };
}

fn set_error(message: impl std::fmt::Display) {
    let text = message.to_string().replace('\0', " ");
    let c = CString::new(text).unwrap_or_default();
    // try_with: a call from a thread-local destructor must not panic across the ABI.
    let _ = LAST_ERROR.try_with(|e| *e.borrow_mut() = LastError::Owned(c));
}

/// Records `message` for `fp_last_error()` and returns `status`.
fn fail(status: fp_status, message: impl std::fmt::Display) -> fp_status {
    set_error(message);
    status
}

/// Like [`fail`] with a static message: allocates nothing.
fn fail_static(status: fp_status, message: &'static CStr) -> fp_status {
    let _ = LAST_ERROR.try_with(|e| *e.borrow_mut() = LastError::Static(message));
    status
}

/// What an `extern "C"` function returns when its body panicked.
trait Boundary {
    fn panicked(message: &str) -> Self;
}

impl Boundary for fp_status {
    fn panicked(message: &str) -> Self {
        fail(
            fp_status::FP_STATUS_PANIC,
            format!("a panic was caught inside failpatch (a bug: please report it): {message}"),
        )
    }
}

impl Boundary for () {
    fn panicked(_: &str) {}
}

/// The one panic boundary: runs an `extern "C"` body and turns a panic into the return
/// type's panic value (`FP_STATUS_PANIC` with a message; nothing for `void`).
fn boundary<T: Boundary>(body: impl FnOnce() -> T) -> T {
    catch_unwind(AssertUnwindSafe(body))
        .unwrap_or_else(|payload| T::panicked(&crate::backend::panic_message(&*payload)))
}

/// Runs a body that returns `Result<(), fp_status>` (so it can use `?` on checks that
/// already recorded their message) inside the [`boundary`].
fn checked(body: impl FnOnce() -> Result<(), fp_status>) -> fp_status {
    boundary(|| match body() {
        Ok(()) => fp_status::FP_STATUS_OK,
        Err(status) => status,
    })
}

/// A handle's state that one thread at a time may use: a second thread that calls in
/// while the first is inside gets `FP_STATUS_BUSY` (no wait, no allocation), never a
/// silently wrong result. One atomic swap per call.
pub struct Exclusive<T> {
    in_use: AtomicBool,
    value: UnsafeCell<T>,
}

impl<T> Exclusive<T> {
    fn new(value: T) -> Self {
        Exclusive {
            in_use: AtomicBool::new(false),
            value: UnsafeCell::new(value),
        }
    }

    /// The state, for the duration of one call; `FP_STATUS_BUSY` while another thread
    /// holds it.
    fn enter(&self) -> Result<ExclusiveGuard<'_, T>, fp_status> {
        if self.in_use.swap(true, Ordering::Acquire) {
            return Err(fail_static(
                fp_status::FP_STATUS_BUSY,
                c"the handle is in use by another thread: a handle serves one thread at a time",
            ));
        }
        Ok(ExclusiveGuard { cell: self })
    }
}

/// Access to an [`Exclusive`]'s state; released when dropped (also by a panic).
struct ExclusiveGuard<'a, T> {
    cell: &'a Exclusive<T>,
}

impl<T> std::ops::Deref for ExclusiveGuard<'_, T> {
    type Target = T;
    fn deref(&self) -> &T {
        // SAFETY: `in_use` makes this guard the only access to the value.
        unsafe { &*self.cell.value.get() }
    }
}

impl<T> std::ops::DerefMut for ExclusiveGuard<'_, T> {
    fn deref_mut(&mut self) -> &mut T {
        // SAFETY: as in `deref`.
        unsafe { &mut *self.cell.value.get() }
    }
}

impl<T> Drop for ExclusiveGuard<'_, T> {
    fn drop(&mut self) {
        self.cell.in_use.store(false, Ordering::Release);
    }
}

/// Hands `value` to the C caller as an opaque handle written to `out`.
fn give<T>(out: &mut *mut T, value: T) {
    *out = Box::into_raw(Box::new(value));
}

/// Frees a handle made by [`give`] (NULL is a no-op), inside the [`boundary`].
///
/// # Safety
/// `handle` is NULL or came from [`give`] and was not freed.
unsafe fn free_handle<T>(handle: *mut T) {
    if !handle.is_null() {
        // SAFETY: the caller's guarantee.
        boundary(|| drop(unsafe { Box::from_raw(handle) }));
    }
}

/// The referent of a required pointer, or `FP_STATUS_NULL_POINTER` naming it.
///
/// # Safety
/// `ptr` is NULL or valid for reads for the returned lifetime.
unsafe fn need<'a, T>(ptr: *const T, name: &str) -> Result<&'a T, fp_status> {
    // SAFETY: the caller's guarantee.
    unsafe { ptr.as_ref() }.ok_or_else(|| {
        fail(
            fp_status::FP_STATUS_NULL_POINTER,
            format!("`{name}` is NULL"),
        )
    })
}

/// Like [`need`], mutable.
///
/// # Safety
/// `ptr` is NULL or valid for reads and writes for the returned lifetime, unaliased.
unsafe fn need_mut<'a, T>(ptr: *mut T, name: &str) -> Result<&'a mut T, fp_status> {
    // SAFETY: the caller's guarantee.
    unsafe { ptr.as_mut() }.ok_or_else(|| {
        fail(
            fp_status::FP_STATUS_NULL_POINTER,
            format!("`{name}` is NULL"),
        )
    })
}

/// A required NUL-terminated UTF-8 string argument.
fn c_str<'a>(ptr: *const c_char, name: &str) -> Result<&'a str, fp_status> {
    if ptr.is_null() {
        return Err(fail(
            fp_status::FP_STATUS_NULL_POINTER,
            format!("`{name}` is NULL"),
        ));
    }
    // SAFETY: the caller passes a NUL-terminated string (checked non-NULL above).
    unsafe { CStr::from_ptr(ptr) }.to_str().map_err(|_| {
        fail(
            fp_status::FP_STATUS_INVALID_ARGUMENT,
            format!("`{name}` is not UTF-8"),
        )
    })
}

/// An optional NUL-terminated UTF-8 string argument (NULL = `None`).
fn opt_c_str<'a>(ptr: *const c_char, name: &str) -> Result<Option<&'a str>, fp_status> {
    if ptr.is_null() {
        return Ok(None);
    }
    c_str(ptr, name).map(Some)
}

/// The `struct_size` a versioned struct starts with.
fn struct_size_of<T>(ptr: *const T) -> usize {
    // SAFETY: every versioned struct starts with `size_t struct_size` (checked per type
    // by `versioned!`), and `ptr` is valid for reads of at least that field.
    unsafe { ptr.cast::<usize>().read_unaligned() }
}

/// A caller's versioned struct (options): the bytes its `struct_size` covers over
/// `defaults`, the fields it does not know from `defaults`. NULL gives `defaults`. A size
/// that is not a published layout ([`check_size`]) is `FP_STATUS_INVALID_ARGUMENT`.
///
/// # Safety
/// `ptr` is NULL or valid for reads of its `struct_size` bytes.
unsafe fn read_sized<T: Copy>(
    ptr: *const T,
    defaults: T,
    min_size: usize,
    name: &str,
) -> Result<T, fp_status> {
    if ptr.is_null() {
        return Ok(defaults);
    }
    let size = struct_size_of(ptr);
    check_size::<T>(size, min_size, name)?;
    let mut value = defaults;
    let n = size.min(std::mem::size_of::<T>());
    // SAFETY: `ptr` holds `size >= n` readable bytes; `value` is a T of at least `n`.
    unsafe { std::ptr::copy_nonoverlapping(ptr.cast::<u8>(), (&raw mut value).cast::<u8>(), n) };
    Ok(value)
}

/// Writes `value` into the caller's versioned struct (stats, info): only the bytes its
/// `struct_size` covers, keeping that size. A size that is not a published layout
/// ([`check_size`]) is refused and nothing is written.
///
/// # Safety
/// `out` is NULL (`FP_STATUS_NULL_POINTER`) or valid for writes of its `struct_size`
/// bytes.
unsafe fn write_sized<T: Copy>(
    out: *mut T,
    value: T,
    min_size: usize,
    name: &str,
) -> Result<(), fp_status> {
    // No reference to `out` is ever formed: an older caller's struct is smaller than T.
    if out.is_null() {
        return Err(fail(fp_status::FP_STATUS_NULL_POINTER, "`out` is NULL"));
    }
    let size = struct_size_of(out);
    check_size::<T>(size, min_size, name)?;
    let n = size.min(std::mem::size_of::<T>());
    let header = std::mem::size_of::<usize>();
    // SAFETY: `out` holds `size >= n >= header` writable bytes; the caller's struct_size
    // (the first `header` bytes) is kept.
    unsafe {
        std::ptr::copy_nonoverlapping(
            (&raw const value).cast::<u8>().add(header),
            out.cast::<u8>().add(header),
            n - header,
        )
    };
    Ok(())
}

/// A versioned struct's size must be one of its published layouts: the first one
/// (`min_size`) or at least this library's (a newer caller's; its extra fields are not
/// ours). A size in between would split a field between the caller's bytes and ours.
fn check_size<T>(size: usize, min_size: usize, name: &str) -> Result<(), fp_status> {
    let full = std::mem::size_of::<T>();
    if size != min_size && size < full {
        return Err(fail(
            fp_status::FP_STATUS_INVALID_ARGUMENT,
            format!(
                "{name}.struct_size is {size}: expected sizeof({name}) = {full} (or {min_size}, its first layout); the _default() functions set it"
            ),
        ));
    }
    Ok(())
}

/// Checks at compile time that a versioned struct starts with `struct_size: usize`.
macro_rules! versioned {
    ($t:ty) => {
        const _: () = assert!(std::mem::offset_of!($t, struct_size) == 0);
    };
}
use versioned;

/// The library version, e.g. "0.1.0" (static storage).
#[no_mangle]
pub extern "C" fn fp_version() -> *const c_char {
    static VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), "\0");
    VERSION.as_ptr().cast()
}

/// The library's `FP_ABI_VERSION`: compare it with the header's at start-up.
#[no_mangle]
pub extern "C" fn fp_abi_version() -> u32 {
    FP_ABI_VERSION
}

/// The name of a status code, e.g. "FP_STATUS_IO" (static storage; "FP_STATUS_(unknown)"
/// for a value this library does not define).
#[no_mangle]
pub extern "C" fn fp_status_name(status: i32) -> *const c_char {
    match fp_status::ALL.get(status as usize) {
        Some(s) if status >= 0 => s.name().as_ptr(),
        _ => c"FP_STATUS_(unknown)".as_ptr(),
    }
}

/// The message of the last failed call on this thread (NUL-terminated, valid until the
/// next failing call on this thread; "" when none failed).
#[no_mangle]
pub extern "C" fn fp_last_error() -> *const c_char {
    LAST_ERROR
        .try_with(|e| match &*e.borrow() {
            LastError::Static(s) => s.as_ptr(),
            LastError::Owned(s) => s.as_ptr(),
        })
        .unwrap_or(c"".as_ptr())
}

const _: () = assert!(
    crate::reb::MAX_ROUTES == 16,
    "the C structs use 16-slot route arrays"
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_constants_are_the_crate_version() {
        let parts: Vec<u32> = env!("CARGO_PKG_VERSION")
            .split('.')
            .map(|p| p.parse().unwrap())
            .collect();
        assert_eq!(
            parts,
            [FP_VERSION_MAJOR, FP_VERSION_MINOR, FP_VERSION_PATCH]
        );
    }

    #[repr(C)]
    #[derive(Clone, Copy, Debug, PartialEq)]
    struct Grown {
        struct_size: usize,
        old: u32,
        new: u32,
    }
    versioned!(Grown);

    #[test]
    fn sized_structs_read_and_write_only_what_the_caller_knows() {
        let defaults = Grown {
            struct_size: std::mem::size_of::<Grown>(),
            old: 1,
            new: 2,
        };
        let min = std::mem::offset_of!(Grown, new);
        // A caller from before `new` existed: its field is read, `new` is the default,
        // and a write leaves the bytes past its size alone.
        let old_caller = Grown {
            struct_size: min,
            old: 7,
            new: 99,
        };
        let read = unsafe { read_sized(&old_caller, defaults, min, "grown") }.unwrap();
        assert_eq!((read.old, read.new), (7, 2));
        let mut out = old_caller;
        unsafe { write_sized(&mut out, defaults, min, "grown") }.unwrap();
        assert_eq!(
            out,
            Grown {
                struct_size: min,
                old: 1,
                new: 99
            }
        );
        // Between the two layouts (it would split `new`), too small, or NULL.
        let between = Grown {
            struct_size: min + 2,
            ..old_caller
        };
        assert!(unsafe { read_sized(&between, defaults, min, "grown") }.is_err());
        let tiny = Grown {
            struct_size: 4,
            ..old_caller
        };
        assert_eq!(
            unsafe { read_sized(&tiny, defaults, min, "grown") },
            Err(fp_status::FP_STATUS_INVALID_ARGUMENT)
        );
        let mut out = tiny;
        assert!(unsafe { write_sized(&mut out, defaults, min, "grown") }.is_err());
        assert_eq!(out, tiny, "nothing written on a refusal");
        assert_eq!(
            unsafe { read_sized(std::ptr::null(), defaults, min, "grown") },
            Ok(defaults)
        );
    }
}
