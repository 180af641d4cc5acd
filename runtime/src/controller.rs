//! The deployment loop: 50-step chunks, execute `n_exec` (25), replan in the background.
//!
//! The caller ticks at its control rate and gets the next action every tick; a tick
//! never waits on inference and does not allocate. Inference of the next chunk starts
//! `lead` ticks before the boundary (from the latest observation pushed) on a worker
//! thread that owns the policy and the patcher. At step `n_exec` the controller switches
//! to the new chunk if it is ready and executes it from its first step (so the robot
//! runs steps 0..n_exec of every chunk; the chunk's observation is `lead` ticks older
//! than its first executed step); if it is late it keeps executing the current chunk
//! (the 50-step chunk is the buffer) and counts one deadline miss; if the buffer runs
//! out it holds the last action and says so in the tick status.
//!
//! `lead` can be chosen by the controller ([`Lead::Auto`]): the smallest lead whose
//! time covers the inference p99.9 seen so far with 20 % headroom, measured against the
//! caller's tick period. The worker can run pinned, SCHED_FIFO and with locked memory
//! ([`ControllerOptions::worker`]); its chunk path allocates nothing after the first chunk
//! ([`Policy::infer_into`] into recycled buffers; the backend's graph calls aside).

use crate::policy::{Chunk, Noise, Observation, Policy};
use crate::reb::{Patcher, MAX_ROUTES};
use crate::rt::{RtError, ThreadPlacement};
use crate::shm::{routes_field, ChunkPublisher, PublishedChunk, ShmError};
use std::sync::atomic::{AtomicPtr, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError, TryLockError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Room for observation buffers returned while a push held the pool's lock (beyond it a
/// tick waits for the lock: a push holds it only to move one buffer).
const RETURNED_CAPACITY: usize = 16;

/// Options of a [`Controller`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControllerOptions {
    /// Steps executed before switching to the next chunk (0 = the manifest's `n_exec`).
    pub n_exec: usize,
    /// Ticks before the boundary at which the next inference starts.
    pub lead: Lead,
    /// Average the overlapping actions of the old and new chunk after a switch
    /// (LeRobot's async client does this); off by default.
    pub blend: bool,
    /// Seed of the first chunk's noise (chunk `k` uses `seed + k`).
    pub seed: u64,
    /// CPU, SCHED_FIFO priority and memory locking of the inference thread, applied by
    /// the thread when it starts; a refusal fails [`Controller::new`] with
    /// [`ControllerError::Rt`].
    pub worker: ThreadPlacement,
}

impl Default for ControllerOptions {
    fn default() -> Self {
        Self {
            n_exec: 0,
            lead: Lead::Ticks(5),
            blend: false,
            seed: 0,
            worker: ThreadPlacement::default(),
        }
    }
}

/// When the next inference starts, in ticks before the chunk boundary.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lead {
    /// A fixed number of ticks (below `n_exec`).
    Ticks(usize),
    /// The smallest lead that covers the inference p99.9 seen so far plus 20 %, at the
    /// measured tick period (plus one tick for the phase of the request); `n_exec - 1`
    /// until the first chunk and the first two ticks are measured. A smaller lead means
    /// a fresher observation; [`ControllerStats::margin`] says what it leaves.
    Auto,
}

/// What one tick returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TickStatus {
    /// A fresh action from the current chunk.
    Ok,
    /// No chunk yet (push an observation and keep ticking); the output is untouched.
    NotReady,
    /// The chunk ran out before the next one arrived: the last action is repeated.
    Held,
}

/// Counters since the controller started.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct ControllerStats {
    /// Ticks served.
    pub ticks: u64,
    /// Chunks switched to.
    pub chunks: u64,
    /// Chunks that were not ready at their `n_exec` boundary.
    pub misses: u64,
    /// Ticks that repeated the last action because the buffer ran out.
    pub holds: u64,
    /// Inferences that failed (the controller keeps executing what it has).
    pub errors: u64,
    /// Longest inference (prefix + N steps + patches).
    pub worst_inference: Duration,
    /// Inference p99.9 so far (from a log-linear histogram, rounded up by at most
    /// 1/16); zero before the first chunk.
    pub inference_p999: Duration,
    /// The lead in use, in ticks.
    pub lead: usize,
    /// The measured tick period (a moving average; zero before the second tick).
    pub tick_period: Duration,
    /// `lead * tick_period - inference_p999` in nanoseconds: the time left before a
    /// chunk at p99.9 would miss its boundary (negative: misses are expected).
    pub margin_ns: i64,
    /// Denoising steps per route (0 = Null) over all chunks.
    pub routes: [u64; MAX_ROUTES],
    /// The routes of the last chunk's denoising steps (first `last_routes_len` valid).
    pub last_routes: [u8; MAX_ROUTES],
    /// Number of valid entries in `last_routes`.
    pub last_routes_len: usize,
    /// The status of the last failed inference (None before any failure).
    pub last_error: Option<crate::status::fp_status>,
}

/// Why a controller could not be created or fed.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    /// An option does not fit the policy.
    #[error("invalid controller option: {0}")]
    InvalidOption(String),
    /// The observation does not match the policy's manifest.
    #[error("observation: {0}")]
    Observation(String),
    /// The worker thread could not be started.
    #[error("cannot start the inference thread: {0}")]
    Thread(String),
    /// The action-chunk service could not be opened.
    #[error("chunk service: {0}")]
    ChunkService(#[from] crate::shm::ShmError),
    /// The inference thread's real-time placement was refused.
    #[error("inference thread: {0}")]
    Rt(#[from] RtError),
}

/// Why [`Controller::try_push_observation`] refused an observation.
#[derive(Debug)]
pub enum PushError<E> {
    /// The caller's fill failed.
    Fill(E),
    /// The filled observation does not match the manifest.
    Observation(ControllerError),
}

/// Why the worker could not start.
enum StartError {
    Rt(RtError),
    ChunkService(ShmError),
}

struct Request {
    observation: Box<Observation>,
    seed: u64,
    /// CLOCK_MONOTONIC ns when the observation was handed to the worker.
    t_obs_ns: u64,
}

/// What the worker needs to publish chunks.
#[derive(Clone, Copy)]
struct PublishSettings {
    n_exec: u32,
    rows: usize,
    action_dim: usize,
}

struct Reply {
    observation: Box<Observation>,
    /// The chunk's buffers (returned through `recycle` once switched to).
    chunk: Chunk,
    /// Why the inference failed (the chunk's contents are then meaningless).
    error: Option<InferenceError>,
    latency: Duration,
}

/// Inference latencies in a fixed log-linear histogram (16 sub-buckets per power of two
/// of microseconds), so the p99.9 is known without allocating.
struct LatencyHistogram {
    counts: [u32; Self::BUCKETS],
    total: u64,
}

impl LatencyHistogram {
    const BUCKETS: usize = 512;

    fn new() -> Self {
        Self {
            counts: [0; Self::BUCKETS],
            total: 0,
        }
    }

    fn bucket(us: u64) -> usize {
        if us < 16 {
            return us as usize;
        }
        let msb = 63 - us.leading_zeros() as usize;
        let sub = ((us >> (msb - 4)) & 15) as usize;
        ((msb - 3) * 16 + sub).min(Self::BUCKETS - 1)
    }

    /// The exclusive upper end of a bucket, in microseconds.
    fn upper_us(bucket: usize) -> u64 {
        if bucket < 16 {
            return bucket as u64 + 1;
        }
        let (msb, sub) = (bucket / 16 + 3, (bucket % 16) as u64);
        (17 + sub) << (msb - 4)
    }

    fn record(&mut self, latency: Duration) {
        let us = latency.as_micros().min(u64::MAX as u128) as u64;
        self.counts[Self::bucket(us)] += 1;
        self.total += 1;
    }

    /// The upper end of the bucket holding the `q` quantile (zero when empty).
    fn quantile(&self, q: f64) -> Duration {
        if self.total == 0 {
            return Duration::ZERO;
        }
        let rank = ((q * self.total as f64).ceil() as u64).clamp(1, self.total);
        let mut seen = 0u64;
        for (bucket, &count) in self.counts.iter().enumerate() {
            seen += u64::from(count);
            if seen >= rank {
                return Duration::from_micros(Self::upper_us(bucket));
            }
        }
        Duration::from_micros(Self::upper_us(Self::BUCKETS - 1))
    }
}

/// The replanning controller; one thread ticks it (it is `Send`, not shared).
pub struct Controller {
    horizon: usize,
    robot_dims: usize,
    n_exec: usize,
    lead_option: Lead,
    lead: usize,
    blend: bool,
    seed: u64,
    /// The chunk being executed, `[H, robot dims]`.
    current: Vec<f32>,
    /// Where the next chunk is assembled before the swap.
    scratch: Vec<f32>,
    /// A chunk that arrived before the boundary.
    pending: Option<Chunk>,
    latencies: LatencyHistogram,
    last_tick: Option<Instant>,
    has_current: bool,
    /// Index of the next action in `current`.
    step: usize,
    last_action: Vec<f32>,
    /// An inference request is outstanding (sent, its chunk not yet switched to).
    requested: bool,
    miss_counted: bool,
    /// Where pushes (from any thread, [`ObservationPusher`]) leave the newest observation.
    inbox: Arc<Inbox>,
    /// Observation buffers the worker gave back while a push held the pool's lock; they
    /// go to the pool at the next tick that finds it free (capacity reserved: no
    /// allocation in `tick`).
    #[allow(clippy::vec_box)] // boxes: they pass through the inbox's atomic slot as is
    returned: Vec<Box<Observation>>,
    /// The last inference failure not yet taken ([`Controller::take_inference_error`]).
    last_error: Option<InferenceError>,
    to_worker: Option<SyncSender<Request>>,
    from_worker: Receiver<Reply>,
    /// Chunk buffers returned to the worker for reuse.
    recycle: SyncSender<Chunk>,
    stats: ControllerStats,
    worker: Option<JoinHandle<()>>,
}

/// A failed inference, as the controller reports it (it keeps executing what it has).
#[derive(Clone, Debug, PartialEq)]
pub struct InferenceError {
    /// The C ABI / wire status of the failure.
    pub status: crate::status::fp_status,
    /// What failed, one line.
    pub message: String,
}

/// The hand-off between pushes and ticks: the newest observation in an atomic slot (a
/// push swaps its filled buffer in, a tick swaps it out: neither ever waits on the
/// other) and a pool of free observation buffers behind a lock that pushes take and that
/// a tick only ever tries.
struct Inbox {
    /// Zeros with every mask valid, shaped like the manifest's observation.
    template: Observation,
    /// The newest observation, waiting to be sent: null, or a `Box<Observation>` this
    /// slot owns (from `Box::into_raw`).
    latest: AtomicPtr<Observation>,
    /// Observation buffers not in use.
    #[allow(clippy::vec_box)] // boxes: they pass through `latest` as is, never reallocated
    free: Mutex<Vec<Box<Observation>>>,
}

#[allow(clippy::vec_box)] // see `Inbox::free`
impl Inbox {
    fn new(template: Observation) -> Self {
        let mut pool = Vec::with_capacity(8);
        pool.extend((0..3).map(|_| Box::new(template.clone())));
        Inbox {
            template,
            latest: AtomicPtr::new(std::ptr::null_mut()),
            free: Mutex::new(pool),
        }
    }

    fn pool(&self) -> MutexGuard<'_, Vec<Box<Observation>>> {
        // The pool is only ever pushed to and popped from under the lock: a poisoned
        // lock still holds a valid Vec.
        self.free.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn try_pool(&self) -> Option<MutexGuard<'_, Vec<Box<Observation>>>> {
        match self.free.try_lock() {
            Ok(g) => Some(g),
            Err(TryLockError::Poisoned(p)) => Some(p.into_inner()),
            Err(TryLockError::WouldBlock) => None,
        }
    }

    /// Takes the newest observation, if one is waiting (lock-free).
    fn take_latest(&self) -> Option<Box<Observation>> {
        let p = self.latest.swap(std::ptr::null_mut(), Ordering::AcqRel);
        // SAFETY: a non-null slot value came from `Box::into_raw` and the swap made this
        // call its only owner.
        (!p.is_null()).then(|| unsafe { Box::from_raw(p) })
    }

    /// Makes `observation` the newest one; returns the one it replaced (lock-free).
    fn put_latest(&self, observation: Box<Observation>) -> Option<Box<Observation>> {
        let p = self
            .latest
            .swap(Box::into_raw(observation), Ordering::AcqRel);
        // SAFETY: as in `take_latest`.
        (!p.is_null()).then(|| unsafe { Box::from_raw(p) })
    }

    /// Puts back an observation that could not be sent, unless a newer push landed
    /// meanwhile (then the older one is returned, for the pool).
    fn restore_latest(&self, observation: Box<Observation>) -> Option<Box<Observation>> {
        let p = Box::into_raw(observation);
        match self.latest.compare_exchange(
            std::ptr::null_mut(),
            p,
            Ordering::AcqRel,
            Ordering::Acquire,
        ) {
            Ok(_) => None,
            // SAFETY: `p` came from `Box::into_raw` just above and was not stored.
            Err(_) => Some(unsafe { Box::from_raw(p) }),
        }
    }

    /// How `observation` departs from the manifest's template, if it does.
    fn mismatch(&self, observation: &Observation) -> Option<String> {
        let (got, want) = (&observation.tensors, &self.template.tensors);
        if got.len() != want.len() {
            return Some(format!(
                "{} tensors, the manifest has {}",
                got.len(),
                want.len()
            ));
        }
        got.iter().zip(want).find_map(|(t, tmpl)| {
            let same = t.name == tmpl.name
                && t.shape == tmpl.shape
                && t.data.dtype() == tmpl.data.dtype()
                && t.data.len() == tmpl.data.len();
            (!same).then(|| format!("tensor `{}` does not match the manifest", tmpl.name))
        })
    }

    /// Fills a pooled buffer (no lock held) and makes it the newest observation.
    fn push<E>(
        &self,
        fill: impl FnOnce(&mut Observation) -> Result<(), E>,
    ) -> Result<(), PushError<E>> {
        let pooled = self.pool().pop();
        let mut buffer = pooled.unwrap_or_else(|| Box::new(self.template.clone()));
        if let Err(e) = fill(&mut buffer) {
            self.recycle(buffer);
            return Err(PushError::Fill(e));
        }
        if let Some(what) = self.mismatch(&buffer) {
            self.recycle(buffer);
            return Err(PushError::Observation(ControllerError::Observation(what)));
        }
        if let Some(previous) = self.put_latest(buffer) {
            self.pool().push(previous);
        }
        Ok(())
    }

    /// Returns a refused buffer to the pool in the manifest's shape (a Rust `fill` may
    /// have replaced or resized its tensors).
    fn recycle(&self, mut buffer: Box<Observation>) {
        if self.mismatch(&buffer).is_some() {
            (*buffer).clone_from(&self.template);
        }
        self.pool().push(buffer);
    }
}

impl Drop for Inbox {
    fn drop(&mut self) {
        drop(self.take_latest());
    }
}

/// Pushes observations into a [`Controller`] from any thread (e.g. the one that reads
/// the cameras) while another thread ticks it: cheap to clone, `Send + Sync`. A push
/// fills a pooled buffer without holding any lock the tick waits on; the next inference
/// uses the newest observation pushed.
#[derive(Clone)]
pub struct ObservationPusher {
    inbox: Arc<Inbox>,
}

impl ObservationPusher {
    /// An observation buffer shaped like the manifest's.
    pub fn observation_template(&self) -> &Observation {
        &self.inbox.template
    }

    /// As [`Controller::try_push_observation`]; the next tick (or
    /// [`Controller::wait_ready`]) sends it to the worker.
    pub fn try_push_observation<E>(
        &self,
        fill: impl FnOnce(&mut Observation) -> Result<(), E>,
    ) -> Result<(), PushError<E>> {
        self.inbox.push(fill)
    }

    /// As [`Controller::push_raw_observation`].
    pub fn push_raw_observation(
        &self,
        pre: &mut crate::preprocess::Preprocessor,
        raw: &crate::preprocess::RawObservation<'_>,
    ) -> Result<(), PushError<crate::preprocess::PreprocessError>> {
        self.inbox.push(|o| pre.fill(raw, o))
    }
}

impl Controller {
    /// Starts a controller that owns `policy` (and `patcher`, when given) on a worker
    /// thread.
    pub fn new(
        policy: Policy,
        patcher: Option<Patcher>,
        options: ControllerOptions,
    ) -> Result<Self, ControllerError> {
        Self::with_chunk_service(policy, patcher, options, None)
    }

    /// Like [`Controller::new`], and the worker also publishes every chunk it produces on
    /// the action-chunk service `chunk_service` (contract 3, e.g. `failpatch/actions`).
    /// Publishing happens on the worker thread, never in `tick()`.
    pub fn with_chunk_service(
        policy: Policy,
        patcher: Option<Patcher>,
        options: ControllerOptions,
        chunk_service: Option<&str>,
    ) -> Result<Self, ControllerError> {
        let m = policy.manifest().clone();
        let n_exec = if options.n_exec == 0 {
            m.n_exec
        } else {
            options.n_exec
        };
        if n_exec == 0 || n_exec > m.horizon {
            return Err(ControllerError::InvalidOption(format!(
                "n_exec {n_exec} must be in 1..={}",
                m.horizon
            )));
        }
        let lead = match options.lead {
            Lead::Ticks(lead) if lead >= n_exec => {
                return Err(ControllerError::InvalidOption(format!(
                    "lead {lead} must be below n_exec {n_exec}"
                )))
            }
            Lead::Ticks(lead) => lead,
            Lead::Auto if n_exec < 2 => {
                return Err(ControllerError::InvalidOption(format!(
                    "Lead::Auto needs n_exec >= 2 (a lead of 1..n_exec ticks), got {n_exec}"
                )))
            }
            Lead::Auto => n_exec - 1,
        };
        let robot_dims = m.robot_action_dims.len();
        let (to_worker, requests) = mpsc::sync_channel::<Request>(1);
        let (replies, from_worker) = mpsc::sync_channel::<Reply>(1);
        let (recycle, recycled) = mpsc::sync_channel::<Chunk>(2);
        let (opened, worker_started) = mpsc::sync_channel::<Result<(), StartError>>(1);
        let service = chunk_service.map(str::to_string);
        let publish = PublishSettings {
            n_exec: n_exec as u32,
            rows: m.horizon,
            action_dim: robot_dims,
        };
        let placement = options.worker;
        let worker = std::thread::Builder::new()
            .name("failpatch-inference".into())
            .spawn(move || {
                let _placed = match placement.apply() {
                    Ok(placed) => placed,
                    Err(e) => {
                        let _ = opened.send(Err(StartError::Rt(e)));
                        return;
                    }
                };
                // iceoryx2 ports stay on the thread that created them.
                let publisher = match service
                    .as_deref()
                    .map(|s| ChunkPublisher::open(s, publish.rows, publish.action_dim))
                {
                    None => None,
                    Some(Ok(p)) => Some(p),
                    Some(Err(e)) => {
                        let _ = opened.send(Err(StartError::ChunkService(e)));
                        return;
                    }
                };
                let _ = opened.send(Ok(()));
                worker_loop(
                    policy, patcher, requests, replies, recycled, publisher, publish,
                )
            })
            .map_err(|e| ControllerError::Thread(e.to_string()))?;
        match worker_started.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                let _ = worker.join();
                return Err(match e {
                    StartError::Rt(e) => ControllerError::Rt(e),
                    StartError::ChunkService(e) => ControllerError::ChunkService(e),
                });
            }
            Err(_) => {
                let _ = worker.join();
                return Err(ControllerError::Thread("the worker thread ended".into()));
            }
        }
        // Zeros with every mask valid: a usable observation until the caller pushes one.
        let mut template = Observation::zeros(&m.observation);
        for t in &mut template.tensors {
            if let crate::policy::TensorData::Bool(v) = &mut t.data {
                v.fill(true);
            }
        }
        Ok(Self {
            horizon: m.horizon,
            robot_dims,
            n_exec,
            lead_option: options.lead,
            lead,
            blend: options.blend,
            seed: options.seed,
            current: vec![0.0; m.horizon * robot_dims],
            scratch: vec![0.0; m.horizon * robot_dims],
            pending: None,
            latencies: LatencyHistogram::new(),
            last_tick: None,
            has_current: false,
            step: 0,
            last_action: vec![0.0; robot_dims],
            requested: false,
            miss_counted: false,
            inbox: Arc::new(Inbox::new(template)),
            returned: Vec::with_capacity(RETURNED_CAPACITY),
            last_error: None,
            to_worker: Some(to_worker),
            from_worker,
            recycle,
            stats: ControllerStats {
                lead,
                ..ControllerStats::default()
            },
            worker: Some(worker),
        })
    }

    /// Number of values per action (the robot dims).
    pub fn action_dim(&self) -> usize {
        self.robot_dims
    }

    /// The counters.
    pub fn stats(&self) -> ControllerStats {
        let mut stats = self.stats;
        let covered = stats.tick_period.as_nanos() as i64 * stats.lead as i64;
        stats.margin_ns = covered - stats.inference_p999.as_nanos() as i64;
        stats
    }

    /// An observation buffer shaped like the manifest's, to fill and push.
    pub fn observation_template(&self) -> &Observation {
        &self.inbox.template
    }

    /// A handle that pushes observations from another thread while this one ticks.
    pub fn pusher(&self) -> ObservationPusher {
        ObservationPusher {
            inbox: Arc::clone(&self.inbox),
        }
    }

    /// The last inference failure since the previous call, if any (each failure is also
    /// counted in [`ControllerStats::errors`] and logged).
    pub fn take_inference_error(&mut self) -> Option<InferenceError> {
        self.last_error.take()
    }

    /// Makes `fill` write the newest observation into a pooled buffer (no allocation
    /// once the pool is warm); it is used for the next inference.
    pub fn push_observation(
        &mut self,
        fill: impl FnOnce(&mut Observation),
    ) -> Result<(), ControllerError> {
        self.try_push_observation(|o| {
            fill(o);
            Ok::<(), std::convert::Infallible>(())
        })
        .map_err(|e| match e {
            PushError::Fill(never) => match never {},
            PushError::Observation(e) => e,
        })
    }

    /// Like [`Controller::push_observation`] with a `fill` that can fail (e.g. a C
    /// caller's tensors that do not match): on any error the buffer goes back to the
    /// pool, the previously pushed observation stays the one the next inference uses,
    /// and nothing is requested.
    pub fn try_push_observation<E>(
        &mut self,
        fill: impl FnOnce(&mut Observation) -> Result<(), E>,
    ) -> Result<(), PushError<E>> {
        self.inbox.push(fill)?;
        if !self.has_current && !self.requested {
            self.request();
        }
        Ok(())
    }

    /// Pushes raw inputs (camera frames, state, task) through `pre`, the policy's
    /// preprocessing stage ([`crate::policy::Policy::preprocessor`]); tokenising
    /// allocates. On error nothing is pushed, as in [`Controller::try_push_observation`].
    pub fn push_raw_observation(
        &mut self,
        pre: &mut crate::preprocess::Preprocessor,
        raw: &crate::preprocess::RawObservation<'_>,
    ) -> Result<(), PushError<crate::preprocess::PreprocessError>> {
        self.try_push_observation(|o| pre.fill(raw, o))
    }

    /// Sends the latest observation to the worker, if it is idle. Lock-free: it never
    /// waits on a push.
    fn request(&mut self) {
        let Some(tx) = self.to_worker.as_ref() else {
            return;
        };
        let Some(observation) = self.inbox.take_latest() else {
            return;
        };
        let seed = self
            .seed
            .wrapping_add(self.stats.chunks + self.stats.errors);
        let t_obs_ns = crate::shm::monotonic_ns();
        match tx.try_send(Request {
            observation,
            seed,
            t_obs_ns,
        }) {
            Ok(()) => self.requested = true,
            Err(TrySendError::Full(r)) | Err(TrySendError::Disconnected(r)) => {
                // A newer push may have landed meanwhile: the newest stays.
                if let Some(older) = self.inbox.restore_latest(r.observation) {
                    self.give_back(older);
                }
            }
        }
    }

    /// Gives an observation buffer back to the pool, or keeps it for a later tick when a
    /// push holds the pool's lock (a tick does not wait on a push while it has room).
    fn give_back(&mut self, observation: Box<Observation>) {
        let pool = if self.returned.len() < RETURNED_CAPACITY {
            self.inbox.try_pool()
        } else {
            Some(self.inbox.pool())
        };
        match pool {
            Some(mut free) => {
                free.append(&mut self.returned);
                free.push(observation);
            }
            None => self.returned.push(observation),
        }
    }

    /// Waits up to `timeout` for the inference in flight to finish, so that the next
    /// tick can use its chunk: for start-up (a robot should not move before it has a
    /// chunk) and for tests that must not depend on the machine's speed. True when the
    /// next tick gives a fresh action (a chunk arrived, or with nothing in flight the
    /// current chunk has actions left); false on a timeout, a failed inference, or
    /// nothing requested and no actions left. The control loop itself never calls this:
    /// `tick` does not wait.
    pub fn wait_ready(&mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        if self.pending.is_some() {
            return true;
        }
        if !self.requested && !self.has_current {
            // An observation pushed from another thread has not been sent yet.
            self.request();
        }
        if !self.requested {
            // Nothing in flight: ready when the current chunk has actions left.
            return self.has_current && self.step < self.horizon;
        }
        match self.from_worker.recv_timeout(timeout) {
            Ok(reply) => match self.accept(reply) {
                // A chunk that arrived after the timeout is kept (the next tick switches
                // to it) but the wait reports what it promised: not ready in time.
                Some(chunk) if Instant::now() > deadline => {
                    self.pending = Some(chunk);
                    false
                }
                Some(chunk) => {
                    if self.has_current {
                        self.pending = Some(chunk);
                    } else {
                        self.switch(chunk);
                    }
                    true
                }
                None => false,
            },
            Err(_) => false,
        }
    }

    /// Takes a finished chunk from the worker, if one is there.
    fn receive(&mut self) -> Option<Chunk> {
        match self.from_worker.try_recv() {
            Ok(reply) => self.accept(reply),
            Err(mpsc::TryRecvError::Empty) => None,
            Err(mpsc::TryRecvError::Disconnected) => {
                if self.requested {
                    // The worker is gone (it cannot be while the controller lives, short
                    // of a panic outside the inference): say so once, never wait on it.
                    self.requested = false;
                    self.to_worker = None;
                    self.stats.errors += 1;
                    let status = crate::status::fp_status::FP_STATUS_PANIC;
                    self.stats.last_error = Some(status);
                    self.last_error = Some(InferenceError {
                        status,
                        message: "the inference thread ended".into(),
                    });
                }
                None
            }
        }
    }

    /// Books a worker's reply: latency, lead, routes; the chunk unless it failed.
    fn accept(&mut self, reply: Reply) -> Option<Chunk> {
        self.give_back(reply.observation);
        self.stats.worst_inference = self.stats.worst_inference.max(reply.latency);
        if reply.error.is_none() {
            // Only chunks that arrived say how long a chunk takes (a fast failure would
            // pull the automatic lead down).
            self.latencies.record(reply.latency);
            self.stats.inference_p999 = self.latencies.quantile(0.999);
            self.update_lead();
        }
        if let Some(error) = reply.error {
            // Keep executing what we have; the next tick may request again.
            self.stats.errors += 1;
            self.stats.last_error = Some(error.status);
            self.last_error = Some(error);
            self.requested = false;
            let _ = self.recycle.try_send(reply.chunk);
            return None;
        }
        let routes = &reply.chunk.routes;
        for (slot, &r) in self.stats.last_routes.iter_mut().zip(routes) {
            *slot = r as u8;
        }
        self.stats.last_routes_len = routes.len().min(MAX_ROUTES);
        for &r in routes {
            if let Some(c) = self.stats.routes.get_mut(r as usize) {
                *c += 1;
            }
        }
        Some(reply.chunk)
    }

    /// With [`Lead::Auto`], the smallest lead that covers the inference p99.9 plus 20 %
    /// at the measured period.
    fn update_lead(&mut self) {
        let period = self.stats.tick_period;
        let p999 = self.stats.inference_p999;
        if self.lead_option == Lead::Auto && !period.is_zero() && !p999.is_zero() {
            let needed = p999.as_secs_f64() * 1.2 / period.as_secs_f64();
            let ticks = needed.ceil() as usize + 1;
            self.lead = ticks.clamp(1, self.n_exec - 1);
        }
        self.stats.lead = self.lead;
    }

    /// Folds the time since the last tick into the period estimate (a moving average
    /// over about 16 ticks).
    fn measure_period(&mut self) {
        let now = Instant::now();
        if let Some(last) = self.last_tick.replace(now) {
            let interval = now.duration_since(last);
            let period = self.stats.tick_period;
            self.stats.tick_period = if period.is_zero() {
                interval
            } else {
                (period * 15 + interval) / 16
            };
        }
    }

    /// Switches to `actions`: its first step is executed now (the chunk's steps
    /// 0..n_exec are what the robot executes, as in the paper's deployment loop); with
    /// `blend`, rows that overlap the old chunk's remaining rows are averaged.
    fn switch(&mut self, chunk: Chunk) {
        let h = self.horizon;
        let r = self.robot_dims;
        self.requested = false;
        self.scratch.copy_from_slice(&chunk.actions);
        if self.blend && self.has_current {
            let overlap = h - self.step.min(h);
            for k in 0..overlap {
                let (new, old) = (k * r, (self.step + k) * r);
                for c in 0..r {
                    self.scratch[new + c] = 0.5 * (self.scratch[new + c] + self.current[old + c]);
                }
            }
        }
        std::mem::swap(&mut self.current, &mut self.scratch);
        self.step = 0;
        self.has_current = true;
        self.miss_counted = false;
        self.stats.chunks += 1;
        let _ = self.recycle.try_send(chunk);
    }

    /// The next action: writes `robot dims` values into `action` and says where it came
    /// from. Never blocks on inference.
    pub fn tick(&mut self, action: &mut [f32]) -> TickStatus {
        self.stats.ticks += 1;
        self.measure_period();
        let ready = self.receive();
        if let Some(chunk) = ready {
            if !self.has_current || self.step >= self.n_exec {
                self.switch(chunk);
            } else {
                self.pending = Some(chunk);
            }
        }
        if self.has_current && self.step >= self.n_exec {
            if let Some(chunk) = self.pending.take() {
                self.switch(chunk);
            } else if !self.miss_counted {
                self.stats.misses += 1;
                self.miss_counted = true;
            }
        }
        if !self.has_current {
            // Observations pushed from another thread are sent from here.
            if !self.requested {
                self.request();
            }
            return TickStatus::NotReady;
        }
        // Start the next inference `lead` ticks before the boundary.
        if self.step + self.lead >= self.n_exec && !self.requested && self.pending.is_none() {
            self.request();
        }
        let r = self.robot_dims;
        let n = action.len().min(r);
        if self.step < self.horizon {
            let row = &self.current[self.step * r..(self.step + 1) * r];
            action[..n].copy_from_slice(&row[..n]);
            self.last_action.copy_from_slice(row);
            self.step += 1;
            TickStatus::Ok
        } else {
            self.stats.holds += 1;
            action[..n].copy_from_slice(&self.last_action[..n]);
            TickStatus::Held
        }
    }
}

impl Drop for Controller {
    fn drop(&mut self) {
        self.to_worker = None;
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}

fn worker_loop(
    mut policy: Policy,
    mut patcher: Option<Patcher>,
    requests: Receiver<Request>,
    replies: SyncSender<Reply>,
    recycled: Receiver<Chunk>,
    mut publisher: Option<ChunkPublisher>,
    publish: PublishSettings,
) {
    let mut chunk_index = 0u32;
    // Two chunk buffers circulate (one executing or pending, one being filled): after
    // they exist, the chunk path allocates nothing (the backend's graph calls aside).
    let mut spare: Option<Chunk> = None;
    while let Ok(Request {
        observation,
        seed,
        t_obs_ns,
    }) = requests.recv()
    {
        let began = Instant::now();
        let mut chunk = spare
            .take()
            .or_else(|| recycled.try_recv().ok())
            .unwrap_or_else(|| Chunk::for_manifest(policy.manifest()));
        // A panic inside the backend (a bug, in tract or ours) fails this inference, not
        // the worker: the next observation is served as usual.
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            policy.infer_into(
                &observation,
                Noise::Seed(seed),
                patcher.as_mut(),
                &mut chunk,
            )
        }));
        let result = match result {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(InferenceError {
                status: crate::status::policy_status(&e),
                message: e.to_string(),
            }),
            Err(panic) => Err(InferenceError {
                status: crate::status::fp_status::FP_STATUS_PANIC,
                message: format!(
                    "the inference panicked (a bug: please report it): {}",
                    crate::backend::panic_message(&*panic)
                ),
            }),
        };
        if let Err(e) = &result {
            tracing::warn!("inference of chunk {chunk_index} failed: {}", e.message);
        }
        if result.is_ok() {
            if let Some(publisher) = publisher.as_mut() {
                let meta = PublishedChunk {
                    episode: 0,
                    chunk: chunk_index,
                    n_exec: publish.n_exec,
                    routes: routes_field(&chunk.routes),
                    t_obs_ns,
                    t_ready_ns: crate::shm::monotonic_ns(),
                };
                if let Err(e) = publisher.publish(&meta, &chunk.actions) {
                    tracing::warn!("could not publish chunk {chunk_index}: {e}");
                }
            }
            chunk_index = chunk_index.wrapping_add(1);
        }
        let reply = Reply {
            observation,
            chunk,
            error: result.err(),
            latency: began.elapsed(),
        };
        if replies.send(reply).is_err() {
            break;
        }
        if spare.is_none() {
            spare = recycled.try_recv().ok();
        }
    }
}
