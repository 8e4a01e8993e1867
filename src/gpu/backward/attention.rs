//! GPU attention for training: the forward with its softmax statistics (`attention.wgsl` with
//! `STATS`), and flash attention's backward in two deterministic kernels without atomics:
//! `backward/attention_dq.wgsl` (parallel over blocks of queries: dQ, and each row's
//! `D = Σ dO ⊙ O`), then `backward/attention_dkv.wgsl` (parallel over blocks of keys: dK and
//! dV, summed over the query heads of each kv head and over the queries in order). Scores are
//! recomputed from the saved row max and sum; none is stored.

use crate::gpu::kernels::{attention_tiled_defines, u32_of, AttentionKernel};
use crate::gpu::params::AttnKernelParams;
use crate::gpu::{GpuOps, GpuTensor};
use crate::ops::backward::{shapes, AttnGrads};
use crate::ops::check::{self, Dims};
use crate::ops::AttnParams;
use anyhow::Result;

/// Queries (dQ kernel, and the forward) or keys (dK/dV kernel) per workgroup.
const ROWS_PER_GROUP: usize = 32;

/// The kernels' parameters (shared with the forward: `common/attention_params.wgsl`).
fn kernel_params(
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    p: &AttnParams,
) -> Result<AttnKernelParams> {
    for (t, name) in [(q, "q"), (k, "k"), (v, "v")] {
        u32_of(t.rows * t.cols, name)?;
    }
    u32_of(q.rows * 2 * p.num_heads, "attention statistics")?;
    Ok(AttnKernelParams::of(q.dims(), k.dims(), v.dims(), p))
}

pub fn attention_with_stats(
    ops: &GpuOps,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    p: &AttnParams,
) -> Result<(GpuTensor, GpuTensor)> {
    check::attention(q.dims(), k.dims(), v.dims(), p)?;
    let params = kernel_params(q, k, v, p)?;
    let out = ops.alloc(q.rows, p.num_heads * p.head_dim)?;
    let stats = ops.alloc(q.rows, 2 * p.num_heads)?;
    // Where the forward runs the tiled flash-attention kernel (hardware GPUs, or forced), the
    // training forward runs it too, writing the same statistics: its output is then the
    // inference forward's, bit for bit.
    if let AttentionKernel::Tiled { rows } = ops.attention_kernel(p.head_dim) {
        let rows = rows as usize;
        ops.dispatch(
            "attention_tiled",
            &attention_tiled_defines(p.head_dim, rows, true),
            bytemuck::bytes_of(&params),
            &[q.read(), k.read(), v.read(), out.write(), stats.write()],
            [q.rows.div_ceil(rows) as u32, p.num_heads as u32, 1],
        )?;
        return Ok((out, stats));
    }
    let defines = [("HD", p.head_dim.to_string()), ("STATS", "1".to_string())];
    ops.dispatch(
        "attention",
        &defines,
        bytemuck::bytes_of(&params),
        &[q.read(), k.read(), v.read(), out.write(), stats.write()],
        [
            q.rows.div_ceil(ROWS_PER_GROUP) as u32,
            p.num_heads as u32,
            1,
        ],
    )?;
    Ok((out, stats))
}

#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    ops: &GpuOps,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    out: &GpuTensor,
    stats: &GpuTensor,
    dout: &GpuTensor,
    p: &AttnParams,
) -> Result<AttnGrads<GpuTensor>> {
    shapes::attention(
        q.dims(),
        k.dims(),
        v.dims(),
        out.dims(),
        stats.dims(),
        dout.dims(),
        p,
    )?;
    let params = kernel_params(q, k, v, p)?;
    let (hd, nh, nkv) = (p.head_dim, p.num_heads, p.num_kv_heads);
    let dq = ops.alloc(q.rows, nh * hd)?;
    let dk = ops.alloc(k.rows, nkv * hd)?;
    let dv = ops.alloc(k.rows, nkv * hd)?;
    let delta = ops.alloc(q.rows, nh)?;
    let defines = [("HD", hd.to_string())];
    ops.dispatch(
        "backward/attention_dq",
        &defines,
        bytemuck::bytes_of(&params),
        &[
            q.read(),
            k.read(),
            v.read(),
            out.read(),
            dout.read(),
            stats.read(),
            dq.write(),
            delta.write(),
        ],
        [q.rows.div_ceil(ROWS_PER_GROUP) as u32, nh as u32, 1],
    )?;
    ops.dispatch(
        "backward/attention_dkv",
        &defines,
        bytemuck::bytes_of(&params),
        &[
            q.read(),
            k.read(),
            v.read(),
            dout.read(),
            stats.read(),
            delta.read(),
            dk.write(),
            dv.write(),
        ],
        [k.rows.div_ceil(ROWS_PER_GROUP) as u32, nkv as u32, 1],
    )?;
    Ok(AttnGrads { dq, dk, dv })
}
