use super::{CpuTensor, CpuWeight};
use crate::ops::check::{self, Dims};
use anyhow::Result;

pub fn mean_tokens(x: &CpuTensor) -> Result<CpuTensor> {
    check::mean_tokens(x.dims())?;
    let mut acc = vec![0.0f64; x.cols];
    for r in 0..x.rows {
        for (a, &v) in acc.iter_mut().zip(x.row(r)) {
            *a += v as f64;
        }
    }
    let data = acc.iter().map(|a| (a / x.rows as f64) as f32).collect();
    CpuTensor::new(data, 1, x.cols)
}

pub fn concat_tokens(parts: &[&CpuTensor]) -> Result<CpuTensor> {
    let (rows, cols) = check::concat_tokens(parts.iter().map(|p| p.dims()))?;
    let mut data = Vec::with_capacity(rows * cols);
    for p in parts {
        data.extend_from_slice(&p.data);
    }
    CpuTensor::new(data, rows, cols)
}

pub fn concat_channels(parts: &[&CpuTensor]) -> Result<CpuTensor> {
    let (rows, cols) = check::concat_channels(parts.iter().map(|p| p.dims()))?;
    let mut out = CpuTensor::zeros(rows, cols);
    let mut c0 = 0;
    for p in parts {
        for r in 0..rows {
            out.data[r * cols + c0..r * cols + c0 + p.cols].copy_from_slice(p.row(r));
        }
        c0 += p.cols;
    }
    Ok(out)
}

pub fn slice_tokens(x: &CpuTensor, start: usize, len: usize) -> Result<CpuTensor> {
    check::slice_tokens(x.dims(), start, len)?;
    CpuTensor::new(
        x.data[start * x.cols..(start + len) * x.cols].to_vec(),
        len,
        x.cols,
    )
}

pub fn gather_rows(table: &CpuWeight, ids: &[u32]) -> Result<CpuTensor> {
    check::gather_rows(table.dims(), ids)?;
    let mut data = Vec::with_capacity(ids.len() * table.cols);
    for &id in ids {
        data.extend(table.rows_f32(id as usize, 1));
    }
    CpuTensor::new(data, ids.len(), table.cols)
}
