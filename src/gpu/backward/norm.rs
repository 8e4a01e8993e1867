//! GPU backward of the normalisations. `backward/norm.wgsl` computes `dx` one workgroup per
//! row (a subgroup or workgroup reduction, as the forward) and leaves each row's statistics;
//! the per-channel gradients are column sums over rows: `backward/norm_params.wgsl` over blocks
//! of rows, then `backward/col_sum.wgsl` over the blocks, in a fixed order.

use super::pointwise::{col_sum_blocks, BLOCK};
use crate::gpu::kernels::u32_of;
use crate::gpu::params::NormParams;
use crate::gpu::{grid, GpuOps, GpuTensor};
use crate::ops::backward::{shapes, NormGrads};
use crate::ops::check::Dims;
use anyhow::Result;

/// How a row is summed: by one fixed-size subgroup where the adapter has one, else a 256-wide
/// workgroup tree (as the forward's `layernorm`).
fn reduce_defines(ops: &GpuOps) -> Vec<(&'static str, String)> {
    match ops.fixed_subgroup_size() {
        Some(sg) => vec![("SG_REDUCE", "1".into()), ("WG", sg.to_string())],
        None => vec![("SG_REDUCE", "0".into())],
    }
}

fn flag(on: bool) -> String {
    if on { "1" } else { "0" }.to_string()
}

/// Which normalisation: LayerNorm (optionally with FiLM's `b`, `γ`), or RMSNorm.
enum Kind<'a> {
    Layer,
    Film {
        b: &'a GpuTensor,
        gamma: &'a GpuTensor,
    },
    Rms,
}

fn backward(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuTensor,
    eps: f32,
    dy: &GpuTensor,
    want_params: bool,
    kind: Kind<'_>,
) -> Result<NormGrads<GpuTensor>> {
    let (rows, cols) = x.dims();
    u32_of(rows * cols, "elements")?;
    let rms = matches!(kind, Kind::Rms);
    let film = match kind {
        Kind::Film { b, gamma } => Some((b, gamma)),
        _ => None,
    };
    let dx = ops.alloc(rows, cols)?;
    let stats = ops.alloc(rows, 2)?;
    let params = NormParams {
        rows: rows as u32,
        cols: cols as u32,
        eps,
    };
    let mut defines = vec![("RMS", flag(rms)), ("FILM", flag(film.is_some()))];
    defines.extend(reduce_defines(ops));
    let mut binds = vec![x.read(), w.read(), dy.read(), dx.write(), stats.write()];
    binds.extend(film.map(|(_, g)| g.read()));
    ops.dispatch(
        "backward/norm",
        &defines,
        bytemuck::bytes_of(&params),
        &binds,
        grid(rows as u64),
    )?;
    let mut grads = NormGrads {
        dx,
        dw: None,
        db: None,
        dgamma: None,
        dbeta: None,
    };
    // The per-channel sums, in norm_params.wgsl's order: dw, db (not RMS), dγ, dβ.
    let mut wanted: Vec<&mut Option<GpuTensor>> = Vec::new();
    if want_params {
        wanted.push(&mut grads.dw);
        if !rms {
            wanted.push(&mut grads.db);
        }
    }
    if film.is_some() {
        wanted.push(&mut grads.dgamma);
        wanted.push(&mut grads.dbeta);
    }
    if wanted.is_empty() {
        return Ok(grads);
    }
    let nb = rows.div_ceil(BLOCK);
    let part = ops.alloc(wanted.len() * nb, cols)?;
    u32_of(part.rows * cols, "partial sums")?;
    let p = [rows as u32, cols as u32, BLOCK as u32, nb as u32];
    let defines = [
        ("PARAMS", flag(want_params)),
        ("RMS", flag(rms)),
        ("FILM", flag(film.is_some())),
    ];
    let mut binds = vec![x.read(), dy.read(), stats.read(), part.write()];
    if let Some((b, g)) = film {
        binds.extend([w.read(), b.read(), g.read()]);
    }
    ops.dispatch(
        "backward/norm_params",
        &defines,
        bytemuck::cast_slice(&p),
        &binds,
        [cols.div_ceil(256) as u32, nb as u32, 1],
    )?;
    for (s, slot) in wanted.into_iter().enumerate() {
        let out = ops.alloc(1, cols)?;
        col_sum_blocks(ops, &part, None, (nb, nb, s * nb), &out)?;
        *slot = Some(out);
    }
    Ok(grads)
}

pub fn layernorm_backward(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuTensor,
    eps: f32,
    dy: &GpuTensor,
    want_params: bool,
) -> Result<NormGrads<GpuTensor>> {
    shapes::layernorm(x.dims(), w.dims(), dy.dims())?;
    backward(ops, x, w, eps, dy, want_params, Kind::Layer)
}

#[allow(clippy::too_many_arguments)]
pub fn layernorm_film_backward(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuTensor,
    b: &GpuTensor,
    gamma: &GpuTensor,
    eps: f32,
    dy: &GpuTensor,
    want_params: bool,
) -> Result<NormGrads<GpuTensor>> {
    shapes::layernorm_film(x.dims(), w.dims(), b.dims(), gamma.dims(), dy.dims())?;
    backward(ops, x, w, eps, dy, want_params, Kind::Film { b, gamma })
}

pub fn rmsnorm_backward(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuTensor,
    eps: f32,
    dy: &GpuTensor,
    want_params: bool,
) -> Result<NormGrads<GpuTensor>> {
    shapes::rmsnorm(x.dims(), w.dims(), dy.dims())?;
    backward(ops, x, w, eps, dy, want_params, Kind::Rms)
}
