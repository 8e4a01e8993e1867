use super::u32_of;
use crate::gpu::params::{ActParams, ChannelParams};
use crate::gpu::{grid, GpuOps, GpuTensor};
use crate::ops::check::{self, Dims};
use crate::ops::Act;
use anyhow::Result;

fn groups(count: usize) -> [u32; 3] {
    grid(count.div_ceil(256) as u64)
}

pub fn activation(ops: &GpuOps, x: &GpuTensor, act: Act) -> Result<GpuTensor> {
    check::activation(x.dims())?;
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
    let (_, half) = check::silu_mul(gu.dims())?;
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
    check::residual(x.dims(), y.dims(), scale.map(Dims::dims))?;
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
    check::film(x.dims(), gamma.dims(), beta.dims())?;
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
