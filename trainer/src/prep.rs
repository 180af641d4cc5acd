//! Offline preparation (computed once, before training): the reliable set H+, the
//! failure-associated set H-, per-task pools of reliable-success chunks and the local
//! success prototype of every H- chunk.
//!
//! - H+ = every chunk of a reliable success + the chunks of a failed rollout before its
//!   onset chunk; H- = the onset chunk and every later chunk of a failed rollout.
//!   Chunks of successes that are not reliable (or undecided) are in neither, nor are the
//!   chunks of a failure whose onset the annotator could not decide (counted in
//!   [`Prepared::failures_without_onset`]).
//! - A chunk's feature is its row mean, l2-normalised. The pool of a task holds the
//!   features of its reliable-success chunks.
//! - `s(h)` for `h` in H- is the coordinate-wise median of the `K_nn` exact nearest
//!   neighbours of `h`'s feature in its task's pool (Euclidean; all of the pool when it
//!   holds fewer). An H- chunk whose task has no reliable success has no prototype and
//!   is left out of H- (counted in [`Prepared::minus_without_prototype`]).

use crate::data::{DataError, Labels, RolloutSet};

/// Default number of nearest neighbours of the prototype.
pub const DEFAULT_KNN: usize = 20;

/// The prepared sets (indices are chunk indices of the rollout file).
#[derive(Clone, Debug, PartialEq)]
pub struct Prepared {
    /// H+ chunks.
    pub plus: Vec<usize>,
    /// H- chunks that have a prototype.
    pub minus: Vec<usize>,
    /// The prototype of `minus[i]` (`d` values each, normalised space), row-major.
    pub prototypes: Vec<f32>,
    /// H- chunks left out for want of a reliable success of their task.
    pub minus_without_prototype: usize,
    /// Chunks of successes that are not reliable (in neither set).
    pub unreliable: usize,
    /// Failed rollouts without an onset label (their chunks are in neither set).
    pub failures_without_onset: usize,
    /// Task of every rollout chunk (copied from its rollout).
    pub chunk_task: Vec<u32>,
    /// Per task, the normalised features of its reliable-success chunks (`d` each).
    pub pools: std::collections::BTreeMap<u32, Vec<f32>>,
}

/// Row mean of one chunk `[H, d]`.
pub fn pooled(chunk: &[f32], hidden_dim: usize) -> Vec<f32> {
    let rows = chunk.len() / hidden_dim;
    let mut out = vec![0f32; hidden_dim];
    for row in chunk.chunks_exact(hidden_dim) {
        out.iter_mut().zip(row).for_each(|(o, x)| *o += x);
    }
    out.iter_mut().for_each(|o| *o /= rows as f32);
    out
}

/// `x / ||x||` (a zero vector stays zero).
pub fn normalised(mut x: Vec<f32>) -> Vec<f32> {
    let norm = x.iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm > 0.0 {
        x.iter_mut().for_each(|v| *v /= norm);
    }
    x
}

/// The normalised feature of one chunk.
pub fn feature(chunk: &[f32], hidden_dim: usize) -> Vec<f32> {
    normalised(pooled(chunk, hidden_dim))
}

/// Euclidean distance.
pub fn distance(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// The coordinate-wise median of the `knn` nearest members of `pool` (features of width
/// `d`, row-major) to `query`; ties in distance go to the lower index. Even counts take
/// the mean of the two middle values. `None` when the pool is empty.
pub fn prototype(query: &[f32], pool: &[f32], d: usize, knn: usize) -> Option<Vec<f32>> {
    let n = pool.len() / d;
    if n == 0 || knn == 0 {
        return None;
    }
    let mut order: Vec<(f32, usize)> = pool
        .chunks_exact(d)
        .enumerate()
        .map(|(i, p)| (distance(query, p), i))
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let chosen: Vec<usize> = order.iter().take(knn.min(n)).map(|&(_, i)| i).collect();
    let mut column = Vec::with_capacity(chosen.len());
    Some(
        (0..d)
            .map(|j| {
                column.clear();
                column.extend(chosen.iter().map(|&i| pool[i * d + j]));
                column.sort_by(f32::total_cmp);
                let m = column.len();
                if m % 2 == 1 {
                    column[m / 2]
                } else {
                    0.5 * (column[m / 2 - 1] + column[m / 2])
                }
            })
            .collect(),
    )
}

/// Builds H+, H- and the prototypes from labelled rollouts.
pub fn prepare(rollouts: &RolloutSet, labels: &Labels, knn: usize) -> Result<Prepared, DataError> {
    labels.validate(rollouts)?;
    let d = rollouts.hidden_dim;
    let chunk_task: Vec<u32> = rollouts
        .chunk_rollout
        .iter()
        .map(|&r| rollouts.rollout_task[r])
        .collect();
    let mut plus = Vec::new();
    let mut minus_all = Vec::new();
    let mut unreliable = 0;
    let failures_without_onset = labels
        .rollouts
        .iter()
        .filter(|l| l.is_failure_without_onset())
        .count();
    let mut pools: std::collections::BTreeMap<u32, Vec<f32>> = Default::default();
    for (i, &task) in chunk_task.iter().enumerate() {
        let label = &labels.rollouts[rollouts.chunk_rollout[i]];
        let c = rollouts.chunk_index[i];
        match (label.success, label.failure_onset_chunk) {
            (true, _) if label.is_reliable() => {
                plus.push(i);
                pools
                    .entry(task)
                    .or_default()
                    .extend(feature(rollouts.chunk(i), d));
            }
            (true, _) => unreliable += 1,
            (false, Some(onset)) if c < onset => plus.push(i),
            (false, Some(_)) => minus_all.push(i),
            (false, None) => {}
        }
    }
    let mut minus = Vec::new();
    let mut prototypes = Vec::new();
    let mut missing = 0;
    for i in minus_all {
        let pool = pools.get(&chunk_task[i]).map_or(&[][..], Vec::as_slice);
        match prototype(&feature(rollouts.chunk(i), d), pool, d, knn) {
            Some(s) => {
                minus.push(i);
                prototypes.extend(s);
            }
            None => missing += 1,
        }
    }
    Ok(Prepared {
        plus,
        minus,
        prototypes,
        minus_without_prototype: missing,
        unreliable,
        failures_without_onset,
        chunk_task,
        pools,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prototype_is_the_median_of_the_nearest() {
        // Pool of 1-d features 0, 1, 2, 10, 11; the 3 nearest to 1.2 are 1, 2, 0 -> median 1.
        let pool = [0.0, 1.0, 2.0, 10.0, 11.0];
        assert_eq!(prototype(&[1.2], &pool, 1, 3), Some(vec![1.0]));
        // 4 nearest to 1.2: 1, 2, 0, 10 -> mean of the middle two (1, 2) = 1.5.
        assert_eq!(prototype(&[1.2], &pool, 1, 4), Some(vec![1.5]));
        // More neighbours than the pool holds: all of it.
        assert_eq!(prototype(&[1.2], &pool, 1, 20), Some(vec![2.0]));
        assert_eq!(prototype(&[1.2], &[], 1, 20), None);
        // Coordinate-wise: 2-d, nearest two of (0,5), (1,1), (9,9) to (0,3) are (0,5), (1,1).
        let pool2 = [0.0, 5.0, 1.0, 1.0, 9.0, 9.0];
        assert_eq!(prototype(&[0.0, 3.0], &pool2, 2, 2), Some(vec![0.5, 3.0]));
    }

    #[test]
    fn normalised_feature_is_a_unit_row_mean() {
        let chunk = [3.0, 0.0, 5.0, 8.0]; // rows (3,0), (5,8) -> mean (4,4)
        let f = feature(&chunk, 2);
        assert!((f[0] - 0.5f32.sqrt()).abs() < 1e-6 && (f[1] - 0.5f32.sqrt()).abs() < 1e-6);
        assert_eq!(normalised(vec![0.0, 0.0]), vec![0.0, 0.0]);
    }
}
