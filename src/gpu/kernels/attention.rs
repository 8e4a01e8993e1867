use crate::gpu::params::{AttnKernelParams, RopeKernelParams};
use crate::gpu::{grid, GpuOps, GpuTensor};
use crate::ops::check::{self, Dims};
use crate::ops::{rope_table, AttnParams, RopeParams};
use anyhow::Result;

/// Queries per workgroup in `attention.wgsl`.
const BQ: usize = 32;
/// Query rows per invocation of the barrier-free kernel: each K/V load serves this many, but
/// every row keeps 2·HD/4 vec4 registers live, and past ~32 per invocation the CPU adapters'
/// compilers take many seconds (hd 128 at 4 rows: 16 s on lavapipe; at 2 rows: 6 s).
fn direct_rows(head_dim: usize) -> usize {
    if head_dim <= 64 {
        4
    } else {
        2
    }
}

pub fn attention(
    ops: &GpuOps,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    p: &AttnParams,
) -> Result<GpuTensor> {
    check::attention(q.dims(), k.dims(), v.dims(), p)?;
    let out = ops.alloc(q.rows, p.num_heads * p.head_dim)?;
    let params = AttnKernelParams {
        lq: q.rows as u32,
        lk: k.rows as u32,
        num_heads: p.num_heads as u32,
        group: (p.num_heads / p.num_kv_heads) as u32,
        q_stride: q.cols as u32,
        k_stride: k.cols as u32,
        v_stride: v.cols as u32,
        q_col: p.q_col as u32,
        k_col: p.k_col as u32,
        v_col: p.v_col as u32,
        causal: p.causal as u32,
        causal_offset: (k.rows - q.rows.min(k.rows)) as u32,
        scale: p.scale,
    };
    let binds = [q.read(), k.read(), v.read(), out.write()];
    // The barrier-free kernel reads whole quads: head dim, strides and column offsets must
    // all be multiples of 4.
    let aligned = [
        p.head_dim as u32,
        params.q_stride,
        params.k_stride,
        params.v_stride,
        params.q_col,
        params.k_col,
        params.v_col,
    ]
    .iter()
    .all(|v| v % 4 == 0);
    if ops.attention_direct() && aligned {
        let qb = direct_rows(p.head_dim);
        let defines = [
            ("HD", p.head_dim.to_string()),
            ("HQ", (p.head_dim / 4).to_string()),
            ("QB", qb.to_string()),
        ];
        ops.dispatch(
            "attention_direct",
            &defines,
            bytemuck::bytes_of(&params),
            &binds,
            [q.rows.div_ceil(8 * qb) as u32, p.num_heads as u32, 1],
        )?;
        return Ok(out);
    }
    let defines = [("HD", p.head_dim.to_string())];
    ops.dispatch(
        "attention",
        &defines,
        bytemuck::bytes_of(&params),
        &binds,
        [q.rows.div_ceil(BQ) as u32, p.num_heads as u32, 1],
    )?;
    Ok(out)
}

pub fn rope(ops: &GpuOps, x: &GpuTensor, p: &RopeParams) -> Result<GpuTensor> {
    check::rope(x.dims(), p)?;
    let (cos, sin) = rope_tables(ops, p, x.rows)?;
    let y = ops.alloc(x.rows, x.cols)?;
    let params = RopeKernelParams {
        rows: x.rows as u32,
        cols: x.cols as u32,
        num_heads: p.num_heads as u32,
        head_dim: p.head_dim as u32,
        pos_offset: p.pos_offset as u32,
    };
    // Rotated pairs, then the pass-through columns.
    let count = x.rows * (p.num_heads * p.head_dim / 2 + (x.cols - p.num_heads * p.head_dim));
    ops.dispatch(
        "rope",
        &[],
        bytemuck::bytes_of(&params),
        &[x.read(), cos.read(), sin.read(), y.write()],
        grid(count.div_ceil(256) as u64),
    )?;
    Ok(y)
}

/// The cos/sin tables of `p` covering `rows` positions from `p.pos_offset`, shared by the
/// forward and the backward: uploaded once per (theta, head dim) and regrown only when a longer
/// sequence arrives, so steady-state steps upload nothing.
pub(crate) fn rope_tables(
    ops: &GpuOps,
    p: &RopeParams,
    rows: usize,
) -> Result<(GpuTensor, GpuTensor)> {
    let needed = p.pos_offset + rows;
    let key = (p.theta.to_bits(), p.head_dim);
    let have = ops.rope_tables.borrow().get(&key).map(|e| e.2).unwrap_or(0);
    if have < needed {
        let positions = needed.next_power_of_two().max(1024);
        let (cos, sin) = rope_table(p.theta, p.head_dim, positions);
        let half = p.head_dim / 2;
        let c = ops.upload_bytes(bytemuck::cast_slice(&cos), positions, half)?;
        let s = ops.upload_bytes(bytemuck::cast_slice(&sin), positions, half)?;
        ops.rope_tables.borrow_mut().insert(key, (c, s, positions));
    }
    let tables = ops.rope_tables.borrow();
    let (cos, sin, _) = &tables[&key];
    Ok((cos.clone(), sin.clone()))
}
