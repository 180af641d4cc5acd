//! Policy backends from shared libraries (contract 5, `failpatch-plugin-abi`): the host
//! side. A plugin is opened with libloading, its entry checked (major version and
//! `struct_size` first, never read past `struct_size`), and each instance keeps the
//! library loaded until it is destroyed. Every plugin failure becomes a [`BackendError`]
//! carrying the plugin's own message.
//!
//! The observation tensors go to the plugin's `run_prefix` (when it has one) and to every
//! `run_step`, as borrowed descriptors: the plugin decides how it splits the work, so the
//! manifest's `prefix.onnx`, which belongs to the built-in backends, does not matter here.

use super::{BackendError, BackendSpec, PolicyBackend};
use crate::export::manifest::{ElemType, InputSpec};
use crate::export::observation::TensorData;
use crate::export::Observation;
use failpatch_plugin_abi as abi;
use std::ffi::{c_char, c_void, CString};
use std::path::{Path, PathBuf};
use std::sync::Arc;

const NAME: &str = "plugin";
/// Size of the error buffer handed to the plugin.
const ERR_LEN: usize = 1024;
/// Longest plugin name read from the entry (a name without a NUL is cut here).
const MAX_NAME: usize = 64;

/// Splits a CLI location `PATH[?config]` into the library path and the config string
/// (empty when there is no `?`).
pub fn split_location(location: &str) -> (PathBuf, String) {
    match location.split_once('?') {
        Some((path, config)) => (PathBuf::from(path), config.to_string()),
        None => (PathBuf::from(location), String::new()),
    }
}

/// An opened plugin library with its checked entry. Shared (`Arc`) by every instance
/// created from it, so the library stays loaded while any of them lives.
pub struct PluginLibrary {
    path: PathBuf,
    name: String,
    abi_minor: u32,
    entry: abi::fp_plugin_entry,
    /// Closed when the last instance is gone (declared last: dropped after everything).
    _library: libloading::Library,
}

impl std::fmt::Debug for PluginLibrary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PluginLibrary")
            .field("path", &self.path)
            .field("name", &self.name)
            .field("abi_minor", &self.abi_minor)
            .field("has_prefix", &self.entry.run_prefix.is_some())
            .finish_non_exhaustive()
    }
}

// SAFETY: the entry is an immutable table of function pointers; the ABI allows `create`
// and `destroy` from any thread, and an instance's other calls are serialised by
// `PluginBackend` (`&mut self`).
unsafe impl Send for PluginLibrary {}
unsafe impl Sync for PluginLibrary {}

impl PluginLibrary {
    /// Opens the shared library at `path` and checks its `fp_plugin_entry_v1`.
    pub fn open(path: &Path) -> Result<Arc<Self>, BackendError> {
        let fail = |reason: String| BackendError::Load {
            backend: NAME,
            graph: path.to_path_buf(),
            reason,
        };
        if !path.is_file() {
            return Err(fail("no such plugin file".into()));
        }
        // SAFETY: opening a library runs its initialisers; loading a plugin means trusting
        // its code, which is the point of a plugin.
        let library = unsafe { libloading::Library::new(path) }
            .map_err(|e| fail(format!("not a loadable shared library: {e}")))?;
        // SAFETY: the symbol is looked up as a data address, not called.
        let address: *const abi::fp_plugin_entry_header = match unsafe {
            library.get::<*const abi::fp_plugin_entry_header>(abi::FP_PLUGIN_ENTRY_SYMBOL)
        } {
            Ok(symbol) => *symbol,
            Err(e) => {
                return Err(fail(format!(
                    "not a failpatch plugin: it exports no `fp_plugin_entry_v1` ({e})"
                )))
            }
        };
        if address.is_null() {
            return Err(fail("`fp_plugin_entry_v1` is a NULL symbol".into()));
        }
        // The header first: nothing else is read before the version and size are checked.
        // SAFETY: every entry begins with the header (contract 5).
        let header = unsafe { address.read_unaligned() };
        if header.abi_major != abi::FP_PLUGIN_ABI_MAJOR {
            return Err(fail(format!(
                "plugin ABI version {}.{} is not supported: this host implements {}.{} (major versions must match)",
                header.abi_major,
                header.abi_minor,
                abi::FP_PLUGIN_ABI_MAJOR,
                abi::FP_PLUGIN_ABI_MINOR
            )));
        }
        if header.struct_size < abi::FP_PLUGIN_ENTRY_V1_SIZE {
            return Err(fail(format!(
                "the entry's struct_size is {} bytes, smaller than the {} bytes of a v1 entry",
                header.struct_size,
                abi::FP_PLUGIN_ENTRY_V1_SIZE
            )));
        }
        // Copy at most struct_size bytes into a zeroed entry: fields the plugin's struct
        // does not have stay NULL (None), and nothing past struct_size is read.
        let mut entry = std::mem::MaybeUninit::<abi::fp_plugin_entry>::zeroed();
        let len = header.struct_size.min(abi::FP_PLUGIN_ENTRY_V1_SIZE);
        // SAFETY: the plugin declares `struct_size` readable bytes at `address`; `len` is
        // at most that and at most the destination's size. All-zero is a valid entry
        // (NULL pointers, None function pointers).
        let entry = unsafe {
            std::ptr::copy_nonoverlapping(
                address.cast::<u8>(),
                entry.as_mut_ptr().cast::<u8>(),
                len,
            );
            entry.assume_init()
        };
        for (function, missing) in [
            ("create", entry.create.is_none()),
            ("destroy", entry.destroy.is_none()),
            ("describe", entry.describe.is_none()),
            ("run_step", entry.run_step.is_none()),
        ] {
            if missing {
                return Err(fail(format!(
                    "the required function `{function}` is NULL in fp_plugin_entry_v1"
                )));
            }
        }
        let name = if entry.name.is_null() {
            path.file_stem()
                .map_or_else(|| NAME.to_string(), |s| s.to_string_lossy().into_owned())
        } else {
            // SAFETY: a non-NULL name points to a NUL-terminated string; at most MAX_NAME
            // bytes are read even if the NUL is missing.
            let bytes: Vec<u8> = (0..MAX_NAME)
                .map(|i| unsafe { *entry.name.add(i) } as u8)
                .take_while(|&b| b != 0)
                .collect();
            String::from_utf8_lossy(&bytes).into_owned()
        };
        Ok(Arc::new(Self {
            path: path.to_path_buf(),
            name,
            abi_minor: header.abi_minor,
            entry,
            _library: library,
        }))
    }

    /// The plugin's name (from the entry, else the file name).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The library file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The minor ABI version the plugin was built against.
    pub fn abi_minor(&self) -> u32 {
        self.abi_minor
    }

    /// Whether the plugin has a `run_prefix`.
    pub fn has_prefix(&self) -> bool {
        self.entry.run_prefix.is_some()
    }
}

/// The plugin's error buffer, NUL-terminated defensively after every call.
struct ErrorBuffer(Box<[c_char; ERR_LEN]>);

impl ErrorBuffer {
    fn new() -> Self {
        Self(Box::new([0; ERR_LEN]))
    }

    /// Clears the message and hands out the buffer for one call.
    fn arm(&mut self) -> *mut c_char {
        self.0[0] = 0;
        self.0.as_mut_ptr()
    }

    /// The message the plugin wrote (never read past the buffer).
    fn message(&mut self) -> String {
        self.0[ERR_LEN - 1] = 0;
        let message = abi::read_message(&self.0[..]);
        if message.is_empty() {
            "(the plugin gave no message)".into()
        } else {
            message
        }
    }
}

/// One instance of a plugin, run as a policy backend.
pub struct PluginBackend {
    instance: *mut c_void,
    library: Arc<PluginLibrary>,
    horizon: usize,
    action_dim: usize,
    hidden_dim: usize,
    observation: Vec<InputSpec>,
    /// Descriptor names and shapes, built once; data pointers are set per call.
    _names: Vec<CString>,
    _shapes: Vec<Vec<i64>>,
    tensors: Vec<abi::fp_plugin_tensor>,
    err: ErrorBuffer,
}

// SAFETY: the ABI lets an instance move between threads as long as its calls do not
// overlap; `PolicyBackend` methods take `&mut self`, and `PluginBackend` is not `Sync`.
unsafe impl Send for PluginBackend {}

impl std::fmt::Debug for PluginBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PluginBackend")
            .field("library", &self.library)
            .field("horizon", &self.horizon)
            .field("action_dim", &self.action_dim)
            .field("hidden_dim", &self.hidden_dim)
            .finish_non_exhaustive()
    }
}

impl Drop for PluginBackend {
    fn drop(&mut self) {
        // The instance is destroyed first; the library (in `self.library`) is released
        // after this body, when the fields drop.
        if let Some(destroy) = self.library.entry.destroy {
            // SAFETY: `instance` came from a successful `create` and is destroyed once.
            unsafe { destroy(self.instance) };
        }
    }
}

/// Opens the plugin at `path` and creates an instance from `config` for the policy `spec`
/// (the CLI's `--backend plugin:PATH[?config]`).
pub fn load(spec: &BackendSpec, path: &Path, config: &str) -> Result<PluginBackend, BackendError> {
    PluginBackend::new(PluginLibrary::open(path)?, spec, config)
}

fn dtype_code(dtype: ElemType) -> abi::fp_plugin_dtype {
    match dtype {
        ElemType::F32 => abi::FP_PLUGIN_DTYPE_F32,
        ElemType::F16 => abi::FP_PLUGIN_DTYPE_F16,
        ElemType::I64 => abi::FP_PLUGIN_DTYPE_I64,
        ElemType::I32 => abi::FP_PLUGIN_DTYPE_I32,
        ElemType::Bool => abi::FP_PLUGIN_DTYPE_BOOL,
    }
}

fn data_of(data: &TensorData) -> (*const c_void, usize) {
    fn raw<T>(v: &[T]) -> (*const c_void, usize) {
        (v.as_ptr().cast(), std::mem::size_of_val(v))
    }
    match data {
        TensorData::F32(v) => raw(v),
        TensorData::F16(v) => raw(v),
        TensorData::I64(v) => raw(v),
        TensorData::I32(v) => raw(v),
        // Rust's bool is one byte, 0 or 1: the ABI's BOOL.
        TensorData::Bool(v) => raw(v),
    }
}

impl PluginBackend {
    /// Creates an instance of `library` from `config`, checks the dimensions it describes
    /// against `spec`, and prepares the observation descriptors.
    pub fn new(
        library: Arc<PluginLibrary>,
        spec: &BackendSpec,
        config: &str,
    ) -> Result<Self, BackendError> {
        let fail = |reason: String| BackendError::Load {
            backend: NAME,
            graph: library.path.clone(),
            reason,
        };
        let config_c = CString::new(config)
            .map_err(|_| fail("the plugin config string contains a NUL byte".into()))?;
        let create = library
            .entry
            .create
            .expect("checked in PluginLibrary::open: create is not NULL");
        let mut err = ErrorBuffer::new();
        let mut instance: *mut c_void = std::ptr::null_mut();
        // SAFETY: arguments follow the ABI: a NUL-terminated config, a valid out pointer
        // and an ERR_LEN-byte error buffer.
        let status = unsafe { create(config_c.as_ptr(), &mut instance, err.arm(), ERR_LEN) };
        if status != abi::FP_PLUGIN_OK {
            return Err(fail(format!(
                "`{}` create failed (status {status}): {}",
                library.name,
                err.message()
            )));
        }
        if instance.is_null() {
            return Err(fail(format!(
                "`{}` create reported success but returned no instance",
                library.name
            )));
        }
        let names: Vec<CString> = spec
            .observation
            .iter()
            .map(|o| CString::new(o.name.as_str()))
            .collect::<Result<_, _>>()
            .map_err(|_| fail("an observation name contains a NUL byte".into()))?;
        let shapes: Vec<Vec<i64>> = spec
            .observation
            .iter()
            .map(|o| o.shape.iter().map(|&d| d as i64).collect())
            .collect();
        let tensors = spec
            .observation
            .iter()
            .zip(&names)
            .zip(&shapes)
            .map(|((o, name), shape)| abi::fp_plugin_tensor {
                name: name.as_ptr(),
                dtype: dtype_code(o.dtype),
                shape: shape.as_ptr(),
                rank: shape.len(),
                data: std::ptr::null(),
                byte_len: 0,
            })
            .collect();
        // From here on, dropping `backend` destroys the instance.
        let mut backend = Self {
            instance,
            library: Arc::clone(&library),
            horizon: spec.horizon,
            action_dim: spec.action_dim,
            hidden_dim: spec.hidden_dim,
            observation: spec.observation.clone(),
            _names: names,
            _shapes: shapes,
            tensors,
            err,
        };
        let describe = library
            .entry
            .describe
            .expect("checked in PluginLibrary::open: describe is not NULL");
        let mut desc = abi::fp_plugin_desc {
            struct_size: std::mem::size_of::<abi::fp_plugin_desc>(),
            ..Default::default()
        };
        // SAFETY: a live instance, a valid out pointer and the error buffer.
        let status = unsafe { describe(instance, &mut desc, backend.err.arm(), ERR_LEN) };
        if status != abi::FP_PLUGIN_OK {
            return Err(fail(format!(
                "`{}` describe failed (status {status}): {}",
                library.name,
                backend.err.message()
            )));
        }
        let found = (desc.horizon, desc.action_dim, desc.hidden_dim);
        let expected = (spec.horizon, spec.action_dim, spec.hidden_dim);
        if found != expected {
            return Err(fail(format!(
                "`{}` produces horizon {}, action_dim {}, hidden_dim {}; the policy manifest has {}, {}, {}",
                library.name, found.0, found.1, found.2, expected.0, expected.1, expected.2
            )));
        }
        // The descriptors point into `_names`/`_shapes`, whose heap buffers do not move
        // when `backend` does.
        backend.err.arm();
        Ok(backend)
    }

    /// The library this instance came from.
    pub fn library(&self) -> &Arc<PluginLibrary> {
        &self.library
    }

    fn run_err(&mut self, function: &str, status: i32) -> BackendError {
        BackendError::Run {
            backend: NAME,
            graph: self.library.path.clone(),
            reason: format!(
                "`{}` {function} failed (status {status}): {}",
                self.library.name,
                self.err.message()
            ),
        }
    }

    /// Points the descriptors at the observation's buffers, checking each tensor against
    /// the manifest (no allocation unless it fails).
    fn bind(&mut self, observation: &Observation) -> Result<(), BackendError> {
        for (spec, tensor) in self.observation.iter().zip(self.tensors.iter_mut()) {
            let bad = |reason: String| BackendError::Run {
                backend: NAME,
                graph: self.library.path.clone(),
                reason,
            };
            let t = observation
                .get(&spec.name)
                .ok_or_else(|| bad(format!("observation `{}` missing", spec.name)))?;
            if t.data.dtype() != spec.dtype || t.shape != spec.shape || t.data.len() != spec.len() {
                return Err(bad(format!(
                    "observation `{}` is {} {:?}, the manifest says {} {:?}",
                    spec.name,
                    t.data.dtype().name(),
                    t.shape,
                    spec.dtype.name(),
                    spec.shape
                )));
            }
            let (data, byte_len) = data_of(&t.data);
            tensor.data = data;
            tensor.byte_len = byte_len;
        }
        Ok(())
    }

    /// Forgets the observation's buffers once a call is over.
    fn unbind(&mut self) {
        for tensor in &mut self.tensors {
            tensor.data = std::ptr::null();
            tensor.byte_len = 0;
        }
    }
}

impl PolicyBackend for PluginBackend {
    fn name(&self) -> &str {
        &self.library.name
    }

    fn run_prefix(&mut self, observation: &Observation) -> Result<(), BackendError> {
        let Some(run_prefix) = self.library.entry.run_prefix else {
            return Ok(());
        };
        self.bind(observation)?;
        // SAFETY: a live instance; descriptors valid for this call (they point into
        // `observation`, borrowed for its duration); the error buffer.
        let status = unsafe {
            run_prefix(
                self.instance,
                self.tensors.as_ptr(),
                self.tensors.len(),
                self.err.arm(),
                ERR_LEN,
            )
        };
        self.unbind();
        if status != abi::FP_PLUGIN_OK {
            return Err(self.run_err("run_prefix", status));
        }
        Ok(())
    }

    fn run_step(
        &mut self,
        observation: &Observation,
        x_t: &[f32],
        timestep: f32,
        hidden: &mut [f32],
    ) -> Result<(), BackendError> {
        let (x_len, hidden_len) = (
            self.horizon * self.action_dim,
            self.horizon * self.hidden_dim,
        );
        if x_t.len() != x_len || hidden.len() != hidden_len {
            return Err(BackendError::Run {
                backend: NAME,
                graph: self.library.path.clone(),
                reason: format!(
                    "x_t holds {} values and hidden {} values, expected H * A = {x_len} and H * d = {hidden_len}",
                    x_t.len(),
                    hidden.len()
                ),
            });
        }
        self.bind(observation)?;
        let run_step = self
            .library
            .entry
            .run_step
            .expect("checked in PluginLibrary::open: run_step is not NULL");
        // A plugin that reports success without filling all of hidden_out is caught below.
        hidden.fill(f32::NAN);
        // SAFETY: a live instance; descriptors, x_t and hidden valid for the call with
        // exactly the lengths passed; the error buffer.
        let status = unsafe {
            run_step(
                self.instance,
                self.tensors.as_ptr(),
                self.tensors.len(),
                x_t.as_ptr(),
                x_len,
                timestep,
                hidden.as_mut_ptr(),
                hidden_len,
                self.err.arm(),
                ERR_LEN,
            )
        };
        self.unbind();
        if status != abi::FP_PLUGIN_OK {
            return Err(self.run_err("run_step", status));
        }
        if let Some(index) = hidden.iter().position(|v| !v.is_finite()) {
            return Err(BackendError::Output {
                backend: NAME,
                graph: self.library.path.clone(),
                name: "hidden_out".into(),
                expected: format!("H * d = {hidden_len} finite values"),
                found: format!(
                    "a non-finite value at index {index} (unwritten or NaN) from `{}` run_step",
                    self.library.name
                ),
            });
        }
        Ok(())
    }
}
