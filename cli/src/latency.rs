//! Latency summaries: p50 / p99 / p99.9 / max and deadline misses, never only a mean.

use std::time::Duration;

/// Percentiles of a set of latency samples.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LatencySummary {
    /// Number of samples.
    pub count: usize,
    /// Median.
    pub p50: Duration,
    /// 99th percentile.
    pub p99: Duration,
    /// 99.9th percentile.
    pub p999: Duration,
    /// Largest sample.
    pub max: Duration,
    /// Samples above the deadline (0 when none was given).
    pub misses: usize,
}

impl LatencySummary {
    /// Summarises `samples` (sorted in place); None when empty.
    pub fn from_samples(samples: &mut [Duration], deadline: Option<Duration>) -> Option<Self> {
        if samples.is_empty() {
            return None;
        }
        samples.sort_unstable();
        let at = |q: f64| {
            samples[((samples.len() as f64 * q).ceil() as usize).clamp(1, samples.len()) - 1]
        };
        Some(Self {
            count: samples.len(),
            p50: at(0.50),
            p99: at(0.99),
            p999: at(0.999),
            max: samples[samples.len() - 1],
            misses: deadline.map_or(0, |d| samples.iter().filter(|&&s| s > d).count()),
        })
    }

    /// One line: `p50 .. us  p99 .. us  p99.9 .. us  max .. us`.
    pub fn line(&self) -> String {
        let us = |d: Duration| d.as_secs_f64() * 1e6;
        format!(
            "p50 {:8.1} us  p99 {:8.1} us  p99.9 {:8.1} us  max {:8.1} us  (n = {})",
            us(self.p50),
            us(self.p99),
            us(self.p999),
            us(self.max),
            self.count
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_nearest_rank() {
        let mut s: Vec<Duration> = (1..=1000).rev().map(Duration::from_micros).collect();
        let l = LatencySummary::from_samples(&mut s, Some(Duration::from_micros(990))).unwrap();
        assert_eq!(l.p50, Duration::from_micros(500));
        assert_eq!(l.p99, Duration::from_micros(990));
        assert_eq!(l.p999, Duration::from_micros(999));
        assert_eq!(l.max, Duration::from_micros(1000));
        assert_eq!(l.misses, 10);
        assert!(LatencySummary::from_samples(&mut [], None).is_none());
    }

    #[test]
    fn small_sets_ties_and_a_sample_at_the_deadline() {
        let us = Duration::from_micros;
        // One sample is every percentile.
        let one = LatencySummary::from_samples(&mut [us(7)], None).unwrap();
        assert_eq!(
            (one.p50, one.p99, one.p999, one.max, one.misses),
            (us(7), us(7), us(7), us(7), 0)
        );
        // Ten samples: p50 is the 5th, p99 and p99.9 the largest (nearest rank).
        let mut ten: Vec<Duration> = (1..=10).map(us).collect();
        let s = LatencySummary::from_samples(&mut ten, Some(us(10))).unwrap();
        assert_eq!((s.p50, s.p99, s.p999), (us(5), us(10), us(10)));
        assert_eq!(
            s.misses, 0,
            "a call that takes exactly the deadline is on time"
        );
        // Ties.
        let mut tied = vec![us(3); 999];
        tied.push(us(4000));
        let s = LatencySummary::from_samples(&mut tied, Some(us(3))).unwrap();
        assert_eq!(
            (s.p50, s.p99, s.p999, s.max),
            (us(3), us(3), us(3), us(4000))
        );
        assert_eq!(s.misses, 1);
        assert!(
            s.line().contains("p99.9      3.0 us") && s.line().contains("(n = 1000)"),
            "{}",
            s.line()
        );
    }
}
