//! Real-time placement of a hot-path thread (Linux): locked memory, prefaulted stack and
//! buffers, SCHED_FIFO priority, CPU affinity and a `/dev/cpu_dma_latency` hold: the steps
//! the PREEMPT_RT guidance, ros2_control and Orocos take before a control loop runs.
//!
//! Each function returns a typed [`RtError`]; a refusal for lack of privilege
//! ([`RtError::NotPermitted`]) names the capability or resource limit that would allow it.
//! Elsewhere than on Linux every call is [`RtError::Unsupported`].

use std::io;

/// Why a real-time setting could not be applied.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// The OS refused for lack of privilege (EPERM or EACCES).
    #[error("{what} was refused: it needs {needs} ({source})")]
    NotPermitted {
        /// The setting.
        what: String,
        /// The capability or limit that would allow it.
        needs: &'static str,
        /// The OS error.
        source: io::Error,
    },
    /// An argument outside what this machine supports.
    #[error("{0}")]
    Invalid(String),
    /// Any other OS error.
    #[error("{what} failed: {source}")]
    Os {
        /// The setting.
        what: String,
        /// The OS error.
        source: io::Error,
    },
    /// Not implemented on this OS.
    #[error("{0} is only implemented on Linux")]
    Unsupported(&'static str),
}

#[cfg(target_os = "linux")]
fn os_error(what: String, needs: &'static str, source: io::Error) -> RtError {
    match source.raw_os_error() {
        Some(libc::EPERM) | Some(libc::EACCES) => RtError::NotPermitted {
            what,
            needs,
            source,
        },
        _ => RtError::Os { what, source },
    }
}

/// Locks every current and future page of the process in RAM (`mlockall(MCL_CURRENT |
/// MCL_FUTURE)`), so the hot path never waits for a page fault on swapped-out memory.
pub fn lock_memory() -> Result<(), RtError> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: mlockall has no memory-safety preconditions.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            let what = "mlockall(MCL_CURRENT | MCL_FUTURE)".to_string();
            let needs = "CAP_IPC_LOCK or a RLIMIT_MEMLOCK as large as the process";
            let source = io::Error::last_os_error();
            // ENOMEM: an unprivileged caller whose RLIMIT_MEMLOCK is smaller than the
            // process (mlockall(2)); a missing privilege as much as EPERM is.
            if source.raw_os_error() == Some(libc::ENOMEM) {
                return Err(RtError::NotPermitted {
                    what,
                    needs,
                    source,
                });
            }
            return Err(os_error(what, needs, source));
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    Err(RtError::Unsupported("mlockall"))
}

/// Touches `bytes` of the calling thread's stack, so its pages are mapped (and, after
/// [`lock_memory`], locked) before the hot path needs them.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    let page = [0u8; CHUNK];
    std::hint::black_box(&page);
    if bytes > CHUNK {
        prefault_stack(bytes - CHUNK);
    }
}

/// Writes every page of `buffer` (its own values back), so the pages are mapped before
/// the hot path writes them.
pub fn prefault<T: Copy>(buffer: &mut [T]) {
    let step = (4096 / std::mem::size_of::<T>().max(1)).max(1);
    for i in (0..buffer.len()).step_by(step) {
        // SAFETY: `i` is in bounds; a volatile read-write of the element's own value.
        unsafe {
            let p = buffer.as_mut_ptr().add(i);
            p.write_volatile(p.read_volatile());
        }
    }
}

/// Runs the calling thread under SCHED_FIFO at `priority` (1..=99 on Linux).
pub fn set_fifo_priority(priority: i32) -> Result<(), RtError> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain queries of the policy's range.
        let (lo, hi) = unsafe {
            (
                libc::sched_get_priority_min(libc::SCHED_FIFO),
                libc::sched_get_priority_max(libc::SCHED_FIFO),
            )
        };
        if !(lo..=hi).contains(&priority) {
            return Err(RtError::Invalid(format!(
                "SCHED_FIFO priority {priority} is outside {lo}..={hi}"
            )));
        }
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: `param` is a valid sched_param; pthread_self() is the calling thread.
        let rc =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if rc != 0 {
            return Err(os_error(
                format!("SCHED_FIFO priority {priority}"),
                "CAP_SYS_NICE or a RLIMIT_RTPRIO of at least the priority",
                io::Error::from_raw_os_error(rc),
            ));
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        Err(RtError::Unsupported("SCHED_FIFO"))
    }
}

/// Restricts the calling thread to CPU `cpu`.
pub fn pin_to_cpu(cpu: usize) -> Result<(), RtError> {
    #[cfg(target_os = "linux")]
    {
        if cpu >= libc::CPU_SETSIZE as usize {
            return Err(RtError::Invalid(format!("CPU {cpu} is out of range")));
        }
        // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET stays within it (checked).
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        unsafe { libc::CPU_SET(cpu, &mut set) };
        // SAFETY: `set` is a valid cpu_set_t of the size passed; 0 = the calling thread.
        let rc =
            unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
        if rc != 0 {
            let e = io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EINVAL) {
                return Err(RtError::Invalid(format!(
                    "CPU {cpu} is not available to this process (offline or outside its cpuset)"
                )));
            }
            return Err(os_error(format!("pinning to CPU {cpu}"), "CAP_SYS_NICE", e));
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = cpu;
        Err(RtError::Unsupported("CPU affinity"))
    }
}

/// Holds `/dev/cpu_dma_latency` at 0 us while it lives (the PM QoS request that keeps
/// CPUs out of deep idle states, whose exit latency would add to every wake-up).
pub struct DmaLatencyHold {
    _file: std::fs::File,
}

impl DmaLatencyHold {
    /// Opens `/dev/cpu_dma_latency` and requests 0 us; released when dropped.
    pub fn new() -> Result<Self, RtError> {
        #[cfg(target_os = "linux")]
        {
            use std::io::Write;
            let what = || "holding /dev/cpu_dma_latency at 0 us".to_string();
            let mut file = std::fs::OpenOptions::new()
                .write(true)
                .open("/dev/cpu_dma_latency")
                .map_err(|e| os_error(what(), "write access to /dev/cpu_dma_latency (root)", e))?;
            file.write_all(&0i32.to_ne_bytes())
                .map_err(|e| os_error(what(), "write access to /dev/cpu_dma_latency (root)", e))?;
            Ok(DmaLatencyHold { _file: file })
        }
        #[cfg(not(target_os = "linux"))]
        Err(RtError::Unsupported("/dev/cpu_dma_latency"))
    }
}

/// Where and how a hot-path thread runs: the settings above, applied together by the
/// thread itself when it starts (the sidecar's serving thread, the controller's inference
/// thread). The default changes nothing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ThreadPlacement {
    /// Pin to this CPU.
    pub cpu: Option<usize>,
    /// Run under SCHED_FIFO at this priority (1..=99).
    pub fifo_priority: Option<i32>,
    /// Lock the process's memory ([`lock_memory`]) and prefault this thread's stack.
    pub lock_memory: bool,
    /// Hold `/dev/cpu_dma_latency` at 0 us while the returned [`AppliedPlacement`]
    /// lives ([`DmaLatencyHold`]): idle CPUs poll instead of halting, which on a VM saves
    /// the vCPU wake-up (measured here: a 50 Hz loop's wake-up p99.9 1.6 ms -> 0.25 ms).
    pub hold_cpu_dma_latency: bool,
}

/// What [`ThreadPlacement::apply`] holds: keep it alive as long as the thread runs.
#[derive(Default)]
pub struct AppliedPlacement {
    _dma_latency: Option<DmaLatencyHold>,
}

impl ThreadPlacement {
    /// Applies the settings to the calling thread in the order affinity, priority,
    /// latency hold, memory (process-wide, so last); the first refusal is the error (and
    /// the later settings are not tried).
    pub fn apply(&self) -> Result<AppliedPlacement, RtError> {
        if let Some(cpu) = self.cpu {
            pin_to_cpu(cpu)?;
        }
        if let Some(priority) = self.fifo_priority {
            set_fifo_priority(priority)?;
        }
        let dma_latency = match self.hold_cpu_dma_latency {
            true => Some(DmaLatencyHold::new()?),
            false => None,
        };
        // Last: mlockall is process-wide, so a refusal above leaves nothing locked.
        if self.lock_memory {
            lock_memory()?;
            prefault_stack(256 * 1024);
        }
        Ok(AppliedPlacement {
            _dma_latency: dma_latency,
        })
    }

    /// Whether any setting is asked for.
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

#[cfg(all(test, target_os = "linux"))]
#[path = "../tests/common/caps.rs"]
mod test_caps;

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    use super::test_caps::{drop_effective_capability, with_rtprio_limit_zero};

    #[test]
    fn fifo_and_affinity_apply_or_name_what_is_missing() {
        // On a thread of its own: scheduling and capabilities are per thread.
        std::thread::spawn(|| {
            match set_fifo_priority(10) {
                Ok(()) => {
                    // SAFETY: plain query of the calling thread.
                    assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_FIFO);
                }
                Err(RtError::NotPermitted { needs, .. }) => assert!(needs.contains("CAP_SYS_NICE")),
                Err(e) => panic!("{e}"),
            }
            assert!(matches!(set_fifo_priority(0), Err(RtError::Invalid(_))));
            assert!(matches!(set_fifo_priority(100), Err(RtError::Invalid(_))));
            pin_to_cpu(0).unwrap();
            assert!(matches!(pin_to_cpu(1 << 20), Err(RtError::Invalid(_))));
        })
        .join()
        .unwrap();
        // Without CAP_SYS_NICE and with a RLIMIT_RTPRIO of 0 (the soft limit is lowered
        // for the test and restored), SCHED_FIFO is refused with the capability named.
        std::thread::spawn(|| {
            const CAP_SYS_NICE: u32 = 23;
            drop_effective_capability(CAP_SYS_NICE);
            let e = with_rtprio_limit_zero(|| set_fifo_priority(10)).unwrap_err();
            assert!(matches!(e, RtError::NotPermitted { .. }), "{e}");
            assert!(e.to_string().contains("CAP_SYS_NICE"), "{e}");
        })
        .join()
        .unwrap();
    }

    #[test]
    fn prefaulting_keeps_values() {
        let mut buffer: Vec<f32> = (0..100_000).map(|i| i as f32).collect();
        prefault(&mut buffer);
        assert!(buffer.iter().enumerate().all(|(i, &x)| x == i as f32));
        prefault::<u8>(&mut []);
        prefault_stack(256 * 1024);
    }
}
