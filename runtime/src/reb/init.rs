//! Writing a valid random REB (`failpatch init-reb`), e.g. as the starting point of
//! training (`zero_down`: the untrained identity) or as test and demo weights.

use super::load::{REB_FORMAT, REB_VERSION};
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use std::collections::HashMap;
use std::path::Path;

/// Dtype the weights are stored in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightDtype {
    /// IEEE f32.
    F32,
    /// bfloat16 (round to nearest even).
    BF16,
    /// IEEE f16 (round to nearest even).
    F16,
}

/// Shapes and seed of a random REB.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InitOptions {
    /// `d`.
    pub hidden_dim: usize,
    /// `d_e`.
    pub expert_dim: usize,
    /// `K` (1..=15).
    pub num_experts: usize,
    /// `A`; 0 writes no `action_proj`.
    pub action_dim: usize,
    /// Seed of the deterministic generator.
    pub seed: u64,
    /// Zero the down projections (the untrained REB is the identity).
    pub zero_down: bool,
    /// Stored dtype.
    pub dtype: WeightDtype,
    /// Added to the Null route's router bias (how strongly the REB prefers Null).
    pub null_bias: f32,
}

impl Default for InitOptions {
    /// The paper's default shapes: d = 1024, d_e = 704, K = 8, A = 32.
    fn default() -> Self {
        Self {
            hidden_dim: 1024,
            expert_dim: 704,
            num_experts: 8,
            action_dim: 32,
            seed: 0,
            zero_down: false,
            dtype: WeightDtype::F32,
            null_bias: 2.0,
        }
    }
}

/// Why a random REB could not be written.
#[derive(Debug, thiserror::Error)]
pub enum InitError {
    /// The options describe no valid REB.
    #[error("invalid REB shape: {0}")]
    InvalidShape(&'static str),
    /// Serialising or writing failed.
    #[error("cannot write REB: {0}")]
    Write(String),
}

/// One tensor of a random REB: name, shape and row-major f32 values.
pub struct NamedTensor {
    /// Tensor name (contract 1).
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub values: Vec<f32>,
}

/// A tensor encoded in its stored dtype.
struct EncodedTensor {
    name: String,
    shape: Vec<usize>,
    dtype: Dtype,
    bytes: Vec<u8>,
}

/// SplitMix64 with Box-Muller normals: small, seeded and identical everywhere.
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// The next 64 random bits (SplitMix64).
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1).
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// A standard normal sample.
    pub fn normal(&mut self) -> f32 {
        let (u, v) = (self.uniform(), self.uniform());
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    }

    /// `n` samples of `N(mean, std^2)`.
    pub(crate) fn normals(&mut self, n: usize, mean: f32, std: f32) -> Vec<f32> {
        (0..n).map(|_| mean + std * self.normal()).collect()
    }
}

impl NamedTensor {
    /// A tensor `name` of `shape` holding the row-major `values`.
    pub fn new(name: impl Into<String>, shape: Vec<usize>, values: Vec<f32>) -> Self {
        Self {
            name: name.into(),
            shape,
            values,
        }
    }
}

impl InitOptions {
    /// The tensors (name, shape, f32 values) of a random REB in contract 1 layout.
    ///
    /// Scales keep the patch a small residual, as after training from the zero-initialised
    /// down projections: gate/up `N(0, 1/d)`, down `N(0, 0.01/d_e)`; the router is
    /// `N(0, 4/d)` with `null_bias` (default +2) on the Null route, so Null is the most common route
    /// while different chunks still pick different experts.
    pub fn tensors(&self) -> Result<Vec<NamedTensor>, InitError> {
        let (d, d_e, k, a) = (
            self.hidden_dim,
            self.expert_dim,
            self.num_experts,
            self.action_dim,
        );
        if d == 0 || d_e == 0 {
            return Err(InitError::InvalidShape(
                "hidden_dim and expert_dim must be > 0",
            ));
        }
        if !(1..=super::MAX_EXPERTS).contains(&k) {
            return Err(InitError::InvalidShape("experts must be in 1..=15"));
        }
        let mut rng = Rng::new(self.seed);
        let (sd, sde) = (1.0 / (d as f32).sqrt(), 1.0 / (d_e as f32).sqrt());
        let mut out = vec![
            NamedTensor::new("router.norm.weight", vec![d], rng.normals(d, 1.0, 0.1)),
            NamedTensor::new("router.norm.bias", vec![d], rng.normals(d, 0.0, 0.1)),
            NamedTensor::new(
                "router.proj.weight",
                vec![k + 1, d],
                rng.normals((k + 1) * d, 0.0, 2.0 * sd),
            ),
            NamedTensor::new("router.proj.bias", vec![k + 1], {
                let mut b = rng.normals(k + 1, 0.0, 0.1);
                b[0] += self.null_bias;
                b
            }),
        ];
        for e in 1..=k {
            out.push(NamedTensor::new(
                format!("experts.{e}.gate.weight"),
                vec![d_e, d],
                rng.normals(d_e * d, 0.0, sd),
            ));
            out.push(NamedTensor::new(
                format!("experts.{e}.up.weight"),
                vec![d_e, d],
                rng.normals(d_e * d, 0.0, sd),
            ));
            let down = if self.zero_down {
                vec![0.0; d * d_e]
            } else {
                rng.normals(d * d_e, 0.0, 0.1 * sde)
            };
            out.push(NamedTensor::new(
                format!("experts.{e}.down.weight"),
                vec![d, d_e],
                down,
            ));
        }
        if a > 0 {
            out.push(NamedTensor::new(
                "action_proj.weight",
                vec![a, d],
                rng.normals(a * d, 0.0, sd),
            ));
            out.push(NamedTensor::new(
                "action_proj.bias",
                vec![a],
                rng.normals(a, 0.0, 0.1),
            ));
        }
        Ok(out)
    }

    /// The bytes of a random REB file.
    pub fn to_bytes(&self) -> Result<Vec<u8>, InitError> {
        reb_bytes(&self.tensors()?, self.dtype)
    }

    /// Writes a random REB file.
    pub fn write(&self, path: &Path) -> Result<(), InitError> {
        let encoded = self.encoded()?;
        let views = views(&encoded)?;
        safetensors::serialize_to_file(views, Some(reb_metadata()), path)
            .map_err(|e| InitError::Write(format!("{}: {e}", path.display())))
    }

    fn encoded(&self) -> Result<Vec<EncodedTensor>, InitError> {
        Ok(encoded(&self.tensors()?, self.dtype))
    }
}

fn encoded(tensors: &[NamedTensor], dtype: WeightDtype) -> Vec<EncodedTensor> {
    tensors
        .iter()
        .map(|t| {
            let (stored, bytes) = encode(&t.values, dtype);
            EncodedTensor {
                name: t.name.clone(),
                shape: t.shape.clone(),
                dtype: stored,
                bytes,
            }
        })
        .collect()
}

/// The bytes of a REB file (contract 1) holding `tensors`, stored as `dtype`: for
/// weights made elsewhere, e.g. fitted by `failpatch demo`. Shapes are not checked here;
/// [`crate::Reb::from_bytes`] checks them when the bytes are loaded.
pub fn reb_bytes(tensors: &[NamedTensor], dtype: WeightDtype) -> Result<Vec<u8>, InitError> {
    let encoded = encoded(tensors, dtype);
    let views = views(&encoded)?;
    safetensors::serialize(views, Some(reb_metadata())).map_err(|e| InitError::Write(e.to_string()))
}

/// The metadata every REB file carries.
pub(crate) fn reb_metadata() -> HashMap<String, String> {
    HashMap::from([
        ("format".to_string(), REB_FORMAT.to_string()),
        ("version".to_string(), REB_VERSION.to_string()),
        ("layer_norm_eps".to_string(), "1e-5".to_string()),
        ("residual_scale".to_string(), "1.0".to_string()),
    ])
}

fn views(encoded: &[EncodedTensor]) -> Result<Vec<(&str, TensorView<'_>)>, InitError> {
    encoded
        .iter()
        .map(|t| {
            TensorView::new(t.dtype, t.shape.clone(), &t.bytes)
                .map(|v| (t.name.as_str(), v))
                .map_err(|e| InitError::Write(e.to_string()))
        })
        .collect()
}

/// Encodes f32 values little-endian in the stored dtype.
pub fn encode(values: &[f32], dtype: WeightDtype) -> (Dtype, Vec<u8>) {
    match dtype {
        WeightDtype::F32 => (
            Dtype::F32,
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ),
        WeightDtype::BF16 => (
            Dtype::BF16,
            values
                .iter()
                .flat_map(|&v| half::bf16::from_f32(v).to_le_bytes())
                .collect(),
        ),
        WeightDtype::F16 => (
            Dtype::F16,
            values
                .iter()
                .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
                .collect(),
        ),
    }
}
