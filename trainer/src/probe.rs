//! `failpatch probe`: the paper's linear probe, which asks whether a representation of
//! the frozen policy already separates the chunks of a failed rollout before its failure
//! onset from the onset chunk and those after it.
//!
//! - Examples: the chunks of failed rollouts with an onset label. Class 0 (nominal) = the
//!   chunks before the onset; class 1 (failure) = the onset chunk and every later chunk.
//!   Successes and failures without an onset label contribute nothing (counted in
//!   [`ProbeReport::excluded_rollouts`]).
//! - Representation: by default every chunk's [`prep::feature`](crate::prep::feature) (the
//!   row mean of the action hidden states, l2-normalised); `--features FILE` runs the same
//!   probe on any representation the user caches instead (visual features, predicted
//!   actions, ...): a safetensors file with an F32 tensor `features` `[M, ...]`, one entry
//!   per chunk of the rollouts file in its order, flattened per chunk ([`load_features`]).
//! - Split: the contributing rollouts are split 80/10/10 into train/val/test, stratified
//!   by outcome, with a seeded shuffle ([`split_rollouts`]).
//! - Features are standardised with the training mean and (population) standard deviation.
//! - L2-regularised logistic regression in scikit-learn's convention,
//!   `min 0.5 ||w||^2 + C sum_i log(1 + exp(-y_i (w.x_i + b)))` with the intercept `b`
//!   not penalised, solved by Newton's method with a Cholesky solve and a backtracking
//!   line search until the gradient vanishes ([`fit_logistic`]).
//! - Test metrics: balanced accuracy (failure predicted when `p > 0.5`, scikit-learn's
//!   rule) and ROC-AUC (ties get average ranks), with 95 % percentile intervals from
//!   bootstrap resamples of test rollouts (rollouts drawn with replacement, all their
//!   chunks taken; resamples that lack a class are skipped and counted).
//! - Shuffled-label control, repeated [`DEFAULT_SHUFFLES`] times (`--shuffles`): the same
//!   pipeline with the training labels permuted (a new permutation each time), evaluated on
//!   the true test labels; the report gives every repetition and their mean, min and max.
//!   It centres on 0.5 across permutations; a single one can land well away from it on
//!   low-dimensional, strongly separated features, which is why it is repeated.

use crate::data::{DataError, Labels, RolloutSet};
use crate::prep::feature;
use failpatch::reb::Rng;
use nalgebra::{DMatrix, DVector};
use std::path::PathBuf;

/// scikit-learn's default inverse regularisation strength.
pub const DEFAULT_C: f64 = 1.0;
/// Default number of bootstrap resamples.
pub const DEFAULT_BOOTSTRAP: usize = 1000;
/// Label of a nominal (H+) chunk.
pub const NOMINAL: u8 = 0;
/// Label of a failure-associated (H-) chunk.
pub const FAILURE: u8 = 1;
/// Default repetitions of the shuffled-label control.
pub const DEFAULT_SHUFFLES: usize = 10;
/// Newton iterations before giving up (the fit reports `converged: false`).
pub const MAX_NEWTON_ITERATIONS: usize = 100;

/// Why the probe could not run.
#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    /// The rollouts or labels are unusable.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A split lacks one class.
    #[error("the {split} split ({rollouts} rollouts) has no {class} chunks; the probe needs both classes there (more rollouts, or another --seed)")]
    MissingClass {
        /// "train" or "test".
        split: &'static str,
        /// "nominal" or "failure".
        class: &'static str,
        /// Rollouts in the split.
        rollouts: usize,
    },
    /// The inputs of a fit are inconsistent.
    #[error("logistic regression: {0}")]
    Fit(String),
    /// A setting is out of range.
    #[error("{0}")]
    Config(String),
}

/// The labelled examples of the probe.
#[derive(Clone, Debug, PartialEq)]
pub struct ProbeData {
    /// Width of a feature.
    pub hidden_dim: usize,
    /// `[n, width]` features, row-major.
    pub features: Vec<f64>,
    /// [`NOMINAL`] or [`FAILURE`] per example.
    pub labels: Vec<u8>,
    /// Rollout of each example.
    pub rollout: Vec<usize>,
    /// Terminal outcome of every rollout of the file.
    pub rollout_success: Vec<bool>,
}

impl ProbeData {
    /// Number of examples.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// Whether there are no examples.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
}

/// A representation cached per rollout chunk: `[M, width]` row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkFeatures {
    /// Values per chunk.
    pub width: usize,
    /// `[M, width]`.
    pub values: Vec<f32>,
}

/// Reads the F32 tensor `features` `[M, ...]` of a safetensors file (flattened per chunk).
pub fn load_features(path: &std::path::Path) -> Result<ChunkFeatures, ProbeError> {
    let bytes = crate::data::read(path)?;
    let file = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| ProbeError::Config(format!("{}: {e}", path.display())))?;
    let rank = file
        .tensor("features")
        .map_err(|_| {
            ProbeError::Config(format!("{}: tensor `features` is missing", path.display()))
        })?
        .shape()
        .len();
    if rank < 2 {
        return Err(ProbeError::Config(format!(
            "{}: tensor `features` has rank {rank}, expected [M, ...] (one entry per chunk)",
            path.display()
        )));
    }
    let (shape, values) = crate::data::f32_tensor(path, &file, "features", rank)?;
    Ok(ChunkFeatures {
        width: shape[1..].iter().product(),
        values,
    })
}

/// The probe's examples from labelled rollouts (see the module docs for the classes), on
/// `features` when given (one entry per rollout chunk), else on [`feature`] of the
/// hidden states.
pub fn probe_data(
    rollouts: &RolloutSet,
    labels: &Labels,
    features: Option<&ChunkFeatures>,
) -> Result<ProbeData, ProbeError> {
    labels.validate(rollouts)?;
    let d = rollouts.hidden_dim;
    if let Some(f) = features {
        if f.width == 0 || f.values.len() != rollouts.num_chunks() * f.width {
            return Err(ProbeError::Config(format!(
                "the features hold {} values of width {}, the rollouts file has {} chunks",
                f.values.len(),
                f.width,
                rollouts.num_chunks()
            )));
        }
    }
    let mut data = ProbeData {
        hidden_dim: features.map_or(d, |f| f.width),
        features: Vec::new(),
        labels: Vec::new(),
        rollout: Vec::new(),
        rollout_success: rollouts.rollout_success.clone(),
    };
    for i in 0..rollouts.num_chunks() {
        let r = rollouts.chunk_rollout[i];
        let label = &labels.rollouts[r];
        let class = match (label.success, label.failure_onset_chunk) {
            (false, Some(onset)) if rollouts.chunk_index[i] < onset => NOMINAL,
            (false, Some(_)) => FAILURE,
            _ => continue,
        };
        match features {
            Some(f) => data.features.extend(
                f.values[i * f.width..(i + 1) * f.width]
                    .iter()
                    .map(|&v| v as f64),
            ),
            None => data
                .features
                .extend(feature(rollouts.chunk(i), d).into_iter().map(f64::from)),
        }
        data.labels.push(class);
        data.rollout.push(r);
    }
    Ok(data)
}

/// Rollout indices of the three splits (each sorted).
#[derive(Clone, Debug, PartialEq, Eq, Default, serde::Serialize)]
pub struct Split {
    /// Training rollouts.
    pub train: Vec<usize>,
    /// Validation rollouts.
    pub val: Vec<usize>,
    /// Test rollouts.
    pub test: Vec<usize>,
}

fn shuffle<T>(items: &mut [T], rng: &mut Rng) {
    for i in (1..items.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        items.swap(i, j);
    }
}

/// Splits `(rollout, success)` candidates 80/10/10, stratified by outcome: within each
/// outcome (shuffled with `seed`), `round(n/10)` rollouts go to test and as many to val,
/// at least one each when the stratum holds 2 (test) or 3 (val) or more; the rest train.
pub fn split_rollouts(candidates: &[(usize, bool)], seed: u64) -> Split {
    let mut rng = Rng::new(seed);
    let mut split = Split::default();
    for outcome in [false, true] {
        let mut group: Vec<usize> = candidates
            .iter()
            .filter(|c| c.1 == outcome)
            .map(|c| c.0)
            .collect();
        group.sort_unstable();
        shuffle(&mut group, &mut rng);
        let n = group.len();
        let tenth = (n as f64 / 10.0).round() as usize;
        let n_test = if n >= 2 { tenth.max(1) } else { 0 };
        let n_val = if n >= 3 { tenth.max(1) } else { 0 };
        let n_train = n - n_test - n_val;
        split.train.extend(&group[..n_train]);
        split.val.extend(&group[n_train..n_train + n_val]);
        split.test.extend(&group[n_train + n_val..]);
    }
    split.train.sort_unstable();
    split.val.sort_unstable();
    split.test.sort_unstable();
    split
}

/// Per-feature mean and standard deviation (population, as scikit-learn's
/// `StandardScaler`; a constant feature gets scale 1).
#[derive(Clone, Debug, PartialEq)]
pub struct Standardiser {
    /// Mean per feature.
    pub mean: Vec<f64>,
    /// Standard deviation per feature (1 where it is 0).
    pub scale: Vec<f64>,
}

impl Standardiser {
    /// Statistics of the `[n, d]` rows `x`.
    pub fn fit(x: &[f64], d: usize) -> Self {
        let n = x.len().checked_div(d).unwrap_or(0);
        let mut mean = vec![0.0; d];
        for row in x.chunks_exact(d.max(1)).take(n) {
            mean.iter_mut().zip(row).for_each(|(m, v)| *m += v);
        }
        mean.iter_mut().for_each(|m| *m /= n.max(1) as f64);
        let mut var = vec![0.0; d];
        for row in x.chunks_exact(d.max(1)).take(n) {
            var.iter_mut()
                .zip(row.iter().zip(&mean))
                .for_each(|(s, (v, m))| *s += (v - m) * (v - m));
        }
        let scale = var
            .into_iter()
            .map(|s| {
                let sd = (s / n.max(1) as f64).sqrt();
                if sd > 1e-12 {
                    sd
                } else {
                    1.0
                }
            })
            .collect();
        Self { mean, scale }
    }

    /// `(x - mean) / scale` for every row of `x`.
    pub fn apply(&self, x: &[f64]) -> Vec<f64> {
        let d = self.mean.len();
        x.chunks_exact(d.max(1))
            .flat_map(|row| {
                row.iter()
                    .zip(self.mean.iter().zip(&self.scale))
                    .map(|(v, (m, s))| (v - m) / s)
            })
            .collect()
    }
}

/// The `n` rows of width `d` of a row-major matrix (empty rows when `d` is 0).
fn rows(x: &[f64], d: usize, n: usize) -> impl Iterator<Item = &[f64]> {
    (0..n).map(move |i| &x[i * d..(i + 1) * d])
}

/// `1 / (1 + exp(-z))`, computed without overflow.
pub fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// `log(1 + exp(z))`, computed without overflow.
fn softplus(z: f64) -> f64 {
    z.max(0.0) + (-z.abs()).exp().ln_1p()
}

/// A fitted logistic regression.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct LogisticFit {
    /// `w`, one weight per feature.
    pub weights: Vec<f64>,
    /// `b`.
    pub intercept: f64,
    /// Newton iterations taken.
    pub iterations: usize,
    /// Whether the gradient's largest entry fell below the tolerance.
    pub converged: bool,
    /// Largest absolute entry of the final gradient.
    pub gradient_norm: f64,
    /// Final value of the objective.
    pub objective: f64,
}

impl LogisticFit {
    /// `w.x + b`.
    pub fn decision(&self, x: &[f64]) -> f64 {
        self.intercept + self.weights.iter().zip(x).map(|(w, v)| w * v).sum::<f64>()
    }

    /// `P(class 1 | x)`.
    pub fn probability(&self, x: &[f64]) -> f64 {
        sigmoid(self.decision(x))
    }

    /// Probabilities of every row of the `[n, d]` matrix `x`.
    pub fn probabilities(&self, x: &[f64]) -> Vec<f64> {
        let d = self.weights.len();
        let n = x.len().checked_div(d).unwrap_or(0);
        rows(x, d, n).map(|row| self.probability(row)).collect()
    }
}

fn check_fit_inputs(x: &[f64], y: &[u8], d: usize, c: f64) -> Result<(), ProbeError> {
    if !(c.is_finite() && c > 0.0) {
        return Err(ProbeError::Fit(format!(
            "C = {c}, expected a positive number"
        )));
    }
    if y.is_empty() || x.len() != y.len() * d {
        return Err(ProbeError::Fit(format!(
            "{} feature values for {} labels of width {d}",
            x.len(),
            y.len()
        )));
    }
    if let Some(v) = y.iter().find(|&&v| v > 1) {
        return Err(ProbeError::Fit(format!("label {v}, expected 0 or 1")));
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(ProbeError::Fit(format!("feature value {i} is not finite")));
    }
    Ok(())
}

/// The objective `0.5 ||w||^2 + C sum_i [log(1 + exp(z_i)) - t_i z_i]`, `z_i = w.x_i + b`,
/// `t_i` in {0, 1} (equal to scikit-learn's form with `y_i = 2 t_i - 1`).
pub fn logistic_objective(
    x: &[f64],
    y: &[u8],
    d: usize,
    c: f64,
    weights: &[f64],
    intercept: f64,
) -> f64 {
    let loss: f64 = rows(x, d, y.len())
        .zip(y)
        .map(|(row, &t)| {
            let z = intercept + weights.iter().zip(row).map(|(w, v)| w * v).sum::<f64>();
            softplus(z) - t as f64 * z
        })
        .sum();
    0.5 * weights.iter().map(|w| w * w).sum::<f64>() + c * loss
}

/// The gradient of [`logistic_objective`]: `d` weight entries, then the intercept's.
pub fn logistic_gradient(
    x: &[f64],
    y: &[u8],
    d: usize,
    c: f64,
    weights: &[f64],
    intercept: f64,
) -> Vec<f64> {
    let mut g: Vec<f64> = weights.to_vec();
    g.push(0.0);
    for (row, &t) in rows(x, d, y.len()).zip(y) {
        let z = intercept + weights.iter().zip(row).map(|(w, v)| w * v).sum::<f64>();
        let r = c * (sigmoid(z) - t as f64);
        g.iter_mut().zip(row).for_each(|(gj, v)| *gj += r * v);
        g[d] += r;
    }
    g
}

/// Fits L2-regularised logistic regression (scikit-learn's convention, intercept not
/// penalised) on the `[n, d]` rows `x` with labels `y` in {0, 1}: Newton's method, the
/// step solved by Cholesky, a backtracking (Armijo) line search, until the gradient's
/// largest entry is below `1e-10 (1 + C n)`.
pub fn fit_logistic(x: &[f64], y: &[u8], d: usize, c: f64) -> Result<LogisticFit, ProbeError> {
    check_fit_inputs(x, y, d, c)?;
    let n = y.len();
    let p = d + 1;
    let design = DMatrix::from_fn(n, p, |i, j| if j < d { x[i * d + j] } else { 1.0 });
    let target = DVector::from_iterator(n, y.iter().map(|&t| t as f64));
    let objective = |theta: &DVector<f64>| -> f64 {
        let z = &design * theta;
        let loss: f64 = z
            .iter()
            .zip(target.iter())
            .map(|(&z, &t)| softplus(z) - t * z)
            .sum();
        0.5 * theta.rows(0, d).norm_squared() + c * loss
    };
    let tolerance = 1e-10 * (1.0 + c * n as f64);
    let mut theta = DVector::<f64>::zeros(p);
    let mut value = objective(&theta);
    let mut iterations = 0;
    let mut converged = false;
    let mut gradient_norm = f64::INFINITY;
    while iterations <= MAX_NEWTON_ITERATIONS {
        let z = &design * &theta;
        let prob = z.map(sigmoid);
        let mut grad = design.tr_mul(&(&prob - &target)) * c;
        for j in 0..d {
            grad[j] += theta[j];
        }
        gradient_norm = grad.amax();
        if gradient_norm <= tolerance {
            converged = true;
            break;
        }
        if iterations == MAX_NEWTON_ITERATIONS {
            break;
        }
        iterations += 1;
        let root: Vec<f64> = prob.iter().map(|&q| (c * q * (1.0 - q)).sqrt()).collect();
        let weighted = DMatrix::from_fn(n, p, |i, j| design[(i, j)] * root[i]);
        // An explicit transpose lets the product use nalgebra's blocked gemm (tr_mul runs
        // column dot products, several times slower at d = 1024).
        let mut hessian = weighted.transpose() * &weighted;
        for j in 0..d {
            hessian[(j, j)] += 1.0;
        }
        let step = solve_spd(hessian, &grad)?;
        let slope = grad.dot(&step);
        let mut t = 1.0;
        let mut candidate = &theta - &step * t;
        let mut candidate_value = objective(&candidate);
        while candidate_value > value - 1e-4 * t * slope && t > 1e-12 {
            t *= 0.5;
            candidate = &theta - &step * t;
            candidate_value = objective(&candidate);
        }
        if candidate_value > value {
            // No decrease even for a tiny step: the optimum is reached to rounding.
            break;
        }
        theta = candidate;
        value = candidate_value;
    }
    Ok(LogisticFit {
        weights: theta.rows(0, d).iter().copied().collect(),
        intercept: theta[d],
        iterations,
        converged,
        gradient_norm,
        objective: value,
    })
}

/// Solves `H s = g` for a symmetric positive (semi)definite `H` by Cholesky, adding a
/// growing ridge when rounding makes it indefinite.
fn solve_spd(hessian: DMatrix<f64>, g: &DVector<f64>) -> Result<DVector<f64>, ProbeError> {
    let scale = hessian.diagonal().amax().max(1e-300);
    let mut jitter = 0.0;
    for _ in 0..12 {
        let mut h = hessian.clone();
        for j in 0..h.nrows() {
            h[(j, j)] += jitter;
        }
        if let Some(chol) = h.cholesky() {
            return Ok(chol.solve(g));
        }
        jitter = if jitter == 0.0 {
            1e-12 * scale
        } else {
            jitter * 100.0
        };
    }
    Err(ProbeError::Fit(
        "the Newton system is not positive definite".into(),
    ))
}

/// ROC-AUC of `scores` for `labels` (1 = positive), ties given average ranks (the
/// Mann-Whitney statistic); `None` when a class is absent.
pub fn roc_auc(scores: &[f64], labels: &[u8]) -> Option<f64> {
    let positives = labels.iter().filter(|&&l| l == 1).count();
    let negatives = labels.len() - positives;
    if positives == 0 || negatives == 0 || scores.len() != labels.len() {
        return None;
    }
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let mut rank_sum = 0.0;
    let mut start = 0;
    while start < order.len() {
        let mut end = start + 1;
        while end < order.len() && scores[order[end]] == scores[order[start]] {
            end += 1;
        }
        // Ranks start + 1 ..= end share their mean.
        let rank = (start + 1 + end) as f64 / 2.0;
        rank_sum += rank
            * order[start..end]
                .iter()
                .filter(|&&i| labels[i] == 1)
                .count() as f64;
        start = end;
    }
    let (p, n) = (positives as f64, negatives as f64);
    Some((rank_sum - p * (p + 1.0) / 2.0) / (p * n))
}

/// Balanced accuracy `(TPR + TNR) / 2` with class 1 predicted when `probability >
/// threshold`; `None` when a class is absent.
pub fn balanced_accuracy(probabilities: &[f64], labels: &[u8], threshold: f64) -> Option<f64> {
    let (mut tp, mut p, mut tn, mut n) = (0usize, 0usize, 0usize, 0usize);
    for (&q, &l) in probabilities.iter().zip(labels) {
        let predicted = q > threshold;
        if l == 1 {
            p += 1;
            tp += predicted as usize;
        } else {
            n += 1;
            tn += !predicted as usize;
        }
    }
    if p == 0 || n == 0 || probabilities.len() != labels.len() {
        return None;
    }
    Some(0.5 * (tp as f64 / p as f64 + tn as f64 / n as f64))
}

/// The `q`-quantile (`q` in `[0, 1]`) of sorted values, interpolated linearly (numpy's
/// default); `None` when empty.
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let h = (sorted.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    Some(sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo]))
}

/// `resamples` bootstrap draws of `groups` group indices each, with replacement.
pub fn bootstrap_draws(groups: usize, resamples: usize, seed: u64) -> Vec<Vec<usize>> {
    let mut rng = Rng::new(seed);
    (0..resamples)
        .map(|_| {
            (0..groups)
                .map(|_| ((rng.uniform() * groups as f64) as usize).min(groups.saturating_sub(1)))
                .collect()
        })
        .collect()
}

/// A point estimate with its 95 % bootstrap interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Estimate {
    /// The metric on the whole split.
    pub point: f64,
    /// 2.5 % quantile of the resampled metric (`None` when no resample had both classes).
    pub lo: Option<f64>,
    /// 97.5 % quantile of the resampled metric.
    pub hi: Option<f64>,
}

/// The percentile interval of `metric` over the draws (each a list of group indices; a
/// draw's examples are all examples of its groups, repeats included); returns `(lo, hi,
/// draws used)`, skipping draws where the metric is undefined.
pub fn bootstrap_interval(
    groups: &[Vec<usize>],
    draws: &[Vec<usize>],
    metric: impl Fn(&[usize]) -> Option<f64>,
) -> (Option<f64>, Option<f64>, usize) {
    let mut values: Vec<f64> = Vec::with_capacity(draws.len());
    let mut examples = Vec::new();
    for draw in draws {
        examples.clear();
        for &g in draw {
            examples.extend_from_slice(&groups[g]);
        }
        if let Some(v) = metric(&examples) {
            values.push(v);
        }
    }
    values.sort_by(f64::total_cmp);
    (
        quantile(&values, 0.025),
        quantile(&values, 0.975),
        values.len(),
    )
}

/// Rollouts and chunks of one split.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct SplitCounts {
    /// Rollouts.
    pub rollouts: usize,
    /// Class-0 chunks.
    pub nominal_chunks: usize,
    /// Class-1 chunks.
    pub failure_chunks: usize,
}

/// Test metrics of one fitted probe.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Evaluation {
    /// Balanced accuracy at threshold 0.5.
    pub balanced_accuracy: Estimate,
    /// ROC-AUC.
    pub roc_auc: Estimate,
    /// Bootstrap resamples in which both classes were present.
    pub resamples_used: usize,
}

/// Convergence of one fit.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct FitSummary {
    /// Newton iterations.
    pub iterations: usize,
    /// Whether the gradient vanished to the tolerance.
    pub converged: bool,
    /// Largest absolute gradient entry at the end.
    pub gradient_norm: f64,
}

impl From<&LogisticFit> for FitSummary {
    fn from(f: &LogisticFit) -> Self {
        Self {
            iterations: f.iterations,
            converged: f.converged,
            gradient_norm: f.gradient_norm,
        }
    }
}

/// Everything `failpatch probe` reports.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ProbeReport {
    /// d.
    pub hidden_dim: usize,
    /// C.
    pub c: f64,
    /// Seed of the split, the permutation and the bootstrap.
    pub seed: u64,
    /// Bootstrap resamples drawn.
    pub bootstrap: usize,
    /// Rollouts that contribute no chunk (successes that are not reliable).
    pub excluded_rollouts: usize,
    /// Rollout indices of each split.
    pub split: Split,
    /// Training split.
    pub train: SplitCounts,
    /// Validation split.
    pub val: SplitCounts,
    /// Test split.
    pub test: SplitCounts,
    /// The probe's fit.
    pub fit: FitSummary,
    /// The probe on the test split.
    pub test_metrics: Evaluation,
    /// Balanced accuracy on the validation split (`None` when it lacks a class).
    pub val_balanced_accuracy: Option<f64>,
    /// ROC-AUC on the validation split.
    pub val_roc_auc: Option<f64>,
    /// The shuffled-label control, one entry per repetition (a new permutation each).
    pub shuffled: Vec<ShuffledControl>,
    /// Mean, min and max over the repetitions.
    pub shuffled_summary: ShuffledSummary,
}

/// One repetition of the shuffled-label control.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ShuffledControl {
    /// The fit on permuted training labels.
    pub fit: FitSummary,
    /// On the test split (true labels).
    pub metrics: Evaluation,
}

/// A metric over the shuffled-label repetitions.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Spread {
    /// Mean.
    pub mean: f64,
    /// Smallest.
    pub min: f64,
    /// Largest.
    pub max: f64,
}

impl Spread {
    fn of(values: &[f64]) -> Self {
        Self {
            mean: values.iter().sum::<f64>() / values.len().max(1) as f64,
            min: values.iter().copied().fold(f64::INFINITY, f64::min),
            max: values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// The shuffled-label control's test metrics over its repetitions.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ShuffledSummary {
    /// Repetitions.
    pub repetitions: usize,
    /// Balanced accuracy.
    pub balanced_accuracy: Spread,
    /// ROC-AUC.
    pub roc_auc: Spread,
}

/// Settings of the probe.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbeConfig {
    /// C (inverse regularisation strength).
    pub c: f64,
    /// Seed of the split, the permutation and the bootstrap.
    pub seed: u64,
    /// Bootstrap resamples.
    pub bootstrap: usize,
    /// Repetitions of the shuffled-label control (at least 1).
    pub shuffles: usize,
}

impl Default for ProbeConfig {
    fn default() -> Self {
        Self {
            c: DEFAULT_C,
            seed: 0,
            bootstrap: DEFAULT_BOOTSTRAP,
            shuffles: DEFAULT_SHUFFLES,
        }
    }
}

/// The examples of the given rollouts: `(features, labels, per-rollout example lists)`.
fn gather(data: &ProbeData, rollouts: &[usize]) -> (Vec<f64>, Vec<u8>, Vec<Vec<usize>>) {
    let d = data.hidden_dim;
    let mut position = vec![usize::MAX; data.rollout_success.len()];
    for (k, &r) in rollouts.iter().enumerate() {
        position[r] = k;
    }
    let (mut x, mut y, mut groups) = (Vec::new(), Vec::new(), vec![Vec::new(); rollouts.len()]);
    for i in 0..data.len() {
        let k = position[data.rollout[i]];
        if k != usize::MAX {
            groups[k].push(y.len());
            x.extend_from_slice(&data.features[i * d..(i + 1) * d]);
            y.push(data.labels[i]);
        }
    }
    (x, y, groups)
}

fn counts(rollouts: &[usize], y: &[u8]) -> SplitCounts {
    let failure = y.iter().filter(|&&l| l == FAILURE).count();
    SplitCounts {
        rollouts: rollouts.len(),
        nominal_chunks: y.len() - failure,
        failure_chunks: failure,
    }
}

fn require_both(split: &'static str, c: &SplitCounts) -> Result<(), ProbeError> {
    for (n, class) in [(c.nominal_chunks, "nominal"), (c.failure_chunks, "failure")] {
        if n == 0 {
            return Err(ProbeError::MissingClass {
                split,
                class,
                rollouts: c.rollouts,
            });
        }
    }
    Ok(())
}

fn evaluate(
    probabilities: &[f64],
    y: &[u8],
    groups: &[Vec<usize>],
    draws: &[Vec<usize>],
) -> Evaluation {
    let pick = |idx: &[usize]| -> (Vec<f64>, Vec<u8>) {
        (
            idx.iter().map(|&i| probabilities[i]).collect(),
            idx.iter().map(|&i| y[i]).collect(),
        )
    };
    let ba = |idx: &[usize]| {
        let (p, l) = pick(idx);
        balanced_accuracy(&p, &l, 0.5)
    };
    let auc = |idx: &[usize]| {
        let (p, l) = pick(idx);
        roc_auc(&p, &l)
    };
    let (ba_lo, ba_hi, used) = bootstrap_interval(groups, draws, ba);
    let (auc_lo, auc_hi, _) = bootstrap_interval(groups, draws, auc);
    Evaluation {
        balanced_accuracy: Estimate {
            point: balanced_accuracy(probabilities, y, 0.5).unwrap_or(f64::NAN),
            lo: ba_lo,
            hi: ba_hi,
        },
        roc_auc: Estimate {
            point: roc_auc(probabilities, y).unwrap_or(f64::NAN),
            lo: auc_lo,
            hi: auc_hi,
        },
        resamples_used: used,
    }
}

/// Runs the whole probe (see the module docs) on labelled rollouts, on `features` when
/// given.
pub fn run_probe(
    rollouts: &RolloutSet,
    labels: &Labels,
    features: Option<&ChunkFeatures>,
    config: &ProbeConfig,
) -> Result<ProbeReport, ProbeError> {
    let data = probe_data(rollouts, labels, features)?;
    run_probe_on(&data, config)
}

/// Runs the probe on prepared examples.
pub fn run_probe_on(data: &ProbeData, config: &ProbeConfig) -> Result<ProbeReport, ProbeError> {
    if !(config.c.is_finite() && config.c > 0.0) {
        return Err(ProbeError::Config(format!(
            "C = {}, expected a positive number",
            config.c
        )));
    }
    let d = data.hidden_dim;
    let mut contributes = vec![false; data.rollout_success.len()];
    data.rollout.iter().for_each(|&r| contributes[r] = true);
    let candidates: Vec<(usize, bool)> = (0..contributes.len())
        .filter(|&r| contributes[r])
        .map(|r| (r, data.rollout_success[r]))
        .collect();
    let split = split_rollouts(&candidates, config.seed);
    let (x_train, y_train, _) = gather(data, &split.train);
    let (x_val, y_val, _) = gather(data, &split.val);
    let (x_test, y_test, test_groups) = gather(data, &split.test);
    let (train, val, test) = (
        counts(&split.train, &y_train),
        counts(&split.val, &y_val),
        counts(&split.test, &y_test),
    );
    require_both("train", &train)?;
    require_both("test", &test)?;
    let standardiser = Standardiser::fit(&x_train, d);
    let (x_train, x_val, x_test) = (
        standardiser.apply(&x_train),
        standardiser.apply(&x_val),
        standardiser.apply(&x_test),
    );
    let draws = bootstrap_draws(
        test_groups.len(),
        config.bootstrap,
        config.seed ^ 0xB007_5742_A9C1_0001,
    );

    let fit = fit_logistic(&x_train, &y_train, d, config.c)?;
    let test_p = fit.probabilities(&x_test);
    let val_p = fit.probabilities(&x_val);
    let test_metrics = evaluate(&test_p, &y_test, &test_groups, &draws);

    let mut permutations = Rng::new(config.seed ^ 0x5348_5546_4C45_0002);
    let mut shuffled = Vec::with_capacity(config.shuffles.max(1));
    for _ in 0..config.shuffles.max(1) {
        let mut shuffled_y = y_train.clone();
        shuffle(&mut shuffled_y, &mut permutations);
        let fit = fit_logistic(&x_train, &shuffled_y, d, config.c)?;
        shuffled.push(ShuffledControl {
            fit: (&fit).into(),
            metrics: evaluate(&fit.probabilities(&x_test), &y_test, &test_groups, &draws),
        });
    }
    let spread = |f: &dyn Fn(&Evaluation) -> f64| {
        Spread::of(&shuffled.iter().map(|s| f(&s.metrics)).collect::<Vec<_>>())
    };
    let shuffled_summary = ShuffledSummary {
        repetitions: shuffled.len(),
        balanced_accuracy: spread(&|e| e.balanced_accuracy.point),
        roc_auc: spread(&|e| e.roc_auc.point),
    };

    Ok(ProbeReport {
        hidden_dim: d,
        c: config.c,
        seed: config.seed,
        bootstrap: config.bootstrap,
        excluded_rollouts: data.rollout_success.len() - candidates.len(),
        split,
        train,
        val,
        test,
        fit: (&fit).into(),
        test_metrics,
        val_balanced_accuracy: balanced_accuracy(&val_p, &y_val, 0.5),
        val_roc_auc: roc_auc(&val_p, &y_val),
        shuffled,
        shuffled_summary,
    })
}

fn with_interval(e: &Estimate) -> String {
    match (e.lo, e.hi) {
        (Some(lo), Some(hi)) => format!("{:.3} [{lo:.3}, {hi:.3}]", e.point),
        _ => format!("{:.3} [n/a]", e.point),
    }
}

fn point(v: Option<f64>) -> String {
    v.map_or_else(|| "n/a".to_string(), |v| format!("{v:.3}"))
}

/// The report as a small text table.
pub fn format_report(r: &ProbeReport) -> String {
    let mut s = format!(
        "linear probe: feature width {}, C = {}, seed {}, {} bootstrap resamples of test rollouts ({} with both classes)\n",
        r.hidden_dim, r.c, r.seed, r.bootstrap, r.test_metrics.resamples_used
    );
    s += &format!(
        "{:<10} {:>9} {:>15} {:>15}\n",
        "split", "rollouts", "nominal chunks", "failure chunks"
    );
    for (name, c) in [("train", &r.train), ("val", &r.val), ("test", &r.test)] {
        s += &format!(
            "{name:<10} {:>9} {:>15} {:>15}\n",
            c.rollouts, c.nominal_chunks, c.failure_chunks
        );
    }
    if r.excluded_rollouts > 0 {
        s += &format!(
            "({} rollouts without a probe chunk: successes, and failures without an onset label)\n",
            r.excluded_rollouts
        );
    }
    let fit = |f: &FitSummary| {
        format!(
            "{} Newton iterations, {}, max |gradient| {:.1e}",
            f.iterations,
            if f.converged {
                "converged"
            } else {
                "NOT converged"
            },
            f.gradient_norm
        )
    };
    let unconverged = r.shuffled.iter().filter(|c| !c.fit.converged).count();
    s += &format!(
        "fit: {} | shuffled-label fits: {} of {} converged\n",
        fit(&r.fit),
        r.shuffled.len() - unconverged,
        r.shuffled.len()
    );
    s += &format!("{:<24} {:<24} {:<24}\n", "", "balanced accuracy", "ROC-AUC");
    s += &format!(
        "{:<24} {:<24} {:<24}\n",
        "test",
        with_interval(&r.test_metrics.balanced_accuracy),
        with_interval(&r.test_metrics.roc_auc)
    );
    s += &format!(
        "{:<24} {:<24} {:<24}\n",
        "val",
        point(r.val_balanced_accuracy),
        point(r.val_roc_auc)
    );
    let spread = |v: &Spread| format!("{:.3} [{:.3}, {:.3}]", v.mean, v.min, v.max);
    s += &format!(
        "{:<24} {:<24} {:<24}\n",
        format!("shuffled-label x{}", r.shuffled_summary.repetitions),
        spread(&r.shuffled_summary.balanced_accuracy),
        spread(&r.shuffled_summary.roc_auc)
    );
    s += "(shuffled-label control: mean [min, max] over the repetitions, each a new permutation of the training labels)\n";
    s
}

/// Arguments of `failpatch probe`.
#[derive(Debug, clap::Args)]
pub struct ProbeArgs {
    /// Cached rollouts (failpatch-rollouts).
    #[arg(long)]
    pub rollouts: PathBuf,
    /// labels.json (failpatch-labels).
    #[arg(long)]
    pub labels: PathBuf,
    /// Seed of the split, the label permutation and the bootstrap.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Bootstrap resamples of test rollouts.
    #[arg(long, default_value_t = DEFAULT_BOOTSTRAP)]
    pub bootstrap: usize,
    /// Inverse L2 regularisation strength (scikit-learn's C).
    #[arg(long, default_value_t = DEFAULT_C)]
    pub c: f64,
    /// Repetitions of the shuffled-label control.
    #[arg(long, default_value_t = DEFAULT_SHUFFLES)]
    pub shuffles: usize,
    /// Probe this representation instead of the pooled hidden states: a safetensors file
    /// with an F32 tensor `features` [M, ...], one entry per chunk of --rollouts in order
    /// (visual features, predicted actions, ...).
    #[arg(long)]
    pub features: Option<PathBuf>,
    /// Also write the report as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Runs `failpatch probe`.
pub fn run(args: &ProbeArgs) -> Result<(), Box<dyn std::error::Error>> {
    let rollouts = RolloutSet::load(&args.rollouts)?;
    let labels = Labels::load(&args.labels)?;
    let features = args.features.as_deref().map(load_features).transpose()?;
    let report = run_probe(
        &rollouts,
        &labels,
        features.as_ref(),
        &ProbeConfig {
            c: args.c,
            seed: args.seed,
            bootstrap: args.bootstrap,
            shuffles: args.shuffles,
        },
    )?;
    print!("{}", format_report(&report));
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(())
}
