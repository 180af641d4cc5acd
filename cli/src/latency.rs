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
}
