//! Interference for the benchmarks (`bench --load N`): N busy processes at normal
//! priority, started and stopped by the bench itself, so that a measurement includes the
//! noise a robot host has (a perception stack, a logger, a compiler...).
//!
//! Each process is this executable's hidden `bench-busy` command: a spinning loop that
//! ends by itself after a bounded time or when its parent is gone, so none outlives a
//! crashed bench.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The busy processes; stopped (killed and reaped) when dropped.
pub(crate) struct Load {
    children: Vec<Child>,
}

impl Load {
    /// Starts `n` busy processes that stop by themselves after `limit`.
    pub(crate) fn start(n: usize, limit: Duration) -> Result<Self, String> {
        let exe = std::env::current_exe().map_err(|e| format!("--load: {e}"))?;
        let mut load = Load {
            children: Vec::with_capacity(n),
        };
        for _ in 0..n {
            let child = Command::new(&exe)
                .args([
                    "bench-busy",
                    "--seconds",
                    &limit.as_secs().max(1).to_string(),
                ])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .spawn()
                .map_err(|e| format!("--load: cannot start {}: {e}", exe.display()))?;
            load.children.push(child);
        }
        Ok(load)
    }

    /// Number of busy processes.
    pub(crate) fn len(&self) -> usize {
        self.children.len()
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        for child in &mut self.children {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// `failpatch bench-busy`: spins until `seconds` have passed or the parent is gone.
pub(crate) fn busy(seconds: u64) -> Result<(), String> {
    let parent = std::os::unix::process::parent_id();
    let end = Instant::now() + Duration::from_secs(seconds);
    let mut x = 0u64;
    while Instant::now() < end {
        for _ in 0..100_000 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        if std::os::unix::process::parent_id() != parent {
            break;
        }
    }
    Ok(())
}
