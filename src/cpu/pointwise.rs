use super::CpuTensor;
use crate::ops::check::{self, Dims};
use crate::ops::Act;
use anyhow::Result;

pub fn activation(x: &CpuTensor, act: Act) -> Result<CpuTensor> {
    check::activation(x.dims())?;
    let data = x
        .data
        .iter()
        .map(|&v| act.apply_f64(v as f64) as f32)
        .collect();
    CpuTensor::new(data, x.rows, x.cols)
}

pub fn silu_mul(gu: &CpuTensor) -> Result<CpuTensor> {
    let (_, i) = check::silu_mul(gu.dims())?;
    let mut data = Vec::with_capacity(gu.rows * i);
    for row in gu.data.chunks_exact(gu.cols) {
        let (g, u) = row.split_at(i);
        data.extend(
            g.iter()
                .zip(u)
                .map(|(&g, &u)| (Act::Silu.apply_f64(g as f64) * u as f64) as f32),
        );
    }
    CpuTensor::new(data, gu.rows, i)
}

pub fn residual(x: &CpuTensor, y: &CpuTensor, scale: Option<&CpuTensor>) -> Result<CpuTensor> {
    check::residual(x.dims(), y.dims(), scale.map(Dims::dims))?;
    let mut out = x.clone();
    for (i, o) in out.data.iter_mut().enumerate() {
        let s = scale.map_or(1.0, |s| s.data[i % x.cols]);
        *o += s * y.data[i];
    }
    Ok(out)
}

pub fn film(x: &CpuTensor, gamma: &CpuTensor, beta: &CpuTensor) -> Result<CpuTensor> {
    check::film(x.dims(), gamma.dims(), beta.dims())?;
    let mut out = x.clone();
    for (i, o) in out.data.iter_mut().enumerate() {
        let c = i % x.cols;
        *o = *o * (1.0 + gamma.data[c]) + beta.data[c];
    }
    Ok(out)
}
