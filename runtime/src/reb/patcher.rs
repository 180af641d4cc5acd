//! The Top-1 patch of one chunk's action hidden states (docs/method.md, steps 1-5).
//!
//! A [`Patcher`] owns scratch for up to `max_rows` rows, allocated in [`Patcher::new`],
//! so [`Patcher::patch`] performs no heap allocation and no syscall. It belongs to one
//! thread at a time; the [`Reb`] it reads is shared.
//!
//! With [`PatcherOptions::threads`] `N > 1` an expert route is split across `N` threads
//! (the caller and `N - 1` pre-spawned workers the patcher owns, see [`super::pool`]):
//! each computes the expert over `1/N` of its hidden columns ([`super::split`]) and the
//! caller sums the partial `dZ`s. The only syscalls are a futex wake per parked worker
//! and, while waiting, `sched_yield`.

use super::int8_expert::{self, Int8Scratch};
use super::pool::{PoolError, PoolOptions, WorkerPool};
use super::split::{max_parts, SplitExperts};
use super::{Bf16Expert, Expert, Reb};
use crate::kernels::{bf16_row_stride, bf16_scratch_rows};
use half::bf16;
use std::sync::Arc;
use std::time::Duration;

/// The most rows a patcher takes (`max_rows`): far above any action chunk (pi0.5: 50),
/// and small enough that its scratch (about `max_rows * (3 d + d_e)` floats) is always a
/// sane allocation rather than an abort.
pub const MAX_PATCH_ROWS: usize = 1 << 16;

/// Size of the fixed route-probability arrays (contracts 3 and 4): K + 1 <= 16.
pub const MAX_ROUTES: usize = 16;

/// How the route is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RouteMode {
    /// The router's Top-1 choice (the FailPatch inference rule).
    Top1,
    /// Always the Null route: the base policy, with the router still evaluated.
    Null,
    /// Always expert `r` (1..=K), for benchmarks and ablations.
    Expert(u32),
}

/// The arithmetic of the expert GEMMs (gate/up and down). The router, the residual
/// add and `W_v` are f32 in every precision.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// f32 weights and activations (the reference numerics).
    #[default]
    F32,
    /// bf16 weights (the f32 weights rounded once, packed when the patcher is created)
    /// and bf16 activations (rounded per call), accumulated in f32: about 2x less weight
    /// traffic and, with AMX-BF16 tiles (or AVX512-BF16), more multiply-adds per
    /// instruction (AMX: about 3.5x faster than f32 on the paper shapes). Relative
    /// (Frobenius) error of `dZ` about 4e-3 on the paper shapes (of `Z'` and `v` about
    /// 3e-4); without AVX512-BF16, AVX2 FMAs (or a portable kernel) compute the same
    /// rounded products in f32 (bit-identical to the AVX512-BF16 kernel; AMX differs by
    /// ~1e-6), at about the f32 speed.
    Bf16,
    /// int8 weights (symmetric, one scale per output channel, quantized when the
    /// patcher is created) and int8 activations (`Z` and the SwiGLU layer, one scale
    /// per row, per call), summed exactly in i32 (AMX-INT8 tiles, else AVX2, else
    /// portable, all bit-identical): half the weight bytes of bf16. Relative
    /// (Frobenius) error against f32 on the random paper-shaped REB: `dZ` 2.6e-2 (most
    /// of it from quantizing the SwiGLU layer), `Z'` and `v` 1.6e-3; on a trained
    /// synthetic REB `dZ` 9e-3 (runtime/tests/int8_patch.rs,
    /// trainer/tests/int8_synthetic.rs).
    Int8,
}

impl Precision {
    /// The name used on the command line and in benchmark tables (`f32`, `bf16`,
    /// `int8`).
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Int8 => "int8",
        }
    }
}

/// A [`Precision`] name that is not `f32`, `bf16` or `int8`.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("unknown precision {0:?}: expected f32, bf16 or int8")]
pub struct ParsePrecisionError(pub String);

impl std::str::FromStr for Precision {
    type Err = ParsePrecisionError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            "int8" => Ok(Precision::Int8),
            other => Err(ParsePrecisionError(other.to_string())),
        }
    }
}

/// Options fixed when a [`Patcher`] is created.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PatcherOptions {
    /// Most rows (`H`) one call may patch; scratch is sized for it.
    pub max_rows: usize,
    /// Inference-time guard: clamp each row's `||dZ_t||` to this value (off when None).
    pub max_patch_norm: Option<f32>,
    /// How the route is chosen.
    pub route_mode: RouteMode,
    /// Arithmetic of the expert GEMMs (default f32).
    pub precision: Precision,
    /// Threads that compute an expert route, the caller included (default 1; at most
    /// [`super::MAX_THREADS`] and `d_e / 32` rounded up).
    pub threads: usize,
    /// Pin worker `i` (1..threads) to CPU `worker_cpu + i - 1` (default: not pinned).
    pub worker_cpu: Option<usize>,
    /// Run the workers under SCHED_FIFO at this priority (default: the creating thread's
    /// policy, which they inherit).
    pub worker_fifo_priority: Option<i32>,
    /// How long an idle worker polls for the next call before it parks (default 200 us);
    /// [`Patcher::wake_workers`] makes the workers poll again ahead of a call.
    pub worker_spin: Duration,
}

impl Default for PatcherOptions {
    fn default() -> Self {
        Self {
            max_rows: 50,
            max_patch_norm: None,
            route_mode: RouteMode::Top1,
            precision: Precision::F32,
            threads: 1,
            worker_cpu: None,
            worker_fifo_priority: None,
            worker_spin: Duration::from_micros(200),
        }
    }
}

/// Why a [`Patcher`] could not be created.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PatcherError {
    /// `max_rows` was 0.
    #[error("max_rows must be at least 1")]
    ZeroRows,
    /// `max_rows` is above [`MAX_PATCH_ROWS`].
    #[error("max_rows = {0} is above the limit of {MAX_PATCH_ROWS} rows")]
    TooManyRows(usize),
    /// `max_patch_norm` was not a finite positive number.
    #[error("max_patch_norm must be a finite number > 0, got {0}")]
    InvalidMaxPatchNorm(f32),
    /// A forced route does not exist in this REB.
    #[error("route {route} does not exist: this REB has experts 1..={num_experts}")]
    InvalidRoute {
        /// The route asked for.
        route: u32,
        /// The number of experts.
        num_experts: usize,
    },
    /// More threads than the expert's hidden columns can be split over (32 each).
    #[error(
        "threads = {threads} is more than this REB's d_e = {expert_dim} can be split over ({max})"
    )]
    ThreadsExceedSplit {
        /// Threads asked for.
        threads: usize,
        /// The REB's `d_e`.
        expert_dim: usize,
        /// The most threads it takes.
        max: usize,
    },
    /// The worker threads could not be started or placed.
    #[error(transparent)]
    Pool(#[from] PoolError),
    /// `Precision::Int8` with more than one thread (its SwiGLU layer is quantized per
    /// whole row, which the column split would cut).
    #[error("precision int8 runs on one thread, got threads = {0}")]
    Int8Threads(usize),
}

/// Why one patch call was rejected. Outputs are untouched whenever this is returned.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PatchError {
    /// `rows` is 0 or above the patcher's `max_rows`.
    #[error("rows = {rows} is outside 1..={max_rows}")]
    RowsOutOfRange {
        /// Rows given.
        rows: usize,
        /// The patcher's limit.
        max_rows: usize,
    },
    /// The row width is not the REB's hidden width.
    #[error("hidden width {found} does not match the REB's hidden_dim {expected}")]
    WidthMismatch {
        /// The REB's `d`.
        expected: usize,
        /// The width given.
        found: usize,
    },
    /// The hidden-state slice does not hold `rows * dim` values.
    #[error("hidden states hold {found} values, expected rows * dim = {expected}")]
    HiddenLength {
        /// `rows * dim`.
        expected: usize,
        /// The slice length.
        found: usize,
    },
    /// A hidden state is NaN or infinite.
    #[error("hidden state at row {row}, column {col} is not finite ({value})")]
    NonFiniteHidden {
        /// Row index.
        row: usize,
        /// Column index.
        col: usize,
        /// The value.
        value: f32,
    },
    /// The hidden states are finite but so large that their mean overflows f32.
    #[error("hidden states are too large: their mean over rows overflows f32")]
    HiddenOverflow,
    /// An action output was requested but the REB has no `action_proj`.
    #[error("an action output was requested but the REB carries no action_proj (W_v)")]
    NoActionProjection,
    /// The action output does not hold `rows * action_dim` values.
    #[error("action output holds {found} values, expected rows * action_dim = {expected}")]
    ActionLength {
        /// `rows * A`.
        expected: usize,
        /// The slice length.
        found: usize,
    },
    /// Finite inputs gave a non-finite result (weights or hidden states so large that the
    /// arithmetic overflows f32); nothing is written.
    #[error("the patch of finite inputs gave a non-finite {what}: the REB's weights or the hidden states are too large for f32")]
    NonFiniteOutput {
        /// Which result: "router logit", "patch dZ", "patched hidden state Z'" or "action v".
        what: &'static str,
    },
    /// The patched-hidden output does not hold `rows * dim` values.
    #[error("patched hidden output holds {found} values, expected rows * dim = {expected}")]
    HiddenOutLength {
        /// `rows * d`.
        expected: usize,
        /// The slice length.
        found: usize,
    },
}

/// What one patch call did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PatchInfo {
    /// The route applied: 0 = Null, r >= 1 = `experts.{r}`.
    pub route: u32,
    /// Number of valid entries in `probs` (K + 1).
    pub num_routes: u32,
    /// Router probabilities `p_0..p_K`; entries past `num_routes` are 0.
    pub probs: [f32; MAX_ROUTES],
    /// Rows whose `||dZ_t||` the `max_patch_norm` guard clamped.
    pub clamped_rows: u32,
    /// The largest `||dZ_t||` before clamping (0 on the Null route).
    pub max_delta_norm: f32,
}

/// Applies the REB's Top-1 patch; owns the scratch, so one per thread.
pub struct Patcher {
    reb: Arc<Reb>,
    options: PatcherOptions,
    /// Column sums, then the pooled `h` (`d`).
    pooled: Vec<f32>,
    /// `LN(h)` (`d`).
    normed: Vec<f32>,
    /// `Z` rounded to bf16 (`bf16_scratch_rows(max_rows) * bf16_row_stride(d)`; bf16
    /// precision only).
    hidden_bf16: Vec<bf16>,
    /// One per thread: the scratch of its share of an expert route.
    parts: Vec<PartScratch>,
    /// The experts cut into one shard per thread (None with one thread).
    split: Option<Arc<SplitExperts>>,
    /// The workers (none with one thread).
    pool: WorkerPool,
    /// The int8 path's scratch (int8 precision only).
    int8: Int8Scratch,
    /// `Z'` (`max_rows * d`), copied to the caller's output once it is known finite.
    patched: Vec<f32>,
    /// `v` (`max_rows * A`), copied to the caller's output once it is known finite.
    actions: Vec<f32>,
}

/// The scratch of one thread's share of an expert route (its hidden columns).
struct PartScratch {
    /// Its columns of the SwiGLU layer (`max_rows * width`; f32 precision only).
    expert_hidden: Vec<f32>,
    /// The same in bf16 (`bf16_scratch_rows(max_rows) * bf16_row_stride(width)`; bf16
    /// precision only). Its padding column stays zero.
    expert_hidden_bf16: Vec<bf16>,
    /// Its partial `dZ` (`max_rows * d`); part 0's becomes the whole `dZ`.
    delta: Vec<f32>,
}

impl Patcher {
    /// A patcher with default options and room for `max_rows` rows.
    pub fn new(reb: Arc<Reb>, max_rows: usize) -> Result<Self, PatcherError> {
        Self::with_options(
            reb,
            PatcherOptions {
                max_rows,
                ..PatcherOptions::default()
            },
        )
    }

    /// A patcher with explicit options; all scratch is allocated here.
    pub fn with_options(reb: Arc<Reb>, options: PatcherOptions) -> Result<Self, PatcherError> {
        if options.max_rows == 0 {
            return Err(PatcherError::ZeroRows);
        }
        if options.max_rows > MAX_PATCH_ROWS {
            return Err(PatcherError::TooManyRows(options.max_rows));
        }
        if let Some(n) = options.max_patch_norm {
            if !(n.is_finite() && n > 0.0) {
                return Err(PatcherError::InvalidMaxPatchNorm(n));
            }
        }
        let dims = reb.dims();
        if let RouteMode::Expert(route) = options.route_mode {
            if route == 0 || route as usize > dims.num_experts {
                return Err(PatcherError::InvalidRoute {
                    route,
                    num_experts: dims.num_experts,
                });
            }
        }
        let threads = options.threads;
        if threads == 0 || threads > super::MAX_THREADS {
            return Err(PoolError::Threads(threads).into());
        }
        if options.precision == Precision::Int8 && threads > 1 {
            return Err(PatcherError::Int8Threads(threads));
        }
        let max = max_parts(dims.expert_dim);
        if threads > max {
            return Err(PatcherError::ThreadsExceedSplit {
                threads,
                expert_dim: dims.expert_dim,
                max,
            });
        }
        let (rows, d) = (options.max_rows, dims.hidden_dim);
        // Pack and cut the experts now (once per REB and thread count), never in `patch`.
        let split = (threads > 1).then(|| reb.split_experts(threads));
        let widths: Vec<usize> = match &split {
            Some(s) => s.ranges().iter().map(|r| r.len()).collect(),
            None => vec![dims.expert_dim],
        };
        let (f32_rows, bf16_rows) = match options.precision {
            Precision::F32 => {
                if let Some(s) = &split {
                    s.f32(&reb.experts);
                }
                (rows, 0)
            }
            Precision::Bf16 => {
                if reb.bf16_kernel() == crate::kernels::Bf16Kernel::Portable {
                    tracing::warn!(
                        "bf16 precision on a CPU without AMX-BF16, AVX512-BF16 or AVX2 runs \
                         the portable bf16 kernel, several times slower than f32 here"
                    );
                }
                match &split {
                    Some(s) => drop(s.bf16(&reb.experts)),
                    None => drop(reb.bf16_experts()),
                }
                (0, bf16_scratch_rows(rows))
            }
            Precision::Int8 => {
                int8_expert::prepare(&reb);
                (0, 0)
            }
        };
        let int8 = match options.precision {
            Precision::Int8 => Int8Scratch::new(dims, rows),
            _ => Int8Scratch::default(),
        };
        let parts = widths
            .iter()
            .map(|&width| PartScratch {
                expert_hidden: vec![0.0; f32_rows * width],
                expert_hidden_bf16: vec![bf16::ZERO; bf16_rows * bf16_row_stride(width)],
                delta: vec![0.0; rows * d],
            })
            .collect();
        let pool = WorkerPool::new(PoolOptions {
            threads,
            first_cpu: options.worker_cpu,
            fifo_priority: options.worker_fifo_priority,
            spin: options.worker_spin,
        })?;
        Ok(Self {
            pooled: vec![0.0; d],
            normed: vec![0.0; d],
            hidden_bf16: vec![bf16::ZERO; bf16_rows * bf16_row_stride(d)],
            parts,
            split,
            pool,
            patched: vec![0.0; rows * d],
            actions: vec![0.0; rows * dims.action_dim],
            int8,
            reb,
            options,
        })
    }

    /// Makes parked workers poll again (for [`PatcherOptions::worker_spin`]), e.g. when
    /// the step's forward pass starts, so their wake-up hides behind it; a no-op with
    /// one thread.
    pub fn wake_workers(&self) {
        self.pool.wake();
    }

    /// The REB this patcher applies.
    pub fn reb(&self) -> &Arc<Reb> {
        &self.reb
    }

    /// The options it was created with.
    pub fn options(&self) -> PatcherOptions {
        self.options
    }

    /// Patches `rows` x `dim` hidden states `Z` (row-major).
    ///
    /// Writes `v = Z' W_v^T + b_v` (`rows * A`) to `action_out` and `Z'` (`rows * d`) to
    /// `hidden_out` when given. Allocation-free. On error nothing is written.
    pub fn patch(
        &mut self,
        hidden: &[f32],
        rows: usize,
        dim: usize,
        action_out: Option<&mut [f32]>,
        hidden_out: Option<&mut [f32]>,
    ) -> Result<PatchInfo, PatchError> {
        let reb = &*self.reb;
        let dims = reb.dims();
        let d = dims.hidden_dim;
        self.validate(
            hidden,
            rows,
            dim,
            action_out.as_deref(),
            hidden_out.as_deref(),
        )?;

        // Step 1: h = mean over rows (the column sums also screen for NaN/Inf).
        let pooled = &mut self.pooled[..];
        pooled.copy_from_slice(&hidden[..d]);
        for row in hidden[d..rows * d].chunks_exact(d) {
            for (p, &z) in pooled.iter_mut().zip(row) {
                *p += z;
            }
        }
        if pooled.iter().any(|p| !p.is_finite()) {
            return Err(first_non_finite(hidden, d).unwrap_or(PatchError::HiddenOverflow));
        }
        let inv_rows = 1.0 / rows as f32;
        pooled.iter_mut().for_each(|p| *p *= inv_rows);

        // Steps 2-3: router probabilities and the Top-1 route.
        let mut info = route(reb, pooled, &mut self.normed, self.options.route_mode)?;

        // Step 4: Z' = Z + s * dZ with the selected expert (Null: Z' = Z), into scratch:
        // the caller's outputs are written only once Z' and v are known finite.
        let patched: &[f32] = if info.route == 0 {
            &hidden[..rows * d]
        } else {
            let index = info.route as usize - 1;
            let precision = self.options.precision;
            if precision == Precision::Bf16 {
                reb.bf16_kernel()
                    .convert(hidden, rows, d, &mut self.hidden_bf16);
            }
            let hidden_bf16 = &self.hidden_bf16[..];
            let split = self.split.as_deref();
            if precision == Precision::Int8 {
                // One thread (checked at creation): the whole dZ into part 0.
                let delta = &mut self.parts[0].delta;
                int8_expert::delta(reb, index, hidden, rows, &mut self.int8, delta);
            } else {
                self.pool
                    .run(&mut self.parts, &|part, scratch: &mut PartScratch| {
                        expert_part(
                            reb,
                            split,
                            precision,
                            index,
                            part,
                            hidden,
                            hidden_bf16,
                            rows,
                            scratch,
                        )
                    });
            }
            // dZ = the sum of the parts' partial dZ.
            let (delta, others) = self.parts.split_first_mut().expect("one part at least");
            let delta = &mut delta.delta[..rows * d];
            for other in others {
                for (a, b) in delta.iter_mut().zip(&other.delta) {
                    *a += b;
                }
            }
            let dest = &mut self.patched[..rows * d];
            let scale = reb.config().residual_scale;
            let limit = self.options.max_patch_norm;
            // `o - o` is 0 for every finite `o` and NaN otherwise: one subtract and add
            // per value, vectorised with the residual add, screens Z' for NaN/Inf.
            let mut screen = [0.0f32; 16];
            for ((z_out, z), dz) in dest
                .chunks_exact_mut(d)
                .zip(hidden.chunks_exact(d))
                .zip(delta.chunks_exact(d))
            {
                let norm = row_norm(dz).ok_or(PatchError::NonFiniteOutput { what: "patch dZ" })?;
                info.max_delta_norm = info.max_delta_norm.max(norm);
                let clamp = match limit {
                    Some(max) if norm > max => {
                        info.clamped_rows += 1;
                        (max as f64 / norm as f64) as f32
                    }
                    _ => 1.0,
                };
                let s = scale * clamp;
                for ((o, &z), &dz) in z_out.iter_mut().zip(z).zip(dz) {
                    *o = z + s * dz;
                }
                screen_finite(&mut screen, z_out);
            }
            if !screen.iter().sum::<f32>().is_finite() {
                return Err(PatchError::NonFiniteOutput {
                    what: "patched hidden state Z'",
                });
            }
            dest
        };

        // Step 5: v = Z' W_v^T + b_v.
        let actions = match (&action_out, reb.action_proj.as_ref()) {
            (Some(_), Some((w_v, b_v))) => {
                let v = &mut self.actions[..rows * dims.action_dim];
                reb.kernel().matmul(patched, rows, w_v, Some(b_v), v);
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(PatchError::NonFiniteOutput { what: "action v" });
                }
                Some(&*v)
            }
            _ => None,
        };
        if let (Some(out), Some(v)) = (action_out, actions) {
            out.copy_from_slice(v);
        }
        if let Some(out) = hidden_out {
            out.copy_from_slice(patched);
        }
        Ok(info)
    }

    fn validate(
        &self,
        hidden: &[f32],
        rows: usize,
        dim: usize,
        action_out: Option<&[f32]>,
        hidden_out: Option<&[f32]>,
    ) -> Result<(), PatchError> {
        let dims = self.reb.dims();
        let max_rows = self.options.max_rows;
        if rows == 0 || rows > max_rows {
            return Err(PatchError::RowsOutOfRange { rows, max_rows });
        }
        if dim != dims.hidden_dim {
            return Err(PatchError::WidthMismatch {
                expected: dims.hidden_dim,
                found: dim,
            });
        }
        let expected = rows * dim;
        if hidden.len() != expected {
            return Err(PatchError::HiddenLength {
                expected,
                found: hidden.len(),
            });
        }
        if let Some(out) = action_out {
            if dims.action_dim == 0 {
                return Err(PatchError::NoActionProjection);
            }
            if out.len() != rows * dims.action_dim {
                return Err(PatchError::ActionLength {
                    expected: rows * dims.action_dim,
                    found: out.len(),
                });
            }
        }
        if let Some(out) = hidden_out {
            if out.len() != expected {
                return Err(PatchError::HiddenOutLength {
                    expected,
                    found: out.len(),
                });
            }
        }
        Ok(())
    }
}

/// One thread's share of an expert route: the SwiGLU layer over its hidden columns, then
/// its partial `dZ` (`scratch.delta`). `part` 0 of an unsplit patcher is the whole expert.
#[allow(clippy::too_many_arguments)]
fn expert_part(
    reb: &Reb,
    split: Option<&SplitExperts>,
    precision: Precision,
    index: usize,
    part: usize,
    hidden: &[f32],
    hidden_bf16: &[bf16],
    rows: usize,
    scratch: &mut PartScratch,
) {
    match precision {
        Precision::F32 => {
            let expert: &Expert = match split {
                Some(s) => &s.f32(&reb.experts)[index][part],
                None => &reb.experts[index],
            };
            let kernel = reb.kernel();
            kernel.swiglu(hidden, rows, &expert.gate_up, &mut scratch.expert_hidden);
            kernel.matmul(
                &scratch.expert_hidden,
                rows,
                &expert.down,
                None,
                &mut scratch.delta,
            );
        }
        Precision::Bf16 => {
            let expert: &Bf16Expert = match split {
                Some(s) => &s.bf16(&reb.experts)[index][part],
                None => &reb.bf16_experts()[index],
            };
            let kernel = reb.bf16_kernel();
            let hidden_layer = &mut scratch.expert_hidden_bf16;
            kernel.swiglu(hidden_bf16, rows, &expert.gate_up, hidden_layer);
            kernel.matmul(hidden_layer, rows, &expert.down, None, &mut scratch.delta);
        }
        Precision::Int8 => unreachable!("int8 patchers run int8_expert::delta, on one thread"),
    }
}

/// Adds `v - v` of every value to 16 lanes: they stay 0 while every value is finite.
#[allow(clippy::eq_op)] // `v - v` is the point: 0 for finite `v`, NaN for NaN and Inf.
fn screen_finite(lanes: &mut [f32; 16], values: &[f32]) {
    let chunks = values.chunks_exact(16);
    for &v in chunks.remainder() {
        lanes[0] += v - v;
    }
    for c in chunks {
        for i in 0..16 {
            lanes[i] += c[i] - c[i];
        }
    }
}

/// `||dz||`, without overflow for finite rows whose squares overflow f32 (then in f64,
/// scaled by the largest entry); None when an entry is NaN or infinite.
fn row_norm(dz: &[f32]) -> Option<f32> {
    // `dot`'s 16 partial sums: a plain `sum` is one serial chain of 1024 dependent adds
    // per row (about 80 us for 50 rows).
    let norm = dot(dz, dz).sqrt();
    if norm.is_finite() {
        return Some(norm);
    }
    let largest = dz.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
    if !largest.is_finite() || dz.iter().any(|v| v.is_nan()) {
        return None;
    }
    let m = largest as f64;
    let sum: f64 = dz.iter().map(|&v| (v as f64 / m).powi(2)).sum();
    // Finite f32 entries: the norm is at most sqrt(len) * f32::MAX; saturate the report.
    Some((m * sum.sqrt()).min(f32::MAX as f64) as f32)
}

/// LayerNorm, router logits, softmax and the route (docs/method.md steps 2-3). Logits
/// that overflow (huge router weights) are an error, never NaN probabilities.
fn route(
    reb: &Reb,
    pooled: &[f32],
    normed: &mut [f32],
    mode: RouteMode,
) -> Result<PatchInfo, PatchError> {
    let router = &reb.router;
    let d = pooled.len();
    let mean = pooled.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
    let var = pooled
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / d as f64;
    let inv_std = 1.0 / (var + reb.config().layer_norm_eps as f64).sqrt();
    for (((n, &h), &w), &b) in normed
        .iter_mut()
        .zip(pooled)
        .zip(&router.norm_weight)
        .zip(&router.norm_bias)
    {
        *n = ((h as f64 - mean) * inv_std) as f32 * w + b;
    }

    let routes = reb.dims().num_routes();
    let mut logits = [f64::NEG_INFINITY; MAX_ROUTES];
    for (k, logit) in logits.iter_mut().enumerate().take(routes) {
        let row = &router.proj_weight[k * d..(k + 1) * d];
        *logit = dot(row, normed) as f64 + router.proj_bias[k] as f64;
        if !logit.is_finite() {
            return Err(PatchError::NonFiniteOutput {
                what: "router logit",
            });
        }
    }
    let max = logits[..routes]
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    let mut exps = [0.0f64; MAX_ROUTES];
    for (e, &l) in exps.iter_mut().zip(&logits[..routes]) {
        *e = (l - max).exp();
    }
    let total: f64 = exps.iter().sum();
    let mut probs = [0.0f32; MAX_ROUTES];
    let mut best = 0;
    for k in 0..routes {
        probs[k] = (exps[k] / total) as f32;
        if probs[k] > probs[best] {
            best = k;
        }
    }
    let route = match mode {
        RouteMode::Top1 => best as u32,
        RouteMode::Null => 0,
        RouteMode::Expert(r) => r,
    };
    Ok(PatchInfo {
        route,
        num_routes: routes as u32,
        probs,
        clamped_rows: 0,
        max_delta_norm: 0.0,
    })
}

/// A dot product with 16 independent partial sums, so the compiler vectorises it.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The first NaN/Inf in row-major hidden states, as an error.
fn first_non_finite(hidden: &[f32], dim: usize) -> Option<PatchError> {
    let index = hidden.iter().position(|v| !v.is_finite())?;
    Some(PatchError::NonFiniteHidden {
        row: index / dim,
        col: index % dim,
        value: hidden[index],
    })
}

impl std::fmt::Debug for Patcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Patcher")
            .field("reb", &self.reb)
            .field("options", &self.options)
            .finish_non_exhaustive()
    }
}
