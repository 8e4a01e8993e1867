use super::{check_vec, CpuTensor};
use crate::ops::Act;
use anyhow::{ensure, Result};

fn same_shape(op: &str, a: &CpuTensor, b: &CpuTensor) -> Result<()> {
    ensure!(
        a.rows == b.rows && a.cols == b.cols,
        "{op}: shapes [{}, {}] and [{}, {}] differ",
        a.rows,
        a.cols,
        b.rows,
        b.cols
    );
    Ok(())
}

pub fn activation(x: &CpuTensor, act: Act) -> Result<CpuTensor> {
    let data = x
        .data
        .iter()
        .map(|&v| act.apply_f64(v as f64) as f32)
        .collect();
    CpuTensor::new(data, x.rows, x.cols)
}

pub fn silu_mul(gu: &CpuTensor) -> Result<CpuTensor> {
    ensure!(
        gu.cols % 2 == 0,
        "silu_mul: {} columns is not gate and up side by side",
        gu.cols
    );
    let i = gu.cols / 2;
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
    same_shape("residual", x, y)?;
    if let Some(s) = scale {
        check_vec("residual scale", s, x.cols)?;
    }
    let mut out = x.clone();
    for (i, o) in out.data.iter_mut().enumerate() {
        let s = scale.map_or(1.0, |s| s.data[i % x.cols]);
        *o += s * y.data[i];
    }
    Ok(out)
}

pub fn film(x: &CpuTensor, gamma: &CpuTensor, beta: &CpuTensor) -> Result<CpuTensor> {
    check_vec("film gamma", gamma, x.cols)?;
    check_vec("film beta", beta, x.cols)?;
    let mut out = x.clone();
    for (i, o) in out.data.iter_mut().enumerate() {
        let c = i % x.cols;
        *o = *o * (1.0 + gamma.data[c]) + beta.data[c];
    }
    Ok(out)
}
