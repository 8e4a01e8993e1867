use super::{CpuTensor, CpuWeight};
use anyhow::{bail, ensure, Result};

pub fn mean_tokens(x: &CpuTensor) -> Result<CpuTensor> {
    ensure!(x.rows > 0, "mean_tokens: no tokens");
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
    ensure!(!parts.is_empty(), "concat_tokens: nothing to concatenate");
    let cols = parts[0].cols;
    let mut data = Vec::new();
    for p in parts {
        ensure!(
            p.cols == cols,
            "concat_tokens: {} columns vs {cols}",
            p.cols
        );
        data.extend_from_slice(&p.data);
    }
    let rows = data.len() / cols.max(1);
    CpuTensor::new(data, rows, cols)
}

pub fn concat_channels(parts: &[&CpuTensor]) -> Result<CpuTensor> {
    ensure!(!parts.is_empty(), "concat_channels: nothing to concatenate");
    let rows = parts[0].rows;
    let cols: usize = parts.iter().map(|p| p.cols).sum();
    let mut out = CpuTensor::zeros(rows, cols);
    let mut c0 = 0;
    for p in parts {
        ensure!(p.rows == rows, "concat_channels: {} rows vs {rows}", p.rows);
        for r in 0..rows {
            out.data[r * cols + c0..r * cols + c0 + p.cols].copy_from_slice(p.row(r));
        }
        c0 += p.cols;
    }
    Ok(out)
}

pub fn slice_tokens(x: &CpuTensor, start: usize, len: usize) -> Result<CpuTensor> {
    ensure!(
        start + len <= x.rows,
        "slice_tokens: rows [{start}, {}) outside [0, {})",
        start + len,
        x.rows
    );
    CpuTensor::new(
        x.data[start * x.cols..(start + len) * x.cols].to_vec(),
        len,
        x.cols,
    )
}

pub fn gather_rows(table: &CpuWeight, ids: &[u32]) -> Result<CpuTensor> {
    let mut data = Vec::with_capacity(ids.len() * table.cols);
    for &id in ids {
        if id as usize >= table.rows {
            bail!(
                "gather_rows: id {id} outside a table of {} rows",
                table.rows
            );
        }
        data.extend(table.rows_f32(id as usize, 1));
    }
    CpuTensor::new(data, ids.len(), table.cols)
}
