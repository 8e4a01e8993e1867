use super::{u32_of, weight_defines};
use crate::gpu::params::{LinearParams, PatchParams};
use crate::gpu::{grid, GpuOps, GpuTensor, GpuWeight};
use crate::ops::check::{self, Dims};
use crate::ops::Act;
use anyhow::{ensure, Result};

/// Rows of X up to which the matrix-vector kernel is used (its accumulator array size).
pub const MATVEC_MAX_M: usize = 8;

/// Outputs per thread of the register-blocked kernel along M and N: fixed by the shader's
/// vec4 accumulators. The workgroup shape and K step are tuned (`gpu::tune`).
const TILE_TM: u32 = 4;
const TILE_TN: u32 = 4;

struct Lora<'a> {
    t: &'a GpuTensor,
    b: &'a GpuWeight,
    scale: f32,
}

/// A residual add fused into the epilogue: `y = res + scale ⊙ y`.
struct Residual<'a> {
    res: &'a GpuTensor,
    scale: Option<&'a GpuTensor>,
}

/// The product with its epilogue; the callers have checked the shapes.
fn linear_impl(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    bias: Option<&GpuTensor>,
    act: Act,
    lora: Option<Lora<'_>>,
    residual: Option<Residual<'_>>,
) -> Result<GpuTensor> {
    let (m, k, n_total) = (x.rows, x.cols, w.rows);
    u32_of(m * k, "linear input elements")?;
    u32_of(m * n_total, "linear output elements")?;
    let y = ops.alloc(m, n_total)?;
    // CPU adapters run the barrier-free kernel for every M (with at most M rows per
    // invocation); GPUs the matrix-vector kernel for M <= 8 and the tiled one above.
    let direct = ops.linear_direct();
    let matvec = !direct && m <= MATVEC_MAX_M;
    let mut defines = weight_defines(ops, w.dtype);
    defines.push(("LORA", if lora.is_some() { "1" } else { "0" }.into()));
    defines.push((
        "RESIDUAL",
        if residual.is_some() { "1" } else { "0" }.into(),
    ));
    if residual.is_some() {
        // Bindings are numbered densely: the residual pair follows LoRA's when present.
        let first = if lora.is_some() { 7 } else { 5 };
        defines.push(("RES_BINDING", first.to_string()));
        defines.push(("RES_SCALE_BINDING", (first + 1).to_string()));
    }
    let tuning = ops.tuning();
    let (tm, tn) = (TILE_TM, TILE_TN);
    let (wx, wy, bk) = (tuning.tiled.wg_x, tuning.tiled.wg_y, tuning.tiled.bk);
    let direct_tm = tuning.direct_rows.min((m as u32).next_power_of_two());
    // With a fixed subgroup size the X loads are shared across the subgroup (one workgroup =
    // one subgroup), which needs whole quads and at least one row per lane.
    let shared_x = ops
        .fixed_subgroup_size()
        .filter(|&sg| direct && k % 4 == 0 && direct_tm >= sg && direct_tm % sg == 0);
    // The plain barrier-free kernel indexes its per-row arrays in a loop, which CPU adapters'
    // compilers only keep in registers up to ~16 rows; the subgroup kernel is unrolled.
    let direct_tm = if shared_x.is_some() {
        direct_tm
    } else {
        direct_tm.min(16)
    };
    if direct {
        defines.push(("TM", direct_tm.to_string()));
        defines.push(("QUAD_IO", if k % 4 == 0 { "1" } else { "0" }.into()));
        if let Some(sg) = shared_x {
            defines.push(("SG", sg.to_string()));
            defines.push(("XS", (direct_tm / sg).to_string()));
        }
    } else if matvec {
        defines.push((
            "SUBGROUPS",
            if ops.has(wgpu::Features::SUBGROUP) {
                "1"
            } else {
                "0"
            }
            .into(),
        ));
    } else {
        for (name, v) in [("WG_X", wx), ("WG_Y", wy), ("BK", bk)] {
            defines.push((name, v.to_string()));
        }
    }
    let kernel = if matvec {
        "linear_matvec"
    } else if shared_x.is_some() {
        "linear_direct_sg"
    } else if direct {
        "linear_direct"
    } else {
        "linear"
    };
    for chunk in &w.chunks {
        let params = LinearParams {
            m: m as u32,
            n: chunk.rows as u32,
            k: k as u32,
            n_total: n_total as u32,
            n_offset: chunk.row0 as u32,
            act: act.code(),
            has_bias: bias.is_some() as u32,
            lora_rank: lora.as_ref().map_or(0, |l| l.t.cols as u32),
            lora_scale: lora.as_ref().map_or(0.0, |l| l.scale),
            res_has_scale: residual.as_ref().is_some_and(|r| r.scale.is_some()) as u32,
        };
        let mut binds = vec![
            x.read(),
            chunk.read(),
            bias.map_or_else(|| ops.dummy(), |b| b.read()),
            y.write(),
        ];
        if let Some(l) = &lora {
            binds.push(l.t.read());
            binds.push(l.b.chunks[0].read());
        }
        if let Some(r) = &residual {
            binds.push(r.res.read());
            binds.push(r.scale.map_or_else(|| ops.dummy(), |s| s.read()));
        }
        let groups = if matvec {
            grid(chunk.rows as u64)
        } else if let Some(sg) = shared_x {
            // One subgroup of SG lanes, each TM×8 outputs.
            [
                (chunk.rows as u32).div_ceil(8 * sg),
                (m as u32).div_ceil(direct_tm),
                1,
            ]
        } else if direct {
            // 8×8 invocations of TM×8 outputs each.
            [
                (chunk.rows as u32).div_ceil(64),
                (m as u32).div_ceil(8 * direct_tm),
                1,
            ]
        } else {
            [
                (chunk.rows as u32).div_ceil(tn * wx),
                (m as u32).div_ceil(tm * wy),
                1,
            ]
        };
        ops.dispatch(
            kernel,
            &defines,
            bytemuck::bytes_of(&params),
            &binds,
            groups,
        )?;
    }
    Ok(y)
}

pub fn linear(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    b: Option<&GpuTensor>,
    act: Act,
) -> Result<GpuTensor> {
    check::linear(x.dims(), w.dims(), b.map(Dims::dims))?;
    linear_impl(ops, x, w, b, act, None, None)
}

/// `res + scale ⊙ (x·Wᵀ + b)` with the residual add in the product's epilogue.
pub fn linear_residual(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    b: Option<&GpuTensor>,
    res: &GpuTensor,
    scale: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    check::linear_residual(
        x.dims(),
        w.dims(),
        b.map(Dims::dims),
        res.dims(),
        scale.map(Dims::dims),
    )?;
    linear_impl(ops, x, w, b, Act::None, None, Some(Residual { res, scale }))
}

/// LoRA fused into the base product's epilogue: `T = x·Aᵀ` first (a small product), then one
/// pass over W that adds `s·T·Bᵀ` per output.
pub fn lora_linear(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    b: Option<&GpuTensor>,
    a: &GpuWeight,
    bm: &GpuWeight,
    scale: f32,
) -> Result<GpuTensor> {
    check::lora(x.dims(), w.dims(), b.map(Dims::dims), a.dims(), bm.dims())?;
    let r = a.rows;
    ensure!(r > 0, "lora_linear: rank 0");
    let t = linear_impl(ops, x, a, None, Act::None, None, None)?;
    // The fused epilogue reads B in W's dtype, at rank ≤ 64, from one binding. Otherwise
    // (training's f32 factors over a bf16 base, a larger rank): the base product, then
    // `y + s·(t·Bᵀ)` as a residual with the scale broadcast per channel.
    if bm.dtype != w.dtype || r > 64 || bm.chunks.len() != 1 {
        let y = linear_impl(ops, x, w, b, Act::None, None, None)?;
        let u = linear_impl(ops, &t, bm, None, Act::None, None, None)?;
        let s = crate::ops::Ops::upload(ops, &vec![scale; bm.rows], 1, bm.rows)?;
        return super::pointwise::residual(ops, &y, &u, Some(&s));
    }
    linear_impl(
        ops,
        x,
        w,
        b,
        Act::None,
        Some(Lora {
            t: &t,
            b: bm,
            scale,
        }),
        None,
    )
}

/// Patch gather (`patch_embed.wgsl`) followed by `linear` with the bias.
pub fn patch_embed(
    ops: &GpuOps,
    img: &GpuTensor,
    height: usize,
    width: usize,
    patch: usize,
    w: &GpuWeight,
    b: &GpuTensor,
) -> Result<GpuTensor> {
    check::patch_embed(img.dims(), height, width, patch, w.dims(), b.dims())?;
    let cols = patch_columns(ops, img, height, width, patch)?;
    linear(ops, &cols, w, Some(b), Act::None)
}

/// The image's patches as rows `[N, C·p·p]` (`patch_embed.wgsl`): the forward multiplies them
/// by W, the backward's dW is dyᵀ times them. Shapes are checked by the caller.
pub(crate) fn patch_columns(
    ops: &GpuOps,
    img: &GpuTensor,
    height: usize,
    width: usize,
    patch: usize,
) -> Result<GpuTensor> {
    let c = img.rows;
    let row_len = c * patch * patch;
    let (gh, gw) = (height / patch, width / patch);
    let cols = ops.alloc(gh * gw, row_len)?;
    let total = gh * gw * row_len;
    let params = PatchParams {
        channels: c as u32,
        height: height as u32,
        width: width as u32,
        patch_size: patch as u32,
        grid_w: gw as u32,
        row_len: row_len as u32,
        total: u32_of(total, "patch_embed elements")?,
    };
    ops.dispatch(
        "patch_embed",
        &[],
        bytemuck::bytes_of(&params),
        &[img.read(), cols.write()],
        grid(total.div_ceil(256) as u64),
    )?;
    Ok(cols)
}
