//! The Preserve-Redirect-Trust objective (docs/method.md, "Training"), term by term.
//!
//! Conventions, for one chunk with rows `Z_t` (t = 1..H) and expert residuals
//! `dh_k = s * dZ_k` (k = 1..K; the Null route k = 0 has `dh_0 = 0`):
//! - `||dh_k||^2` is the per-row squared l2 norm averaged over the H rows;
//! - candidate action loss `l_k = mean_t ||W_v (Z_t + dh_k,t) + b_v - u_t||^2`, so `l_0` is
//!   the frozen policy's own loss;
//! - the chunk representation is the row mean, and `d(x, s) = || x / ||x|| - s ||` is the
//!   Euclidean distance of the l2-normalised representation to the local success
//!   prototype s (a median of normalised chunks); `c_k` is the patched chunk;
//! - `p = softmax(logits)` over all K+1 routes (the Null route is never masked);
//! - `log p` is `ln(max(p, 1e-6))` (the clamp of the defaults table; `prob_floor`).
//!
//! Terms (batch means over the chunks of each branch):
//! - demo weights over the experts only (Null never enters them), detached:
//!   `w_k = exp(-l_k/T_d) / sum_{j=1..K} exp(-l_j/T_d)`, k = 1..K;
//! - `L_expert = sum_{k=1..K} w_k l_k`;
//! - `L_router_demo`: cross-entropy of `p` against the target `q_0 = 1[min_{k>=1} l_k >= l_0]`,
//!   `q_k = (1 - q_0) w_k` (k >= 1), so the target is one-hot Null when no expert beats the
//!   frozen output and `w` (no Null mass) otherwise; class-balanced: each chunk is weighted
//!   by `B / (C * n_c)` where c is its target class (argmax, ties to the lowest index),
//!   n_c the chunks of that class in the batch and C the number of classes present;
//! - `L_P = -log p_0 + sum_{k>=1} p_k ||dh_k||^2` on H+;
//! - utility `a_k = d(h,s) - d(c_k,s) - lambda_u ||dh_k||^2` (k >= 1); target `q` = Null
//!   when `max_k a_k <= m`, else `softmax(a / T)` over the experts (detached);
//!   `L_R = -sum_k q_k log p_k + lambda_r sum_{k>=1} q_k [m_r - (d(h,s) - d(c_k,s))]_+` on H-;
//! - `L_T = sum_{k>=1} q_k ||dh_k||^2` on H-;
//! - total `L_expert + lambda_rd L_router_demo + lambda_P L_P + lambda_R L_R + lambda_T L_T`.
//!
//! No-Null ablation ([`TrainableReb::null_route`] false): the Null logit is a masked
//! constant, `q_0 = 0` in both router targets and Preserve is `sum_k p_k ||dh_k||^2` alone.
//!
//! Warm-up (the first 5k of 30k steps, [`StepSchedule::demo_null_target`] false): only the
//! demo router target leaves Null out (`q_0 = 0`, the target is `w` over the experts).
//! Preserve (with `-log p_0`), Redirect (with its Null target) and Trust are unchanged from
//! step 0, and the router's Null logit is never masked.

use crate::model::{ModelError, TrainableReb};
use candle_core::{Device, Tensor, D};

/// Default floor of the probabilities whose logs are taken (`ln max(p, floor)`).
pub const PROB_FLOOR: f64 = 1e-6;
/// Added under square roots of norms so that a zero vector has a gradient.
const NORM_EPS: f64 = 1e-12;

/// The weights and constants of the objective (the defaults table of docs/method.md).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossWeights {
    /// lambda_rd: demo router cross-entropy.
    pub lambda_rd: f64,
    /// lambda_P: Preserve.
    pub lambda_p: f64,
    /// lambda_R: Redirect.
    pub lambda_r: f64,
    /// lambda_T: Trust.
    pub lambda_t: f64,
    /// lambda_u: residual-size penalty inside the Redirect utility.
    pub lambda_u: f64,
    /// T: temperature of the Redirect target.
    pub temperature: f64,
    /// m: Null threshold of the Redirect utility.
    pub null_margin: f64,
    /// lambda_r: weight of the Redirect margin term.
    pub lambda_margin: f64,
    /// m_r: margin of the Redirect distance gain.
    pub gain_margin: f64,
    /// Probabilities are clamped to at least this before their log is taken.
    pub prob_floor: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            lambda_rd: 1.0,
            lambda_p: 0.2,
            lambda_r: 0.2,
            lambda_t: 0.05,
            lambda_u: 0.01,
            temperature: 0.2,
            null_margin: 0.1,
            lambda_margin: 0.01,
            gain_margin: 0.1,
            prob_floor: PROB_FLOOR,
        }
    }
}

/// Per-step settings that change during training.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepSchedule {
    /// T_d, the temperature of the demo weights.
    pub demo_temperature: f64,
    /// Whether the demo router target may be Null (`q_0 = 1[min_{k>=1} l_k >= l_0]`); false
    /// during warm-up, when `q_0 = 0` and the target is `w` over the experts. No other term
    /// depends on it.
    pub demo_null_target: bool,
}

/// A batch of demonstration chunks.
pub struct DemoBatch {
    /// `Z` `[B, H, d]`.
    pub hidden: Tensor,
    /// `u` `[B, H, A]`.
    pub target: Tensor,
}

/// A batch of failure-associated chunks with their prototypes.
pub struct MinusBatch {
    /// `Z` `[B, H, d]`.
    pub hidden: Tensor,
    /// Local success prototypes `[B, d]` (normalised space).
    pub prototypes: Tensor,
}

/// The value of every term (0 for a term that was not computed: its batch was not given
/// or its weight is 0).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct LossValues {
    /// L_expert.
    pub expert: f64,
    /// L_router_demo.
    pub router_demo: f64,
    /// L_P.
    pub preserve: f64,
    /// L_R.
    pub redirect: f64,
    /// L_T.
    pub trust: f64,
    /// The weighted total.
    pub total: f64,
}

/// The terms as tensors (for backward) and as values.
pub struct Loss {
    /// The weighted total, a scalar tensor.
    pub total: Tensor,
    /// Every term's value.
    pub values: LossValues,
}

/// What the model computes for one batch: probabilities and residuals.
#[derive(Clone)]
struct Routed {
    /// `p` `[B, K+1]`.
    probs: Tensor,
    /// `log max(p, floor)` `[B, K+1]`.
    log_probs: Tensor,
    /// `dh_k` for k = 1..=K, stacked `[K, B, H, d]`.
    residuals: Tensor,
    /// `||dh_k||^2` `[B, K]`.
    residual_sq: Tensor,
}

fn route(model: &TrainableReb, z: &Tensor, prob_floor: f64) -> Result<Routed, ModelError> {
    let pooled = z.mean(1)?;
    let logits = model.router_logits(&pooled)?;
    // (`softmax_last_dim` has no backward pass; this one is made of differentiable ops.)
    let probs = candle_nn::ops::softmax(&logits, D::Minus1)?;
    let log_probs = probs.clamp(prob_floor, 1.0)?.log()?;
    let residuals = model.residuals_stacked(z)?;
    // [K, B] -> [B, K]
    let residual_sq = residuals
        .sqr()?
        .sum(D::Minus1)?
        .mean(D::Minus1)?
        .t()?
        .contiguous()?;
    Ok(Routed {
        probs,
        log_probs,
        residuals,
        residual_sq,
    })
}

impl Routed {
    /// The chunks `start..start + len` of the batch.
    fn narrow(&self, start: usize, len: usize) -> Result<Self, ModelError> {
        Ok(Self {
            probs: self.probs.narrow(0, start, len)?,
            log_probs: self.log_probs.narrow(0, start, len)?,
            residuals: self.residuals.narrow(1, start, len)?,
            residual_sq: self.residual_sq.narrow(0, start, len)?,
        })
    }
}

/// Softmax of plain values.
fn softmax(values: &[f64]) -> Vec<f64> {
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = values.iter().map(|v| (v - max).exp()).collect();
    let sum: f64 = e.iter().sum();
    e.into_iter().map(|x| x / sum).collect()
}

fn rows(t: &Tensor) -> Result<Vec<Vec<f64>>, ModelError> {
    Ok(t.to_dtype(candle_core::DType::F64)?.to_vec2::<f64>()?)
}

fn constant(rows: &[Vec<f64>], device: &Device) -> Result<Tensor, ModelError> {
    let (b, k) = (rows.len(), rows.first().map_or(0, Vec::len));
    let flat: Vec<f32> = rows.iter().flatten().map(|&v| v as f32).collect();
    Ok(Tensor::from_vec(flat, (b, k), device)?)
}

fn scalar(t: &Tensor) -> Result<f64, ModelError> {
    Ok(t.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?)
}

/// The demo branch: `(L_expert, L_router_demo)` for a batch of demonstrations.
pub fn demo_terms(
    model: &TrainableReb,
    batch: &DemoBatch,
    weights: &LossWeights,
    schedule: StepSchedule,
) -> Result<(Tensor, Tensor), ModelError> {
    let routed = route(model, &batch.hidden, weights.prob_floor)?;
    demo_terms_routed(model, batch, &routed, schedule)
}

fn demo_terms_routed(
    model: &TrainableReb,
    batch: &DemoBatch,
    routed: &Routed,
    schedule: StepSchedule,
) -> Result<(Tensor, Tensor), ModelError> {
    let device = model.device();
    let k = model.shape.experts;
    let (b, h, _) = batch.hidden.dims3()?;
    let a = model.shape.action_dim;
    let row_loss = |v: &Tensor| -> Result<Tensor, ModelError> {
        // mean_t ||v_t - u_t||^2 over the last two dims.
        Ok(v.broadcast_sub(&batch.target)?
            .sqr()?
            .sum(D::Minus1)?
            .mean(D::Minus1)?)
    };
    let base_v = model.project(&batch.hidden)?; // [B, H, A]
                                                // The frozen output's loss l_0 only decides the router target; it is a constant.
    let base = rows(&row_loss(&base_v)?.unsqueeze(1)?)?;
    // W_v (Z + dZ_k) + b_v = (W_v Z + b_v) + W_v dZ_k: one GEMM for all K experts.
    let delta_v = routed
        .residuals
        .reshape((k * b * h, model.shape.hidden_dim))?
        .matmul(&model.w_v.t()?)?
        .reshape((k, b, h, a))?;
    let expert_losses = row_loss(&delta_v.broadcast_add(&base_v)?)?
        .t()?
        .contiguous()?; // [B, K], l_1..l_K
    let values = rows(&expert_losses)?;
    // w over the experts only.
    let w: Vec<Vec<f64>> = values
        .iter()
        .map(|l| {
            softmax(
                &l.iter()
                    .map(|v| -v / schedule.demo_temperature)
                    .collect::<Vec<_>>(),
            )
        })
        .collect();
    let targets: Vec<Vec<f64>> = values
        .iter()
        .zip(&base)
        .zip(&w)
        .map(|((l, l0), w)| {
            let best_expert = l.iter().copied().fold(f64::INFINITY, f64::min);
            let q0 = if schedule.demo_null_target && model.null_route && best_expert >= l0[0] {
                1.0
            } else {
                0.0
            };
            std::iter::once(q0)
                .chain(w.iter().map(|wk| (1.0 - q0) * wk))
                .collect()
        })
        .collect();
    let expert = (expert_losses * constant(&w, device)?)?.sum(1)?.mean(0)?;
    let class_weights = balanced_weights(&targets);
    let ce = (constant(&targets, device)? * &routed.log_probs)?
        .sum(1)?
        .neg()?;
    let cw = Tensor::from_vec(
        class_weights.iter().map(|&v| v as f32).collect::<Vec<_>>(),
        b,
        device,
    )?;
    let router = ((ce * cw)?.sum(0)? / b as f64)?;
    Ok((expert, router))
}

/// Per-chunk weights `B / (C * n_c)` of class-balanced cross-entropy, the class being the
/// argmax of the target (ties to the lowest index).
pub fn balanced_weights(targets: &[Vec<f64>]) -> Vec<f64> {
    let class = |t: &Vec<f64>| {
        t.iter()
            .enumerate()
            .fold((0, f64::NEG_INFINITY), |best, (k, &v)| {
                if v > best.1 {
                    (k, v)
                } else {
                    best
                }
            })
            .0
    };
    let classes: Vec<usize> = targets.iter().map(class).collect();
    let mut counts = std::collections::BTreeMap::new();
    for &c in &classes {
        *counts.entry(c).or_insert(0usize) += 1;
    }
    let (b, present) = (targets.len() as f64, counts.len() as f64);
    classes
        .iter()
        .map(|c| b / (present * counts[c] as f64))
        .collect()
}

/// Preserve on H+ chunks `[B, H, d]` (the same at every step).
pub fn preserve_term(
    model: &TrainableReb,
    hidden: &Tensor,
    weights: &LossWeights,
) -> Result<Tensor, ModelError> {
    preserve_term_routed(model, &route(model, hidden, weights.prob_floor)?)
}

fn preserve_term_routed(model: &TrainableReb, routed: &Routed) -> Result<Tensor, ModelError> {
    let k = model.shape.experts;
    let p_experts = routed.probs.narrow(1, 1, k)?;
    let size = (p_experts * &routed.residual_sq)?.sum(1)?;
    if !model.null_route {
        // No Null route: only the residual-size part is left.
        return Ok(size.mean(0)?);
    }
    let per_chunk = (size - routed.log_probs.narrow(1, 0, 1)?.squeeze(1)?)?;
    Ok(per_chunk.mean(0)?)
}

/// Distance `|| x / ||x|| - s ||` per chunk for pooled `x` `[..., B, d]` and prototypes
/// `[B, d]`: `[..., B]`.
fn prototype_distance(pooled: &Tensor, prototypes: &Tensor) -> Result<Tensor, ModelError> {
    let norm = (pooled.sqr()?.sum_keepdim(D::Minus1)? + NORM_EPS)?.sqrt()?;
    let unit = pooled.broadcast_div(&norm)?;
    Ok((unit.broadcast_sub(prototypes)?.sqr()?.sum(D::Minus1)? + NORM_EPS)?.sqrt()?)
}

/// Redirect and Trust on H- chunks: `(L_R, L_T)` (the same at every step).
pub fn redirect_trust_terms(
    model: &TrainableReb,
    batch: &MinusBatch,
    weights: &LossWeights,
) -> Result<(Tensor, Tensor), ModelError> {
    let routed = route(model, &batch.hidden, weights.prob_floor)?;
    redirect_trust_terms_routed(model, batch, &routed, weights)
}

fn redirect_trust_terms_routed(
    model: &TrainableReb,
    batch: &MinusBatch,
    routed: &Routed,
    weights: &LossWeights,
) -> Result<(Tensor, Tensor), ModelError> {
    let device = model.device();
    let k = model.shape.experts;
    let pooled = batch.hidden.mean(1)?;
    let base = prototype_distance(&pooled, &batch.prototypes)?; // [B]
                                                                // Patched pooled representations of every expert, [K, B, d].
    let patched = routed.residuals.mean(2)?.broadcast_add(&pooled)?;
    let gains = prototype_distance(&patched, &batch.prototypes)?
        .broadcast_sub(&base)?
        .neg()?
        .t()?
        .contiguous()?; // [B, K]
    let utility = (&gains - (&routed.residual_sq * weights.lambda_u)?)?;
    let targets: Vec<Vec<f64>> = rows(&utility)?
        .iter()
        .map(|a| {
            let best = a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let mut q = vec![0.0; k + 1];
            if model.null_route && best <= weights.null_margin {
                q[0] = 1.0;
            } else {
                let scaled: Vec<f64> = a.iter().map(|v| v / weights.temperature).collect();
                q[1..].copy_from_slice(&softmax(&scaled));
            }
            q
        })
        .collect();
    let q = constant(&targets, device)?;
    let q_experts = q.narrow(1, 1, k)?;
    let ce = (&q * &routed.log_probs)?.sum(1)?.neg()?;
    let hinge = (gains.neg()? + weights.gain_margin)?.relu()?;
    let margin = (&q_experts * hinge)?.sum(1)?;
    let redirect = (ce + (margin * weights.lambda_margin)?)?.mean(0)?;
    let trust = (q_experts * &routed.residual_sq)?.sum(1)?.mean(0)?;
    Ok((redirect, trust))
}

/// Every term of the objective for one step; a branch given as `None` contributes 0.
pub fn objective(
    model: &TrainableReb,
    demos: Option<&DemoBatch>,
    plus: Option<&Tensor>,
    minus: Option<&MinusBatch>,
    weights: &LossWeights,
    schedule: StepSchedule,
) -> Result<Loss, ModelError> {
    let zero = Tensor::zeros((), candle_core::DType::F32, model.device())?;
    let plus = plus.filter(|_| weights.lambda_p != 0.0);
    let minus = minus.filter(|_| weights.lambda_r != 0.0 || weights.lambda_t != 0.0);
    // One forward over the chunks of every branch (one GEMM per projection for the whole
    // global batch), then each term on its branch's rows.
    let parts: Vec<&Tensor> = [demos.map(|b| &b.hidden), plus, minus.map(|b| &b.hidden)]
        .into_iter()
        .flatten()
        .collect();
    let all = match parts.as_slice() {
        [] => None,
        [one] => Some(route(model, one, weights.prob_floor)?),
        many => Some(route(model, &Tensor::cat(many, 0)?, weights.prob_floor)?),
    };
    let mut start = 0;
    let mut take = |hidden: &Tensor| -> Result<Routed, ModelError> {
        let n = hidden.dim(0)?;
        let routed = all
            .as_ref()
            .expect("a branch is present, so the forward ran")
            .narrow(start, n)?;
        start += n;
        Ok(routed)
    };
    let (expert, router) = match demos {
        Some(batch) => {
            let routed = take(&batch.hidden)?;
            demo_terms_routed(model, batch, &routed, schedule)?
        }
        None => (zero.clone(), zero.clone()),
    };
    let preserve = match plus {
        Some(hidden) => preserve_term_routed(model, &take(hidden)?)?,
        None => zero.clone(),
    };
    let (redirect, trust) = match minus {
        Some(batch) => {
            let routed = take(&batch.hidden)?;
            redirect_trust_terms_routed(model, batch, &routed, weights)?
        }
        None => (zero.clone(), zero),
    };
    let total = (&expert
        + (&router * weights.lambda_rd)?
        + (&preserve * weights.lambda_p)?
        + (&redirect * weights.lambda_r)?
        + (&trust * weights.lambda_t)?)?;
    let values = LossValues {
        expert: scalar(&expert)?,
        router_demo: scalar(&router)?,
        preserve: scalar(&preserve)?,
        redirect: scalar(&redirect)?,
        trust: scalar(&trust)?,
        total: scalar(&total)?,
    };
    Ok(Loss { total, values })
}
