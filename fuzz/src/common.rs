//! Shared helpers of the fuzz targets: a per-process scratch directory, fixtures built
//! once per process (a small valid REB, the raw-input test policy), byte readers, and the
//! finite-or-error check.
//!
//! The targets (fuzz_targets/*.rs) and the stable regression test
//! (../tests/fuzz_regressions.rs) call the same entry points with the same inputs; the
//! harness bodies live here in [`harness`] so that both use one copy.

use failpatch::reb::InitOptions;
use failpatch::reb::WeightDtype;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A directory of this process's own (created once, removed by nobody: a fuzz run is a
/// process; the files inside are overwritten on every input). Prefer `$FUZZ_TMPDIR`,
/// then /dev/shm (fast), then the system temp dir.
pub fn scratch_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let base = std::env::var_os("FUZZ_TMPDIR")
            .map(PathBuf::from)
            .or_else(|| {
                let shm = Path::new("/dev/shm");
                shm.is_dir().then(|| shm.to_path_buf())
            })
            .unwrap_or_else(std::env::temp_dir);
        let dir = base.join(format!("failpatch-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("create the fuzz scratch dir");
        dir
    })
}

/// A sub-directory of [`scratch_dir`] (created if needed).
pub fn scratch_sub(name: &str) -> PathBuf {
    let dir = scratch_dir().join(name);
    std::fs::create_dir_all(&dir).expect("create a scratch sub-dir");
    dir
}

/// The small REB every target that needs a valid one uses: d = 16, d_e = 32 (one split
/// part of 32 columns), K = 3, A = 4, f32, seed 7.
pub fn small_reb_options() -> InitOptions {
    InitOptions {
        hidden_dim: 16,
        expert_dim: 32,
        num_experts: 3,
        action_dim: 4,
        seed: 7,
        zero_down: false,
        dtype: WeightDtype::F32,
        null_bias: 0.0,
    }
}

/// The bytes of [`small_reb_options`].
pub fn small_reb_bytes() -> &'static [u8] {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| small_reb_options().to_bytes().expect("small REB"))
}

/// The small REB, loaded.
pub fn small_reb() -> std::sync::Arc<failpatch::Reb> {
    static REB: OnceLock<std::sync::Arc<failpatch::Reb>> = OnceLock::new();
    REB.get_or_init(|| {
        std::sync::Arc::new(failpatch::Reb::from_bytes(small_reb_bytes()).expect("small REB loads"))
    })
    .clone()
}

/// The small REB written to a file (for the C ABI, which loads from a path).
pub fn small_reb_path() -> &'static Path {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        let path = scratch_dir().join("small.reb");
        std::fs::write(&path, small_reb_bytes()).expect("write small.reb");
        path
    })
}

/// The raw-input test policy (testkit's small pi0.5-shaped export with the LeRobot
/// fixture's preprocessing and tokenizer), written once per process, and its case 0.
pub struct RawPolicy {
    /// Its directory.
    pub dir: PathBuf,
    /// Case 0 of the fixture (a valid frame, state and task).
    pub case: failpatch_testkit::lerobot_fixture::RawCase,
}

/// The [`RawPolicy`] of this process.
pub fn raw_policy() -> &'static RawPolicy {
    static POLICY: OnceLock<RawPolicy> = OnceLock::new();
    POLICY.get_or_init(|| {
        let dir = scratch_sub("raw-policy");
        let case = failpatch_testkit::lerobot_fixture::write_raw_test_policy(&dir, 0)
            .expect("write the raw test policy");
        RawPolicy { dir, case }
    })
}

/// Reads little-endian values off the front of a byte slice; past the end it yields 0
/// (so every input means something).
pub struct Bytes<'a> {
    data: &'a [u8],
}

impl<'a> Bytes<'a> {
    /// A reader of `data`.
    pub fn new(data: &'a [u8]) -> Self {
        Self { data }
    }

    /// The next `n` bytes (fewer at the end).
    pub fn take(&mut self, n: usize) -> &'a [u8] {
        let n = n.min(self.data.len());
        let (head, tail) = self.data.split_at(n);
        self.data = tail;
        head
    }

    /// What is left.
    pub fn rest(&mut self) -> &'a [u8] {
        self.take(self.data.len())
    }

    /// Bytes left.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether nothing is left.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The next byte.
    pub fn u8(&mut self) -> u8 {
        self.take(1).first().copied().unwrap_or(0)
    }

    /// The next little-endian u16.
    pub fn u16(&mut self) -> u16 {
        let mut b = [0u8; 2];
        let s = self.take(2);
        b[..s.len()].copy_from_slice(s);
        u16::from_le_bytes(b)
    }

    /// The next little-endian u32.
    pub fn u32(&mut self) -> u32 {
        let mut b = [0u8; 4];
        let s = self.take(4);
        b[..s.len()].copy_from_slice(s);
        u32::from_le_bytes(b)
    }

    /// The next little-endian u64.
    pub fn u64(&mut self) -> u64 {
        let mut b = [0u8; 8];
        let s = self.take(8);
        b[..s.len()].copy_from_slice(s);
        u64::from_le_bytes(b)
    }

    /// The next little-endian f32 (any bit pattern).
    pub fn f32(&mut self) -> f32 {
        f32::from_bits(self.u32())
    }

    /// The next f32, made finite: a non-finite bit pattern becomes its mantissa as a
    /// small number (so inputs are finite but may be huge).
    pub fn finite_f32(&mut self) -> f32 {
        let x = self.f32();
        if x.is_finite() {
            x
        } else {
            (x.to_bits() & 0x7f_ffff) as f32 * 1e-3
        }
    }
}

/// Panics (a fuzz finding) when `values` holds a NaN or infinity: an OK result of a
/// finite input must be finite (issue 30, finite-or-error).
pub fn assert_finite(what: &str, values: &[f32]) {
    if let Some(i) = values.iter().position(|x| !x.is_finite()) {
        panic!(
            "finite-or-error violated: {what}[{i}] = {} returned as OK from a finite input",
            values[i]
        );
    }
}

/// The repository root (from testkit's fixture path, which both the fuzz crate and the
/// root test package can see).
pub fn repo_root() -> PathBuf {
    failpatch_testkit::lerobot_fixture::fixture_dir().join("../../../..")
}

extern "C" {
    fn dlopen(filename: *const std::ffi::c_char, flag: std::ffi::c_int) -> *mut std::ffi::c_void;
    fn dlsym(
        handle: *mut std::ffi::c_void,
        symbol: *const std::ffi::c_char,
    ) -> *mut std::ffi::c_void;
}

type SetFn = unsafe extern "C" fn(*const u8, usize);

/// fuzz/plugin/fuzz_plugin.c compiled into this process's scratch dir and held open
/// (so it stays loaded, and its configuration with it, across the host's opens).
fn fuzz_plugin() -> &'static (PathBuf, usize) {
    static PLUGIN: OnceLock<(PathBuf, usize)> = OnceLock::new();
    PLUGIN.get_or_init(|| {
        let root = repo_root();
        let out = scratch_dir().join("libfuzz_plugin.so");
        let output = std::process::Command::new("gcc")
            .args([
                "-std=c11", "-O1", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC", "-I",
            ])
            .arg(root.join("include"))
            .arg(root.join("fuzz/plugin/fuzz_plugin.c"))
            .arg("-o")
            .arg(&out)
            .output()
            .expect("gcc runs");
        assert!(
            output.status.success(),
            "gcc fuzz_plugin.c: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        let c = std::ffi::CString::new(out.to_str().expect("utf-8")).expect("path");
        // SAFETY: our own library; RTLD_NOW (2).
        let handle = unsafe { dlopen(c.as_ptr(), 2) };
        assert!(!handle.is_null(), "dlopen the fuzz plugin");
        let set = unsafe { dlsym(handle, c"fuzz_plugin_set".as_ptr()) };
        assert!(!set.is_null(), "fuzz_plugin_set");
        (out, set as usize)
    })
}

fn plugin_export() -> &'static failpatch::policy::PolicyExport {
    static E: OnceLock<failpatch::policy::PolicyExport> = OnceLock::new();
    E.get_or_init(|| failpatch::policy::PolicyExport::load(&raw_policy().dir).expect("export"))
}

fn plugin_observation() -> &'static failpatch::export::Observation {
    static O: OnceLock<failpatch::export::Observation> = OnceLock::new();
    O.get_or_init(|| {
        let case = &raw_policy().case;
        let manifest = failpatch::export::Manifest::load(&raw_policy().dir).expect("manifest");
        let mut pre = failpatch::preprocess::Preprocessor::new(&raw_policy().dir, &manifest)
            .expect("preprocessor");
        let frame = failpatch::preprocess::Frame {
            camera: &case.camera,
            height: case.height,
            width: case.width,
            channels: 3,
            data: &case.frame,
        };
        pre.observation(&failpatch::preprocess::RawObservation {
            frames: std::slice::from_ref(&frame),
            state: Some(&case.state),
            task: &case.task,
        })
        .expect("fixture observation")
    })
}

/// The plugin entry target (see fuzz/plugin/fuzz_plugin.c for the layout): the plugin is
/// configured from the input, opened by the host (PluginLibrary::open), instantiated and
/// described (PluginBackend::new against the raw test policy's spec), then a chunk is
/// inferred; an OK chunk whose plugin answers were finite must be finite.
pub fn plugin_entry(data: &[u8]) -> Result<String, String> {
    use failpatch::backend::plugin::{PluginBackend, PluginLibrary};
    let (path, set) = fuzz_plugin();
    let export = plugin_export();
    let spec = &export.spec;
    let mut cfg = data.to_vec();
    if cfg.len() < 56 {
        cfg.resize(56, 0);
    }
    cfg[32..40].copy_from_slice(&(spec.horizon as u64).to_le_bytes());
    cfg[40..48].copy_from_slice(&(spec.action_dim as u64).to_le_bytes());
    cfg[48..56].copy_from_slice(&(spec.hidden_dim as u64).to_le_bytes());
    // SAFETY: the plugin copies at most 4096 bytes of the slice.
    let set: SetFn = unsafe { std::mem::transmute::<usize, SetFn>(*set) };
    unsafe { set(cfg.as_ptr(), cfg.len()) };
    let values_finite = cfg[56..cfg.len().min(4096)]
        .chunks_exact(4)
        .all(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite());
    let library = PluginLibrary::open(path).map_err(|e| e.to_string())?;
    let name = library.name().to_string();
    assert!(name.len() <= 64, "plugin name of {} bytes kept", name.len());
    let backend = PluginBackend::new(library, spec, "fuzz").map_err(|e| e.to_string())?;
    let mut policy = failpatch::policy::Policy::with_backend(export.clone(), Box::new(backend));
    let chunk = policy
        .infer(
            plugin_observation(),
            failpatch::policy::Noise::Seed(1),
            None,
        )
        .map_err(|e| e.to_string())?;
    if values_finite {
        assert_finite("plugin chunk actions", &chunk.actions);
    }
    Ok(format!("plugin `{name}`: {} actions", chunk.actions.len()))
}

/// With `FAILPATCH_FUZZ_DEBUG` set, prints each input's outcome (to see which seeds a
/// parser accepts: `FAILPATCH_FUZZ_DEBUG=1 target/.../<target> -runs=0 corpus/<target>`).
pub fn report<T: std::fmt::Debug, E: std::fmt::Debug>(outcome: &Result<T, E>) {
    static DEBUG: OnceLock<bool> = OnceLock::new();
    if *DEBUG.get_or_init(|| std::env::var_os("FAILPATCH_FUZZ_DEBUG").is_some()) {
        eprintln!("outcome: {outcome:?}");
    }
}

/// With `FAILPATCH_FUZZ_SKIP_KNOWN` set (scripts/fuzz.sh --skip-known), inputs that only
/// reproduce an already-reported finding return early, so a run explores past it. The
/// regression test never sets it.
pub fn skip_known() -> bool {
    static SKIP: OnceLock<bool> = OnceLock::new();
    *SKIP.get_or_init(|| std::env::var_os("FAILPATCH_FUZZ_SKIP_KNOWN").is_some())
}
