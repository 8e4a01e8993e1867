use super::{u32_of, weight_defines};
use crate::gpu::params::CopyParams;
use crate::gpu::{grid, GpuOps, GpuTensor, GpuWeight};
use crate::ops::check::{self, Dims};
use anyhow::{ensure, Result};

pub fn mean_tokens(ops: &GpuOps, x: &GpuTensor) -> Result<GpuTensor> {
    check::mean_tokens(x.dims())?;
    let y = ops.alloc(1, x.cols)?;
    let p = [u32_of(x.rows, "rows")?, u32_of(x.cols, "cols")?];
    ops.dispatch(
        "mean_tokens",
        &[],
        bytemuck::cast_slice(&p),
        &[x.read(), y.write()],
        grid(x.cols.div_ceil(256) as u64),
    )?;
    Ok(y)
}

/// `dst[dst_row0.., dst_col0..] = src[src_row0.., src_col0..]` over a rows×cols block.
fn copy_block(
    ops: &GpuOps,
    src: &GpuTensor,
    (src_row0, src_col0): (usize, usize),
    dst: &GpuTensor,
    (dst_row0, dst_col0): (usize, usize),
    (rows, cols): (usize, usize),
) -> Result<()> {
    let count = rows * cols;
    let p = CopyParams {
        rows: rows as u32,
        cols: cols as u32,
        src_stride: src.cols as u32,
        src_row0: src_row0 as u32,
        src_col0: src_col0 as u32,
        dst_stride: dst.cols as u32,
        dst_row0: dst_row0 as u32,
        dst_col0: dst_col0 as u32,
    };
    u32_of(count, "copied elements")?;
    ops.dispatch(
        "copy_block",
        &[],
        bytemuck::bytes_of(&p),
        &[src.read(), dst.write()],
        grid(count.div_ceil(256) as u64),
    )
}

pub fn concat_tokens(ops: &GpuOps, parts: &[&GpuTensor]) -> Result<GpuTensor> {
    let (rows, cols) = check::concat_tokens(parts.iter().map(|p| p.dims()))?;
    let out = ops.alloc(rows, cols)?;
    let mut r0 = 0;
    for p in parts {
        copy_block(ops, p, (0, 0), &out, (r0, 0), (p.rows, cols))?;
        r0 += p.rows;
    }
    Ok(out)
}

pub fn concat_channels(ops: &GpuOps, parts: &[&GpuTensor]) -> Result<GpuTensor> {
    let (rows, cols) = check::concat_channels(parts.iter().map(|p| p.dims()))?;
    let out = ops.alloc(rows, cols)?;
    let mut c0 = 0;
    for p in parts {
        copy_block(ops, p, (0, 0), &out, (0, c0), (rows, p.cols))?;
        c0 += p.cols;
    }
    Ok(out)
}

pub fn slice_tokens(ops: &GpuOps, x: &GpuTensor, start: usize, len: usize) -> Result<GpuTensor> {
    check::slice_tokens(x.dims(), start, len)?;
    let out = ops.alloc(len, x.cols)?;
    copy_block(ops, x, (start, 0), &out, (0, 0), (len, x.cols))?;
    Ok(out)
}

pub fn gather_rows(ops: &GpuOps, table: &GpuWeight, ids: &[u32]) -> Result<GpuTensor> {
    check::gather_rows(table.dims(), ids)?;
    // This backend has no empty tensors.
    ensure!(!ids.is_empty(), "gather_rows: no ids");
    ensure!(
        !table.dtype.is_quantized(),
        "gather_rows: an embedding table is never block-quantized ({})",
        table.dtype
    );
    let id_buf = ops.upload_bytes(bytemuck::cast_slice(ids), 1, ids.len())?;
    let out = ops.alloc(ids.len(), table.cols)?;
    let count = ids.len() * table.cols;
    u32_of(count, "gathered elements")?;
    let defines = weight_defines(ops, table.dtype);
    for chunk in &table.chunks {
        let p = [
            ids.len() as u32,
            table.cols as u32,
            chunk.row0 as u32,
            chunk.rows as u32,
        ];
        ops.dispatch(
            "gather_rows",
            &defines,
            bytemuck::cast_slice(&p),
            &[id_buf.read(), chunk.read(), out.write()],
            grid(count.div_ceil(256) as u64),
        )?;
    }
    Ok(out)
}
