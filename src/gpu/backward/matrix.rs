//! GPU backward of the matrix ops (`linear`, `lora_linear`, `linear_residual`, `patch_embed`)
//! on two kernels in `shaders/backward/`:
//! - `matmul`: `C = α·A·B (+ C)`, A read through strides (so `dy` and `dyᵀ` are both an A
//!   without a transposed copy, optionally scaled per channel: LayerScale's `s ⊙ dy`), B a
//!   weight chunk read in place in its stored dtype or an f32 tensor; workgroup-tiled like the
//!   forward `linear.wgsl`. Every product of the backward is one: `dx = dy·W`, `dW = dyᵀ·x`,
//!   LoRA's `u = dy·B`, `dB = s·dyᵀ·t`, `dA = s·uᵀ·x`, `dx += s·u·A`, patch_embed's `dyᵀ·cols`.
//! - `linear_db`: column sums (`db = Σ_rows dy`, through a LayerScale `Σ_rows s ⊙ dy`, and
//!   `dscale = Σ_rows dy ⊙ y`).
//!
//! A weight split across bindings (`GpuWeight::chunks`) splits the reduction of `dy·W`: one
//! dispatch per chunk, each after the first adding to the output, in chunk order. The forward
//! kernels do the rest: `linear` for LoRA's `t = x·Aᵀ` and for `linear_residual`'s recomputed
//! branch, `patch_embed`'s gather for the patch rows.

use crate::dtype::DType;
use crate::gpu::kernels::{u32_of, weight_defines};
use crate::gpu::params::{ColSumParams, MatmulParams};
use crate::gpu::{grid, BindRef, GpuOps, GpuTensor, GpuWeight};
use crate::ops::backward::{shapes, LinearGrads, LinearResidualGrads, LinearWants, LoraGrads};
use crate::ops::check::Dims;
use crate::ops::{Act, Ops};
use anyhow::{ensure, Result};

/// The output tile of `matmul.wgsl` (64 × 64: 16 × 16 invocations of 4 × 4).
const TILE: usize = 64;

/// Which index of A a per-channel scale follows.
#[derive(Clone, Copy)]
enum ScaleBy {
    /// The output row `i` (`dW = (s ⊙ dy)ᵀ·x`: the scale of dW's row).
    Row,
    /// The reduction index `r` (`dx = (s ⊙ dy)·W`: the scale of W's row).
    Reduction,
}

/// The left operand of `matmul`: `A(i, r) = t[off + i·si + r·sr]`, times `s[i]` or `s[r]`.
#[derive(Clone, Copy)]
struct Lhs<'a> {
    t: &'a GpuTensor,
    off: usize,
    si: usize,
    sr: usize,
    scale: Option<(&'a GpuTensor, ScaleBy)>,
}

impl<'a> Lhs<'a> {
    /// `t [M, R]` itself.
    fn rows(t: &'a GpuTensor) -> Lhs<'a> {
        Lhs {
            t,
            off: 0,
            si: t.cols,
            sr: 1,
            scale: None,
        }
    }

    /// `tᵀ`: `t [R, M]` read as `[M, R]`.
    fn transposed(t: &'a GpuTensor) -> Lhs<'a> {
        Lhs {
            t,
            off: 0,
            si: 1,
            sr: t.cols,
            scale: None,
        }
    }

    fn scaled(self, s: Option<&'a GpuTensor>, by: ScaleBy) -> Lhs<'a> {
        Lhs {
            scale: s.map(|s| (s, by)),
            ..self
        }
    }
}

/// One dispatch of `matmul.wgsl`: `out [m, n] = alpha·A·B (+ out)` over `r`, reduction indices
/// `[r0, r0 + r)` of A against the `r` rows of `b` (`[r, n]` in `b_dtype`).
#[allow(clippy::too_many_arguments)]
fn matmul_block(
    ops: &GpuOps,
    a: Lhs<'_>,
    r0: usize,
    b: BindRef<'_>,
    b_dtype: DType,
    out: &GpuTensor,
    r: usize,
    alpha: f32,
    accumulate: bool,
) -> Result<()> {
    let (m, n) = (out.rows, out.cols);
    u32_of(a.t.rows * a.t.cols, "backward product operand elements")?;
    u32_of(r * n, "backward product weight block elements")?;
    u32_of(m * n, "backward product output elements")?;
    let (scale_mode, s_off, s) = match a.scale {
        None => (0, 0, ops.dummy()),
        Some((s, ScaleBy::Row)) => (1, 0, s.read()),
        Some((s, ScaleBy::Reduction)) => (2, r0, s.read()),
    };
    let params = MatmulParams {
        m: m as u32,
        n: n as u32,
        r: r as u32,
        a_off: u32_of(a.off + r0 * a.sr, "backward product offset")?,
        a_si: a.si as u32,
        a_sr: a.sr as u32,
        accumulate: accumulate as u32,
        alpha,
        scale_mode,
        s_off: s_off as u32,
    };
    ops.dispatch(
        "backward/matmul",
        &weight_defines(ops, b_dtype),
        bytemuck::bytes_of(&params),
        &[a.t.read(), b, s, out.write()],
        [
            u32_of(n.div_ceil(TILE), "backward product column tiles")?,
            u32_of(m.div_ceil(TILE), "backward product row tiles")?,
            1,
        ],
    )
}

/// `out (+)= alpha · A·W` with `W [R, n]` a weight read in place, chunk by chunk (each chunk a
/// block of the reduction, added in order).
fn times_weight(
    ops: &GpuOps,
    a: Lhs<'_>,
    w: &GpuWeight,
    out: &GpuTensor,
    alpha: f32,
    accumulate: bool,
) -> Result<()> {
    for (i, chunk) in w.chunks.iter().enumerate() {
        matmul_block(
            ops,
            a,
            chunk.row0,
            chunk.read(),
            w.dtype,
            out,
            chunk.rows,
            alpha,
            accumulate || i > 0,
        )?;
    }
    Ok(())
}

/// `alpha · A·B` with `B [R, n]` an f32 tensor: a new `[m, n]` tensor (a weight gradient).
fn times_tensor(
    ops: &GpuOps,
    a: Lhs<'_>,
    m: usize,
    b: &GpuTensor,
    alpha: f32,
) -> Result<GpuTensor> {
    let out = ops.alloc(m, b.cols)?;
    matmul_block(ops, a, 0, b.read(), DType::F32, &out, b.rows, alpha, false)?;
    Ok(out)
}

/// What `linear_db.wgsl` sums down the rows of `a`.
enum ColTerm<'a> {
    Plain,
    /// `a ⊙ b`, `b` of `a`'s shape.
    Times(&'a GpuTensor),
    /// `a ⊙ s` per column, `s [1, cols]`.
    PerColumn(&'a GpuTensor),
}

/// `[1, cols]`: the column sums of `a` (or of a product, see [`ColTerm`]).
fn col_sums(ops: &GpuOps, a: &GpuTensor, term: ColTerm<'_>) -> Result<GpuTensor> {
    u32_of(a.rows * a.cols, "column-sum elements")?;
    let out = ops.alloc(1, a.cols)?;
    let (mode, b) = match term {
        ColTerm::Plain => (0, ops.dummy()),
        ColTerm::Times(b) => (1, b.read()),
        ColTerm::PerColumn(s) => (2, s.read()),
    };
    let params = ColSumParams {
        rows: a.rows as u32,
        cols: a.cols as u32,
        mode,
    };
    ops.dispatch(
        "backward/linear_db",
        &[],
        bytemuck::bytes_of(&params),
        &[a.read(), b, out.write()],
        grid(a.cols.div_ceil(16) as u64),
    )?;
    Ok(out)
}

/// The gradients of `x·Wᵀ + b` from `dy` (times the LayerScale `scale` per column when given,
/// folded into the products' operand loads rather than materialised).
fn linear_grads(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    dy: &GpuTensor,
    scale: Option<&GpuTensor>,
    want: LinearWants,
) -> Result<LinearGrads<GpuTensor>> {
    let (m, k, n) = (x.rows, x.cols, w.rows);
    let dx = if want.dx {
        let dx = ops.alloc(m, k)?;
        let a = Lhs::rows(dy).scaled(scale, ScaleBy::Reduction);
        times_weight(ops, a, w, &dx, 1.0, false)?;
        Some(dx)
    } else {
        None
    };
    let dw = if want.dw {
        let a = Lhs::transposed(dy).scaled(scale, ScaleBy::Row);
        Some(times_tensor(ops, a, n, x, 1.0)?)
    } else {
        None
    };
    let db = if want.db {
        let term = scale.map_or(ColTerm::Plain, ColTerm::PerColumn);
        Some(col_sums(ops, dy, term)?)
    } else {
        None
    };
    Ok(LinearGrads { dx, dw, db })
}

pub fn linear_backward(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    dy: &GpuTensor,
    want: LinearWants,
) -> Result<LinearGrads<GpuTensor>> {
    shapes::linear(x.dims(), w.dims(), dy.dims())?;
    linear_grads(ops, x, w, dy, None, want)
}

/// `t = x·Aᵀ` (the forward's `linear`), `u = dy·B`; `dB = s·dyᵀ·t`, `dA = s·uᵀ·x`,
/// `dx = dy·W + s·u·A` (W and both factors read in place in their stored dtypes).
#[allow(clippy::too_many_arguments)]
pub fn lora_linear_backward(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    lora_a: &GpuWeight,
    lora_b: &GpuWeight,
    scale: f32,
    dy: &GpuTensor,
    want_dx: bool,
    want_dbias: bool,
) -> Result<LoraGrads<GpuTensor>> {
    shapes::lora(x.dims(), w.dims(), lora_a.dims(), lora_b.dims(), dy.dims())?;
    let (m, n, r) = (x.rows, w.rows, lora_a.rows);
    let t = ops.linear(x, lora_a, None, Act::None)?;
    let u = ops.alloc(m, r)?;
    times_weight(ops, Lhs::rows(dy), lora_b, &u, 1.0, false)?;
    let db_lora = times_tensor(ops, Lhs::transposed(dy), n, &t, scale)?;
    let da = times_tensor(ops, Lhs::transposed(&u), r, x, scale)?;
    let dx = if want_dx {
        let dx = ops.alloc(m, x.cols)?;
        times_weight(ops, Lhs::rows(dy), w, &dx, 1.0, false)?;
        times_weight(ops, Lhs::rows(&u), lora_a, &dx, scale, true)?;
        Some(dx)
    } else {
        None
    };
    let dbias = if want_dbias {
        Some(col_sums(ops, dy, ColTerm::Plain)?)
    } else {
        None
    };
    Ok(LoraGrads {
        dx,
        da,
        db_lora,
        dbias,
    })
}

/// The product's gradients from `s ⊙ dy`; `dscale = Σ_rows dy ⊙ (x·Wᵀ + b)` with the branch
/// recomputed by the forward's `linear`.
#[allow(clippy::too_many_arguments)]
pub fn linear_residual_backward(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    b: Option<&GpuTensor>,
    scale: Option<&GpuTensor>,
    dy: &GpuTensor,
    want: LinearWants,
    want_dscale: bool,
) -> Result<LinearResidualGrads<GpuTensor>> {
    shapes::linear_residual(
        x.dims(),
        w.dims(),
        b.map(Dims::dims),
        scale.map(Dims::dims),
        dy.dims(),
    )?;
    ensure!(
        !want_dscale || scale.is_some(),
        "linear_residual_backward: a LayerScale gradient without a LayerScale"
    );
    let lin = linear_grads(ops, x, w, dy, scale, want)?;
    let dscale = if want_dscale {
        let y = ops.linear(x, w, b, Act::None)?;
        Some(col_sums(ops, dy, ColTerm::Times(&y))?)
    } else {
        None
    };
    Ok(LinearResidualGrads {
        dx: lin.dx,
        dw: lin.dw,
        db: lin.db,
        dscale,
    })
}

/// The forward's patch gather (`patch_embed.wgsl`: one `[C·p·p]` row per patch in PyTorch's
/// `[C, p, p]` order), then `dW = dyᵀ·cols` and `db = Σ_rows dy`.
pub fn patch_embed_backward(
    ops: &GpuOps,
    img: &GpuTensor,
    height: usize,
    width: usize,
    patch: usize,
    w: &GpuWeight,
    dy: &GpuTensor,
) -> Result<(GpuTensor, GpuTensor)> {
    shapes::patch_embed(img.dims(), height, width, patch, w.dims(), dy.dims())?;
    let cols = crate::gpu::kernels::patch_columns(ops, img, height, width, patch)?;
    let dw = times_tensor(ops, Lhs::transposed(dy), w.rows, &cols, 1.0)?;
    let db = col_sums(ops, dy, ColTerm::Plain)?;
    Ok((dw, db))
}
