use super::{CpuTensor, CpuWeight};
use crate::ops::check::{self, Dims};
use crate::ops::Act;
use anyhow::Result;
use faer::{linalg::matmul::matmul, Accum, MatMut, MatRef, Par};

/// Rows of a weight widened to f32 at a time: bounds the scratch memory for 16-bit weights.
const ROW_BLOCK: usize = 512;

/// `out[:, n0..n0+nb] (+)= x · w[n0..n0+nb]ᵀ`, the weight widened one row block at a time.
fn matmul_wt(x: &CpuTensor, w: &CpuWeight, out: &mut [f32], n_total: usize, accum: bool) {
    let (m, k) = (x.rows, x.cols);
    let xm = MatRef::from_row_major_slice(&x.data, m, k);
    let mut om = MatMut::from_row_major_slice_mut(out, m, n_total);
    let mut n0 = 0;
    while n0 < w.rows {
        let nb = ROW_BLOCK.min(w.rows - n0);
        let block = w.rows_f32(n0, nb);
        let wb = MatRef::from_row_major_slice(&block, nb, k);
        let dst = om.as_mut().submatrix_mut(0, n0, m, nb);
        let mode = if accum { Accum::Add } else { Accum::Replace };
        matmul(dst, mode, xm, wb.transpose(), 1.0f32, Par::rayon(0));
        n0 += nb;
    }
}

fn epilogue(out: &mut [f32], n: usize, b: Option<&CpuTensor>, act: Act) {
    for row in out.chunks_exact_mut(n) {
        if let Some(b) = b {
            for (o, bv) in row.iter_mut().zip(&b.data) {
                *o += bv;
            }
        }
        if act != Act::None {
            for o in row.iter_mut() {
                *o = act.apply_f64(*o as f64) as f32;
            }
        }
    }
}

/// `act(x·Wᵀ + b)`.
pub fn linear(x: &CpuTensor, w: &CpuWeight, b: Option<&CpuTensor>, act: Act) -> Result<CpuTensor> {
    check::linear(x.dims(), w.dims(), b.map(Dims::dims))?;
    let mut out = vec![0.0f32; x.rows * w.rows];
    matmul_wt(x, w, &mut out, w.rows, false);
    epilogue(&mut out, w.rows, b, act);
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
    let mut t = vec![0.0f32; x.rows * r];
    matmul_wt(x, a, &mut t, r, false);
    for v in &mut t {
        *v *= scale;
    }
    let t = CpuTensor::new(t, x.rows, r)?;
    let mut out = vec![0.0f32; x.rows * w.rows];
    matmul_wt(x, w, &mut out, w.rows, false);
    matmul_wt(&t, bm, &mut out, w.rows, true);
    epilogue(&mut out, w.rows, b, Act::None);
    CpuTensor::new(out, x.rows, w.rows)
}

/// Gather non-overlapping patches into rows `[C·p·p]` in PyTorch's `[C, p, p]` order; the
/// shapes are those `check::patch_embed` accepts.
fn im2col(img: &CpuTensor, height: usize, width: usize, patch: usize) -> Result<CpuTensor> {
    let c = img.rows;
    let (gh, gw) = (height / patch, width / patch);
    let kk = c * patch * patch;
    let mut cols = vec![0.0f32; gh * gw * kk];
    for py in 0..gh {
        for px in 0..gw {
            let row = &mut cols[(py * gw + px) * kk..][..kk];
            for ch in 0..c {
                for dy in 0..patch {
                    for dx in 0..patch {
                        let src = ch * height * width + (py * patch + dy) * width + px * patch + dx;
                        row[(ch * patch + dy) * patch + dx] = img.data[src];
                    }
                }
            }
        }
    }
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
    let cols = im2col(img, height, width, patch)?;
    linear(&cols, w, Some(b), Act::None)
}
