use super::{check_vec, same_shape, u32_of};
use crate::gpu::params::{ActParams, ChannelParams};
use crate::gpu::{grid, GpuOps, GpuTensor};
use crate::ops::Act;
use anyhow::Result;

fn groups(count: usize) -> [u32; 3] {
    grid(count.div_ceil(256) as u64)
}

pub fn activation(ops: &GpuOps, x: &GpuTensor, act: Act) -> Result<GpuTensor> {
    let count = x.rows * x.cols;
    let y = ops.alloc(x.rows, x.cols)?;
    let p = ActParams {
        count: u32_of(count, "elements")?,
        act: act.code(),
    };
    ops.dispatch(
        "activation",
        &[],
        bytemuck::bytes_of(&p),
        &[x.read(), y.write()],
        groups(count),
    )?;
    Ok(y)
}

pub fn silu_mul(ops: &GpuOps, gu: &GpuTensor) -> Result<GpuTensor> {
    anyhow::ensure!(
        gu.cols % 2 == 0,
        "silu_mul: {} columns is not gate and up side by side",
        gu.cols
    );
    let half = gu.cols / 2;
    let count = gu.rows * half;
    let y = ops.alloc(gu.rows, half)?;
    let p = [u32_of(count, "elements")?, half as u32];
    ops.dispatch(
        "silu_mul",
        &[],
        bytemuck::cast_slice(&p),
        &[gu.read(), y.write()],
        groups(count),
    )?;
    Ok(y)
}

pub fn residual(
    ops: &GpuOps,
    x: &GpuTensor,
    y: &GpuTensor,
    scale: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    same_shape("residual", x, y)?;
    if let Some(s) = scale {
        check_vec("residual scale", s, x.cols)?;
    }
    let count = x.rows * x.cols;
    let out = ops.alloc(x.rows, x.cols)?;
    let p = ChannelParams {
        count: u32_of(count, "elements")?,
        cols: x.cols as u32,
        has_scale: scale.is_some() as u32,
    };
    let s = scale.map_or_else(|| ops.dummy(), |s| s.read());
    ops.dispatch(
        "residual",
        &[],
        bytemuck::bytes_of(&p),
        &[x.read(), y.read(), s, out.write()],
        groups(count),
    )?;
    Ok(out)
}

pub fn film(ops: &GpuOps, x: &GpuTensor, gamma: &GpuTensor, beta: &GpuTensor) -> Result<GpuTensor> {
    check_vec("film gamma", gamma, x.cols)?;
    check_vec("film beta", beta, x.cols)?;
    let count = x.rows * x.cols;
    let y = ops.alloc(x.rows, x.cols)?;
    let p = [u32_of(count, "elements")?, x.cols as u32];
    ops.dispatch(
        "film",
        &[],
        bytemuck::cast_slice(&p),
        &[x.read(), gamma.read(), beta.read(), y.write()],
        groups(count),
    )?;
    Ok(y)
}
