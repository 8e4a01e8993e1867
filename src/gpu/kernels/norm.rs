use super::u32_of;
use crate::gpu::params::NormParams;
use crate::gpu::{grid, GpuOps, GpuTensor};
use crate::ops::check::{self, Dims};
use anyhow::Result;

/// LayerNorm, with TacFiLM's `(1 + γ)`, `β` fused in when `film` is given.
pub fn layernorm(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuTensor,
    b: &GpuTensor,
    film: Option<(&GpuTensor, &GpuTensor)>,
    eps: f32,
) -> Result<GpuTensor> {
    match film {
        Some((g, be)) => check::layernorm_film(x.dims(), w.dims(), b.dims(), g.dims(), be.dims()),
        None => check::layernorm(x.dims(), w.dims(), b.dims()),
    }?;
    let y = ops.alloc(x.rows, x.cols)?;
    let params = NormParams {
        rows: u32_of(x.rows, "rows")?,
        cols: u32_of(x.cols, "cols")?,
        eps,
    };
    let mut binds = vec![x.read(), w.read(), b.read(), y.write()];
    if let Some((g, be)) = film {
        binds.push(g.read());
        binds.push(be.read());
    }
    let mut defines = vec![("FILM", if film.is_some() { "1" } else { "0" }.to_string())];
    defines.extend(reduce_defines(ops));
    ops.dispatch(
        "layernorm",
        &defines,
        bytemuck::bytes_of(&params),
        &binds,
        grid(x.rows as u64),
    )?;
    Ok(y)
}

/// How a row is summed: by one fixed-size subgroup where the adapter has one (`SG_REDUCE`,
/// workgroup = subgroup), else a 256-wide workgroup tree through workgroup memory.
fn reduce_defines(ops: &GpuOps) -> Vec<(&'static str, String)> {
    match ops.fixed_subgroup_size() {
        Some(sg) => vec![("SG_REDUCE", "1".into()), ("WG", sg.to_string())],
        None => vec![("SG_REDUCE", "0".into())],
    }
}

pub fn rmsnorm(ops: &GpuOps, x: &GpuTensor, w: &GpuTensor, eps: f32) -> Result<GpuTensor> {
    check::rmsnorm(x.dims(), w.dims())?;
    let y = ops.alloc(x.rows, x.cols)?;
    let params = NormParams {
        rows: u32_of(x.rows, "rows")?,
        cols: u32_of(x.cols, "cols")?,
        eps,
    };
    ops.dispatch(
        "rmsnorm",
        &reduce_defines(ops),
        bytemuck::bytes_of(&params),
        &[x.read(), w.read(), y.write()],
        grid(x.rows as u64),
    )?;
    Ok(y)
}
