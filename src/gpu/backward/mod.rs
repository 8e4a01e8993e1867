//! `impl Backward for GpuOps`: the training step's gradients, optimiser and loss on the GPU, one
//! WGSL kernel (in `shaders/backward/`) per backward op, each checked against its CPU twin in
//! `crate::cpu::backward` by the parity suite. The trait's contract and the math are in
//! `crate::ops::backward`; each wrapper runs the same shape contract
//! (`crate::ops::backward::shapes`) before it dispatches.
//!
//! The wrappers are grouped like the forward's: `matrix` (linear, LoRA, linear_residual,
//! patch_embed), `norm`, `attention`, `pointwise` (activations, silu_mul, residual, film, rope),
//! `tokens` (mean, concat, slice, gather) and `optim` (loss, AdamW, accumulation, norms).

mod attention;
// The params structs of `matrix` and `optim` are checked against their shaders in `gpu::params`.
pub(super) mod matrix;
mod norm;
pub(super) mod optim;
mod pointwise;
mod tokens;

use super::{GpuOps, GpuTensor, GpuWeight};
use crate::ops::backward::{
    AdamW, AttnGrads, Backward, FilmGrads, L1Loss, LinearGrads, LinearResidualGrads, LinearWants,
    LoraGrads, NormGrads, ResidualGrads,
};
use crate::ops::{Act, AttnParams, RopeParams};
use anyhow::Result;

impl Backward for GpuOps {
    fn weight_from_tensor(&self, t: &GpuTensor) -> Result<GpuWeight> {
        optim::weight_from_tensor(self, t)
    }

    fn zeros(&self, rows: usize, cols: usize) -> Result<GpuTensor> {
        optim::zeros(self, rows, cols)
    }

    fn accumulate(&self, acc: &mut GpuTensor, g: &GpuTensor) -> Result<()> {
        optim::accumulate(self, acc, g)
    }

    fn scale_in_place(&self, t: &mut GpuTensor, s: f32) -> Result<()> {
        optim::scale_in_place(self, t, s)
    }

    fn sum_squares(&self, grads: &[&GpuTensor]) -> Result<f64> {
        optim::sum_squares(self, grads)
    }

    fn adamw(
        &self,
        p: &mut GpuTensor,
        g: &GpuTensor,
        m: &mut GpuTensor,
        v: &mut GpuTensor,
        step: u64,
        hp: &AdamW,
    ) -> Result<()> {
        optim::adamw(self, p, g, m, v, step, hp)
    }

    fn l1_loss(
        &self,
        pred: &GpuTensor,
        target: &GpuTensor,
        grad_scale: f32,
    ) -> Result<L1Loss<GpuTensor>> {
        optim::l1_loss(self, pred, target, grad_scale)
    }

    fn linear_backward(
        &self,
        x: &GpuTensor,
        w: &GpuWeight,
        dy: &GpuTensor,
        want: LinearWants,
    ) -> Result<LinearGrads<GpuTensor>> {
        matrix::linear_backward(self, x, w, dy, want)
    }

    fn lora_linear_backward(
        &self,
        x: &GpuTensor,
        w: &GpuWeight,
        lora_a: &GpuWeight,
        lora_b: &GpuWeight,
        scale: f32,
        dy: &GpuTensor,
        want_dx: bool,
        want_dbias: bool,
    ) -> Result<LoraGrads<GpuTensor>> {
        matrix::lora_linear_backward(self, x, w, lora_a, lora_b, scale, dy, want_dx, want_dbias)
    }

    fn linear_residual_backward(
        &self,
        x: &GpuTensor,
        w: &GpuWeight,
        b: Option<&GpuTensor>,
        scale: Option<&GpuTensor>,
        dy: &GpuTensor,
        want: LinearWants,
        want_dscale: bool,
    ) -> Result<LinearResidualGrads<GpuTensor>> {
        matrix::linear_residual_backward(self, x, w, b, scale, dy, want, want_dscale)
    }

    fn patch_embed_backward(
        &self,
        img: &GpuTensor,
        height: usize,
        width: usize,
        patch: usize,
        w: &GpuWeight,
        dy: &GpuTensor,
    ) -> Result<(GpuTensor, GpuTensor)> {
        matrix::patch_embed_backward(self, img, height, width, patch, w, dy)
    }

    fn layernorm_backward(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        eps: f32,
        dy: &GpuTensor,
        want_params: bool,
    ) -> Result<NormGrads<GpuTensor>> {
        norm::layernorm_backward(self, x, w, eps, dy, want_params)
    }

    fn layernorm_film_backward(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: &GpuTensor,
        gamma: &GpuTensor,
        eps: f32,
        dy: &GpuTensor,
        want_params: bool,
    ) -> Result<NormGrads<GpuTensor>> {
        norm::layernorm_film_backward(self, x, w, b, gamma, eps, dy, want_params)
    }

    fn rmsnorm_backward(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        eps: f32,
        dy: &GpuTensor,
        want_params: bool,
    ) -> Result<NormGrads<GpuTensor>> {
        norm::rmsnorm_backward(self, x, w, eps, dy, want_params)
    }

    fn attention_with_stats(
        &self,
        q: &GpuTensor,
        k: &GpuTensor,
        v: &GpuTensor,
        p: &AttnParams,
    ) -> Result<(GpuTensor, GpuTensor)> {
        attention::attention_with_stats(self, q, k, v, p)
    }

    fn attention_backward(
        &self,
        q: &GpuTensor,
        k: &GpuTensor,
        v: &GpuTensor,
        out: &GpuTensor,
        stats: &GpuTensor,
        dout: &GpuTensor,
        p: &AttnParams,
    ) -> Result<AttnGrads<GpuTensor>> {
        attention::attention_backward(self, q, k, v, out, stats, dout, p)
    }

    fn rope_backward(&self, dy: &GpuTensor, p: &RopeParams) -> Result<GpuTensor> {
        pointwise::rope_backward(self, dy, p)
    }

    fn activation_backward(&self, x: &GpuTensor, act: Act, dy: &GpuTensor) -> Result<GpuTensor> {
        pointwise::activation_backward(self, x, act, dy)
    }

    fn silu_mul_backward(&self, gu: &GpuTensor, dy: &GpuTensor) -> Result<GpuTensor> {
        pointwise::silu_mul_backward(self, gu, dy)
    }

    fn residual_backward(
        &self,
        y: &GpuTensor,
        scale: Option<&GpuTensor>,
        dout: &GpuTensor,
        want_dscale: bool,
    ) -> Result<ResidualGrads<GpuTensor>> {
        pointwise::residual_backward(self, y, scale, dout, want_dscale)
    }

    fn film_backward(
        &self,
        x: &GpuTensor,
        gamma: &GpuTensor,
        dout: &GpuTensor,
    ) -> Result<FilmGrads<GpuTensor>> {
        pointwise::film_backward(self, x, gamma, dout)
    }

    fn mean_tokens_backward(&self, dy: &GpuTensor, rows: usize) -> Result<GpuTensor> {
        tokens::mean_tokens_backward(self, dy, rows)
    }

    fn concat_tokens_backward(&self, dy: &GpuTensor, rows: &[usize]) -> Result<Vec<GpuTensor>> {
        tokens::concat_tokens_backward(self, dy, rows)
    }

    fn concat_channels_backward(&self, dy: &GpuTensor, cols: &[usize]) -> Result<Vec<GpuTensor>> {
        tokens::concat_channels_backward(self, dy, cols)
    }

    fn slice_tokens_backward(
        &self,
        dy: &GpuTensor,
        rows: usize,
        start: usize,
    ) -> Result<GpuTensor> {
        tokens::slice_tokens_backward(self, dy, rows, start)
    }

    fn gather_rows_backward(
        &self,
        dy: &GpuTensor,
        ids: &[u32],
        table_rows: usize,
    ) -> Result<GpuTensor> {
        tokens::gather_rows_backward(self, dy, ids, table_rows)
    }
}
