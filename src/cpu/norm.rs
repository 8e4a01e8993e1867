use super::CpuTensor;
use crate::ops::check::{self, Dims};
use anyhow::Result;

/// Mean and 1/σ of one row, accumulated in f64 so the reference is not the weak side.
fn moments(row: &[f32], eps: f32) -> (f64, f64) {
    let n = row.len() as f64;
    let mean = row.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean, 1.0 / (var + eps as f64).sqrt())
}

/// `LN(x)·w + b` over each row (biased variance, as PyTorch).
pub fn layernorm(x: &CpuTensor, w: &CpuTensor, b: &CpuTensor, eps: f32) -> Result<CpuTensor> {
    check::layernorm(x.dims(), w.dims(), b.dims())?;
    let mut out = CpuTensor::zeros(x.rows, x.cols);
    for r in 0..x.rows {
        let row = x.row(r);
        let (mean, rstd) = moments(row, eps);
        for c in 0..x.cols {
            let h = (row[c] as f64 - mean) * rstd;
            out.data[r * x.cols + c] = (h * w.data[c] as f64 + b.data[c] as f64) as f32;
        }
    }
    Ok(out)
}

/// `(LN(x)·w + b)·(1 + γ) + β`.
pub fn layernorm_film(
    x: &CpuTensor,
    w: &CpuTensor,
    b: &CpuTensor,
    gamma: &CpuTensor,
    beta: &CpuTensor,
    eps: f32,
) -> Result<CpuTensor> {
    check::layernorm_film(x.dims(), w.dims(), b.dims(), gamma.dims(), beta.dims())?;
    let mut out = layernorm(x, w, b, eps)?;
    for row in out.data.chunks_exact_mut(x.cols) {
        for c in 0..x.cols {
            row[c] = (row[c] as f64 * (1.0 + gamma.data[c] as f64) + beta.data[c] as f64) as f32;
        }
    }
    Ok(out)
}

/// Llama's RMSNorm: `x / sqrt(mean(x²) + eps) · w`.
pub fn rmsnorm(x: &CpuTensor, w: &CpuTensor, eps: f32) -> Result<CpuTensor> {
    check::rmsnorm(x.dims(), w.dims())?;
    let mut out = CpuTensor::zeros(x.rows, x.cols);
    for r in 0..x.rows {
        let row = x.row(r);
        let ms = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / x.cols as f64;
        let inv = 1.0 / (ms + eps as f64).sqrt();
        for c in 0..x.cols {
            out.data[r * x.cols + c] = (row[c] as f64 * inv * w.data[c] as f64) as f32;
        }
    }
    Ok(out)
}
