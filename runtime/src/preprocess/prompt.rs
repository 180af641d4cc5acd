//! The robot state and the task string: LeRobot's quantile normalisation, pi0.5's state
//! discretisation and its prompt (`Pi05PrepareStateTokenizerProcessorStep`).

use crate::export::StateSpec;
use std::fmt::Write;

/// `2 (s - q01) / d - 1` with `d = q99 - q01` (`eps` where `d == 0`), f32 as LeRobot's
/// `NormalizerProcessorStep` (QUANTILES); written into `out[..dim]`, zeros after (LeRobot's
/// `pad_vector`).
pub fn normalize_state(spec: &StateSpec, state: &[f32], out: &mut [f32]) {
    out.fill(0.0);
    for (j, &s) in state.iter().enumerate() {
        let d = spec.q99[j] - spec.q01[j];
        let d = if d == 0.0 { spec.eps } else { d };
        out[j] = 2.0 * (s - spec.q01[j]) / d - 1.0;
    }
}

/// `np.digitize(x, np.linspace(-1, 1, bins + 1)[:-1]) - 1`: the number of bin edges at or
/// below `x`, minus one (so values below -1 give -1 and values at or above the last edge
/// give `bins - 1`, as in LeRobot). The edges `-1 + 2 i / bins` are exact in f64 for
/// power-of-two `bins`, as numpy computes them.
pub fn discretize(x: f32, bins: usize) -> i64 {
    let x = x as f64;
    let step = 2.0 / bins as f64;
    let edge = |i: usize| -1.0 + i as f64 * step;
    // The edges rise with i (each rounding is monotonic), so the edges at or below `x`
    // are a prefix: a binary search counts them in log2(bins) steps, whatever `bins` is.
    let (mut lo, mut hi) = (0usize, bins);
    while lo < hi {
        let mid = lo + (hi - lo) / 2;
        if edge(mid) <= x {
            lo = mid + 1;
        } else {
            hi = mid;
        }
    }
    lo as i64 - 1
}

/// LeRobot's task cleaning: `task.strip().replace("_", " ").replace("\n", " ")`.
pub fn clean_task(task: &str) -> String {
    task.trim().replace(['_', '\n'], " ")
}

/// The prompt: `template` with `{task}` replaced by the cleaned task and `{state}` by the
/// space-separated bins of the normalised, padded state.
pub fn render(template: &str, task: &str, state_bins: &[i64]) -> String {
    let mut bins = String::with_capacity(state_bins.len() * 4);
    for (i, b) in state_bins.iter().enumerate() {
        if i > 0 {
            bins.push(' ');
        }
        let _ = write!(bins, "{b}");
    }
    template.replace("{task}", task).replace("{state}", &bins)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digitize_matches_numpy_at_the_edges() {
        // np.digitize(x, np.linspace(-1, 1, 257)[:-1]) - 1
        assert_eq!(discretize(-1.5, 256), -1);
        assert_eq!(discretize(-1.0, 256), 0);
        assert_eq!(discretize(0.0, 256), 128);
        assert_eq!(discretize(-0.0078125, 256), 127);
        assert_eq!(discretize(-0.0078124, 256), 127);
        assert_eq!(discretize(0.99, 256), 254);
        assert_eq!(discretize(1.0, 256), 255);
        assert_eq!(discretize(7.0, 256), 255);
    }

    #[test]
    fn digitize_equals_the_linear_count_and_is_fast_for_many_bins() {
        let linear = |x: f32, bins: usize| {
            let step = 2.0 / bins as f64;
            (0..bins)
                .take_while(|&i| -1.0 + i as f64 * step <= x as f64)
                .count() as i64
                - 1
        };
        for bins in [1, 2, 3, 7, 256, 1000] {
            for k in -300..=300 {
                let x = k as f32 / 250.0;
                assert_eq!(discretize(x, bins), linear(x, bins), "{x} {bins}");
            }
        }
        // A cap-sized bin count costs a few steps, not a scan.
        assert_eq!(discretize(1.0, crate::limits::MAX_DIM), 65_535);
        assert_eq!(discretize(0.0, 1 << 40), 1 << 39);
    }

    #[test]
    fn task_is_cleaned_like_lerobot() {
        assert_eq!(clean_task("  pick_up the\ncube \n"), "pick up the cube");
    }

    #[test]
    fn prompt_fills_both_fields() {
        let p = render(
            "Task: {task}, State: {state};\nAction: ",
            "go",
            &[0, 128, -1],
        );
        assert_eq!(p, "Task: go, State: 0 128 -1;\nAction: ");
    }
}
