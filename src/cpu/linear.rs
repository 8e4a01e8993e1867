use super::par::{self, Cost};
use super::{fastmath, pool, profile, CpuTensor, CpuWeight};
use crate::ops::check::{self, Dims};
use crate::ops::Act;
use anyhow::Result;
use faer::{linalg::matmul::matmul, Accum, MatMut, MatRef, Par};

/// Rows of a packed weight widened to f32 at a time: bounds the scratch memory for 16-bit
/// weights that are not kept widened.
const ROW_BLOCK: usize = 512;

/// All of rayon's threads for faer's products.
fn faer_par() -> Par {
    Par::rayon(par::threads())
}

/// `out (+)= x · wᵀ`, `out [m, w.rows]`: one product when the weight is kept widened, else one
/// per block of rows widened into a scratch buffer that is reused.
fn matmul_wt(x: &CpuTensor, w: &CpuWeight, out: &mut [f32], accum: bool) {
    let (m, k, n) = (x.rows, x.cols, w.rows);
    let xm = MatRef::from_row_major_slice(&x.data, m, k);
    let mut om = MatMut::from_row_major_slice_mut(out, m, n);
    let mode = if accum { Accum::Add } else { Accum::Replace };
    if k == 0 && !accum {
        // An empty sum: `out` may hold a reused buffer's values, which Replace must not keep.
        out.fill(0.0);
        return;
    }
    let _t = profile::part("· product (faer)");
    if let Some(wide) = w.wide() {
        let wm = MatRef::from_row_major_slice(wide, n, k);
        matmul(om, mode, xm, wm.transpose(), 1.0f32, faer_par());
        // A product small enough for faer to run on this thread leaves it with dirty vector
        // registers (see `par::clean_simd_state`).
        par::clean_simd_state();
        return;
    }
    let mut block = pool::uninit(ROW_BLOCK.min(n) * k);
    let mut n0 = 0;
    while n0 < n {
        let nb = ROW_BLOCK.min(n - n0);
        let block = &mut block[..nb * k];
        w.rows_f32_into(n0, block);
        let wb = MatRef::from_row_major_slice(block, nb, k);
        let dst = om.as_mut().submatrix_mut(0, n0, m, nb);
        matmul(dst, mode, xm, wb.transpose(), 1.0f32, faer_par());
        par::clean_simd_state();
        n0 += nb;
    }
    pool::recycle(block);
}

/// The epilogue applied to each `n`-wide row of `out` in place: `+ b`, then `act`, then
/// `res + s ⊙ (…)` when a residual is given. Rows are split over threads; each value's
/// arithmetic is the unfused ops' (`linear` then `residual`), so fusing changes no bit.
fn epilogue(
    out: &mut [f32],
    n: usize,
    b: Option<&CpuTensor>,
    act: Act,
    res: Option<(&CpuTensor, Option<&CpuTensor>)>,
) {
    if b.is_none() && act == Act::None && res.is_none() {
        return;
    }
    let _t = profile::part(match (act, res.is_some()) {
        (Act::None, false) => "· bias",
        (Act::None, true) => "· bias + residual",
        _ => "· bias + activation",
    });
    let cost = if act == Act::None || act == Act::Relu {
        Cost::Light
    } else {
        Cost::Heavy
    };
    par::for_rows(out, n, cost, |r0, block| {
        for (i, row) in block.chunks_exact_mut(n).enumerate() {
            if let Some(b) = b {
                for (o, bv) in row.iter_mut().zip(&b.data) {
                    *o += bv;
                }
            }
            fastmath::act_in_place(row, act);
            if let Some((res, scale)) = res {
                let rrow = res.row(r0 + i);
                match scale {
                    Some(s) => {
                        for ((o, &r), &sv) in row.iter_mut().zip(rrow).zip(&s.data) {
                            *o = r + sv * *o;
                        }
                    }
                    None => {
                        for (o, &r) in row.iter_mut().zip(rrow) {
                            *o = r + 1.0 * *o;
                        }
                    }
                }
            }
        }
    });
}

/// `act(x·Wᵀ + b)`.
pub fn linear(x: &CpuTensor, w: &CpuWeight, b: Option<&CpuTensor>, act: Act) -> Result<CpuTensor> {
    check::linear(x.dims(), w.dims(), b.map(Dims::dims))?;
    let mut out = pool::uninit(x.rows * w.rows);
    matmul_wt(x, w, &mut out, false);
    epilogue(&mut out, w.rows, b, act, None);
    CpuTensor::new(out, x.rows, w.rows)
}

/// `res + s ⊙ (x·Wᵀ + b)`, the same values as `linear` then `residual` without the
/// intermediate tensor.
pub fn linear_residual(
    x: &CpuTensor,
    w: &CpuWeight,
    b: Option<&CpuTensor>,
    res: &CpuTensor,
    scale: Option<&CpuTensor>,
) -> Result<CpuTensor> {
    check::linear_residual(
        x.dims(),
        w.dims(),
        b.map(Dims::dims),
        res.dims(),
        scale.map(Dims::dims),
    )?;
    let mut out = pool::uninit(x.rows * w.rows);
    matmul_wt(x, w, &mut out, false);
    epilogue(&mut out, w.rows, b, Act::None, Some((res, scale)));
    CpuTensor::new(out, x.rows, w.rows)
}

/// `x·Wᵀ + b + s·(x·Aᵀ)·Bᵀ`.
pub fn lora_linear(
    x: &CpuTensor,
    w: &CpuWeight,
    b: Option<&CpuTensor>,
    a: &CpuWeight,
    bm: &CpuWeight,
    scale: f32,
) -> Result<CpuTensor> {
    check::lora(x.dims(), w.dims(), b.map(Dims::dims), a.dims(), bm.dims())?;
    let r = a.rows;
    let mut t = pool::uninit(x.rows * r);
    matmul_wt(x, a, &mut t, false);
    for v in &mut t {
        *v *= scale;
    }
    let t = CpuTensor::new(t, x.rows, r)?;
    let mut out = pool::uninit(x.rows * w.rows);
    matmul_wt(x, w, &mut out, false);
    matmul_wt(&t, bm, &mut out, true);
    epilogue(&mut out, w.rows, b, Act::None, None);
    CpuTensor::new(out, x.rows, w.rows)
}

/// Gather non-overlapping patches into rows `[C·p·p]` in PyTorch's `[C, p, p]` order; the
/// shapes are those `check::patch_embed` accepts. Patches are split over threads.
fn im2col(img: &CpuTensor, height: usize, width: usize, patch: usize) -> Result<CpuTensor> {
    let c = img.rows;
    let (gh, gw) = (height / patch, width / patch);
    let kk = c * patch * patch;
    let mut cols = pool::uninit(gh * gw * kk);
    par::for_rows(&mut cols, kk, Cost::Light, |p0, block| {
        for (i, row) in block.chunks_exact_mut(kk).enumerate() {
            let (py, px) = ((p0 + i) / gw, (p0 + i) % gw);
            for ch in 0..c {
                for dy in 0..patch {
                    let src = ch * height * width + (py * patch + dy) * width + px * patch;
                    let dst = (ch * patch + dy) * patch;
                    row[dst..dst + patch].copy_from_slice(&img.data[src..src + patch]);
                }
            }
        }
    });
    CpuTensor::new(cols, gh * gw, kk)
}

/// Conv2d with kernel = stride = patch, as im2col followed by `linear`.
pub fn patch_embed(
    img: &CpuTensor,
    height: usize,
    width: usize,
    patch: usize,
    w: &CpuWeight,
    b: &CpuTensor,
) -> Result<CpuTensor> {
    check::patch_embed(img.dims(), height, width, patch, w.dims(), b.dims())?;
    let cols = {
        let _t = profile::part("· im2col");
        im2col(img, height, width, patch)?
    };
    linear(&cols, w, Some(b), Act::None)
}
