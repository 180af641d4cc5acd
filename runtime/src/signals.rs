//! Termination requests (SIGINT, SIGTERM) as a flag a serving loop checks.
//!
//! iceoryx2 0.10's own handling keeps only the last signal it caught in one slot, and it
//! catches others too (e.g. SIGCONT): a SIGTERM followed by a SIGCONT, which is how
//! systemd stops a service, was lost about one time in ten and the sidecar kept running.
//! Here each termination signal sets its own flag, and nothing else touches it.

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_termination(_signal: libc::c_int) {
    // Async-signal-safe: one atomic store.
    REQUESTED.store(true, Ordering::SeqCst);
}

/// Installs the SIGINT and SIGTERM handlers of this process (replacing any). Blocking
/// calls they interrupt return early (no SA_RESTART), so a loop sees the flag soon.
pub fn install_termination_handlers() -> std::io::Result<()> {
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction with a valid handler and an empty mask is a valid
        // argument; the handler only stores an atomic.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_termination as extern "C" fn(libc::c_int) as usize;
            libc::sigemptyset(&mut action.sa_mask);
            if libc::sigaction(signal, &action, std::ptr::null_mut()) != 0 {
                return Err(std::io::Error::last_os_error());
            }
        }
    }
    Ok(())
}

/// Whether SIGINT or SIGTERM arrived since the handlers were installed.
pub fn termination_requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}
