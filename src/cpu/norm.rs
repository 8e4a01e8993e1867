use super::par::{self, Cost};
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

/// LayerNorm of each row, then FiLM when `film` is given; rows are split over threads, each
/// row normalised in one.
fn layernorm_rows(
    x: &CpuTensor,
    w: &CpuTensor,
    b: &CpuTensor,
    film: Option<(&CpuTensor, &CpuTensor)>,
    eps: f32,
) -> CpuTensor {
    let cols = x.cols;
    let mut out = CpuTensor::zeros(x.rows, cols);
    par::for_rows2(
        &mut out.data,
        cols,
        &x.data,
        cols,
        Cost::Light,
        |_, ob, xb| {
            for (orow, row) in ob.chunks_exact_mut(cols).zip(xb.chunks_exact(cols)) {
                let (mean, rstd) = moments(row, eps);
                for c in 0..cols {
                    let h = (row[c] as f64 - mean) * rstd;
                    orow[c] = (h * w.data[c] as f64 + b.data[c] as f64) as f32;
                }
                if let Some((gamma, beta)) = film {
                    // The LayerNorm output is rounded to f32 first, as the unfused ops would.
                    for ((o, &g), &be) in orow.iter_mut().zip(&gamma.data).zip(&beta.data) {
                        *o = (*o as f64 * (1.0 + g as f64) + be as f64) as f32;
                    }
                }
            }
        },
    );
    out
}

/// `LN(x)·w + b` over each row (biased variance, as PyTorch).
pub fn layernorm(x: &CpuTensor, w: &CpuTensor, b: &CpuTensor, eps: f32) -> Result<CpuTensor> {
    check::layernorm(x.dims(), w.dims(), b.dims())?;
    Ok(layernorm_rows(x, w, b, None, eps))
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
    Ok(layernorm_rows(x, w, b, Some((gamma, beta)), eps))
}

/// Llama's RMSNorm: `x / sqrt(mean(x²) + eps) · w`.
pub fn rmsnorm(x: &CpuTensor, w: &CpuTensor, eps: f32) -> Result<CpuTensor> {
    check::rmsnorm(x.dims(), w.dims())?;
    let cols = x.cols;
    let mut out = CpuTensor::zeros(x.rows, cols);
    par::for_rows2(
        &mut out.data,
        cols,
        &x.data,
        cols,
        Cost::Light,
        |_, ob, xb| {
            for (orow, row) in ob.chunks_exact_mut(cols).zip(xb.chunks_exact(cols)) {
                let ms = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / cols as f64;
                let inv = 1.0 / (ms + eps as f64).sqrt();
                for c in 0..cols {
                    orow[c] = (row[c] as f64 * inv * w.data[c] as f64) as f32;
                }
            }
        },
    );
    Ok(out)
}
