//! GPU backward of the element-wise ops (`rope`, the activations, `silu_mul`, `residual`,
//! `film`), and the column sums behind every per-channel gradient: `backward/col_sum.wgsl` over
//! blocks of [`BLOCK`] rows, then over the blocks' partial sums, each in a fixed order.

use super::tokens::{copy_block, groups};
use crate::gpu::kernels::u32_of;
use crate::gpu::params::{ActParams, RopeKernelParams};
use crate::gpu::{GpuOps, GpuTensor};
use crate::ops::backward::{shapes, FilmGrads, ResidualGrads};
use crate::ops::check::Dims;
use crate::ops::{Act, RopeParams};
use anyhow::{ensure, Result};

/// Rows each partial column sum covers.
pub(super) const BLOCK: usize = 64;

/// `out[b, c] = Σ a[row0 + r, c] (⊙ m[row0 + r, c])` over the rows `r` of block `b` of
/// `block` rows in `[0, rows)`: one dispatch of `backward/col_sum.wgsl`.
pub(super) fn col_sum_blocks(
    ops: &GpuOps,
    a: &GpuTensor,
    m: Option<&GpuTensor>,
    (rows, block, row0): (usize, usize, usize),
    out: &GpuTensor,
) -> Result<()> {
    let cols = a.cols;
    u32_of(a.rows * cols, "elements")?;
    let p = [rows as u32, cols as u32, block as u32, row0 as u32];
    let defines = [("PROD", if m.is_some() { "1" } else { "0" }.to_string())];
    let mut binds = vec![a.read()];
    binds.extend(m.map(|m| m.read()));
    binds.push(out.write());
    ops.dispatch(
        "backward/col_sum",
        &defines,
        bytemuck::cast_slice(&p),
        &binds,
        [cols.div_ceil(256) as u32, rows.div_ceil(block) as u32, 1],
    )
}

/// `Σ_rows a (⊙ m)`: `[1, cols]`, over blocks of [`BLOCK`] rows and then over the blocks.
pub(super) fn col_sums(ops: &GpuOps, a: &GpuTensor, m: Option<&GpuTensor>) -> Result<GpuTensor> {
    let (rows, cols) = a.dims();
    let out = ops.alloc(1, cols)?;
    if rows <= BLOCK {
        col_sum_blocks(ops, a, m, (rows, rows, 0), &out)?;
        return Ok(out);
    }
    let nb = rows.div_ceil(BLOCK);
    let part = ops.alloc(nb, cols)?;
    col_sum_blocks(ops, a, m, (rows, BLOCK, 0), &part)?;
    col_sum_blocks(ops, &part, None, (nb, nb, 0), &out)?;
    Ok(out)
}

/// `out = a ⊙ s` per channel, or `a ⊙ (1 + s)` with `one_plus`.
fn scale_channels(ops: &GpuOps, a: &GpuTensor, s: &GpuTensor, one_plus: bool) -> Result<GpuTensor> {
    let count = u32_of(a.rows * a.cols, "elements")?;
    let out = ops.alloc(a.rows, a.cols)?;
    let p = [count, a.cols as u32];
    ops.dispatch(
        "backward/scale_channels",
        &[("ONE_PLUS", if one_plus { "1" } else { "0" }.to_string())],
        bytemuck::cast_slice(&p),
        &[a.read(), s.read(), out.write()],
        groups(count as usize),
    )?;
    Ok(out)
}

pub fn rope_backward(ops: &GpuOps, dy: &GpuTensor, p: &RopeParams) -> Result<GpuTensor> {
    shapes::rope(dy.dims(), p)?;
    u32_of(dy.rows * dy.cols, "elements")?;
    let needed = p.pos_offset + dy.rows;
    u32_of(needed * p.head_dim, "rope table entries")?;
    // The forward's cos/sin table cache: either direction fills it for both.
    let (cos, sin) = crate::gpu::kernels::rope_tables(ops, p, dy.rows)?;
    let dx = ops.alloc(dy.rows, dy.cols)?;
    let params = RopeKernelParams {
        rows: dy.rows as u32,
        cols: dy.cols as u32,
        num_heads: p.num_heads as u32,
        head_dim: p.head_dim as u32,
        pos_offset: p.pos_offset as u32,
    };
    // Rotated pairs, then the pass-through columns.
    let count = dy.rows * (p.num_heads * p.head_dim / 2 + (dy.cols - p.num_heads * p.head_dim));
    // The forward's kernel with the transposed rotation.
    ops.dispatch(
        "rope",
        &[("BACKWARD", "1".into())],
        bytemuck::bytes_of(&params),
        &[dy.read(), cos.read(), sin.read(), dx.write()],
        groups(count),
    )?;
    Ok(dx)
}

pub fn activation_backward(
    ops: &GpuOps,
    x: &GpuTensor,
    act: Act,
    dy: &GpuTensor,
) -> Result<GpuTensor> {
    shapes::activation(x.dims(), dy.dims())?;
    let count = u32_of(x.rows * x.cols, "elements")?;
    let dx = ops.alloc(x.rows, x.cols)?;
    let p = ActParams {
        count,
        act: act.code(),
    };
    ops.dispatch(
        "backward/activation",
        &[],
        bytemuck::bytes_of(&p),
        &[x.read(), dy.read(), dx.write()],
        groups(count as usize),
    )?;
    Ok(dx)
}

pub fn silu_mul_backward(ops: &GpuOps, gu: &GpuTensor, dy: &GpuTensor) -> Result<GpuTensor> {
    shapes::silu_mul(gu.dims(), dy.dims())?;
    u32_of(gu.rows * gu.cols, "elements")?;
    let half = gu.cols / 2;
    let count = gu.rows * half;
    let dgu = ops.alloc(gu.rows, gu.cols)?;
    let p = [count as u32, half as u32];
    ops.dispatch(
        "backward/silu_mul",
        &[],
        bytemuck::cast_slice(&p),
        &[gu.read(), dy.read(), dgu.write()],
        groups(count),
    )?;
    Ok(dgu)
}

pub fn residual_backward(
    ops: &GpuOps,
    y: &GpuTensor,
    scale: Option<&GpuTensor>,
    dout: &GpuTensor,
    want_dscale: bool,
) -> Result<ResidualGrads<GpuTensor>> {
    shapes::residual(y.dims(), scale.map(Dims::dims), dout.dims())?;
    ensure!(
        !want_dscale || scale.is_some(),
        "residual_backward: a LayerScale gradient without a LayerScale"
    );
    let dy = match scale {
        Some(s) => scale_channels(ops, dout, s, false)?,
        None => {
            // A copy, not a second handle on dout's buffer: gradients are accumulated in place.
            let c = ops.alloc(dout.rows, dout.cols)?;
            copy_block(ops, dout, (0, 0), &c, (0, 0), dout.dims())?;
            c
        }
    };
    let dscale = if want_dscale {
        Some(col_sums(ops, dout, Some(y))?)
    } else {
        None
    };
    Ok(ResidualGrads { dy, dscale })
}

pub fn film_backward(
    ops: &GpuOps,
    x: &GpuTensor,
    gamma: &GpuTensor,
    dout: &GpuTensor,
) -> Result<FilmGrads<GpuTensor>> {
    shapes::film(x.dims(), gamma.dims(), dout.dims())?;
    Ok(FilmGrads {
        dx: scale_channels(ops, dout, gamma, true)?,
        dgamma: col_sums(ops, dout, Some(x))?,
        dbeta: col_sums(ops, dout, None)?,
    })
}
