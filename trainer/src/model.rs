//! The trainable REB in candle: router (LayerNorm + linear over K+1 routes) and K SwiGLU
//! experts, with the frozen action projection `W_v` alongside. Saved in contract 1's
//! format (`failpatch-reb` version 1), so the runtime loads it unchanged.
//!
//! Shapes (docs/method.md): `Z` `[B, H, d]`; pooled `h = mean_t Z_t` `[B, d]`;
//! `logits = LN(h) W_r^T + b_r` `[B, K+1]`; expert k: `dZ_k = s * W_down,k [SiLU(W_gate,k Z) * (W_up,k Z)]`
//! on every row; `v = Z' W_v^T + b_v`.
//!
//! The experts' weights are stacked so the dense K-expert forward is one GEMM per
//! projection: the gate and up projections of all experts are one `[K d_e, d]` matrix
//! each (rows `(k-1) d_e .. k d_e` are expert k's), applied to all `B H` rows at once, and
//! the down projections one batched `[K, d, d_e]` product.

use crate::data::{self, DataError, FrozenProjection, Tensor as OutTensor};
use candle_core::{DType, Device, Tensor, Var, D};
use failpatch::reb::Rng;
use std::collections::HashMap;
use std::path::Path;

/// Null-route bias written into the REB of a run without the Null route (its weight row is
/// written as zeros): `p_0 = exp(-1e4 - max)` is 0 in f32, so Top-1 never picks route 0.
pub const NO_NULL_BIAS: f32 = -1.0e4;

/// Standard deviation of the router projection's initial weights.
pub const ROUTER_INIT_STD: f32 = 0.02;

/// Why the model could not be built, run or saved.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A candle operation failed (a shape bug or an out-of-memory device).
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// A file could not be read or written.
    #[error(transparent)]
    Data(#[from] DataError),
    /// The REB file could not be used to start from.
    #[error("{0}")]
    Reb(String),
}

/// Sizes of a REB.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RebShape {
    /// d.
    pub hidden_dim: usize,
    /// d_e.
    pub expert_dim: usize,
    /// K (routes 1..=K; route 0 is Null).
    pub experts: usize,
    /// A.
    pub action_dim: usize,
}

/// The trainable REB plus the frozen `W_v`.
pub struct TrainableReb {
    /// Sizes.
    pub shape: RebShape,
    /// LayerNorm weight `[d]`.
    pub norm_weight: Var,
    /// LayerNorm bias `[d]`.
    pub norm_bias: Var,
    /// Router projection `[K+1, d]` (row 0: Null).
    pub router_weight: Var,
    /// Router bias `[K+1]`.
    pub router_bias: Var,
    /// `W_gate` of experts 1..=K stacked, `[K d_e, d]` (PyTorch layout per expert).
    pub gate: Var,
    /// `W_up` of experts 1..=K stacked, `[K d_e, d]`.
    pub up: Var,
    /// `W_down` of experts 1..=K, `[K, d, d_e]` (zero-initialised, so a fresh REB is the
    /// identity).
    pub down: Var,
    /// Frozen `W_v` `[A, d]` (not trained).
    pub w_v: Tensor,
    /// Frozen `b_v` `[A]`.
    pub b_v: Tensor,
    /// Frozen projection as plain values, written into the REB file.
    pub projection: FrozenProjection,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
    /// Residual scale s.
    pub residual_scale: f64,
    /// Whether the Null route is on (see [`crate::train::TrainConfig::null_route`]).
    pub null_route: bool,
    device: Device,
}

fn normals(rng: &mut Rng, n: usize, std: f32) -> Vec<f32> {
    (0..n).map(|_| std * rng.normal()).collect()
}

impl TrainableReb {
    /// A fresh REB: LayerNorm (1, 0), router weights `N(0, 0.02^2)` with zero bias,
    /// gate/up `N(0, 1/d)`, down projections zero (the identity patch), from `seed`.
    pub fn new(
        shape: RebShape,
        projection: &FrozenProjection,
        seed: u64,
        device: &Device,
    ) -> Result<Self, ModelError> {
        check_projection(shape, projection)?;
        let RebShape {
            hidden_dim: d,
            expert_dim: de,
            experts: k,
            ..
        } = shape;
        let mut rng = Rng::new(seed);
        let var = |values: Vec<f32>, dims: &[usize]| Var::from_vec(values, dims, device);
        let norm_weight = var(vec![1.0; d], &[d])?;
        let norm_bias = var(vec![0.0; d], &[d])?;
        let router_weight = var(normals(&mut rng, (k + 1) * d, ROUTER_INIT_STD), &[k + 1, d])?;
        let router_bias = var(vec![0.0; k + 1], &[k + 1])?;
        let std = 1.0 / (d as f32).sqrt();
        // Expert by expert (gate, then up), as the weights were always drawn.
        let (mut gate, mut up) = (
            Vec::with_capacity(k * de * d),
            Vec::with_capacity(k * de * d),
        );
        for _ in 0..k {
            gate.extend(normals(&mut rng, de * d, std));
            up.extend(normals(&mut rng, de * d, std));
        }
        let experts = [
            var(gate, &[k * de, d])?,
            var(up, &[k * de, d])?,
            var(vec![0.0; k * d * de], &[k, d, de])?,
        ];
        Self::assemble(
            shape,
            [norm_weight, norm_bias, router_weight, router_bias],
            experts,
            projection,
            1e-5,
            1.0,
            device,
        )
    }

    /// Continues from a contract-1 REB file (for fine-tuning or resuming from a
    /// checkpoint); `projection` is the frozen `W_v` to train against.
    pub fn from_file(
        path: &Path,
        projection: &FrozenProjection,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let bytes = data::read(path)?;
        let weights = failpatch::reb::RebWeights::from_safetensors(&bytes)
            .map_err(|e| ModelError::Reb(format!("{}: {e}", path.display())))?;
        let dims = weights.dims();
        let shape = RebShape {
            hidden_dim: dims.hidden_dim,
            expert_dim: dims.expert_dim,
            experts: dims.num_experts,
            action_dim: projection.action_dim,
        };
        check_projection(shape, projection)?;
        let (d, de) = (shape.hidden_dim, shape.expert_dim);
        let var = |values: &[f32], dims: &[usize]| Var::from_vec(values.to_vec(), dims, device);
        let (mut gate, mut up, mut down) = (Vec::new(), Vec::new(), Vec::new());
        for r in 1..=shape.experts {
            let (g, u, w) = weights.expert(r).ok_or_else(|| {
                ModelError::Reb(format!("{}: expert {r} is missing", path.display()))
            })?;
            gate.extend_from_slice(g);
            up.extend_from_slice(u);
            down.extend_from_slice(w);
        }
        let k = shape.experts;
        let experts = [
            var(&gate, &[k * de, d])?,
            var(&up, &[k * de, d])?,
            var(&down, &[k, d, de])?,
        ];
        let (norm_weight, norm_bias) = weights.router_norm();
        let (router_weight, router_bias) = weights.router_proj();
        let config = weights.config();
        Self::assemble(
            shape,
            [
                var(norm_weight, &[d])?,
                var(norm_bias, &[d])?,
                var(router_weight, &[shape.experts + 1, d])?,
                var(router_bias, &[shape.experts + 1])?,
            ],
            experts,
            projection,
            config.layer_norm_eps as f64,
            config.residual_scale as f64,
            device,
        )
    }

    fn assemble(
        shape: RebShape,
        [norm_weight, norm_bias, router_weight, router_bias]: [Var; 4],
        [gate, up, down]: [Var; 3],
        projection: &FrozenProjection,
        layer_norm_eps: f64,
        residual_scale: f64,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let (a, d) = (projection.action_dim, projection.hidden_dim);
        Ok(Self {
            shape,
            norm_weight,
            norm_bias,
            router_weight,
            router_bias,
            gate,
            up,
            down,
            w_v: Tensor::from_vec(projection.weight.clone(), (a, d), device)?,
            b_v: Tensor::from_vec(projection.bias.clone(), a, device)?,
            projection: projection.clone(),
            layer_norm_eps,
            residual_scale,
            null_route: true,
            device: device.clone(),
        })
    }

    /// The device the tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Every trainable variable (router, then experts), for the optimiser.
    pub fn vars(&self) -> Vec<Var> {
        let mut vars = vec![
            self.norm_weight.clone(),
            self.norm_bias.clone(),
            self.router_weight.clone(),
            self.router_bias.clone(),
        ];
        vars.extend([self.gate.clone(), self.up.clone(), self.down.clone()]);
        vars
    }

    /// Router logits `[B, K+1]` for pooled representations `h` `[B, d]`.
    pub fn router_logits(&self, pooled: &Tensor) -> Result<Tensor, ModelError> {
        let mean = pooled.mean_keepdim(D::Minus1)?;
        let centred = pooled.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + self.layer_norm_eps)?.sqrt()?)?;
        let normed = normed
            .broadcast_mul(self.norm_weight.as_tensor())?
            .broadcast_add(self.norm_bias.as_tensor())?;
        let logits = normed
            .matmul(&self.router_weight.as_tensor().t()?)?
            .broadcast_add(self.router_bias.as_tensor())?;
        if self.null_route {
            return Ok(logits);
        }
        // No Null route: its logit is a constant NO_NULL_BIAS (no gradient reaches row 0).
        let b = logits.dim(0)?;
        let null = Tensor::full(NO_NULL_BIAS, (b, 1), &self.device)?;
        Ok(Tensor::cat(
            &[null, logits.narrow(1, 1, self.shape.experts)?],
            1,
        )?)
    }

    /// The scaled residuals `s * dZ_k` of every expert k = 1..=K applied to every row of
    /// `z` `[B, H, d]`, stacked: `[K, B, H, d]`. One GEMM for the gate projections of all
    /// experts, one for the up projections, one batched GEMM for the down projections.
    pub fn residuals_stacked(&self, z: &Tensor) -> Result<Tensor, ModelError> {
        let (b, h, d) = z.dims3()?;
        let (k, de) = (self.shape.experts, self.shape.expert_dim);
        let rows = z.reshape((b * h, d))?;
        let gate = rows.matmul(&self.gate.as_tensor().t()?)?; // [B H, K d_e]
        let up = rows.matmul(&self.up.as_tensor().t()?)?;
        let hidden = (candle_nn::ops::silu(&gate)? * up)?
            .reshape((b * h, k, de))?
            .transpose(0, 1)?
            .contiguous()?; // [K, B H, d_e]
        let delta = hidden.matmul(&self.down.as_tensor().transpose(1, 2)?)?; // [K, B H, d]
        Ok((delta * self.residual_scale)?.reshape((k, b, h, d))?)
    }

    /// The residuals of [`TrainableReb::residuals_stacked`], one `[B, H, d]` per expert.
    pub fn residuals(&self, z: &Tensor) -> Result<Vec<Tensor>, ModelError> {
        let stacked = self.residuals_stacked(z)?;
        (0..self.shape.experts)
            .map(|k| Ok(stacked.get(k)?))
            .collect()
    }

    /// `x W_v^T + b_v` `[B, H, A]` for `x` `[B, H, d]`.
    pub fn project(&self, x: &Tensor) -> Result<Tensor, ModelError> {
        let (b, h, d) = x.dims3()?;
        let v = x
            .reshape((b * h, d))?
            .matmul(&self.w_v.t()?)?
            .broadcast_add(&self.b_v)?;
        Ok(v.reshape((b, h, self.shape.action_dim))?)
    }

    /// Writes the REB in contract 1's format, with `W_v` as `action_proj`.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let values = |v: &Var| -> Result<Vec<f32>, ModelError> {
            Ok(v.as_tensor()
                .flatten_all()?
                .to_dtype(DType::F32)?
                .to_vec1::<f32>()?)
        };
        let RebShape {
            hidden_dim: d,
            expert_dim: de,
            experts: k,
            action_dim: a,
        } = self.shape;
        let (mut router_weight, mut router_bias) =
            (values(&self.router_weight)?, values(&self.router_bias)?);
        if !self.null_route {
            router_weight[..d].iter_mut().for_each(|w| *w = 0.0);
            router_bias[0] = NO_NULL_BIAS;
        }
        let mut owned: Vec<(String, Vec<usize>, Vec<f32>)> = vec![
            (
                "router.norm.weight".into(),
                vec![d],
                values(&self.norm_weight)?,
            ),
            ("router.norm.bias".into(), vec![d], values(&self.norm_bias)?),
            ("router.proj.weight".into(), vec![k + 1, d], router_weight),
            ("router.proj.bias".into(), vec![k + 1], router_bias),
        ];
        let (gate, up, down) = (values(&self.gate)?, values(&self.up)?, values(&self.down)?);
        let n = de * d;
        for i in 0..k {
            let r = i + 1;
            owned.push((
                format!("experts.{r}.gate.weight"),
                vec![de, d],
                gate[i * n..(i + 1) * n].to_vec(),
            ));
            owned.push((
                format!("experts.{r}.up.weight"),
                vec![de, d],
                up[i * n..(i + 1) * n].to_vec(),
            ));
            owned.push((
                format!("experts.{r}.down.weight"),
                vec![d, de],
                down[i * n..(i + 1) * n].to_vec(),
            ));
        }
        owned.push((
            "action_proj.weight".into(),
            vec![a, d],
            self.projection.weight.clone(),
        ));
        owned.push((
            "action_proj.bias".into(),
            vec![a],
            self.projection.bias.clone(),
        ));
        if let Some((name, _, _)) = owned
            .iter()
            .find(|(_, _, v)| v.iter().any(|x| !x.is_finite()))
        {
            return Err(ModelError::Reb(format!(
                "{}: refusing to save: `{name}` holds a non-finite value (the training diverged)",
                path.display()
            )));
        }
        let tensors: Vec<(&str, OutTensor<'_>)> = owned
            .iter()
            .map(|(n, s, v)| (n.as_str(), OutTensor::F32(s.clone(), v)))
            .collect();
        let metadata = HashMap::from([
            ("format".to_string(), "failpatch-reb".to_string()),
            ("version".to_string(), "1".to_string()),
            (
                "layer_norm_eps".to_string(),
                format!("{:e}", self.layer_norm_eps),
            ),
            (
                "residual_scale".to_string(),
                format!("{}", self.residual_scale),
            ),
        ]);
        Ok(data::write_with_metadata(path, metadata, &tensors)?)
    }
}

fn check_projection(shape: RebShape, projection: &FrozenProjection) -> Result<(), ModelError> {
    if projection.hidden_dim != shape.hidden_dim || projection.action_dim != shape.action_dim {
        return Err(ModelError::Reb(format!(
            "the frozen projection is [{}, {}], the REB needs [{}, {}] (A, d)",
            projection.action_dim, projection.hidden_dim, shape.action_dim, shape.hidden_dim
        )));
    }
    if shape.experts == 0 || shape.experts > failpatch::reb::MAX_ROUTES - 1 {
        return Err(ModelError::Reb(format!(
            "{} experts; contract 1 allows 1..={}",
            shape.experts,
            failpatch::reb::MAX_ROUTES - 1
        )));
    }
    Ok(())
}
