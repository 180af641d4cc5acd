//! Waiting on shared memory against a deadline, and the sidecar's adaptive poll window.
//!
//! iceoryx2 0.10's `Listener::timed_wait` is a socket receive timeout, which the kernel
//! rounds to its tick: asked for 100 us it waited 6-7 ms here (HZ = 250). So a deadline is
//! kept by polling CLOCK_MONOTONIC (`Instant`), and a sleep on an event is only ever asked
//! to end [`SLEEP_GUARD`] before the deadline: a sleep that ends late still leaves the
//! rest of the wait to polling, and the wait returns within a poll of its deadline.
//!
//! Polling yields the CPU between looks ([`poll_pause`]): the kernel tends to wake the
//! other side of an exchange on the waker's CPU, and a poll that does not yield would keep
//! it from running there until the next tick (measured here: round trips of 2-3 ms, the
//! length of the spin, instead of tens of microseconds).

use std::time::{Duration, Instant};

/// How long before a deadline any sleep must be asked to end (more than the worst
/// timed-wait overshoot seen on a tick-based kernel, ~8 ms).
pub const SLEEP_GUARD: Duration = Duration::from_millis(10);

/// Sleeps shorter than this are not worth a syscall: poll instead.
const MIN_SLEEP: Duration = Duration::from_micros(500);

/// Within this of the deadline a poll spins without yielding.
const YIELD_FLOOR: Duration = Duration::from_micros(200);

/// Calls `poll` until it yields a value or `deadline` passes, polling without pause until
/// `spin_until` and then sleeping with `sleep(max)` (which may return early, and must not
/// be trusted to return on time) at most until `SLEEP_GUARD` before the deadline.
///
/// A value is returned only if the clock, read after the poll that produced it, is not
/// past `deadline`: a value that arrived late (the thread was preempted between two
/// looks, or the poll itself was slow) is dropped and the wait ends with `Ok(None)`, as
/// it does once the deadline has passed, never later than one `poll` after it.
pub fn wait_until<T, E>(
    deadline: Instant,
    spin_until: Instant,
    mut poll: impl FnMut() -> Result<Option<T>, E>,
    mut sleep: impl FnMut(Duration),
) -> Result<Option<T>, E> {
    loop {
        let value = poll()?;
        let now = Instant::now();
        if now > deadline {
            return Ok(None);
        }
        if value.is_some() {
            return Ok(value);
        }
        let left = deadline - now;
        if now >= spin_until && left > SLEEP_GUARD + MIN_SLEEP {
            sleep(left - SLEEP_GUARD);
        } else if left > YIELD_FLOOR {
            poll_pause();
        } else {
            // The last stretch: a yield could hand the CPU away past the deadline.
            std::hint::spin_loop();
        }
    }
}

/// The pause between two looks of a poll: `sched_yield`, so a thread the kernel woke on
/// this CPU (the sidecar answering, or the client it answers) runs at once.
#[inline]
pub fn poll_pause() {
    std::thread::yield_now();
}

/// How long the sidecar keeps polling for the next request after an answer, adapted the
/// way Linux's haltpoll adapts its guest poll: the window doubles (from `GROW_START`, up
/// to its maximum) when a request arrives soon after the window closed, since a longer
/// window would have caught it without a wake-up; it halves when the server sleeps longer
/// than the maximum, so an idle server stops burning its core.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PollWindow {
    current: Duration,
    max: Duration,
}

impl PollWindow {
    /// The first window after a shrink to zero.
    pub const GROW_START: Duration = Duration::from_micros(20);

    /// A window that starts closed and grows up to `max` (`Duration::ZERO`: never poll).
    pub fn new(max: Duration) -> Self {
        PollWindow {
            current: Duration::ZERO,
            max,
        }
    }

    /// The current window.
    pub fn current(&self) -> Duration {
        self.current
    }

    /// Adapts the window to a sleep that a request ended after `slept` (a sleep that ran
    /// to its timeout with no request counts as idle).
    pub fn after_sleep(&mut self, slept: Duration, woken_by_request: bool) {
        if woken_by_request && slept <= self.max {
            self.current = (self.current * 2).max(Self::GROW_START).min(self.max);
        } else if slept > self.max {
            self.current /= 2;
            if self.current < Self::GROW_START {
                self.current = Duration::ZERO;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wait_until_returns_the_value_or_none_and_never_sleeps_into_the_guard() {
        let now = Instant::now();
        let mut polls = 0;
        let got: Result<Option<u32>, ()> = wait_until(
            now + Duration::from_secs(60),
            now,
            || {
                polls += 1;
                Ok((polls == 3).then_some(7))
            },
            |_| {},
        );
        assert_eq!(got, Ok(Some(7)));
        // A deadline already past: one poll, no sleep, None.
        let mut slept = false;
        let got: Result<Option<u32>, ()> = wait_until(now, now, || Ok(None), |_| slept = true);
        assert_eq!(got, Ok(None));
        assert!(!slept);
        // Every sleep asked for ends SLEEP_GUARD before the deadline.
        let entry = Instant::now();
        let deadline = entry + SLEEP_GUARD + Duration::from_millis(30);
        let mut asked = Vec::new();
        let _: Result<Option<u32>, ()> = wait_until(
            deadline,
            entry,
            || Ok(None),
            |d| {
                asked.push(d);
                std::thread::sleep(d);
            },
        );
        assert!(!asked.is_empty());
        let budget = deadline.duration_since(entry);
        assert!(
            asked.iter().all(|&d| d + SLEEP_GUARD <= budget),
            "{asked:?}"
        );
        // A value that a poll produced after the deadline is a miss, not an answer (a slow
        // poll stands for a thread preempted between two looks).
        let deadline = Instant::now() + Duration::from_millis(1);
        let got: Result<Option<u32>, ()> = wait_until(
            deadline,
            deadline,
            || {
                std::thread::sleep(Duration::from_millis(3));
                Ok(Some(7))
            },
            |_| {},
        );
        assert_eq!(got, Ok(None));
        // Errors of the poll pass through.
        let got: Result<Option<u32>, &str> = wait_until(deadline, now, || Err("gone"), |_| {});
        assert_eq!(got, Err("gone"));
    }

    #[test]
    fn poll_window_grows_on_near_misses_and_shrinks_to_zero_when_idle() {
        let max = Duration::from_micros(200);
        let mut w = PollWindow::new(max);
        assert_eq!(w.current(), Duration::ZERO);
        w.after_sleep(Duration::from_micros(50), true);
        assert_eq!(w.current(), PollWindow::GROW_START);
        for _ in 0..10 {
            w.after_sleep(Duration::from_micros(50), true);
        }
        assert_eq!(w.current(), max);
        // A sleep that ends by timeout within the max changes nothing.
        w.after_sleep(Duration::from_micros(100), false);
        assert_eq!(w.current(), max);
        for _ in 0..5 {
            w.after_sleep(Duration::from_millis(20), true);
        }
        assert_eq!(w.current(), Duration::ZERO);
        assert_eq!(PollWindow::new(Duration::ZERO).current(), Duration::ZERO);
    }
}
