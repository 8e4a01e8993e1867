use super::par::{self, Cost};
use super::{CpuTensor, CpuWeight};
use crate::ops::check::{self, Dims};
use anyhow::Result;

/// Mean over rows; columns are split over threads, each column summed in row order in one.
pub fn mean_tokens(x: &CpuTensor) -> Result<CpuTensor> {
    check::mean_tokens(x.dims())?;
    let cols = x.cols;
    let col_mean = |c0: usize, out: &mut [f32]| {
        let mut acc = vec![0.0f64; out.len()];
        for r in 0..x.rows {
            for (a, &v) in acc.iter_mut().zip(&x.row(r)[c0..c0 + out.len()]) {
                *a += v as f64;
            }
        }
        for (o, a) in out.iter_mut().zip(&acc) {
            *o = (a / x.rows as f64) as f32;
        }
    };
    let mut data = vec![0.0f32; cols];
    // Blocks of at least 64 columns (whole cache lines of each row), one per task.
    let per = cols.div_ceil(4 * par::threads()).max(64);
    if x.rows * cols < par::MIN_TASK || per >= cols {
        col_mean(0, &mut data);
    } else {
        let dst = par::SharedMut::new(&mut data);
        par::run(cols.div_ceil(per), |i| {
            let (c0, c1) = (i * per, ((i + 1) * per).min(cols));
            // SAFETY: task `i` alone has columns [c0, c1) of `data`, which outlives `run`.
            col_mean(c0, unsafe { dst.slice(c0, c1 - c0) });
        });
    }
    CpuTensor::new(data, 1, cols)
}

pub fn concat_tokens(parts: &[&CpuTensor]) -> Result<CpuTensor> {
    let (rows, cols) = check::concat_tokens(parts.iter().map(|p| p.dims()))?;
    let mut out = CpuTensor::zeros(rows, cols);
    let mut rest = &mut out.data[..];
    let mut pieces = Vec::with_capacity(parts.len());
    for p in parts {
        let (head, tail) = rest.split_at_mut(p.data.len());
        pieces.push((head, &p.data[..]));
        rest = tail;
    }
    for (d, s) in pieces {
        par::for_rows2(d, 1, s, 1, Cost::Light, |_, d, s| d.copy_from_slice(s));
    }
    Ok(out)
}

pub fn concat_channels(parts: &[&CpuTensor]) -> Result<CpuTensor> {
    let (rows, cols) = check::concat_channels(parts.iter().map(|p| p.dims()))?;
    let mut out = CpuTensor::zeros(rows, cols);
    par::for_rows(&mut out.data, cols, Cost::Light, |r0, block| {
        for (i, orow) in block.chunks_exact_mut(cols).enumerate() {
            let mut c0 = 0;
            for p in parts {
                orow[c0..c0 + p.cols].copy_from_slice(p.row(r0 + i));
                c0 += p.cols;
            }
        }
    });
    Ok(out)
}

pub fn slice_tokens(x: &CpuTensor, start: usize, len: usize) -> Result<CpuTensor> {
    check::slice_tokens(x.dims(), start, len)?;
    CpuTensor::new(
        par::copy(&x.data[start * x.cols..(start + len) * x.cols]),
        len,
        x.cols,
    )
}

pub fn gather_rows(table: &CpuWeight, ids: &[u32]) -> Result<CpuTensor> {
    check::gather_rows(table.dims(), ids)?;
    let cols = table.cols;
    let mut out = CpuTensor::zeros(ids.len(), cols);
    par::for_rows(&mut out.data, cols, Cost::Light, |r0, block| {
        for (i, row) in block.chunks_exact_mut(cols).enumerate() {
            table.rows_f32_into(ids[r0 + i] as usize, row);
        }
    });
    Ok(out)
}
