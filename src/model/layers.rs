//! Building blocks shared by every part of the policy, generic over the op interface.

use crate::checkpoint::WeightStore;
use crate::ops::{Act, HostWeight, Ops};
use anyhow::{ensure, Result};
use std::borrow::Cow;

/// Uploads named checkpoint tensors to a backend, checking their shapes.
pub struct Loader<'a, O: Ops> {
    pub ops: &'a O,
    pub store: &'a WeightStore,
}

pub struct Linear<O: Ops> {
    pub w: O::Weight,
    pub b: Option<O::Tensor>,
    pub out_dim: usize,
}

impl<O: Ops> Linear<O> {
    pub fn fwd(&self, ops: &O, x: &O::Tensor, act: Act) -> Result<O::Tensor> {
        ops.linear(x, &self.w, self.b.as_ref(), act)
    }
}

pub struct Norm<O: Ops> {
    pub w: O::Tensor,
    pub b: Option<O::Tensor>,
    pub eps: f32,
}

impl<O: Ops> Norm<O> {
    /// LayerNorm (with bias); `film` fuses TacFiLM's `(1 + γ)`, `β` into the same kernel.
    pub fn ln(&self, ops: &O, x: &O::Tensor, film: Option<(&O::Tensor, &O::Tensor)>) -> Result<O::Tensor> {
        let b = self.b.as_ref().expect("LayerNorm has a bias");
        match film {
            Some((g, be)) => ops.layernorm_film(x, &self.w, b, g, be, self.eps),
            None => ops.layernorm(x, &self.w, b, self.eps),
        }
    }

    pub fn rms(&self, ops: &O, x: &O::Tensor) -> Result<O::Tensor> {
        ops.rmsnorm(x, &self.w, self.eps)
    }
}

impl<'a, O: Ops> Loader<'a, O> {
    pub fn new(ops: &'a O, store: &'a WeightStore) -> Self {
        Loader { ops, store }
    }

    /// A `[1, len]` f32 tensor from any stored dtype (biases, norms, LayerScale are small).
    pub fn vec(&self, name: &str, len: usize) -> Result<O::Tensor> {
        let v = self.store.f32s(name, &[len])?;
        self.ops.upload(&v, 1, len)
    }

    /// A tensor of the given stored shape as `[rows, cols]` f32.
    pub fn tensor(&self, name: &str, shape: &[usize], rows: usize, cols: usize) -> Result<O::Tensor> {
        let v = self.store.f32s(name, shape)?;
        self.ops.upload(&v, rows, cols)
    }

    /// `Linear(in→out)` at `{prefix}.weight` (+ `{prefix}.bias`).
    pub fn linear(&self, prefix: &str, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear<O>> {
        self.linear_rows(prefix, in_dim, out_dim, 0, out_dim, bias)
    }

    /// Output rows `[r0, r0 + n)` of a `Linear(in→out)`: FiLM generators emit `[γ; β]` stacked
    /// and are loaded as two halves so no column split is needed at run time.
    pub fn linear_rows(&self, prefix: &str, in_dim: usize, out_dim: usize, r0: usize, n: usize, bias: bool)
        -> Result<Linear<O>> {
        let full = self.store.linear(&format!("{prefix}.weight"), out_dim, in_dim)?;
        let es = full.dtype.size_bytes();
        let bytes = &full.bytes[r0 * in_dim * es..(r0 + n) * in_dim * es];
        let w = self.ops.upload_weight(&HostWeight::new(full.dtype, n, in_dim, Cow::Borrowed(bytes))?)?;
        let b = if bias {
            let v = self.store.f32s(&format!("{prefix}.bias"), &[out_dim])?;
            Some(self.ops.upload(&v[r0..r0 + n], 1, n)?)
        } else {
            None
        };
        Ok(Linear { w, b, out_dim: n })
    }

    /// A Conv2d with kernel = stride = patch, viewed as `[D, C·p·p]`.
    pub fn patch_conv(&self, prefix: &str, d: usize, c: usize, p: usize) -> Result<Linear<O>> {
        let w = self.store.matrix(&format!("{prefix}.weight"), &[d, c, p, p], d, c * p * p)?;
        let w = self.ops.upload_weight(&w)?;
        let b = Some(self.vec(&format!("{prefix}.bias"), d)?);
        Ok(Linear { w, b, out_dim: d })
    }

    pub fn layernorm(&self, prefix: &str, d: usize, eps: f32) -> Result<Norm<O>> {
        Ok(Norm {
            w: self.vec(&format!("{prefix}.weight"), d)?,
            b: Some(self.vec(&format!("{prefix}.bias"), d)?),
            eps,
        })
    }

    pub fn rmsnorm(&self, prefix: &str, d: usize, eps: f32) -> Result<Norm<O>> {
        Ok(Norm { w: self.vec(&format!("{prefix}.weight"), d)?, b: None, eps })
    }

    /// The first of `names` that exists (checkpoints name LayerScale `gamma` or `scale_factor`).
    pub fn first_of(&self, names: &[String]) -> Result<String> {
        for n in names {
            if self.store.contains(n) {
                return Ok(n.clone());
            }
        }
        ensure!(!names.is_empty(), "no candidate names");
        // Report the canonical name.
        self.store.info(&names[0]).map(|_| names[0].clone())
    }
}
