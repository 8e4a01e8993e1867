//! GPU optimiser, loss and gradient bookkeeping, on four kernels in `shaders/backward/`:
//! - `update`: in place `out = 0`, `out = x`, `out += x`, `out *= s` (zeros, copies,
//!   accumulation, scaling: each the reference's single f32 operation, so bit-identical);
//! - `sum_squares`: per-workgroup partial sums of `x²`, every tensor's partials into one buffer,
//!   read back once and added on the host in f64 in a fixed order;
//! - `adamw`: one AdamW step over parameter, gradient and both moments, in f32;
//! - `l1_loss`: the loss and its gradient in one pass.
//!
//! The in-place ops write a tensor's buffer only while no clone shares it: a `GpuTensor` clone
//! shares its buffer (the forward's tensors are never written after the op that made them), so a
//! shared tensor is first copied into a fresh buffer (copy-on-write), and a clone taken before
//! the update keeps the old values.

use crate::gpu::kernels::u32_of;
use crate::gpu::params::{AdamWParams, L1Params, SumSquaresParams, UpdateParams};
use crate::gpu::{grid, BindRef, GpuOps, GpuTensor, GpuWeight};
use crate::ops::backward::{shapes, AdamW, L1Loss};
use crate::ops::check::Dims;
use anyhow::{anyhow, ensure, Result};
use std::rc::Rc;

/// Elements per workgroup of `sum_squares.wgsl`.
const SQ_PER_GROUP: usize = 2048;

/// The operations of `update.wgsl`.
#[derive(Clone, Copy)]
enum Update {
    Zero = 0,
    Copy = 1,
    Add = 2,
    Scale = 3,
}

fn elements(rows: usize, cols: usize) -> Result<u32> {
    u32_of(rows * cols, "elements")
}

/// One dispatch of `update.wgsl` on `count` elements of `out` (with `x` for Copy and Add).
fn update(
    ops: &GpuOps,
    op: Update,
    x: Option<&GpuTensor>,
    out: BindRef<'_>,
    count: usize,
    s: f32,
) -> Result<()> {
    let params = UpdateParams {
        count: u32_of(count, "elements")?,
        op: op as u32,
        s,
    };
    ops.dispatch(
        "backward/update",
        &[],
        bytemuck::bytes_of(&params),
        &[x.map_or_else(|| ops.dummy(), |x| x.read()), out],
        grid(count.div_ceil(256) as u64),
    )
}

/// Make `t` the only holder of its buffer (copying it into a fresh one if a clone shares it),
/// so that it can be written in place.
fn own(ops: &GpuOps, t: &mut GpuTensor) -> Result<()> {
    if Rc::strong_count(&t.buf) > 1 {
        let fresh = ops.alloc(t.rows, t.cols)?;
        update(
            ops,
            Update::Copy,
            Some(t),
            fresh.write(),
            t.rows * t.cols,
            0.0,
        )?;
        *t = fresh;
    }
    Ok(())
}

/// A device-side copy of `t` into a new f32 weight (one chunk: a tensor fits one binding).
pub fn weight_from_tensor(ops: &GpuOps, t: &GpuTensor) -> Result<GpuWeight> {
    let count = elements(t.rows, t.cols)?;
    let w = ops.buffers.alloc_f32_weight(&ops.dev, t.rows, t.cols)?;
    let chunk = &w.chunks[0];
    let out = BindRef {
        buffer: &chunk.buffer,
        offset: 0,
        size: chunk.bytes,
        write: true,
    };
    update(ops, Update::Copy, Some(t), out, count as usize, 0.0)?;
    Ok(w)
}

pub fn zeros(ops: &GpuOps, rows: usize, cols: usize) -> Result<GpuTensor> {
    let n = rows
        .checked_mul(cols)
        .ok_or_else(|| anyhow!("zeros: [{rows}, {cols}] overflows"))?;
    u32_of(n, "zeros elements")?;
    let t = ops.alloc(rows, cols)?;
    update(ops, Update::Zero, None, t.write(), n, 0.0)?;
    Ok(t)
}

pub fn accumulate(ops: &GpuOps, acc: &mut GpuTensor, g: &GpuTensor) -> Result<()> {
    shapes::accumulate(acc.dims(), g.dims())?;
    let count = elements(acc.rows, acc.cols)?;
    own(ops, acc)?;
    update(ops, Update::Add, Some(g), acc.write(), count as usize, 0.0)
}

pub fn scale_in_place(ops: &GpuOps, t: &mut GpuTensor, s: f32) -> Result<()> {
    let count = elements(t.rows, t.cols)?;
    own(ops, t)?;
    update(ops, Update::Scale, None, t.write(), count as usize, s)
}

/// Per-workgroup partial sums of every tensor into one buffer, one read-back, then the
/// partials added in f64 in tensor and element order.
pub fn sum_squares(ops: &GpuOps, grads: &[&GpuTensor]) -> Result<f64> {
    let mut groups = Vec::with_capacity(grads.len());
    for g in grads {
        groups.push(elements(g.rows, g.cols)?.div_ceil(SQ_PER_GROUP as u32) as usize);
    }
    let total: usize = groups.iter().sum();
    if total == 0 {
        return Ok(0.0);
    }
    let partials = ops.alloc(1, total)?;
    let mut off = 0;
    for (g, &n_groups) in grads.iter().zip(&groups) {
        let params = SumSquaresParams {
            count: (g.rows * g.cols) as u32,
            groups: n_groups as u32,
            out_off: u32_of(off, "partial sums")?,
        };
        ops.dispatch(
            "backward/sum_squares",
            &[],
            bytemuck::bytes_of(&params),
            &[g.read(), partials.write()],
            grid(n_groups as u64),
        )?;
        off += n_groups;
    }
    let values = crate::ops::Ops::download(ops, &partials)?;
    Ok(values.iter().map(|&v| v as f64).sum())
}

/// `Backward::adamw`: the step's scalars in f64 on the host, rounded once; the update in f32 in
/// one kernel, in place on `p`, `m` and `v`.
pub fn adamw(
    ops: &GpuOps,
    p: &mut GpuTensor,
    g: &GpuTensor,
    m: &mut GpuTensor,
    v: &mut GpuTensor,
    step: u64,
    hp: &AdamW,
) -> Result<()> {
    shapes::adamw(p.dims(), g.dims(), m.dims(), v.dims(), step)?;
    let count = elements(p.rows, p.cols)?;
    // Distinct buffers, each held only here: after these, none aliases another or `g`.
    own(ops, p)?;
    own(ops, m)?;
    own(ops, v)?;
    let t = step.min(i32::MAX as u64) as i32;
    let bc1 = 1.0 - hp.beta1.powi(t);
    let bc2 = 1.0 - hp.beta2.powi(t);
    let params = AdamWParams {
        count,
        beta1: hp.beta1 as f32,
        beta2: hp.beta2 as f32,
        one_minus_beta1: (1.0 - hp.beta1) as f32,
        one_minus_beta2: (1.0 - hp.beta2) as f32,
        eps: hp.eps as f32,
        decay: (1.0 - hp.lr * hp.weight_decay) as f32,
        step_size: (hp.lr / bc1) as f32,
        bc2_sqrt: bc2.sqrt() as f32,
    };
    ops.dispatch(
        "backward/adamw",
        &[],
        bytemuck::bytes_of(&params),
        &[g.read(), p.write(), m.write(), v.write()],
        grid((count as usize).div_ceil(256) as u64),
    )
}

/// `grad_scale · mean |pred − target|` `[1, 1]` and its gradient, in one single-workgroup pass
/// (the prediction is an action chunk: `[B·K, A]`).
pub fn l1_loss(
    ops: &GpuOps,
    pred: &GpuTensor,
    target: &GpuTensor,
    grad_scale: f32,
) -> Result<L1Loss<GpuTensor>> {
    shapes::l1_loss(pred.dims(), target.dims())?;
    let count = elements(pred.rows, pred.cols)?;
    ensure!(count > 0, "l1_loss: no elements");
    let dpred = ops.alloc(pred.rows, pred.cols)?;
    let loss = ops.alloc(1, 1)?;
    let params = L1Params {
        count,
        g: (grad_scale as f64 / count as f64) as f32,
    };
    ops.dispatch(
        "backward/l1_loss",
        &[],
        bytemuck::bytes_of(&params),
        &[pred.read(), target.read(), dpred.write(), loss.write()],
        [1, 1, 1],
    )?;
    Ok(L1Loss { loss, dpred })
}
