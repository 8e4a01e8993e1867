//! GPU backward of the token bookkeeping: `mean_tokens` (a broadcast), the concats (the
//! forward's `copy_block` kernel, one part at a time), `slice_tokens` (a zero-padded copy) and
//! `gather_rows` (a scatter-add grouped by id on the host, so that it needs no atomics and adds
//! in the order of the ids).

use crate::gpu::kernels::u32_of;
use crate::gpu::params::CopyParams;
use crate::gpu::{grid, GpuOps, GpuTensor};
use crate::ops::backward::shapes;
use crate::ops::check::Dims;
use anyhow::{ensure, Result};

/// Workgroups of 256 invocations for `count` elements.
pub(super) fn groups(count: usize) -> [u32; 3] {
    grid(count.div_ceil(256) as u64)
}

/// `dst[dst_row0.., dst_col0..] = src[src_row0.., src_col0..]` over a rows×cols block (the
/// forward's `copy_block` kernel).
pub(super) fn copy_block(
    ops: &GpuOps,
    src: &GpuTensor,
    (src_row0, src_col0): (usize, usize),
    dst: &GpuTensor,
    (dst_row0, dst_col0): (usize, usize),
    (rows, cols): (usize, usize),
) -> Result<()> {
    let count = u32_of(rows * cols, "copied elements")?;
    let p = CopyParams {
        rows: rows as u32,
        cols: cols as u32,
        src_stride: u32_of(src.cols, "columns")?,
        src_row0: u32_of(src_row0, "rows")?,
        src_col0: src_col0 as u32,
        dst_stride: u32_of(dst.cols, "columns")?,
        dst_row0: u32_of(dst_row0, "rows")?,
        dst_col0: dst_col0 as u32,
    };
    ops.dispatch(
        "copy_block",
        &[],
        bytemuck::bytes_of(&p),
        &[src.read(), dst.write()],
        groups(count as usize),
    )
}

pub fn mean_tokens_backward(ops: &GpuOps, dy: &GpuTensor, rows: usize) -> Result<GpuTensor> {
    shapes::mean_tokens(dy.dims(), rows)?;
    let count = u32_of(rows * dy.cols, "elements")?;
    let dx = ops.alloc(rows, dy.cols)?;
    let p = [rows as u32, dy.cols as u32];
    ops.dispatch(
        "backward/broadcast_row",
        &[],
        bytemuck::cast_slice(&p),
        &[dy.read(), dx.write()],
        groups(count as usize),
    )?;
    Ok(dx)
}

pub fn concat_tokens_backward(
    ops: &GpuOps,
    dy: &GpuTensor,
    rows: &[usize],
) -> Result<Vec<GpuTensor>> {
    shapes::concat_tokens(dy.dims(), rows)?;
    // This backend has no empty tensors.
    ensure!(
        rows.iter().all(|&r| r > 0),
        "concat_tokens_backward: an empty part in {rows:?}"
    );
    let mut r0 = 0;
    rows.iter()
        .map(|&r| {
            let part = ops.alloc(r, dy.cols)?;
            copy_block(ops, dy, (r0, 0), &part, (0, 0), (r, dy.cols))?;
            r0 += r;
            Ok(part)
        })
        .collect()
}

pub fn concat_channels_backward(
    ops: &GpuOps,
    dy: &GpuTensor,
    cols: &[usize],
) -> Result<Vec<GpuTensor>> {
    shapes::concat_channels(dy.dims(), cols)?;
    ensure!(
        cols.iter().all(|&c| c > 0),
        "concat_channels_backward: an empty part in {cols:?}"
    );
    let mut c0 = 0;
    cols.iter()
        .map(|&c| {
            let part = ops.alloc(dy.rows, c)?;
            copy_block(ops, dy, (0, c0), &part, (0, 0), (dy.rows, c))?;
            c0 += c;
            Ok(part)
        })
        .collect()
}

pub fn slice_tokens_backward(
    ops: &GpuOps,
    dy: &GpuTensor,
    rows: usize,
    start: usize,
) -> Result<GpuTensor> {
    shapes::slice_tokens(dy.dims(), rows, start)?;
    let count = u32_of(rows * dy.cols, "elements")?;
    let dx = ops.alloc(rows, dy.cols)?;
    let p = [rows as u32, dy.cols as u32, start as u32, dy.rows as u32];
    ops.dispatch(
        "backward/pad_rows",
        &[],
        bytemuck::cast_slice(&p),
        &[dy.read(), dx.write()],
        groups(count as usize),
    )?;
    Ok(dx)
}

/// The positions of `ids` grouped by id, each group in the order of `ids` (a stable counting
/// sort): offsets `[table_rows + 1]` followed by the positions.
fn group_by_id(ids: &[u32], table_rows: usize) -> Vec<u32> {
    let mut index = vec![0u32; table_rows + 1 + ids.len()];
    for &id in ids {
        index[id as usize + 1] += 1;
    }
    for t in 0..table_rows {
        index[t + 1] += index[t];
    }
    let (offsets, positions) = index.split_at_mut(table_rows + 1);
    let mut next = offsets[..table_rows].to_vec();
    for (i, &id) in ids.iter().enumerate() {
        positions[next[id as usize] as usize] = i as u32;
        next[id as usize] += 1;
    }
    index
}

pub fn gather_rows_backward(
    ops: &GpuOps,
    dy: &GpuTensor,
    ids: &[u32],
    table_rows: usize,
) -> Result<GpuTensor> {
    shapes::gather_rows(dy.dims(), ids, table_rows)?;
    let count = u32_of(table_rows * dy.cols, "table elements")?;
    u32_of(table_rows + 1 + ids.len(), "index entries")?;
    let index = group_by_id(ids, table_rows);
    let index = ops.upload_bytes(bytemuck::cast_slice(&index), 1, index.len())?;
    let out = ops.alloc(table_rows, dy.cols)?;
    let p = [table_rows as u32, dy.cols as u32];
    ops.dispatch(
        "backward/scatter_rows",
        &[],
        bytemuck::cast_slice(&p),
        &[index.read(), dy.read(), out.write()],
        groups(count as usize),
    )?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::group_by_id;

    #[test]
    fn ids_group_stably() {
        // Table of 4 rows; row 1 twice (positions 0 and 3), row 3 once, rows 0 and 2 never.
        let index = group_by_id(&[1, 3, 2, 1], 4);
        assert_eq!(index, vec![0, 0, 2, 3, 4, 0, 3, 2, 1]);
    }
}
