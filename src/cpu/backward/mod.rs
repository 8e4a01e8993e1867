//! The CPU reference of the backward op contract ([`crate::ops::backward::Backward`]):
//! plain Rust with faer products, f32 tensors as the forward, row reductions accumulated in
//! f64.
//!
//! Every output element's reduction runs in one thread in a fixed order (column sums walk the
//! rows in order; attention's `dK`/`dV` are summed over query blocks one after the other by the
//! task that owns their kv head; the products are faer's, which split work over output blocks),
//! so results do not depend on the thread count: a test checks that.
//!
//! What is here: the backward of `linear`, `lora_linear` (the frozen base read in its stored
//! dtype one row block at a time), `linear_residual` with LayerScale, `patch_embed` (its
//! parameters), `layernorm`, `layernorm_film`, `rmsnorm`, `attention` (flash-attention style:
//! recomputed from saved row max/sum statistics one block of [`QUERY_BLOCK`] queries at a
//! time), `rope`, every [`Act`], `silu_mul`, `residual`, `film`, `mean_tokens`, the concats,
//! `slice_tokens` and `gather_rows`; the L1 loss, AdamW, global-norm clipping and gradient
//! accumulation. The tests below check each against central finite differences of small f64
//! forwards written from `model.md`, and check that a deliberately broken backward fails them.
//!
//! The GPU kernels (`crate::gpu::backward`) are checked against these by the backward parity
//! suite (`crate::parity::backward`).

use super::{par, pool, CpuOps, CpuTensor, CpuWeight};
use crate::dtype::DType;
use crate::ops::backward::{
    shapes, AdamW, AttnGrads, Backward, FilmGrads, L1Loss, LinearGrads, LinearResidualGrads,
    LinearWants, LoraGrads, NormGrads, ResidualGrads,
};
use crate::ops::check::Dims;
use crate::ops::{rope_table, Act, AttnParams, HostWeight, Ops, RopeParams};
use anyhow::{ensure, Result};
use faer::{linalg::matmul::matmul, Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Rows of a frozen weight widened to f32 at a time (as the forward's `linear`).
const ROW_BLOCK: usize = 512;

/// Queries whose scores attention's backward (and its forward with statistics) hold at once,
/// per head.
pub const QUERY_BLOCK: usize = 64;

// ---- a test-only hook that breaks one op's backward (the mutation check) -------------------

#[cfg(test)]
thread_local! {
    static BROKEN: std::cell::Cell<Option<&'static str>> = const { std::cell::Cell::new(None) };
}

/// Whether the tests asked `op`'s backward to compute a wrong gradient (read on the calling
/// thread, at the op's entry). Always false outside tests.
fn broken(op: &str) -> bool {
    #[cfg(test)]
    {
        BROKEN.with(|b| b.get() == Some(op))
    }
    #[cfg(not(test))]
    {
        let _ = op;
        false
    }
}

// ---- helpers -------------------------------------------------------------------------------

mod attention;
mod products;

use attention::*;
use products::*;

/// `out[r][c] = f(src[r][c], s[c])` over rows of `cols` values, in a pooled buffer, rows split
/// over threads (each value is its own: the split changes no bit).
fn per_column(src: &[f32], cols: usize, s: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    let mut out = pool::uninit(src.len());
    crate::cpu::par::for_rows2(
        &mut out,
        cols,
        src,
        cols,
        crate::cpu::par::Cost::Light,
        |_, o, x| {
            for (orow, xrow) in o.chunks_exact_mut(cols).zip(x.chunks_exact(cols)) {
                for ((ov, &xv), &sv) in orow.iter_mut().zip(xrow).zip(s) {
                    *ov = f(xv, sv);
                }
            }
        },
    );
    out
}

fn tensor(data: Vec<f32>, rows: usize, cols: usize) -> CpuTensor {
    debug_assert_eq!(data.len(), rows * cols);
    CpuTensor { rows, cols, data }
}

/// Mean and `1/σ` of a LayerNorm row, as the forward computes them (f64, biased variance).
fn ln_moments(row: &[f32], eps: f32) -> (f64, f64) {
    let n = row.len() as f64;
    let mean = row.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean, 1.0 / (var + eps as f64).sqrt())
}

/// `1/rms` of an RMSNorm row.
fn rms_inv(row: &[f32], eps: f32) -> f64 {
    let ms = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / row.len() as f64;
    1.0 / (ms + eps as f64).sqrt()
}

/// The derivative of an activation at `x`, in f64 (the forward's definitions in
/// [`Act::apply_f64`]). ReLU's derivative at 0 is 0, as PyTorch's.
pub fn act_derivative_f64(act: Act, x: f64) -> f64 {
    match act {
        Act::None => 1.0,
        Act::Gelu => {
            let cdf = 0.5 * (1.0 + libm::erf(x / std::f64::consts::SQRT_2));
            let pdf = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
            cdf + x * pdf
        }
        Act::GeluTanh => {
            let c = (2.0 / std::f64::consts::PI).sqrt();
            let t = (c * (x + 0.044715 * x * x * x)).tanh();
            0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * x * x)
        }
        Act::Relu => {
            if x > 0.0 {
                1.0
            } else {
                0.0
            }
        }
        Act::Silu => {
            let s = 1.0 / (1.0 + (-x).exp());
            s * (1.0 + x * (1.0 - s))
        }
    }
}

/// `[C·p·p]`-long patch rows in PyTorch's `[C, p, p]` order (the forward's im2col); `swap`
/// exchanges the two in-patch axes (the mutation check's broken gradient).
fn im2col(img: &CpuTensor, height: usize, width: usize, patch: usize, swap: bool) -> Vec<f32> {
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
                        let (sy, sx) = if swap { (dx, dy) } else { (dy, dx) };
                        let src = ch * height * width + (py * patch + sy) * width + px * patch + sx;
                        row[(ch * patch + dy) * patch + dx] = img.data[src];
                    }
                }
            }
        }
    }
    cols
}

/// The gradients of a linear product from `g`, the gradient of `x·Wᵀ + b`.
fn linear_grads(
    x: &CpuTensor,
    w: &CpuWeight,
    g: &[f32],
    want: LinearWants,
    flip_dx: bool,
) -> LinearGrads<CpuTensor> {
    let (m, k, n) = (x.rows, x.cols, w.rows);
    let dx = want.dx.then(|| {
        let mut dx = pool::uninit(m * k);
        dy_times_w(g, m, w, &mut dx, false);
        if flip_dx {
            dx.iter_mut().for_each(|v| *v = -*v);
        }
        tensor(dx, m, k)
    });
    let dw = want
        .dw
        .then(|| tensor(at_b(g, &x.data, m, n, k, 1.0), n, k));
    let db = want.db.then(|| tensor(col_sums(g, n), 1, n));
    LinearGrads { dx, dw, db }
}

impl Backward for CpuOps {
    fn weight_from_tensor(&self, t: &CpuTensor) -> Result<CpuWeight> {
        self.upload_weight(&HostWeight::from_f32(DType::F32, t.rows, t.cols, &t.data))
    }

    fn zeros(&self, rows: usize, cols: usize) -> Result<CpuTensor> {
        let n = rows
            .checked_mul(cols)
            .ok_or_else(|| anyhow::anyhow!("zeros: [{rows}, {cols}] overflows"))?;
        Ok(tensor(pool::zeroed(n), rows, cols))
    }

    fn accumulate(&self, acc: &mut CpuTensor, g: &CpuTensor) -> Result<()> {
        let _t = self.prof("accumulate");
        shapes::accumulate(acc.dims(), g.dims())?;
        // The mutation check's broken accumulation keeps only the last micro-batch.
        let bad = broken("accumulate");
        acc.data
            .iter_mut()
            .zip(&g.data)
            .for_each(|(a, &v)| *a = if bad { v } else { *a + v });
        Ok(())
    }

    fn scale_in_place(&self, t: &mut CpuTensor, s: f32) -> Result<()> {
        t.data.iter_mut().for_each(|v| *v *= s);
        Ok(())
    }

    fn sum_squares(&self, grads: &[&CpuTensor]) -> Result<f64> {
        let _t = self.prof("sum_squares");
        // The mutation check's broken norm sums magnitudes instead of squares.
        let bad = broken("clip_grad_norm");
        Ok(grads
            .iter()
            .flat_map(|g| g.data.iter())
            .map(|&v| {
                if bad {
                    (v as f64).abs()
                } else {
                    (v as f64).powi(2)
                }
            })
            .sum())
    }

    fn adamw(
        &self,
        p: &mut CpuTensor,
        g: &CpuTensor,
        m: &mut CpuTensor,
        v: &mut CpuTensor,
        step: u64,
        hp: &AdamW,
    ) -> Result<()> {
        let _t = self.prof("adamw");
        shapes::adamw(p.dims(), g.dims(), m.dims(), v.dims(), step)?;
        let t = step.min(i32::MAX as u64) as i32;
        let (bc1, bc2) = if broken("adamw") {
            (1.0, 1.0)
        } else {
            (1.0 - hp.beta1.powi(t), 1.0 - hp.beta2.powi(t))
        };
        let step_size = hp.lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        let decay = 1.0 - hp.lr * hp.weight_decay;
        // Each value's update is its own: blocks of values split over threads change no bit.
        // (`par::run`, not a rayon iterator: its tasks clear the vector registers a product
        // left dirty, without which this scalar f64 loop runs several times slower.)
        const BLOCK: usize = 1 << 15;
        let n = p.data.len();
        let (ps, ms, vs) = (
            par::SharedMut::new(&mut p.data),
            par::SharedMut::new(&mut m.data),
            par::SharedMut::new(&mut v.data),
        );
        par::run(n.div_ceil(BLOCK), |i| {
            let (s, len) = (i * BLOCK, BLOCK.min(n - i * BLOCK));
            // SAFETY: task `i` alone has values [s, s + len) of the three buffers, which
            // outlive `run`.
            let (pb, mb, vb) = unsafe { (ps.slice(s, len), ms.slice(s, len), vs.slice(s, len)) };
            for (((pi, &gi), mi), vi) in pb.iter_mut().zip(&g.data[s..s + len]).zip(mb).zip(vb) {
                let gi = gi as f64;
                // The moments are stored (and then read) in f32, as torch's.
                *mi = (hp.beta1 * *mi as f64 + (1.0 - hp.beta1) * gi) as f32;
                *vi = (hp.beta2 * *vi as f64 + (1.0 - hp.beta2) * gi * gi) as f32;
                let denom = (*vi as f64).sqrt() / bc2_sqrt + hp.eps;
                *pi = (*pi as f64 * decay - step_size * *mi as f64 / denom) as f32;
            }
        });
        Ok(())
    }

    fn l1_loss(
        &self,
        pred: &CpuTensor,
        target: &CpuTensor,
        grad_scale: f32,
    ) -> Result<L1Loss<CpuTensor>> {
        let _t = self.prof("l1_loss");
        shapes::l1_loss(pred.dims(), target.dims())?;
        // The mutation check's broken loss averages over rows only (sums the action dims).
        let n = if broken("l1_loss") {
            pred.rows
        } else {
            pred.rows * pred.cols
        } as f64;
        let s = grad_scale as f64;
        let mut sum = 0.0f64;
        let mut dpred = Vec::with_capacity(pred.data.len());
        for (&a, &b) in pred.data.iter().zip(&target.data) {
            let d = a as f64 - b as f64;
            sum += d.abs();
            let sign = if d > 0.0 {
                1.0
            } else if d < 0.0 {
                -1.0
            } else {
                0.0
            };
            dpred.push((s * sign / n) as f32);
        }
        Ok(L1Loss {
            loss: tensor(vec![(s * sum / n) as f32], 1, 1),
            dpred: tensor(dpred, pred.rows, pred.cols),
        })
    }

    fn linear_backward(
        &self,
        x: &CpuTensor,
        w: &CpuWeight,
        dy: &CpuTensor,
        want: LinearWants,
    ) -> Result<LinearGrads<CpuTensor>> {
        let _t = self.prof("linear_backward");
        shapes::linear(x.dims(), w.dims(), dy.dims())?;
        Ok(linear_grads(x, w, &dy.data, want, broken("linear")))
    }

    fn lora_linear_backward(
        &self,
        x: &CpuTensor,
        w: &CpuWeight,
        a: &CpuWeight,
        bm: &CpuWeight,
        scale: f32,
        dy: &CpuTensor,
        want_dx: bool,
        want_dbias: bool,
    ) -> Result<LoraGrads<CpuTensor>> {
        let _t = self.prof("lora_linear_backward");
        shapes::lora(x.dims(), w.dims(), a.dims(), bm.dims(), dy.dims())?;
        let (m, k, n, r) = (x.rows, x.cols, w.rows, a.rows);
        // The factors are small (rank r): widened whole. The base W is not.
        let a32 = a.rows_f32(0, r);
        let b32 = bm.rows_f32(0, n);
        let mut t = pool::uninit(m * r);
        a_bt(&x.data, &a32, m, k, r, 1.0, &mut t, false);
        let mut u = pool::uninit(m * r);
        a_b(&dy.data, &b32, m, n, r, 1.0, &mut u, false);
        let db_lora = tensor(at_b(&dy.data, &t, m, n, r, scale), n, r);
        let da = tensor(at_b(&u, &x.data, m, r, k, scale), r, k);
        let dx = want_dx.then(|| {
            let mut dx = pool::uninit(m * k);
            dy_times_w(&dy.data, m, w, &mut dx, false);
            // The mutation check's broken gradient drops the adapter's path to x.
            if !broken("lora_linear") {
                a_b(&u, &a32, m, r, k, scale, &mut dx, true);
            }
            tensor(dx, m, k)
        });
        let dbias = want_dbias.then(|| tensor(col_sums(&dy.data, n), 1, n));
        pool::recycle(t);
        pool::recycle(u);
        Ok(LoraGrads {
            dx,
            da,
            db_lora,
            dbias,
        })
    }

    fn linear_residual_backward(
        &self,
        x: &CpuTensor,
        w: &CpuWeight,
        b: Option<&CpuTensor>,
        scale: Option<&CpuTensor>,
        dy: &CpuTensor,
        want: LinearWants,
        want_dscale: bool,
    ) -> Result<LinearResidualGrads<CpuTensor>> {
        let _t = self.prof("linear_residual_backward");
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
        let n = w.rows;
        let g: Vec<f32> = match scale {
            // The mutation check's broken gradient forgets the LayerScale on the branch.
            Some(s) if !broken("linear_residual") => per_column(&dy.data, n, &s.data, |d, s| d * s),
            _ => pool::copied(&dy.data),
        };
        let lin = linear_grads(x, w, &g, want, false);
        pool::recycle(g);
        let dscale = if want_dscale {
            let y = super::linear(x, w, b, Act::None)?;
            Some(tensor(col_sums_prod(&dy.data, &y.data, n), 1, n))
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

    fn patch_embed_backward(
        &self,
        img: &CpuTensor,
        height: usize,
        width: usize,
        patch: usize,
        w: &CpuWeight,
        dy: &CpuTensor,
    ) -> Result<(CpuTensor, CpuTensor)> {
        let _t = self.prof("patch_embed_backward");
        shapes::patch_embed(img.dims(), height, width, patch, w.dims(), dy.dims())?;
        let cols = im2col(img, height, width, patch, broken("patch_embed"));
        let (np, kk, d) = (dy.rows, w.cols, w.rows);
        let dw = tensor(at_b(&dy.data, &cols, np, d, kk, 1.0), d, kk);
        let db = tensor(col_sums(&dy.data, d), 1, d);
        Ok((dw, db))
    }

    fn layernorm_backward(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        eps: f32,
        dy: &CpuTensor,
        want_params: bool,
    ) -> Result<NormGrads<CpuTensor>> {
        let _t = self.prof("layernorm_backward");
        shapes::layernorm(x.dims(), w.dims(), dy.dims())?;
        Ok(ln_backward(
            x,
            w,
            eps,
            &dy.data,
            want_params,
            broken("layernorm"),
        ))
    }

    fn layernorm_film_backward(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: &CpuTensor,
        gamma: &CpuTensor,
        eps: f32,
        dy: &CpuTensor,
        want_params: bool,
    ) -> Result<NormGrads<CpuTensor>> {
        let _t = self.prof("layernorm_film_backward");
        shapes::layernorm_film(x.dims(), w.dims(), b.dims(), gamma.dims(), dy.dims())?;
        let cols = x.cols;
        let bad = broken("layernorm_film");
        // dγ = Σ dy ⊙ z with z = LN(x)·w + b (the broken gradient drops the affine), dβ = Σ dy.
        let mut dg = vec![0.0f64; cols];
        for r in 0..x.rows {
            let row = x.row(r);
            let (mean, rstd) = ln_moments(row, eps);
            let dyr = &dy.data[r * cols..][..cols];
            for c in 0..cols {
                let h = (row[c] as f64 - mean) * rstd;
                let z = if bad {
                    h
                } else {
                    h * w.data[c] as f64 + b.data[c] as f64
                };
                dg[c] += dyr[c] as f64 * z;
            }
        }
        let dbeta = col_sums(&dy.data, cols);
        let dz = per_column(&dy.data, cols, &gamma.data, |d, g| {
            (d as f64 * (1.0 + g as f64)) as f32
        });
        let mut grads = ln_backward(x, w, eps, &dz, want_params, false);
        pool::recycle(dz);
        grads.dgamma = Some(tensor(dg.into_iter().map(|v| v as f32).collect(), 1, cols));
        grads.dbeta = Some(tensor(dbeta, 1, cols));
        Ok(grads)
    }

    fn rmsnorm_backward(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        eps: f32,
        dy: &CpuTensor,
        want_params: bool,
    ) -> Result<NormGrads<CpuTensor>> {
        let _t = self.prof("rmsnorm_backward");
        shapes::rmsnorm(x.dims(), w.dims(), dy.dims())?;
        let (rows, cols) = (x.rows, x.cols);
        let bad = broken("rmsnorm");
        let mut dx = pool::uninit(rows * cols);
        dx.par_chunks_mut(cols.max(1))
            .enumerate()
            .for_each(|(r, out)| {
                let row = x.row(r);
                let dyr = &dy.data[r * cols..][..cols];
                let inv = rms_inv(row, eps);
                // mean(g ⊙ x̂) with g = dy ⊙ w.
                let proj = if bad {
                    0.0
                } else {
                    (0..cols)
                        .map(|c| dyr[c] as f64 * w.data[c] as f64 * row[c] as f64 * inv)
                        .sum::<f64>()
                        / cols as f64
                };
                for c in 0..cols {
                    let g = dyr[c] as f64 * w.data[c] as f64;
                    out[c] = (inv * (g - row[c] as f64 * inv * proj)) as f32;
                }
            });
        let dw = want_params.then(|| {
            let mut acc = vec![0.0f64; cols];
            for r in 0..rows {
                let row = x.row(r);
                let inv = rms_inv(row, eps);
                for c in 0..cols {
                    acc[c] += dy.data[r * cols + c] as f64 * row[c] as f64 * inv;
                }
            }
            tensor(acc.into_iter().map(|v| v as f32).collect(), 1, cols)
        });
        Ok(NormGrads {
            dx: tensor(dx, rows, cols),
            dw,
            db: None,
            dgamma: None,
            dbeta: None,
        })
    }

    fn attention_with_stats(
        &self,
        q: &CpuTensor,
        k: &CpuTensor,
        v: &CpuTensor,
        p: &AttnParams,
    ) -> Result<(CpuTensor, CpuTensor)> {
        let _t = self.prof("attention_with_stats");
        crate::ops::check::attention(q.dims(), k.dims(), v.dims(), p)?;
        let (lq, hd, nh) = (q.rows, p.head_dim, p.num_heads);
        let heads: Vec<_> = (0..nh)
            .into_par_iter()
            .map(|h| attn_head_forward(q, k, v, p, h))
            .collect();
        let mut out = pool::zeroed(lq * nh * hd);
        let mut stats = pool::zeroed(lq * 2 * nh);
        for (h, (o, mx, sm)) in heads.iter().enumerate() {
            put_cols(&mut out, nh * hd, h * hd, o, hd);
            for i in 0..lq {
                stats[i * 2 * nh + h] = mx[i];
                stats[i * 2 * nh + nh + h] = sm[i];
            }
        }
        heads.into_iter().for_each(|(o, _, _)| pool::recycle(o));
        Ok((tensor(out, lq, nh * hd), tensor(stats, lq, 2 * nh)))
    }

    fn attention_backward(
        &self,
        q: &CpuTensor,
        k: &CpuTensor,
        v: &CpuTensor,
        out: &CpuTensor,
        stats: &CpuTensor,
        dout: &CpuTensor,
        p: &AttnParams,
    ) -> Result<AttnGrads<CpuTensor>> {
        let _t = self.prof("attention_backward");
        shapes::attention(
            q.dims(),
            k.dims(),
            v.dims(),
            out.dims(),
            stats.dims(),
            dout.dims(),
            p,
        )?;
        let bad = broken("attention");
        let (lq, lk, hd, nh, nkv) = (q.rows, k.rows, p.head_dim, p.num_heads, p.num_kv_heads);
        let parts: Vec<_> = (0..nkv)
            .into_par_iter()
            .map(|kh| attn_kv_head_backward(q, k, v, out, stats, dout, p, kh, bad))
            .collect();
        let group = nh / nkv;
        let mut dq = pool::zeroed(lq * nh * hd);
        let mut dk = pool::zeroed(lk * nkv * hd);
        let mut dv = pool::zeroed(lk * nkv * hd);
        for (kh, (dkh, dvh, dqs)) in parts.iter().enumerate() {
            put_cols(&mut dk, nkv * hd, kh * hd, dkh, hd);
            put_cols(&mut dv, nkv * hd, kh * hd, dvh, hd);
            for (gi, dqh) in dqs.iter().enumerate() {
                put_cols(&mut dq, nh * hd, (kh * group + gi) * hd, dqh, hd);
            }
        }
        for (dkh, dvh, dqs) in parts {
            pool::recycle(dkh);
            pool::recycle(dvh);
            dqs.into_iter().for_each(pool::recycle);
        }
        Ok(AttnGrads {
            dq: tensor(dq, lq, nh * hd),
            dk: tensor(dk, lk, nkv * hd),
            dv: tensor(dv, lk, nkv * hd),
        })
    }

    fn rope_backward(&self, dy: &CpuTensor, p: &RopeParams) -> Result<CpuTensor> {
        let _t = self.prof("rope_backward");
        shapes::rope(dy.dims(), p)?;
        let half = p.head_dim / 2;
        let (cos, sin) = rope_table(p.theta, p.head_dim, p.pos_offset + dy.rows);
        // The forward rotates by +θ; its transpose by −θ (the broken gradient rotates by +θ).
        let sgn = if broken("rope") { -1.0f64 } else { 1.0 };
        let mut out = dy.clone();
        for r in 0..dy.rows {
            let pos = p.pos_offset + r;
            for h in 0..p.num_heads {
                let base = r * dy.cols + h * p.head_dim;
                for i in 0..half {
                    let (c, s) = (cos[pos * half + i] as f64, sgn * sin[pos * half + i] as f64);
                    let d1 = dy.data[base + i] as f64;
                    let d2 = dy.data[base + half + i] as f64;
                    out.data[base + i] = (d1 * c + d2 * s) as f32;
                    out.data[base + half + i] = (d2 * c - d1 * s) as f32;
                }
            }
        }
        Ok(out)
    }

    fn activation_backward(&self, x: &CpuTensor, act: Act, dy: &CpuTensor) -> Result<CpuTensor> {
        let _t = self.prof("activation_backward");
        shapes::activation(x.dims(), dy.dims())?;
        // The broken gradient passes dy through as if every activation were the identity.
        let act = if broken("activation") { Act::None } else { act };
        // Element-wise in f32 (the forward's vectorised functions, `fastmath`), blocks of
        // values split over threads: the split changes no value.
        let mut data = pool::uninit(x.data.len());
        data.par_chunks_mut(1 << 14)
            .zip(x.data.par_chunks(1 << 14))
            .zip(dy.data.par_chunks(1 << 14))
            .for_each(|((o, xs), ds)| super::fastmath::act_backward_into(o, xs, ds, act));
        Ok(tensor(data, x.rows, x.cols))
    }

    fn silu_mul_backward(&self, gu: &CpuTensor, dy: &CpuTensor) -> Result<CpuTensor> {
        let _t = self.prof("silu_mul_backward");
        shapes::silu_mul(gu.dims(), dy.dims())?;
        let i = gu.cols / 2;
        let bad = broken("silu_mul");
        let mut d = pool::uninit(gu.rows * gu.cols);
        // Rows split over threads, each in f32 by the forward's vectorised SiLU (`fastmath`);
        // the broken gradient leaves out the factor u.
        let rows_per_task = ((1usize << 12) / i.max(1)).max(1);
        d.par_chunks_mut(gu.cols.max(1))
            .with_min_len(rows_per_task)
            .zip(gu.data.par_chunks(gu.cols.max(1)))
            .zip(dy.data.par_chunks(i.max(1)))
            .for_each(|((drow, row), dyr)| {
                let (g, u) = row.split_at(i);
                super::fastmath::silu_mul_backward_into(drow, g, u, dyr, !bad);
            });
        Ok(tensor(d, gu.rows, gu.cols))
    }

    fn residual_backward(
        &self,
        y: &CpuTensor,
        scale: Option<&CpuTensor>,
        dout: &CpuTensor,
        want_dscale: bool,
    ) -> Result<ResidualGrads<CpuTensor>> {
        let _t = self.prof("residual_backward");
        shapes::residual(y.dims(), scale.map(Dims::dims), dout.dims())?;
        ensure!(
            !want_dscale || scale.is_some(),
            "residual_backward: a LayerScale gradient without a LayerScale"
        );
        let cols = dout.cols;
        let dy = match scale {
            Some(s) if !broken("residual") => per_column(&dout.data, cols, &s.data, |d, s| d * s),
            _ => pool::copied(&dout.data),
        };
        let dscale = want_dscale.then(|| tensor(col_sums_prod(&dout.data, &y.data, cols), 1, cols));
        Ok(ResidualGrads {
            dy: tensor(dy, dout.rows, cols),
            dscale,
        })
    }

    fn film_backward(
        &self,
        x: &CpuTensor,
        gamma: &CpuTensor,
        dout: &CpuTensor,
    ) -> Result<FilmGrads<CpuTensor>> {
        let _t = self.prof("film_backward");
        shapes::film(x.dims(), gamma.dims(), dout.dims())?;
        let cols = x.cols;
        let bad = broken("film");
        let dx = per_column(&dout.data, cols, &gamma.data, |d, g| {
            if bad {
                d
            } else {
                (d as f64 * (1.0 + g as f64)) as f32
            }
        });
        Ok(FilmGrads {
            dx: tensor(dx, x.rows, cols),
            dgamma: tensor(col_sums_prod(&dout.data, &x.data, cols), 1, cols),
            dbeta: tensor(col_sums(&dout.data, cols), 1, cols),
        })
    }

    fn mean_tokens_backward(&self, dy: &CpuTensor, rows: usize) -> Result<CpuTensor> {
        let _t = self.prof("mean_tokens_backward");
        shapes::mean_tokens(dy.dims(), rows)?;
        let inv = if broken("mean_tokens") {
            1.0
        } else {
            1.0 / rows as f64
        };
        let row: Vec<f32> = dy.data.iter().map(|&d| (d as f64 * inv) as f32).collect();
        Ok(tensor(row.repeat(rows), rows, dy.cols))
    }

    fn concat_tokens_backward(&self, dy: &CpuTensor, rows: &[usize]) -> Result<Vec<CpuTensor>> {
        let _t = self.prof("concat_tokens_backward");
        shapes::concat_tokens(dy.dims(), rows)?;
        let bad = broken("concat_tokens");
        let mut r0 = 0;
        Ok(rows
            .iter()
            .map(|&r| {
                let start = if bad { 0 } else { r0 };
                r0 += r;
                tensor(
                    pool::copied(&dy.data[start * dy.cols..(start + r) * dy.cols]),
                    r,
                    dy.cols,
                )
            })
            .collect())
    }

    fn concat_channels_backward(&self, dy: &CpuTensor, cols: &[usize]) -> Result<Vec<CpuTensor>> {
        let _t = self.prof("concat_channels_backward");
        shapes::concat_channels(dy.dims(), cols)?;
        let bad = broken("concat_channels");
        let mut c0 = 0;
        Ok(cols
            .iter()
            .map(|&c| {
                let start = if bad { 0 } else { c0 };
                c0 += c;
                let mut data = pool::uninit(dy.rows * c);
                crate::cpu::par::for_rows2(
                    &mut data,
                    c,
                    &dy.data,
                    dy.cols,
                    crate::cpu::par::Cost::Light,
                    |_, o, src| {
                        for (orow, srow) in o.chunks_exact_mut(c).zip(src.chunks_exact(dy.cols)) {
                            orow.copy_from_slice(&srow[start..start + c]);
                        }
                    },
                );
                tensor(data, dy.rows, c)
            })
            .collect())
    }

    fn slice_tokens_backward(
        &self,
        dy: &CpuTensor,
        rows: usize,
        start: usize,
    ) -> Result<CpuTensor> {
        let _t = self.prof("slice_tokens_backward");
        shapes::slice_tokens(dy.dims(), rows, start)?;
        let start = if broken("slice_tokens") { 0 } else { start };
        let mut out = pool::zeroed(rows * dy.cols);
        out[start * dy.cols..][..dy.data.len()].copy_from_slice(&dy.data);
        Ok(tensor(out, rows, dy.cols))
    }

    fn gather_rows_backward(
        &self,
        dy: &CpuTensor,
        ids: &[u32],
        table_rows: usize,
    ) -> Result<CpuTensor> {
        let _t = self.prof("gather_rows_backward");
        shapes::gather_rows(dy.dims(), ids, table_rows)?;
        let bad = broken("gather_rows");
        let d = dy.cols;
        let mut out = vec![0.0f32; table_rows * d];
        for (i, &id) in ids.iter().enumerate() {
            let dst = &mut out[id as usize * d..][..d];
            for (o, &g) in dst.iter_mut().zip(dy.row(i)) {
                // The broken gradient overwrites where repeated ids must add up.
                *o = if bad { g } else { *o + g };
            }
        }
        Ok(tensor(out, table_rows, d))
    }
}

/// LayerNorm's backward from `dy` (the gradient of `LN(x)·w + b`); `drop_proj` is the mutation
/// check's broken gradient (without the `x̂·mean(g ⊙ x̂)` term).
fn ln_backward(
    x: &CpuTensor,
    w: &CpuTensor,
    eps: f32,
    dy: &[f32],
    want_params: bool,
    drop_proj: bool,
) -> NormGrads<CpuTensor> {
    let (rows, cols) = (x.rows, x.cols);
    let mut dx = pool::uninit(rows * cols);
    dx.par_chunks_mut(cols.max(1))
        .enumerate()
        .for_each(|(r, out)| {
            let row = x.row(r);
            let dyr = &dy[r * cols..][..cols];
            let (mean, rstd) = ln_moments(row, eps);
            let (mut mg, mut mgx) = (0.0f64, 0.0f64);
            for c in 0..cols {
                let g = dyr[c] as f64 * w.data[c] as f64;
                mg += g;
                mgx += g * (row[c] as f64 - mean) * rstd;
            }
            mg /= cols as f64;
            mgx /= cols as f64;
            if drop_proj {
                mgx = 0.0;
            }
            for c in 0..cols {
                let g = dyr[c] as f64 * w.data[c] as f64;
                let h = (row[c] as f64 - mean) * rstd;
                out[c] = (rstd * (g - mg - h * mgx)) as f32;
            }
        });
    let (dw, db) = if want_params {
        let mut acc = vec![0.0f64; cols];
        for r in 0..rows {
            let row = x.row(r);
            let (mean, rstd) = ln_moments(row, eps);
            for c in 0..cols {
                acc[c] += dy[r * cols + c] as f64 * (row[c] as f64 - mean) * rstd;
            }
        }
        (
            Some(tensor(acc.into_iter().map(|v| v as f32).collect(), 1, cols)),
            Some(tensor(col_sums(dy, cols), 1, cols)),
        )
    } else {
        (None, None)
    };
    NormGrads {
        dx: tensor(dx, rows, cols),
        dw,
        db,
        dgamma: None,
        dbeta: None,
    }
}

/// Every backward op against central finite differences of an f64 forward written here from
/// `model.md`'s math (independent of the f32 CPU forward), over odd and round shapes; and
/// every check shown to fail on a deliberately broken backward.
#[cfg(test)]
mod tests;
