//! The experts cut into column shards for a multi-thread patcher.
//!
//! Shard `i` of an expert holds hidden columns `c0..c1` of its SwiGLU layer: those rows of
//! `gate` and `up` (`[c1 - c0, d]`) and those columns of `down` (`[d, c1 - c0]`). Thread
//! `i` computes `dZ_i = SwiGLU_i(Z) W_down[:, c0..c1]^T`, a partial `dZ` over its columns,
//! with no exchange between the threads until the partials are summed: each thread
//! streams `1/N` of the expert's weights, and the layer between the GEMMs never leaves
//! its thread. Shards are whole multiples of [`SHARD_COLUMNS`] so every shard's `down`
//! still takes the AMX kernels (whole tile steps of input columns).

use super::{Bf16Expert, Expert};
use crate::kernels::{PackedBf16GateUp, PackedBf16Matrix, PackedGateUp, PackedMatrix};
use std::ops::Range;
use std::sync::OnceLock;

/// Hidden columns per unit of a shard (one AMX-BF16 tile step of `down`'s input).
pub(crate) const SHARD_COLUMNS: usize = 32;

/// Most shards an expert with `expert_dim` hidden columns can be cut into.
pub(crate) fn max_parts(expert_dim: usize) -> usize {
    expert_dim.div_ceil(SHARD_COLUMNS)
}

/// The experts of one REB cut into `parts` shards each, in f32 and (on first use) bf16.
pub(crate) struct SplitExperts {
    parts: usize,
    ranges: Vec<Range<usize>>,
    f32: OnceLock<Vec<Vec<Expert>>>,
    bf16: OnceLock<Vec<Vec<Bf16Expert>>>,
}

impl SplitExperts {
    /// Shards of `expert_dim` columns over `parts` (1..=[`max_parts`]); weights are cut on
    /// first use.
    pub(crate) fn new(parts: usize, expert_dim: usize) -> Self {
        assert!(
            (1..=max_parts(expert_dim)).contains(&parts),
            "caller checks"
        );
        let units = max_parts(expert_dim);
        let mut start = 0;
        let ranges = (0..parts)
            .map(|i| {
                let n = units / parts + usize::from(i < units % parts);
                let end = (start + n * SHARD_COLUMNS).min(expert_dim);
                let range = start..end;
                start = end;
                range
            })
            .collect();
        Self {
            parts,
            ranges,
            f32: OnceLock::new(),
            bf16: OnceLock::new(),
        }
    }

    /// Number of shards per expert.
    pub(crate) fn parts(&self) -> usize {
        self.parts
    }

    /// The hidden columns of each shard.
    pub(crate) fn ranges(&self) -> &[Range<usize>] {
        &self.ranges
    }

    /// `[expert][shard]` in f32, cut from `whole` on the first call.
    pub(crate) fn f32(&self, whole: &[Expert]) -> &[Vec<Expert>] {
        self.f32.get_or_init(|| {
            whole
                .iter()
                .map(|e| self.ranges.iter().map(|r| cut(e, r.clone())).collect())
                .collect()
        })
    }

    /// `[expert][shard]` in bf16 (the f32 shards rounded), cut from `whole` on the first
    /// call.
    pub(crate) fn bf16(&self, whole: &[Expert]) -> &[Vec<Bf16Expert>] {
        self.bf16.get_or_init(|| {
            whole
                .iter()
                .map(|e| {
                    let shards = self.ranges.iter().map(|r| cut(e, r.clone()));
                    shards
                        .map(|s| Bf16Expert {
                            gate_up: PackedBf16GateUp::from_packed(&s.gate_up),
                            down: PackedBf16Matrix::from_packed(&s.down),
                        })
                        .collect()
                })
                .collect()
        })
    }
}

/// Hidden columns `cols` of `expert`: those gate/up rows and down columns, packed.
fn cut(expert: &Expert, cols: Range<usize>) -> Expert {
    let (d, width) = (expert.gate_up.in_dim(), cols.len());
    let mut gate = vec![0.0f32; width * d];
    let mut up = vec![0.0f32; width * d];
    for (j, o) in cols.clone().enumerate() {
        for k in 0..d {
            gate[j * d + k] = expert.gate_up.gate(o, k);
            up[j * d + k] = expert.gate_up.up(o, k);
        }
    }
    let out = expert.down.out_dim();
    let mut down = vec![0.0f32; out * width];
    for o in 0..out {
        for (j, k) in cols.clone().enumerate() {
            down[o * width + j] = expert.down.get(o, k);
        }
    }
    Expert {
        gate_up: PackedGateUp::pack(&gate, &up, width, d),
        down: PackedMatrix::pack(&down, out, width),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_the_columns_in_whole_units() {
        let s = SplitExperts::new(2, 704);
        assert_eq!(s.ranges(), &[0..352, 352..704]);
        let s = SplitExperts::new(3, 704);
        assert_eq!(s.ranges(), &[0..256, 256..480, 480..704]);
        let s = SplitExperts::new(2, 40);
        assert_eq!(s.ranges(), &[0..32, 32..40]);
        assert_eq!(max_parts(40), 2);
    }
}
