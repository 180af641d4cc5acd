//! A pre-spawned pool of pinned worker threads for one [`Patcher`](super::Patcher): the
//! intra-op split of an expert route across cores.
//!
//! [`WorkerPool::run`] hands task `i` to worker `i` (task 0 runs on the caller) and
//! returns when every task has finished, like a scoped thread, but without spawning,
//! allocating or taking a lock: the job is published through one atomic generation
//! counter, each worker reports through its own. An idle worker spins for the next job
//! for a bounded time ([`PoolOptions::spin`]), then parks; the caller unparks only the
//! workers that parked (one futex wake each). [`WorkerPool::wake`] makes the workers spin
//! again ahead of a call, so their wake-up hides behind the caller's other work.
//!
//! A task that panics on a worker is caught there and re-raised on the caller when the
//! call ends, so a worker never dies with the job half done.

use crate::rt::{pin_to_cpu, set_fifo_priority};
use std::cell::UnsafeCell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};

/// Most threads one pool may use (the caller included).
pub const MAX_THREADS: usize = 16;

/// How the workers are placed and how long they spin.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PoolOptions {
    /// Threads in all, the caller included (1 = no workers).
    pub threads: usize,
    /// Pin worker `i` (1..threads) to CPU `first_cpu + i - 1`.
    pub first_cpu: Option<usize>,
    /// Run the workers under SCHED_FIFO at this priority.
    pub fifo_priority: Option<i32>,
    /// How long an idle worker polls for the next job before it parks.
    pub spin: Duration,
}

/// Why the pool could not be started.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum PoolError {
    /// `threads` was 0 or above [`MAX_THREADS`].
    #[error("threads must be 1..={MAX_THREADS}, got {0}")]
    Threads(usize),
    /// A worker could not be spawned or placed (pinned, prioritised).
    #[error("patch worker {worker}: {reason}")]
    Worker {
        /// The worker (1..threads).
        worker: usize,
        /// What failed.
        reason: String,
        /// Whether the OS refused for lack of privilege (pinning, SCHED_FIFO).
        not_permitted: bool,
    },
}

/// The type-erased job: `call(task, items, i)` runs task `i` on item `i`.
#[derive(Clone, Copy)]
struct Job {
    call: unsafe fn(*const (), *mut (), usize),
    task: *const (),
    items: *mut (),
}

/// A cache line of its own for each worker's counters (no false sharing).
#[repr(align(128))]
struct Slot {
    /// The last generation this worker finished.
    done: AtomicU64,
    /// Whether the worker is (about to be) parked.
    parked: AtomicBool,
    /// Whether its last task panicked.
    panicked: AtomicBool,
}

struct Shared {
    /// The generation of the job in `job`; a new value publishes a new job.
    generation: AtomicU64,
    shutdown: AtomicBool,
    /// Written by the caller before it publishes a generation, read by the workers
    /// after they see it; never written while a worker may read it (the caller waits
    /// for every `done` before it returns from `run`).
    job: UnsafeCell<Option<Job>>,
    /// `slots[i - 1]` belongs to worker `i`.
    slots: Vec<Slot>,
    spin: Duration,
}

// SAFETY: `job` is only written by the thread inside `run`/`drop` while no worker reads
// it (the generation protocol above); everything else is atomic.
unsafe impl Sync for Shared {}
// SAFETY: as above; the raw pointers in `Job` are only dereferenced during `run`, whose
// borrows outlive every use.
unsafe impl Send for Shared {}

/// The worker threads of one patcher (none when `threads` is 1).
pub struct WorkerPool {
    shared: Arc<Shared>,
    threads: Vec<Thread>,
    handles: Vec<JoinHandle<()>>,
    generation: u64,
}

impl WorkerPool {
    /// Spawns `options.threads - 1` workers, each placed as asked before it reports ready.
    pub fn new(options: PoolOptions) -> Result<Self, PoolError> {
        if options.threads == 0 || options.threads > MAX_THREADS {
            return Err(PoolError::Threads(options.threads));
        }
        let workers = options.threads - 1;
        let shared = Arc::new(Shared {
            generation: AtomicU64::new(0),
            shutdown: AtomicBool::new(false),
            job: UnsafeCell::new(None),
            slots: (0..workers)
                .map(|_| Slot {
                    done: AtomicU64::new(0),
                    parked: AtomicBool::new(false),
                    panicked: AtomicBool::new(false),
                })
                .collect(),
            spin: options.spin,
        });
        let mut pool = Self {
            shared,
            threads: Vec::with_capacity(workers),
            handles: Vec::with_capacity(workers),
            generation: 0,
        };
        for worker in 1..=workers {
            let (ready_tx, ready_rx) = mpsc::channel();
            let shared = Arc::clone(&pool.shared);
            let spawned = std::thread::Builder::new()
                .name(format!("fp-patch-{worker}"))
                .spawn(move || {
                    let placed = place(worker, options);
                    let ok = placed.is_ok();
                    let _ = ready_tx.send(placed);
                    if ok {
                        work(&shared, worker);
                    }
                });
            let handle = spawned.map_err(|e| PoolError::Worker {
                worker,
                reason: format!("spawn failed: {e}"),
                not_permitted: false,
            })?;
            let placed = ready_rx.recv().unwrap_or_else(|_| {
                Err(PoolError::Worker {
                    worker,
                    reason: "exited before it was ready".into(),
                    not_permitted: false,
                })
            });
            match placed {
                Ok(()) => {
                    pool.threads.push(handle.thread().clone());
                    pool.handles.push(handle);
                }
                Err(e) => {
                    let _ = handle.join();
                    return Err(e); // `pool` drops here and stops the workers already up
                }
            }
        }
        Ok(pool)
    }

    /// Threads in all, the caller included.
    pub fn threads(&self) -> usize {
        self.threads.len() + 1
    }

    /// Wakes the parked workers so they spin (for [`PoolOptions::spin`]) ahead of the
    /// next [`run`](Self::run).
    pub fn wake(&self) {
        for (slot, thread) in self.shared.slots.iter().zip(&self.threads) {
            if slot.parked.load(Ordering::SeqCst) {
                thread.unpark();
            }
        }
    }

    /// Runs `task(i, &mut items[i])` for every `i`, task 0 on the calling thread and task
    /// `i` on worker `i`, and returns when all have finished. No allocation; a futex wake
    /// per parked worker.
    ///
    /// # Panics
    /// If `items.len() != self.threads()`, or a task panicked (on any thread).
    pub fn run<T: Send, F: Fn(usize, &mut T) + Sync>(&mut self, items: &mut [T], task: &F) {
        assert_eq!(items.len(), self.threads(), "one item per thread");
        if self.threads.is_empty() {
            return task(0, &mut items[0]);
        }
        /// # Safety
        /// `task` is a live `&F`, `items` a live `[T]` longer than `i`, and no other
        /// thread touches item `i`.
        unsafe fn call<T, F: Fn(usize, &mut T)>(task: *const (), items: *mut (), i: usize) {
            let task = unsafe { &*task.cast::<F>() };
            let item = unsafe { &mut *items.cast::<T>().add(i) };
            task(i, item)
        }
        self.generation += 1;
        let generation = self.generation;
        // SAFETY: no worker reads `job` now: each has finished the previous generation
        // (waited for below) and reads only after it sees the new one (Release below).
        unsafe {
            *self.shared.job.get() = Some(Job {
                call: call::<T, F>,
                task: (task as *const F).cast(),
                items: items.as_mut_ptr().cast(),
            })
        };
        // SeqCst pairs with the worker's `parked` store then `generation` load: either it
        // sees this generation, or we see it parked and unpark it.
        self.shared.generation.store(generation, Ordering::SeqCst);
        self.wake();
        // Task 0 here. A panic must not unwind past the workers still using `items`.
        let own = catch_unwind(AssertUnwindSafe(|| {
            // SAFETY: item 0 is only given to this thread.
            unsafe { call::<T, F>((task as *const F).cast(), items.as_mut_ptr().cast(), 0) }
        }));
        let mut spins = 0u32;
        let mut panicked = false;
        for slot in &self.shared.slots {
            while slot.done.load(Ordering::Acquire) != generation {
                // Yield now and then: an unpinned worker may share this CPU.
                spins += 1;
                if spins.is_multiple_of(256) {
                    std::thread::yield_now();
                } else {
                    std::hint::spin_loop();
                }
            }
            panicked |= slot.panicked.swap(false, Ordering::Relaxed);
        }
        if let Err(payload) = own {
            std::panic::resume_unwind(payload);
        }
        assert!(!panicked, "a patch worker's task panicked");
    }
}

impl Drop for WorkerPool {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::SeqCst);
        for thread in &self.threads {
            thread.unpark();
        }
        for handle in self.handles.drain(..) {
            let _ = handle.join();
        }
    }
}

impl std::fmt::Debug for WorkerPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerPool")
            .field("threads", &self.threads())
            .finish_non_exhaustive()
    }
}

/// Pins and prioritises the calling worker as `options` asks.
fn place(worker: usize, options: PoolOptions) -> Result<(), PoolError> {
    let fail = |e: crate::rt::RtError| PoolError::Worker {
        worker,
        not_permitted: matches!(e, crate::rt::RtError::NotPermitted { .. }),
        reason: e.to_string(),
    };
    if let Some(first) = options.first_cpu {
        pin_to_cpu(first + worker - 1).map_err(fail)?;
    }
    if let Some(priority) = options.fifo_priority {
        set_fifo_priority(priority).map_err(fail)?;
    }
    Ok(())
}

/// A worker's loop: wait (spin, then park) for a new generation, run its task, report.
fn work(shared: &Shared, worker: usize) {
    let slot = &shared.slots[worker - 1];
    let mut seen = 0u64;
    loop {
        let generation = wait_for_job(shared, slot, seen);
        if shared.shutdown.load(Ordering::SeqCst) {
            return;
        }
        // SAFETY: the caller wrote `job` before publishing `generation` (Acquire in
        // `wait_for_job`) and does not touch it until this worker reports `done`.
        if let Some(job) = unsafe { *shared.job.get() } {
            // SAFETY: the caller's `run` keeps `task` and `items` alive until `done`, and
            // gives item `worker` to this thread only.
            let result = catch_unwind(AssertUnwindSafe(|| unsafe {
                (job.call)(job.task, job.items, worker)
            }));
            slot.panicked.store(result.is_err(), Ordering::Relaxed);
        }
        seen = generation;
        slot.done.store(generation, Ordering::Release);
    }
}

/// Spins for `shared.spin`, then parks, until the generation differs from `seen` or the
/// pool shuts down; returns the generation seen.
fn wait_for_job(shared: &Shared, slot: &Slot, seen: u64) -> u64 {
    let mut since = Instant::now();
    let mut spins = 0u32;
    loop {
        let generation = shared.generation.load(Ordering::Acquire);
        if generation != seen || shared.shutdown.load(Ordering::Relaxed) {
            return generation;
        }
        spins = spins.wrapping_add(1);
        if !spins.is_multiple_of(64) {
            std::hint::spin_loop();
            continue;
        }
        if since.elapsed() < shared.spin {
            continue;
        }
        slot.parked.store(true, Ordering::SeqCst);
        // Re-check after announcing the park (pairs with the caller's SeqCst store).
        if shared.generation.load(Ordering::SeqCst) == seen
            && !shared.shutdown.load(Ordering::SeqCst)
        {
            std::thread::park();
        }
        slot.parked.store(false, Ordering::SeqCst);
        since = Instant::now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(threads: usize) -> PoolOptions {
        PoolOptions {
            threads,
            first_cpu: None,
            fifo_priority: None,
            spin: Duration::from_micros(50),
        }
    }

    #[test]
    fn every_task_runs_once_per_call_on_its_own_item() {
        for threads in [1, 2, 3] {
            let mut pool = WorkerPool::new(options(threads)).unwrap();
            let mut items = vec![0u64; threads];
            for call in 1..=200u64 {
                pool.run(&mut items, &|i, item: &mut u64| *item += i as u64 + 1);
                if call % 50 == 0 {
                    // Long enough for the workers to park between calls.
                    std::thread::sleep(Duration::from_millis(2));
                }
            }
            let expected: Vec<u64> = (0..threads as u64).map(|i| 200 * (i + 1)).collect();
            assert_eq!(items, expected);
        }
    }

    #[test]
    fn a_worker_panic_reaches_the_caller_and_the_pool_still_works() {
        let mut pool = WorkerPool::new(options(2)).unwrap();
        let mut items = [0u32; 2];
        let caught = catch_unwind(AssertUnwindSafe(|| {
            pool.run(&mut items, &|i, _: &mut u32| assert_ne!(i, 1, "boom"))
        }));
        assert!(caught.is_err());
        pool.run(&mut items, &|_, item: &mut u32| *item += 1);
        assert_eq!(items, [1, 1]);
    }

    #[test]
    fn bad_thread_counts_and_cpus_are_refused() {
        assert_eq!(
            WorkerPool::new(options(0)).unwrap_err(),
            PoolError::Threads(0)
        );
        assert_eq!(
            WorkerPool::new(options(MAX_THREADS + 1)).unwrap_err(),
            PoolError::Threads(MAX_THREADS + 1)
        );
        let err = WorkerPool::new(PoolOptions {
            first_cpu: Some(1 << 20),
            ..options(2)
        })
        .unwrap_err();
        assert!(matches!(err, PoolError::Worker { worker: 1, .. }), "{err}");
    }
}
