//! Random weights (`--random-weights`, the demo, the bench): real shapes without a checkpoint.
//!
//! Every tensor asked for is invented from the seed and its name, so a value does not depend on
//! the order in which tensors are asked for. The source knows no key names: how a tensor is
//! drawn ([`Init`]) is said by the model with each request, and which optional parts a
//! generated checkpoint has is declared by the model with each query (see
//! [`super::WeightStore::has`]).

use crate::dtype::DType;
use crate::ops::HostWeight;
use std::borrow::Cow;

/// How a generated tensor's values are drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Init {
    /// A weight matrix: U(±1/√fan_in), `fan_in` the product of every dim but the first.
    Matrix,
    /// A norm's weight: 1 + U(±0.1).
    Norm,
    /// LayerScale: 0.1 + U(±0.05).
    LayerScale,
    /// Anything else (biases, position embeddings, prefix tokens): U(±0.02).
    Small,
}

/// Where the values come from.
#[derive(Clone, Copy, Debug)]
enum Values {
    /// Seeded random values.
    Seeded(u64),
    /// All zeros, never touched: for counting parameters and FLOPs without paying for random
    /// generation.
    Zeros,
}

/// The random-weights source: values of the requested shape, in `dtype`.
#[derive(Clone, Copy, Debug)]
pub struct RandomWeights {
    values: Values,
    dtype: DType,
}

/// Large matrices are generated in parallel blocks of this many values, each seeded from the
/// name and the block index.
const BLOCK: usize = 1 << 20;

impl RandomWeights {
    pub fn seeded(seed: u64, dtype: DType) -> Self {
        RandomWeights {
            values: Values::Seeded(seed),
            dtype,
        }
    }

    pub fn zeros(dtype: DType) -> Self {
        RandomWeights {
            values: Values::Zeros,
            dtype,
        }
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// A weight matrix `name` of stored shape `shape`, viewed as `[rows, cols]`.
    pub fn matrix(
        &self,
        name: &str,
        shape: &[usize],
        rows: usize,
        cols: usize,
    ) -> HostWeight<'static> {
        match self.values {
            Values::Zeros => HostWeight {
                dtype: self.dtype,
                rows,
                cols,
                bytes: Cow::Owned(vec![0u8; self.dtype.bytes_for(rows, cols)]),
            },
            Values::Seeded(seed) => HostWeight::from_f32(
                self.dtype,
                rows,
                cols,
                &invent(seed, name, shape, Init::Matrix),
            ),
        }
    }

    /// Any tensor `name` of shape `shape`, drawn as `init` says, rounded through the dtype.
    pub fn f32s(&self, name: &str, shape: &[usize], init: Init) -> Vec<f32> {
        match self.values {
            Values::Zeros => vec![0.0; shape.iter().product()],
            Values::Seeded(seed) => invent(seed, name, shape, init)
                .into_iter()
                .map(|v| self.dtype.round_trip(v))
                .collect(),
        }
    }
}

/// FNV-1a of the name, from the seed: each tensor's own stream.
fn name_seed(seed: u64, name: &str) -> u64 {
    name.bytes().fold(seed ^ 0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

fn invent(seed: u64, name: &str, shape: &[usize], init: Init) -> Vec<f32> {
    let h = name_seed(seed, name);
    let n: usize = shape.iter().product();
    let small = |scale: f32| crate::rng::SplitMix64::new(h).vec(n, scale);
    match init {
        Init::Matrix => {
            use rayon::prelude::*;
            let fan_in = if shape.len() >= 2 {
                shape[1..].iter().product::<usize>()
            } else {
                1
            };
            let scale = 1.0 / (fan_in as f32).sqrt();
            let mut out = vec![0.0f32; n];
            out.par_chunks_mut(BLOCK).enumerate().for_each(|(i, c)| {
                let mut r = crate::rng::SplitMix64::new(h ^ (i as u64).wrapping_mul(0x9E37_79B9));
                for v in c.iter_mut() {
                    *v = r.uniform() * scale;
                }
            });
            out
        }
        Init::Norm => small(0.1).into_iter().map(|v| 1.0 + v).collect(),
        Init::LayerScale => small(0.05).into_iter().map(|v| 0.1 + v).collect(),
        Init::Small => small(0.02),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_depend_on_seed_and_name_only() {
        let r = RandomWeights::seeded(7, DType::F32);
        let a = r.f32s("a.bias", &[16], Init::Small);
        assert_eq!(a, r.f32s("a.bias", &[16], Init::Small));
        assert_ne!(a, r.f32s("b.bias", &[16], Init::Small));
        assert_ne!(
            a,
            RandomWeights::seeded(8, DType::F32).f32s("a.bias", &[16], Init::Small)
        );
        let w = r.matrix("a.weight", &[8, 4], 8, 4).to_f32();
        assert!(w.iter().all(|v| v.abs() <= 0.5) && w.iter().any(|v| *v != 0.0));
        let norm = r.f32s("n.weight", &[64], Init::Norm);
        assert!(norm.iter().all(|v| (0.9..=1.1).contains(v)));
        let ls = r.f32s("l.gamma", &[64], Init::LayerScale);
        assert!(ls.iter().all(|v| (0.05..=0.15).contains(v)));
    }

    #[test]
    fn zeros_are_zeros() {
        let r = RandomWeights::zeros(DType::BF16);
        assert!(r
            .matrix("w", &[3, 2, 2], 3, 4)
            .bytes
            .iter()
            .all(|b| *b == 0));
        assert_eq!(r.f32s("n", &[5], Init::Norm), vec![0.0; 5]);
    }
}
