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

use super::{CpuOps, CpuTensor, CpuWeight};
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

fn tensor(data: Vec<f32>, rows: usize, cols: usize) -> CpuTensor {
    debug_assert_eq!(data.len(), rows * cols);
    CpuTensor { rows, cols, data }
}

fn acc_mode(add: bool) -> Accum {
    if add {
        Accum::Add
    } else {
        Accum::Replace
    }
}

/// `dx (+)= dy · W`: `dy [M, N]`, `W [N, K]` in its stored dtype, widened one block of
/// [`ROW_BLOCK`] rows at a time.
fn dy_times_w(dy: &[f32], m: usize, w: &CpuWeight, dx: &mut [f32], add: bool) {
    let (n, k) = (w.rows, w.cols);
    let dym = MatRef::from_row_major_slice(dy, m, n);
    let mut dxm = MatMut::from_row_major_slice_mut(dx, m, k);
    if n == 0 && !add {
        dxm.fill(0.0);
    }
    let mut n0 = 0;
    let mut first = !add;
    while n0 < n {
        let nb = ROW_BLOCK.min(n - n0);
        let block = w.rows_f32(n0, nb);
        let wb = MatRef::from_row_major_slice(&block, nb, k);
        matmul(
            dxm.as_mut(),
            acc_mode(!first),
            dym.submatrix(0, n0, m, nb),
            wb,
            1.0f32,
            Par::rayon(0),
        );
        first = false;
        n0 += nb;
    }
}

/// `alpha · aᵀ · b`: `a [M, N]`, `b [M, K]` → `[N, K]` (a weight gradient).
fn at_b(a: &[f32], b: &[f32], m: usize, n: usize, k: usize, alpha: f32) -> Vec<f32> {
    let mut out = vec![0.0f32; n * k];
    let am = MatRef::from_row_major_slice(a, m, n);
    let bm = MatRef::from_row_major_slice(b, m, k);
    matmul(
        MatMut::from_row_major_slice_mut(&mut out, n, k),
        Accum::Replace,
        am.transpose(),
        bm,
        alpha,
        Par::rayon(0),
    );
    out
}

/// `out (+)= alpha · a · bᵀ`: `a [M, K]`, `b [N, K]` → `[M, N]`.
#[allow(clippy::too_many_arguments)]
fn a_bt(
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    out: &mut [f32],
    add: bool,
) {
    let am = MatRef::from_row_major_slice(a, m, k);
    let bm = MatRef::from_row_major_slice(b, n, k);
    matmul(
        MatMut::from_row_major_slice_mut(out, m, n),
        acc_mode(add),
        am,
        bm.transpose(),
        alpha,
        Par::rayon(0),
    );
}

/// `out (+)= alpha · a · b`: `a [M, K]`, `b [K, N]` → `[M, N]`.
#[allow(clippy::too_many_arguments)]
fn a_b(a: &[f32], b: &[f32], m: usize, k: usize, n: usize, alpha: f32, out: &mut [f32], add: bool) {
    let am = MatRef::from_row_major_slice(a, m, k);
    let bm = MatRef::from_row_major_slice(b, k, n);
    matmul(
        MatMut::from_row_major_slice_mut(out, m, n),
        acc_mode(add),
        am,
        bm,
        alpha,
        Par::rayon(0),
    );
}

/// `Σ_rows t` over a row-major `[rows, cols]` buffer: `[1, cols]`, each column summed in f64
/// down the rows in order.
fn col_sums(t: &[f32], cols: usize) -> Vec<f32> {
    let mut acc = vec![0.0f64; cols];
    for row in t.chunks_exact(cols.max(1)) {
        for (a, &v) in acc.iter_mut().zip(row) {
            *a += v as f64;
        }
    }
    acc.into_iter().map(|a| a as f32).collect()
}

/// `Σ_rows a ⊙ b`, as [`col_sums`].
fn col_sums_prod(a: &[f32], b: &[f32], cols: usize) -> Vec<f32> {
    let mut acc = vec![0.0f64; cols];
    for (ra, rb) in a.chunks_exact(cols.max(1)).zip(b.chunks_exact(cols.max(1))) {
        for ((s, &x), &y) in acc.iter_mut().zip(ra).zip(rb) {
            *s += x as f64 * y as f64;
        }
    }
    acc.into_iter().map(|a| a as f32).collect()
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

/// Rows of one head of `t`: `[rows, hd]` starting at row `r0`, column `col`.
fn head_rows(t: &CpuTensor, r0: usize, rows: usize, col: usize, hd: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice_with_stride(&t.data[r0 * t.cols + col..], rows, hd, t.cols)
}

/// Keys visible to query `i` (the forward's mask: `j <= i + (Lk − Lq)` when causal).
fn visible(p: &AttnParams, i: usize, lq: usize, lk: usize) -> usize {
    if p.causal {
        (i + (lk - lq.min(lk)) + 1).min(lk)
    } else {
        lk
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
        let mut dx = vec![0.0f32; m * k];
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

/// One head of attention's forward with statistics: `(o [Lq, hd], max [Lq], sum [Lq])`.
fn attn_head_forward(
    q: &CpuTensor,
    k: &CpuTensor,
    v: &CpuTensor,
    p: &AttnParams,
    h: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (lq, lk, hd) = (q.rows, k.rows, p.head_dim);
    let kh = h / (p.num_heads / p.num_kv_heads);
    let km = head_rows(k, 0, lk, p.k_col + kh * hd, hd);
    let vm = head_rows(v, 0, lk, p.v_col + kh * hd, hd);
    let mut o = vec![0.0f32; lq * hd];
    let (mut mx, mut sm) = (vec![0.0f32; lq], vec![0.0f32; lq]);
    let mut s = vec![0.0f32; QUERY_BLOCK.min(lq) * lk];
    for i0 in (0..lq).step_by(QUERY_BLOCK) {
        let bq = QUERY_BLOCK.min(lq - i0);
        let s = &mut s[..bq * lk];
        let qb = head_rows(q, i0, bq, p.q_col + h * hd, hd);
        matmul(
            MatMut::from_row_major_slice_mut(s, bq, lk),
            Accum::Replace,
            qb,
            km.transpose(),
            p.scale,
            Par::Seq,
        );
        for (bi, row) in s.chunks_exact_mut(lk).enumerate() {
            let i = i0 + bi;
            let vis = visible(p, i, lq, lk);
            let (m, sum) = super::fastmath::softmax_in_place(row, vis);
            mx[i] = m;
            sm[i] = sum;
        }
        matmul(
            MatMut::from_row_major_slice_mut(&mut o[i0 * hd..(i0 + bq) * hd], bq, hd),
            Accum::Replace,
            MatRef::from_row_major_slice(s, bq, lk),
            vm,
            1.0f32,
            Par::Seq,
        );
    }
    (o, mx, sm)
}

/// The backward of the heads sharing kv head `kh`: `(dk [Lk, hd], dv [Lk, hd], dq per head)`.
#[allow(clippy::too_many_arguments)]
fn attn_kv_head_backward(
    q: &CpuTensor,
    k: &CpuTensor,
    v: &CpuTensor,
    out: &CpuTensor,
    stats: &CpuTensor,
    dout: &CpuTensor,
    p: &AttnParams,
    kh: usize,
    drop_delta: bool,
) -> (Vec<f32>, Vec<f32>, Vec<Vec<f32>>) {
    let (lq, lk, hd, nh) = (q.rows, k.rows, p.head_dim, p.num_heads);
    let group = nh / p.num_kv_heads;
    let km = head_rows(k, 0, lk, p.k_col + kh * hd, hd);
    let vm = head_rows(v, 0, lk, p.v_col + kh * hd, hd);
    let mut dk = vec![0.0f32; lk * hd];
    let mut dv = vec![0.0f32; lk * hd];
    let mut dqs = Vec::with_capacity(group);
    let cap = QUERY_BLOCK.min(lq) * lk;
    // One block's probabilities and score gradients.
    let (mut pb, mut ds) = (vec![0.0f32; cap], vec![0.0f32; cap]);
    let mut first = true;
    for h in kh * group..(kh + 1) * group {
        let mut dq = vec![0.0f32; lq * hd];
        for i0 in (0..lq).step_by(QUERY_BLOCK) {
            let bq = QUERY_BLOCK.min(lq - i0);
            let (pb, ds) = (&mut pb[..bq * lk], &mut ds[..bq * lk]);
            let qb = head_rows(q, i0, bq, p.q_col + h * hd, hd);
            let dob = head_rows(dout, i0, bq, h * hd, hd);
            matmul(
                MatMut::from_row_major_slice_mut(pb, bq, lk),
                Accum::Replace,
                qb,
                km.transpose(),
                p.scale,
                Par::Seq,
            );
            matmul(
                MatMut::from_row_major_slice_mut(ds, bq, lk),
                Accum::Replace,
                dob,
                vm.transpose(),
                1.0f32,
                Par::Seq,
            );
            for bi in 0..bq {
                let i = i0 + bi;
                let vis = visible(p, i, lq, lk);
                let m = stats.data[i * stats.cols + h];
                let l = stats.data[i * stats.cols + nh + h];
                let orow = &out.data[i * out.cols + h * hd..][..hd];
                let dorow = &dout.data[i * dout.cols + h * hd..][..hd];
                let delta = if drop_delta {
                    0.0
                } else {
                    orow.iter()
                        .zip(dorow)
                        .map(|(&o, &d)| o as f64 * d as f64)
                        .sum::<f64>()
                };
                let prow = &mut pb[bi * lk..][..lk];
                let drow = &mut ds[bi * lk..][..lk];
                // The forward's weights again from its statistics (bit for bit where the
                // scores are).
                super::fastmath::softmax_from_stats(prow, vis, m, l);
                for (d, &pij) in drow.iter_mut().zip(prow.iter()) {
                    *d = (pij as f64 * (*d as f64 - delta)) as f32;
                }
            }
            let pm = MatRef::from_row_major_slice(pb, bq, lk);
            let dsm = MatRef::from_row_major_slice(ds, bq, lk);
            matmul(
                MatMut::from_row_major_slice_mut(&mut dq[i0 * hd..(i0 + bq) * hd], bq, hd),
                Accum::Replace,
                dsm,
                km,
                p.scale,
                Par::Seq,
            );
            matmul(
                MatMut::from_row_major_slice_mut(&mut dk, lk, hd),
                acc_mode(!first),
                dsm.transpose(),
                qb,
                p.scale,
                Par::Seq,
            );
            matmul(
                MatMut::from_row_major_slice_mut(&mut dv, lk, hd),
                acc_mode(!first),
                pm.transpose(),
                dob,
                1.0f32,
                Par::Seq,
            );
            first = false;
        }
        dqs.push(dq);
    }
    (dk, dv, dqs)
}

/// Copy a contiguous `[rows, hd]` block into columns `[col, col + hd)` of `dst [rows, cols]`.
fn put_cols(dst: &mut [f32], cols: usize, col: usize, src: &[f32], hd: usize) {
    for (drow, srow) in dst.chunks_exact_mut(cols).zip(src.chunks_exact(hd)) {
        drow[col..col + hd].copy_from_slice(srow);
    }
}

impl Backward for CpuOps {
    fn weight_from_tensor(&self, t: &CpuTensor) -> Result<CpuWeight> {
        self.upload_weight(&HostWeight::from_f32(DType::F32, t.rows, t.cols, &t.data))
    }

    fn zeros(&self, rows: usize, cols: usize) -> Result<CpuTensor> {
        let n = rows
            .checked_mul(cols)
            .ok_or_else(|| anyhow::anyhow!("zeros: [{rows}, {cols}] overflows"))?;
        Ok(tensor(vec![0.0; n], rows, cols))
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
        for (((pi, &gi), mi), vi) in p
            .data
            .iter_mut()
            .zip(&g.data)
            .zip(m.data.iter_mut())
            .zip(v.data.iter_mut())
        {
            let gi = gi as f64;
            // The moments are stored (and then read) in f32, as torch's.
            *mi = (hp.beta1 * *mi as f64 + (1.0 - hp.beta1) * gi) as f32;
            *vi = (hp.beta2 * *vi as f64 + (1.0 - hp.beta2) * gi * gi) as f32;
            let denom = (*vi as f64).sqrt() / bc2_sqrt + hp.eps;
            *pi = (*pi as f64 * decay - step_size * *mi as f64 / denom) as f32;
        }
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
        let mut t = vec![0.0f32; m * r];
        a_bt(&x.data, &a32, m, k, r, 1.0, &mut t, false);
        let mut u = vec![0.0f32; m * r];
        a_b(&dy.data, &b32, m, n, r, 1.0, &mut u, false);
        let db_lora = tensor(at_b(&dy.data, &t, m, n, r, scale), n, r);
        let da = tensor(at_b(&u, &x.data, m, r, k, scale), r, k);
        let dx = want_dx.then(|| {
            let mut dx = vec![0.0f32; m * k];
            dy_times_w(&dy.data, m, w, &mut dx, false);
            // The mutation check's broken gradient drops the adapter's path to x.
            if !broken("lora_linear") {
                a_b(&u, &a32, m, r, k, scale, &mut dx, true);
            }
            tensor(dx, m, k)
        });
        let dbias = want_dbias.then(|| tensor(col_sums(&dy.data, n), 1, n));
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
            Some(s) if !broken("linear_residual") => dy
                .data
                .chunks_exact(n.max(1))
                .flat_map(|row| row.iter().zip(&s.data).map(|(&d, &s)| d * s))
                .collect(),
            _ => dy.data.clone(),
        };
        let lin = linear_grads(x, w, &g, want, false);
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
        let dz: Vec<f32> = dy
            .data
            .chunks_exact(cols.max(1))
            .flat_map(|row| {
                row.iter()
                    .zip(&gamma.data)
                    .map(|(&d, &g)| (d as f64 * (1.0 + g as f64)) as f32)
            })
            .collect();
        let mut grads = ln_backward(x, w, eps, &dz, want_params, false);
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
        let mut dx = vec![0.0f32; rows * cols];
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
        let mut out = vec![0.0f32; lq * nh * hd];
        let mut stats = vec![0.0f32; lq * 2 * nh];
        for (h, (o, mx, sm)) in heads.iter().enumerate() {
            put_cols(&mut out, nh * hd, h * hd, o, hd);
            for i in 0..lq {
                stats[i * 2 * nh + h] = mx[i];
                stats[i * 2 * nh + nh + h] = sm[i];
            }
        }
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
        let mut dq = vec![0.0f32; lq * nh * hd];
        let mut dk = vec![0.0f32; lk * nkv * hd];
        let mut dv = vec![0.0f32; lk * nkv * hd];
        for (kh, (dkh, dvh, dqs)) in parts.iter().enumerate() {
            put_cols(&mut dk, nkv * hd, kh * hd, dkh, hd);
            put_cols(&mut dv, nkv * hd, kh * hd, dvh, hd);
            for (gi, dqh) in dqs.iter().enumerate() {
                put_cols(&mut dq, nh * hd, (kh * group + gi) * hd, dqh, hd);
            }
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
        let mut data = vec![0.0f32; x.data.len()];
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
        let mut d = vec![0.0f32; gu.rows * gu.cols];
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
            Some(s) if !broken("residual") => dout
                .data
                .chunks_exact(cols.max(1))
                .flat_map(|row| row.iter().zip(&s.data).map(|(&d, &s)| d * s))
                .collect(),
            _ => dout.data.clone(),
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
        let dx = dout
            .data
            .chunks_exact(cols.max(1))
            .flat_map(|row| {
                row.iter().zip(&gamma.data).map(move |(&d, &g)| {
                    if bad {
                        d
                    } else {
                        (d as f64 * (1.0 + g as f64)) as f32
                    }
                })
            })
            .collect();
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
                    dy.data[start * dy.cols..(start + r) * dy.cols].to_vec(),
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
                let mut data = Vec::with_capacity(dy.rows * c);
                for r in 0..dy.rows {
                    data.extend_from_slice(&dy.row(r)[start..start + c]);
                }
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
        let mut out = vec![0.0f32; rows * dy.cols];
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
    let mut dx = vec![0.0f32; rows * cols];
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
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// Each op's check: its name (as the mutation hook knows it), the worst relative error its
    /// gradients may have, and the runner that returns the worst error over its cases. The
    /// error of one gradient is `max |analytic − fd| / max |fd|` over its checked coordinates
    /// (all of them, or [`MAX_COORDS`] drawn at random for large tensors), floored at a
    /// hundredth of the largest `max |fd|` of the case's gradients; forwards that the
    /// backward module computes itself (attention's with statistics, the L1 loss) count too.
    /// The analytic side is f32 arithmetic; the central differences are f64 with a step of
    /// `STEP·max(1, |x|)`, so the tolerances are the f32 rounding of each op's reductions.
    const OPS: &[(&str, f64, Runner)] = &[
        // f32 products over K ≤ 72 (faer), then f32 sums.
        ("linear", 2e-6, case_linear),
        ("lora_linear", 2e-6, case_lora),
        ("linear_residual", 2e-6, case_linear_residual),
        ("patch_embed", 2e-6, case_patch_embed),
        // f64 row reductions: f32 only in the inputs and the result.
        ("layernorm", 1e-6, case_layernorm),
        ("layernorm_film", 1e-6, case_layernorm_film),
        ("rmsnorm", 1e-6, case_rmsnorm),
        // f32 scores and products; its forward with statistics against f64 too.
        ("attention", 1e-5, case_attention),
        // The forward's f32 cos/sin table against f64 angles, positions up to 56.
        ("rope", 5e-6, case_rope),
        ("activation", 1e-6, case_activation),
        ("silu_mul", 1e-6, case_silu_mul),
        ("residual", 1e-6, case_residual),
        ("film", 1e-6, case_film),
        ("mean_tokens", 1e-6, case_mean_tokens),
        // Copies: exact but for the differences' own rounding.
        ("concat_tokens", 1e-9, case_concat_tokens),
        ("concat_channels", 1e-9, case_concat_channels),
        ("slice_tokens", 1e-9, case_slice_tokens),
        ("gather_rows", 1e-9, case_gather_rows),
        ("l1_loss", 1e-6, case_l1_loss),
        // Against torch's formula in f64: f32 storage of p (spacing ≤ 4e-9) against an update
        // of ≈ 3·lr = 1.5e-3.
        ("adamw", 1e-5, case_adamw),
        ("clip_grad_norm", 1e-6, case_clip_grad_norm),
        ("accumulate", 1e-6, case_accumulate),
    ];

    /// Runs an op's cases and returns their worst relative error.
    type Runner = fn(&CpuOps) -> f64;

    /// Coordinates of one gradient checked by finite differences at most.
    const MAX_COORDS: usize = 200;
    /// The central difference's relative step.
    const STEP: f64 = 1e-4;

    /// Sets the mutation hook for this thread while alive.
    struct Break;
    impl Break {
        fn op(op: &'static str) -> Break {
            BROKEN.with(|b| b.set(Some(op)));
            Break
        }
    }
    impl Drop for Break {
        fn drop(&mut self) {
            BROKEN.with(|b| b.set(None));
        }
    }

    struct Gen(SplitMix64);
    impl Gen {
        fn new(seed: u64) -> Gen {
            Gen(SplitMix64::new(seed))
        }
        fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
            self.0.vec(n, scale)
        }
        /// Values of magnitude in `[margin, margin + scale)`, either sign (clear of kinks).
        fn away(&mut self, n: usize, scale: f32, margin: f32) -> Vec<f32> {
            (0..n)
                .map(|_| {
                    let u = self.0.uniform();
                    u.signum() * (margin + u.abs() * scale)
                })
                .collect()
        }
    }

    fn wide(v: &[f32]) -> Vec<f64> {
        v.iter().map(|&x| x as f64).collect()
    }
    fn t(o: &CpuOps, d: &[f32], r: usize, c: usize) -> CpuTensor {
        o.upload(d, r, c).unwrap()
    }
    /// A weight in `dt` and the values it holds.
    fn wt(o: &CpuOps, dt: DType, d: &[f32], r: usize, c: usize) -> (CpuWeight, Vec<f64>) {
        let w = o.upload_weight(&HostWeight::from_f32(dt, r, c, d)).unwrap();
        (w, d.iter().map(|&x| dt.round_trip(x) as f64).collect())
    }
    fn dot(a: &[f64], b: &[f64]) -> f64 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }
    fn rel(a: &[f32], r: &[f64]) -> f64 {
        let d = a
            .iter()
            .zip(r)
            .map(|(&a, &r)| (a as f64 - r).abs())
            .fold(0.0, f64::max);
        d / r.iter().map(|v| v.abs()).fold(1e-12, f64::max)
    }

    /// The worst relative error of the analytic gradients `grads` (input index, gradient)
    /// against central differences of `loss` at `inputs`.
    fn fd_error(
        inputs: &[Vec<f64>],
        loss: &dyn Fn(&[Vec<f64>]) -> f64,
        grads: &[(usize, &[f32])],
        seed: u64,
    ) -> f64 {
        let mut rng = SplitMix64::new(seed ^ 0xFD);
        let mut xs = inputs.to_vec();
        // Per gradient: max |analytic − fd| and max |fd| over its checked coordinates.
        let mut per = Vec::with_capacity(grads.len());
        for &(j, g) in grads {
            let n = xs[j].len();
            assert_eq!(g.len(), n, "gradient {j} has the wrong length");
            let idx: Vec<usize> = if n <= MAX_COORDS {
                (0..n).collect()
            } else {
                (0..MAX_COORDS)
                    .map(|_| rng.below(n as u64) as usize)
                    .collect()
            };
            let (mut dmax, mut fmax) = (0.0f64, 0.0f64);
            for &i in &idx {
                let x0 = xs[j][i];
                let h = STEP * x0.abs().max(1.0);
                xs[j][i] = x0 + h;
                let lp = loss(&xs);
                xs[j][i] = x0 - h;
                let lm = loss(&xs);
                xs[j][i] = x0;
                let fd = (lp - lm) / (2.0 * h);
                dmax = dmax.max((g[i] as f64 - fd).abs());
                fmax = fmax.max(fd.abs());
            }
            if std::env::var_os("FD_DEBUG").is_some() {
                eprintln!("  input {j}: max|a-fd| {dmax:e} max|fd| {fmax:e}");
            }
            per.push((dmax, fmax));
        }
        // A gradient that is zero, or nearly, beside the case's others (the query gradient
        // of one query over one key) is measured against a hundredth of the case's largest.
        let floor = 1e-2 * per.iter().map(|p| p.1).fold(0.0, f64::max);
        per.iter()
            .map(|&(d, f)| d / f.max(floor).max(1e-30))
            .fold(0.0, f64::max)
    }

    // ---- f64 forwards (model.md) ---------------------------------------------------------

    fn act64(act: Act, x: f64) -> f64 {
        match act {
            Act::None => x,
            Act::Gelu => 0.5 * x * (1.0 + libm::erf(x / 2f64.sqrt())),
            Act::GeluTanh => {
                let c = (2.0 / std::f64::consts::PI).sqrt();
                0.5 * x * (1.0 + (c * (x + 0.044715 * x.powi(3))).tanh())
            }
            Act::Relu => x.max(0.0),
            Act::Silu => x / (1.0 + (-x).exp()),
        }
    }

    /// `x·Wᵀ + b`, `x [m, k]`, `W [n, k]`.
    fn lin64(x: &[f64], m: usize, k: usize, w: &[f64], n: usize, b: Option<&[f64]>) -> Vec<f64> {
        let mut y = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = b.map_or(0.0, |b| b[j]);
                for l in 0..k {
                    s += x[i * k + l] * w[j * k + l];
                }
                y[i * n + j] = s;
            }
        }
        y
    }

    fn ln64(x: &[f64], k: usize, w: &[f64], b: &[f64], eps: f64) -> Vec<f64> {
        let mut y = Vec::with_capacity(x.len());
        for row in x.chunks(k) {
            let mean = row.iter().sum::<f64>() / k as f64;
            let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / k as f64;
            for c in 0..k {
                y.push((row[c] - mean) / (var + eps).sqrt() * w[c] + b[c]);
            }
        }
        y
    }

    fn rms64(x: &[f64], k: usize, w: &[f64], eps: f64) -> Vec<f64> {
        let mut y = Vec::with_capacity(x.len());
        for row in x.chunks(k) {
            let ms = row.iter().map(|v| v * v).sum::<f64>() / k as f64;
            for c in 0..k {
                y.push(row[c] / (ms + eps).sqrt() * w[c]);
            }
        }
        y
    }

    /// Softmax attention with the column offsets, kv groups and causal mask of `p`.
    #[allow(clippy::too_many_arguments)]
    fn attn64(
        q: &[f64],
        qc: usize,
        k: &[f64],
        kc: usize,
        v: &[f64],
        vc: usize,
        lq: usize,
        lk: usize,
        p: &AttnParams,
    ) -> Vec<f64> {
        let (h_n, hd) = (p.num_heads, p.head_dim);
        let group = h_n / p.num_kv_heads;
        let scale = 1.0 / (hd as f64).sqrt();
        let mut out = vec![0.0; lq * h_n * hd];
        for h in 0..h_n {
            let kh = h / group;
            for i in 0..lq {
                let vis = if p.causal { i + (lk - lq) + 1 } else { lk };
                let s: Vec<f64> = (0..vis)
                    .map(|j| {
                        (0..hd)
                            .map(|d| {
                                q[i * qc + p.q_col + h * hd + d] * k[j * kc + p.k_col + kh * hd + d]
                            })
                            .sum::<f64>()
                            * scale
                    })
                    .collect();
                let m = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                let z: f64 = e.iter().sum();
                for d in 0..hd {
                    out[i * h_n * hd + h * hd + d] = (0..vis)
                        .map(|j| e[j] / z * v[j * vc + p.v_col + kh * hd + d])
                        .sum();
                }
            }
        }
        out
    }

    /// HF `rotate_half` RoPE with angles `pos · θ^(−2i/hd)` in f64.
    fn rope64(x: &[f64], cols: usize, p: &RopeParams) -> Vec<f64> {
        let half = p.head_dim / 2;
        let mut y = x.to_vec();
        for (r, row) in x.chunks(cols).enumerate() {
            let pos = (p.pos_offset + r) as f64;
            for h in 0..p.num_heads {
                let b = h * p.head_dim;
                for i in 0..half {
                    let a = pos * (p.theta as f64).powf(-((2 * i) as f64) / p.head_dim as f64);
                    let (x1, x2) = (row[b + i], row[b + half + i]);
                    y[r * cols + b + i] = x1 * a.cos() - x2 * a.sin();
                    y[r * cols + b + half + i] = x2 * a.cos() + x1 * a.sin();
                }
            }
        }
        y
    }

    // ---- the cases -----------------------------------------------------------------------

    fn case_linear(o: &CpuOps) -> f64 {
        let cases = [
            (1, 5, 3, DType::F32, Act::None),
            (3, 64, 5, DType::BF16, Act::None),
            (17, 72, 64, DType::F32, Act::None),
            (3, 5, 72, DType::F16, Act::Gelu),
            (17, 64, 5, DType::BF16, Act::GeluTanh),
            (3, 72, 17, DType::F32, Act::Silu),
        ];
        let mut worst = 0.0f64;
        for (ci, &(m, k, n, dt, act)) in cases.iter().enumerate() {
            let mut g = Gen::new(100 + ci as u64);
            let (x, wv, b, r) = (
                g.vec(m * k, 1.0),
                g.vec(n * k, 0.5),
                g.vec(n, 0.5),
                g.vec(m * n, 1.0),
            );
            let (w, w64) = wt(o, dt, &wv, n, k);
            let (xt, bt) = (t(o, &x, m, k), t(o, &b, 1, n));
            // A fused activation: its input kept, its backward first.
            let z = crate::cpu::linear(&xt, &w, Some(&bt), Act::None).unwrap();
            let dz = o.activation_backward(&z, act, &t(o, &r, m, n)).unwrap();
            let gr = o.linear_backward(&xt, &w, &dz, LinearWants::ALL).unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                let y: Vec<f64> = lin64(&v[0], m, k, &v[1], n, Some(&v[2]))
                    .into_iter()
                    .map(|z| act64(act, z))
                    .collect();
                dot(&r64, &y)
            };
            let (dx, dw, db) = (gr.dx.unwrap(), gr.dw.unwrap(), gr.db.unwrap());
            worst = worst.max(fd_error(
                &[wide(&x), w64, wide(&b)],
                &loss,
                &[(0, &dx.data), (1, &dw.data), (2, &db.data)],
                ci as u64,
            ));
        }
        worst
    }

    fn case_lora(o: &CpuOps) -> f64 {
        let cases = [
            (1, 5, 3, 1, DType::F32, 2.0f32),
            (3, 64, 5, 4, DType::BF16, 0.5),
            (17, 72, 64, 4, DType::F16, 1.0),
            (3, 5, 72, 1, DType::BF16, 0.25),
        ];
        let mut worst = 0.0f64;
        for (ci, &(m, k, n, rk, dt, s)) in cases.iter().enumerate() {
            let mut g = Gen::new(200 + ci as u64);
            let x = g.vec(m * k, 1.0);
            let (wv, av, bv) = (g.vec(n * k, 0.5), g.vec(rk * k, 0.5), g.vec(n * rk, 0.5));
            let (bias, r) = (g.vec(n, 0.5), g.vec(m * n, 1.0));
            let (w, w64) = wt(o, dt, &wv, n, k);
            let (a, _) = wt(o, DType::F32, &av, rk, k);
            let (bm, _) = wt(o, DType::F32, &bv, n, rk);
            let gr = o
                .lora_linear_backward(&t(o, &x, m, k), &w, &a, &bm, s, &t(o, &r, m, n), true, true)
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                let mut y = lin64(&v[0], m, k, &w64, n, Some(&v[3]));
                let tt = lin64(&v[0], m, k, &v[1], rk, None);
                let up = lin64(&tt, m, rk, &v[2], n, None);
                y.iter_mut().zip(&up).for_each(|(y, u)| *y += s as f64 * u);
                dot(&r64, &y)
            };
            let (dx, dbias) = (gr.dx.unwrap(), gr.dbias.unwrap());
            worst = worst.max(fd_error(
                &[wide(&x), wide(&av), wide(&bv), wide(&bias)],
                &loss,
                &[
                    (0, &dx.data),
                    (1, &gr.da.data),
                    (2, &gr.db_lora.data),
                    (3, &dbias.data),
                ],
                ci as u64,
            ));
        }
        worst
    }

    fn case_linear_residual(o: &CpuOps) -> f64 {
        let cases = [
            (1, 5, 3, DType::F32, true),
            (3, 64, 5, DType::F32, false),
            (17, 72, 64, DType::BF16, true),
        ];
        let mut worst = 0.0f64;
        for (ci, &(m, k, n, dt, with_scale)) in cases.iter().enumerate() {
            let mut g = Gen::new(300 + ci as u64);
            let (x, wv, b) = (g.vec(m * k, 1.0), g.vec(n * k, 0.5), g.vec(n, 0.5));
            let (res, sc, r) = (g.vec(m * n, 1.0), g.vec(n, 1.0), g.vec(m * n, 1.0));
            let (w, w64) = wt(o, dt, &wv, n, k);
            let (bt, st) = (t(o, &b, 1, n), t(o, &sc, 1, n));
            let scale = with_scale.then_some(&st);
            let gr = o
                .linear_residual_backward(
                    &t(o, &x, m, k),
                    &w,
                    Some(&bt),
                    scale,
                    &t(o, &r, m, n),
                    LinearWants::ALL,
                    with_scale,
                )
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                let y = lin64(&v[0], m, k, &w64, n, Some(&v[1]));
                let out: Vec<f64> = (0..m * n)
                    .map(|i| v[2][i] + if with_scale { v[3][i % n] } else { 1.0 } * y[i])
                    .collect();
                dot(&r64, &out)
            };
            let (dx, dw, db) = (gr.dx.unwrap(), gr.dw.unwrap(), gr.db.unwrap());
            let mut grads: Vec<(usize, &[f32])> = vec![(0, &dx.data), (2, &r)];
            let dw_err = {
                // dW is checked against the weight's values through the same loss.
                let loss_w = |v: &[Vec<f64>]| {
                    let y = lin64(&wide(&x), m, k, &v[0], n, Some(&wide(&b)));
                    let out: Vec<f64> = (0..m * n)
                        .map(|i| if with_scale { sc[i % n] as f64 } else { 1.0 } * y[i])
                        .collect();
                    dot(&r64, &out)
                };
                fd_error(
                    std::slice::from_ref(&w64),
                    &loss_w,
                    &[(0, &dw.data)],
                    ci as u64,
                )
            };
            grads.push((1, &db.data));
            let ds = gr.dscale;
            if let Some(ds) = &ds {
                grads.push((3, &ds.data));
            }
            worst = worst.max(dw_err).max(fd_error(
                &[wide(&x), wide(&b), wide(&res), wide(&sc)],
                &loss,
                &grads,
                ci as u64,
            ));
        }
        worst
    }

    fn case_patch_embed(o: &CpuOps) -> f64 {
        let cases = [
            (3, 4, 6, 2, 5, DType::F32),
            (6, 8, 8, 4, 3, DType::BF16),
            (1, 3, 3, 3, 1, DType::F32),
        ];
        let mut worst = 0.0f64;
        for (ci, &(c, hh, ww, p, d, dt)) in cases.iter().enumerate() {
            let mut g = Gen::new(400 + ci as u64);
            let kk = c * p * p;
            let (gh, gw) = (hh / p, ww / p);
            let (img, wv, b, r) = (
                g.vec(c * hh * ww, 1.0),
                g.vec(d * kk, 0.5),
                g.vec(d, 0.5),
                g.vec(gh * gw * d, 1.0),
            );
            let (w, w64) = wt(o, dt, &wv, d, kk);
            let (dw, db) = o
                .patch_embed_backward(
                    &t(o, &img, c, hh * ww),
                    hh,
                    ww,
                    p,
                    &w,
                    &t(o, &r, gh * gw, d),
                )
                .unwrap();
            let (img64, r64) = (wide(&img), wide(&r));
            // Conv2d with kernel = stride = p, written out directly.
            let loss = |v: &[Vec<f64>]| {
                let mut l = 0.0;
                for py in 0..gh {
                    for px in 0..gw {
                        for od in 0..d {
                            let mut s = v[1][od];
                            for ch in 0..c {
                                for dy in 0..p {
                                    for dx in 0..p {
                                        s += v[0][od * kk + (ch * p + dy) * p + dx]
                                            * img64
                                                [ch * hh * ww + (py * p + dy) * ww + px * p + dx];
                                    }
                                }
                            }
                            l += r64[(py * gw + px) * d + od] * s;
                        }
                    }
                }
                l
            };
            worst = worst.max(fd_error(
                &[w64, wide(&b)],
                &loss,
                &[(0, &dw.data), (1, &db.data)],
                ci as u64,
            ));
        }
        worst
    }

    const NORM_SHAPES: [(usize, usize, f32); 5] = [
        (1, 5, 1e-6),
        (3, 64, 1e-5),
        (17, 72, 1e-6),
        (17, 5, 1e-5),
        (3, 72, 1e-6),
    ];

    fn case_layernorm(o: &CpuOps) -> f64 {
        let mut worst = 0.0f64;
        for (ci, &(m, k, eps)) in NORM_SHAPES.iter().enumerate() {
            let mut g = Gen::new(500 + ci as u64);
            let x: Vec<f32> = g.vec(m * k, 1.0).iter().map(|v| v + 0.3).collect();
            let (w, b, r) = (g.vec(k, 1.0), g.vec(k, 0.5), g.vec(m * k, 1.0));
            let gr = o
                .layernorm_backward(&t(o, &x, m, k), &t(o, &w, 1, k), eps, &t(o, &r, m, k), true)
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| dot(&r64, &ln64(&v[0], k, &v[1], &v[2], eps as f64));
            let (dw, db) = (gr.dw.unwrap(), gr.db.unwrap());
            worst = worst.max(fd_error(
                &[wide(&x), wide(&w), wide(&b)],
                &loss,
                &[(0, &gr.dx.data), (1, &dw.data), (2, &db.data)],
                ci as u64,
            ));
        }
        worst
    }

    fn case_layernorm_film(o: &CpuOps) -> f64 {
        let mut worst = 0.0f64;
        for (ci, &(m, k, eps)) in NORM_SHAPES.iter().enumerate() {
            let mut g = Gen::new(600 + ci as u64);
            let x: Vec<f32> = g.vec(m * k, 1.0).iter().map(|v| v - 0.2).collect();
            let (w, b, ga, be, r) = (
                g.vec(k, 1.0),
                g.vec(k, 0.5),
                g.vec(k, 0.5),
                g.vec(k, 0.5),
                g.vec(m * k, 1.0),
            );
            let gr = o
                .layernorm_film_backward(
                    &t(o, &x, m, k),
                    &t(o, &w, 1, k),
                    &t(o, &b, 1, k),
                    &t(o, &ga, 1, k),
                    eps,
                    &t(o, &r, m, k),
                    true,
                )
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                let z = ln64(&v[0], k, &v[1], &v[2], eps as f64);
                let y: Vec<f64> = z
                    .iter()
                    .enumerate()
                    .map(|(i, z)| z * (1.0 + v[3][i % k]) + v[4][i % k])
                    .collect();
                dot(&r64, &y)
            };
            let (dw, db, dg, dbe) = (
                gr.dw.unwrap(),
                gr.db.unwrap(),
                gr.dgamma.unwrap(),
                gr.dbeta.unwrap(),
            );
            worst = worst.max(fd_error(
                &[wide(&x), wide(&w), wide(&b), wide(&ga), wide(&be)],
                &loss,
                &[
                    (0, &gr.dx.data),
                    (1, &dw.data),
                    (2, &db.data),
                    (3, &dg.data),
                    (4, &dbe.data),
                ],
                ci as u64,
            ));
        }
        worst
    }

    fn case_rmsnorm(o: &CpuOps) -> f64 {
        let mut worst = 0.0f64;
        for (ci, &(m, k, eps)) in NORM_SHAPES.iter().enumerate() {
            let mut g = Gen::new(700 + ci as u64);
            let (x, w, r) = (g.vec(m * k, 1.0), g.vec(k, 1.0), g.vec(m * k, 1.0));
            let gr = o
                .rmsnorm_backward(&t(o, &x, m, k), &t(o, &w, 1, k), eps, &t(o, &r, m, k), true)
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| dot(&r64, &rms64(&v[0], k, &v[1], eps as f64));
            let dw = gr.dw.unwrap();
            worst = worst.max(fd_error(
                &[wide(&x), wide(&w)],
                &loss,
                &[(0, &gr.dx.data), (1, &dw.data)],
                ci as u64,
            ));
        }
        worst
    }

    /// One attention case: `(lq, lk, heads, kv heads, head dim, causal, layout)`, the layout
    /// being separate tensors with `pad` leading columns, or one fused `[Q | K | V]`.
    #[derive(Clone, Copy)]
    enum Layout {
        Separate { pad: usize },
        Fused,
    }

    fn case_attention(o: &CpuOps) -> f64 {
        let cases = [
            (17, 17, 3, 3, 8, false, Layout::Separate { pad: 0 }),
            (17, 17, 3, 3, 8, false, Layout::Fused),
            (5, 9, 1, 1, 64, true, Layout::Separate { pad: 0 }),
            (17, 5, 3, 3, 8, false, Layout::Separate { pad: 3 }),
            (17, 17, 4, 2, 8, true, Layout::Fused),
            (70, 70, 1, 1, 5, true, Layout::Separate { pad: 0 }),
            (66, 3, 3, 1, 4, false, Layout::Separate { pad: 1 }),
            (3, 3, 1, 1, 72, false, Layout::Fused),
            (1, 1, 1, 1, 5, true, Layout::Separate { pad: 0 }),
        ];
        let mut worst = 0.0f64;
        for (ci, &(lq, lk, nh, nkv, hd, causal, layout)) in cases.iter().enumerate() {
            let mut g = Gen::new(800 + ci as u64);
            let (dq_n, dkv_n) = (nh * hd, nkv * hd);
            let mut p = AttnParams {
                num_kv_heads: nkv,
                causal,
                ..AttnParams::new(nh, hd)
            };
            let r = g.vec(lq * dq_n, 1.0);
            let r64 = wide(&r);
            let dout = t(o, &r, lq, dq_n);
            match layout {
                Layout::Separate { pad } => {
                    p.q_col = pad;
                    p.k_col = pad;
                    p.v_col = pad;
                    let (qc, kc) = (pad + dq_n, pad + dkv_n);
                    let (q, k, v) = (
                        g.vec(lq * qc, 2.0),
                        g.vec(lk * kc, 2.0),
                        g.vec(lk * kc, 1.0),
                    );
                    let (qt, kt, vt) = (t(o, &q, lq, qc), t(o, &k, lk, kc), t(o, &v, lk, kc));
                    let (out, stats) = o.attention_with_stats(&qt, &kt, &vt, &p).unwrap();
                    let want = attn64(&wide(&q), qc, &wide(&k), kc, &wide(&v), kc, lq, lk, &p);
                    worst = worst.max(rel(&out.data, &want));
                    let gr = o
                        .attention_backward(&qt, &kt, &vt, &out, &stats, &dout, &p)
                        .unwrap();
                    // The gradients in the inputs' own layout (zero in the pad columns).
                    let spread = |d: &CpuTensor, rows: usize, cols: usize| {
                        let mut full = vec![0.0f32; rows * cols];
                        put_cols(&mut full, cols, pad, &d.data, d.cols);
                        full
                    };
                    let (dq, dk, dv) = (
                        spread(&gr.dq, lq, qc),
                        spread(&gr.dk, lk, kc),
                        spread(&gr.dv, lk, kc),
                    );
                    let loss = |x: &[Vec<f64>]| {
                        dot(&r64, &attn64(&x[0], qc, &x[1], kc, &x[2], kc, lq, lk, &p))
                    };
                    worst = worst.max(fd_error(
                        &[wide(&q), wide(&k), wide(&v)],
                        &loss,
                        &[(0, &dq), (1, &dk), (2, &dv)],
                        ci as u64,
                    ));
                }
                Layout::Fused => {
                    assert_eq!(lq, lk);
                    p.k_col = dq_n;
                    p.v_col = dq_n + dkv_n;
                    let cols = dq_n + 2 * dkv_n;
                    let x = g.vec(lq * cols, 2.0);
                    let xt = t(o, &x, lq, cols);
                    let (out, stats) = o.attention_with_stats(&xt, &xt, &xt, &p).unwrap();
                    let x64 = wide(&x);
                    worst = worst.max(rel(
                        &out.data,
                        &attn64(&x64, cols, &x64, cols, &x64, cols, lq, lk, &p),
                    ));
                    let gr = o
                        .attention_backward(&xt, &xt, &xt, &out, &stats, &dout, &p)
                        .unwrap();
                    let d = crate::cpu::concat_channels(&[&gr.dq, &gr.dk, &gr.dv]).unwrap();
                    let loss = |v: &[Vec<f64>]| {
                        dot(
                            &r64,
                            &attn64(&v[0], cols, &v[0], cols, &v[0], cols, lq, lk, &p),
                        )
                    };
                    worst = worst.max(fd_error(&[x64], &loss, &[(0, &d.data)], ci as u64));
                }
            }
        }
        worst
    }

    fn case_rope(o: &CpuOps) -> f64 {
        let cases = [
            (3, 1, 8, 0, 0, 1e4f32),
            (17, 3, 8, 5, 40, 1e4),
            (1, 2, 64, 3, 7, 5e5),
            (17, 1, 72, 0, 3, 1e4),
        ];
        let mut worst = 0.0f64;
        for (ci, &(rows, nh, hd, extra, off, theta)) in cases.iter().enumerate() {
            let mut g = Gen::new(900 + ci as u64);
            let cols = nh * hd + extra;
            let p = RopeParams {
                num_heads: nh,
                head_dim: hd,
                theta,
                pos_offset: off,
            };
            let (x, r) = (g.vec(rows * cols, 1.0), g.vec(rows * cols, 1.0));
            let dx = o.rope_backward(&t(o, &r, rows, cols), &p).unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| dot(&r64, &rope64(&v[0], cols, &p));
            worst = worst.max(fd_error(&[wide(&x)], &loss, &[(0, &dx.data)], ci as u64));
        }
        worst
    }

    fn case_activation(o: &CpuOps) -> f64 {
        let mut worst = 0.0f64;
        for (ai, act) in [Act::None, Act::Gelu, Act::GeluTanh, Act::Relu, Act::Silu]
            .into_iter()
            .enumerate()
        {
            for (si, &(m, k)) in [(3, 5), (17, 72), (1, 64)].iter().enumerate() {
                let mut g = Gen::new(1000 + 10 * ai as u64 + si as u64);
                // Clear of ReLU's kink at 0 by far more than the difference step.
                let (x, r) = (g.away(m * k, 3.0, 0.02), g.vec(m * k, 1.0));
                let dx = o
                    .activation_backward(&t(o, &x, m, k), act, &t(o, &r, m, k))
                    .unwrap();
                let r64 = wide(&r);
                let loss =
                    |v: &[Vec<f64>]| v[0].iter().zip(&r64).map(|(&x, r)| r * act64(act, x)).sum();
                worst = worst.max(fd_error(&[wide(&x)], &loss, &[(0, &dx.data)], si as u64));
            }
        }
        worst
    }

    fn case_silu_mul(o: &CpuOps) -> f64 {
        let mut worst = 0.0f64;
        for (ci, &(m, i)) in [(1, 5), (17, 72), (3, 64)].iter().enumerate() {
            let mut g = Gen::new(1100 + ci as u64);
            let (gu, r) = (g.vec(m * 2 * i, 3.0), g.vec(m * i, 1.0));
            let d = o
                .silu_mul_backward(&t(o, &gu, m, 2 * i), &t(o, &r, m, i))
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                let mut l = 0.0;
                for row in 0..m {
                    for c in 0..i {
                        let (gv, uv) = (v[0][row * 2 * i + c], v[0][row * 2 * i + i + c]);
                        l += r64[row * i + c] * act64(Act::Silu, gv) * uv;
                    }
                }
                l
            };
            worst = worst.max(fd_error(&[wide(&gu)], &loss, &[(0, &d.data)], ci as u64));
        }
        worst
    }

    fn case_residual(o: &CpuOps) -> f64 {
        let mut worst = 0.0f64;
        for (ci, &(m, k, with_scale)) in [(3, 5, true), (17, 72, false), (1, 64, true)]
            .iter()
            .enumerate()
        {
            let mut g = Gen::new(1200 + ci as u64);
            let (x, y, s, r) = (
                g.vec(m * k, 1.0),
                g.vec(m * k, 1.0),
                g.vec(k, 1.0),
                g.vec(m * k, 1.0),
            );
            let st = t(o, &s, 1, k);
            let gr = o
                .residual_backward(
                    &t(o, &y, m, k),
                    with_scale.then_some(&st),
                    &t(o, &r, m, k),
                    with_scale,
                )
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                (0..m * k)
                    .map(|i| {
                        r64[i] * (v[0][i] + if with_scale { v[2][i % k] } else { 1.0 } * v[1][i])
                    })
                    .sum()
            };
            let mut grads: Vec<(usize, &[f32])> = vec![(0, &r), (1, &gr.dy.data)];
            if let Some(ds) = &gr.dscale {
                grads.push((2, &ds.data));
            }
            worst = worst.max(fd_error(
                &[wide(&x), wide(&y), wide(&s)],
                &loss,
                &grads,
                ci as u64,
            ));
        }
        worst
    }

    fn case_film(o: &CpuOps) -> f64 {
        let mut worst = 0.0f64;
        for (ci, &(m, k)) in [(3, 5), (17, 72), (1, 64)].iter().enumerate() {
            let mut g = Gen::new(1300 + ci as u64);
            let (x, ga, be, r) = (
                g.vec(m * k, 1.0),
                g.vec(k, 0.5),
                g.vec(k, 0.5),
                g.vec(m * k, 1.0),
            );
            let gr = o
                .film_backward(&t(o, &x, m, k), &t(o, &ga, 1, k), &t(o, &r, m, k))
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                (0..m * k)
                    .map(|i| r64[i] * (v[0][i] * (1.0 + v[1][i % k]) + v[2][i % k]))
                    .sum()
            };
            worst = worst.max(fd_error(
                &[wide(&x), wide(&ga), wide(&be)],
                &loss,
                &[(0, &gr.dx.data), (1, &gr.dgamma.data), (2, &gr.dbeta.data)],
                ci as u64,
            ));
        }
        worst
    }

    fn case_mean_tokens(o: &CpuOps) -> f64 {
        let mut worst = 0.0f64;
        for (ci, &(m, k)) in [(1, 5), (17, 72), (3, 64)].iter().enumerate() {
            let mut g = Gen::new(1400 + ci as u64);
            let (x, r) = (g.vec(m * k, 1.0), g.vec(k, 1.0));
            let dx = o.mean_tokens_backward(&t(o, &r, 1, k), m).unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                (0..k)
                    .map(|c| r64[c] * (0..m).map(|i| v[0][i * k + c]).sum::<f64>() / m as f64)
                    .sum()
            };
            worst = worst.max(fd_error(&[wide(&x)], &loss, &[(0, &dx.data)], ci as u64));
        }
        worst
    }

    fn case_concat_tokens(o: &CpuOps) -> f64 {
        let cases: [(&[usize], usize); 3] = [(&[1, 3, 17], 5), (&[3, 3], 64), (&[17], 72)];
        let mut worst = 0.0f64;
        for (ci, &(rows, k)) in cases.iter().enumerate() {
            let mut g = Gen::new(1500 + ci as u64);
            let total: usize = rows.iter().sum();
            let parts: Vec<Vec<f32>> = rows.iter().map(|&r| g.vec(r * k, 1.0)).collect();
            let r = g.vec(total * k, 1.0);
            let d = o.concat_tokens_backward(&t(o, &r, total, k), rows).unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                let cat: Vec<f64> = v.iter().flatten().copied().collect();
                dot(&r64, &cat)
            };
            let inputs: Vec<Vec<f64>> = parts.iter().map(|p| wide(p)).collect();
            let grads: Vec<(usize, &[f32])> = d
                .iter()
                .enumerate()
                .map(|(i, d)| (i, &d.data[..]))
                .collect();
            worst = worst.max(fd_error(&inputs, &loss, &grads, ci as u64));
        }
        worst
    }

    fn case_concat_channels(o: &CpuOps) -> f64 {
        let cases: [(usize, &[usize]); 3] = [(3, &[5, 64, 3]), (17, &[72, 1]), (1, &[5, 5])];
        let mut worst = 0.0f64;
        for (ci, &(m, cols)) in cases.iter().enumerate() {
            let mut g = Gen::new(1600 + ci as u64);
            let total: usize = cols.iter().sum();
            let parts: Vec<Vec<f32>> = cols.iter().map(|&c| g.vec(m * c, 1.0)).collect();
            let r = g.vec(m * total, 1.0);
            let d = o
                .concat_channels_backward(&t(o, &r, m, total), cols)
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                let mut l = 0.0;
                for i in 0..m {
                    let mut c0 = 0;
                    for (p, &c) in v.iter().zip(cols) {
                        for j in 0..c {
                            l += r64[i * total + c0 + j] * p[i * c + j];
                        }
                        c0 += c;
                    }
                }
                l
            };
            let inputs: Vec<Vec<f64>> = parts.iter().map(|p| wide(p)).collect();
            let grads: Vec<(usize, &[f32])> = d
                .iter()
                .enumerate()
                .map(|(i, d)| (i, &d.data[..]))
                .collect();
            worst = worst.max(fd_error(&inputs, &loss, &grads, ci as u64));
        }
        worst
    }

    fn case_slice_tokens(o: &CpuOps) -> f64 {
        let mut worst = 0.0f64;
        for (ci, &(rows, k, start, len)) in [(17, 5, 3, 7), (3, 64, 1, 2), (17, 72, 16, 1)]
            .iter()
            .enumerate()
        {
            let mut g = Gen::new(1700 + ci as u64);
            let (x, r) = (g.vec(rows * k, 1.0), g.vec(len * k, 1.0));
            let dx = o
                .slice_tokens_backward(&t(o, &r, len, k), rows, start)
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| dot(&r64, &v[0][start * k..(start + len) * k]);
            worst = worst.max(fd_error(&[wide(&x)], &loss, &[(0, &dx.data)], ci as u64));
        }
        worst
    }

    fn case_gather_rows(o: &CpuOps) -> f64 {
        let cases: [(usize, usize, &[u32], DType); 3] = [
            (11, 5, &[3, 0, 3, 10, 3, 7], DType::F32),
            (3, 72, &[2, 2, 1], DType::BF16),
            (17, 64, &[16], DType::F32),
        ];
        let mut worst = 0.0f64;
        for (ci, &(v_rows, d, ids, dt)) in cases.iter().enumerate() {
            let mut g = Gen::new(1800 + ci as u64);
            let (tab, r) = (g.vec(v_rows * d, 1.0), g.vec(ids.len() * d, 1.0));
            let (_, tab64) = wt(o, dt, &tab, v_rows, d);
            let dt_ = o
                .gather_rows_backward(&t(o, &r, ids.len(), d), ids, v_rows)
                .unwrap();
            let r64 = wide(&r);
            let loss = |v: &[Vec<f64>]| {
                ids.iter()
                    .enumerate()
                    .map(|(i, &id)| {
                        dot(
                            &r64[i * d..(i + 1) * d],
                            &v[0][id as usize * d..(id as usize + 1) * d],
                        )
                    })
                    .sum()
            };
            worst = worst.max(fd_error(&[tab64], &loss, &[(0, &dt_.data)], ci as u64));
        }
        worst
    }

    fn case_l1_loss(o: &CpuOps) -> f64 {
        // `[B·K, A]`: batch 1 × chunk 8 × 7 dims, batch 2 × 5 × 14, one row.
        let mut worst = 0.0f64;
        for (ci, &(rows, cols, gs)) in [(8, 7, 1.0f32), (10, 14, 0.25), (1, 7, 0.5)]
            .iter()
            .enumerate()
        {
            let mut g = Gen::new(1900 + ci as u64);
            let target = g.vec(rows * cols, 1.0);
            let diff = g.away(rows * cols, 0.5, 0.01);
            let pred: Vec<f32> = target.iter().zip(&diff).map(|(t, d)| t + d).collect();
            let l = o
                .l1_loss(&t(o, &pred, rows, cols), &t(o, &target, rows, cols), gs)
                .unwrap();
            let t64 = wide(&target);
            let loss = |v: &[Vec<f64>]| {
                gs as f64
                    * v[0]
                        .iter()
                        .zip(&t64)
                        .map(|(p, t)| (p - t).abs())
                        .sum::<f64>()
                    / (rows * cols) as f64
            };
            let p64 = wide(&pred);
            worst = worst.max(rel(&l.loss.data, &[loss(std::slice::from_ref(&p64))]));
            worst = worst.max(fd_error(&[p64], &loss, &[(0, &l.dpred.data)], ci as u64));
        }
        worst
    }

    /// Three AdamW steps against torch's formula written out in f64.
    fn case_adamw(o: &CpuOps) -> f64 {
        let hp = AdamW::default();
        let mut g = Gen::new(2000);
        let n = 64;
        // Small enough that f32's spacing near p (≤ 4e-9) is far below the update (≈ 3·lr),
        // large enough that weight decay moves it measurably.
        let p0 = g.vec(n, 0.05);
        // Gradients of every magnitude, down to where ε matters, and one always zero.
        let grads: Vec<Vec<f32>> = (0..3)
            .map(|_| {
                g.vec(n, 1.0)
                    .iter()
                    .enumerate()
                    .map(|(i, v)| {
                        if i == 0 {
                            0.0
                        } else {
                            v * 10f32.powi(-((i % 10) as i32))
                        }
                    })
                    .collect()
            })
            .collect();
        let (mut p, mut m, mut v) = (
            t(o, &p0, 1, n),
            t(o, &vec![0.0; n], 1, n),
            t(o, &vec![0.0; n], 1, n),
        );
        for (s, gr) in grads.iter().enumerate() {
            o.adamw(&mut p, &t(o, gr, 1, n), &mut m, &mut v, s as u64 + 1, &hp)
                .unwrap();
        }
        let (mut rp, mut rm, mut rv) = (wide(&p0), vec![0.0f64; n], vec![0.0f64; n]);
        for (s, gr) in grads.iter().enumerate() {
            let step = (s + 1) as i32;
            let bc1 = 1.0 - hp.beta1.powi(step);
            let bc2 = 1.0 - hp.beta2.powi(step);
            for i in 0..n {
                let gi = gr[i] as f64;
                rp[i] *= 1.0 - hp.lr * hp.weight_decay;
                rm[i] = hp.beta1 * rm[i] + (1.0 - hp.beta1) * gi;
                rv[i] = hp.beta2 * rv[i] + (1.0 - hp.beta2) * gi * gi;
                rp[i] -= hp.lr / bc1 * rm[i] / (rv[i].sqrt() / bc2.sqrt() + hp.eps);
            }
        }
        // The update (p − p₀) is what must be right; p itself is dominated by p₀.
        let upd: Vec<f32> = p
            .data
            .iter()
            .zip(&p0)
            .map(|(a, b)| (*a as f64 - *b as f64) as f32)
            .collect();
        let rupd: Vec<f64> = rp.iter().zip(&p0).map(|(a, &b)| a - b as f64).collect();
        rel(&upd, &rupd)
            .max(rel(&m.data, &rm))
            .max(rel(&v.data, &rv))
    }

    fn case_clip_grad_norm(o: &CpuOps) -> f64 {
        let mut g = Gen::new(2100);
        let parts = [g.vec(15, 1.0), g.vec(64 * 5, 0.1), g.vec(1, 3.0)];
        let norm: f64 = parts
            .iter()
            .flatten()
            .map(|&v| (v as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        let mut worst = 0.0f64;
        for max_norm in [0.5 * norm as f32, 2.0 * norm as f32] {
            let mut ts: Vec<CpuTensor> = parts.iter().map(|p| t(o, p, 1, p.len())).collect();
            let got = {
                let mut refs: Vec<&mut CpuTensor> = ts.iter_mut().collect();
                o.clip_grad_norm(&mut refs, max_norm).unwrap()
            };
            worst = worst.max(rel(&[got], &[norm]));
            let coef = (max_norm as f64 / (norm + 1e-6)).min(1.0);
            for (tn, p) in ts.iter().zip(&parts) {
                let want: Vec<f64> = p.iter().map(|&v| v as f64 * coef).collect();
                worst = worst.max(rel(&tn.data, &want));
            }
        }
        worst
    }

    /// Two micro-batches, each loss divided by 2 (OFT's `1/G`), accumulated: the gradient of
    /// the whole batch.
    fn case_accumulate(o: &CpuOps) -> f64 {
        let mut g = Gen::new(2200);
        let (m, k, n) = (6, 5, 7);
        let (x, wv, target) = (g.vec(m * k, 1.0), g.vec(n * k, 0.5), g.vec(m * n, 1.0));
        let (w, _) = wt(o, DType::F32, &wv, n, k);
        let dw_of = |rows: std::ops::Range<usize>, gs: f32| {
            let xt = t(o, &x[rows.start * k..rows.end * k], rows.len(), k);
            let y = crate::cpu::linear(&xt, &w, None, Act::None).unwrap();
            let tt = t(o, &target[rows.start * n..rows.end * n], rows.len(), n);
            let l = o.l1_loss(&y, &tt, gs).unwrap();
            let want = LinearWants {
                dx: false,
                dw: true,
                db: false,
            };
            o.linear_backward(&xt, &w, &l.dpred, want)
                .unwrap()
                .dw
                .unwrap()
        };
        let whole = dw_of(0..m, 1.0);
        let mut acc = o.zeros(n, k).unwrap();
        o.accumulate(&mut acc, &dw_of(0..m / 2, 0.5)).unwrap();
        o.accumulate(&mut acc, &dw_of(m / 2..m, 0.5)).unwrap();
        rel(&acc.data, &wide(&whole.data))
    }

    // ---- the tests -----------------------------------------------------------------------

    #[test]
    fn backward_matches_finite_differences() {
        let o = CpuOps::with_profile(false);
        let mut failed = Vec::new();
        eprintln!("{:<18} {:>10} {:>10}", "op", "worst", "tolerance");
        for &(op, tol, run) in OPS {
            let err = run(&o);
            eprintln!("{op:<18} {err:>10.2e} {tol:>10.0e}");
            if err.is_nan() || err > tol {
                failed.push(format!("{op}: {err:e} > {tol:e}"));
            }
        }
        assert!(failed.is_empty(), "gradients off: {failed:?}");
    }

    /// Each check fails when its op's backward is broken (a sign flip, a dropped term, a wrong
    /// offset or normaliser), so none passes vacuously.
    #[test]
    fn backward_mutations_fail_their_check() {
        let o = CpuOps::with_profile(false);
        let mut passed = Vec::new();
        for &(op, tol, run) in OPS {
            let _broken = Break::op(op);
            let err = run(&o);
            eprintln!("{op:<18} broken: {err:>10.2e} (tolerance {tol:.0e})");
            if err <= tol {
                passed.push(format!("{op}: {err:e} <= {tol:e}"));
            }
        }
        assert!(passed.is_empty(), "broken backwards passed: {passed:?}");
    }

    /// The results do not depend on the thread count.
    #[test]
    fn backward_is_deterministic_across_thread_counts() {
        let run = || {
            let o = CpuOps::with_profile(false);
            let mut g = Gen::new(2300);
            let (m, k, n) = (300, 257, 130);
            let (x, wv, dy) = (g.vec(m * k, 1.0), g.vec(n * k, 0.5), g.vec(m * n, 1.0));
            let (w, _) = wt(&o, DType::BF16, &wv, n, k);
            let lin = o
                .linear_backward(&t(&o, &x, m, k), &w, &t(&o, &dy, m, n), LinearWants::ALL)
                .unwrap();
            let (l, nh, hd) = (150, 4, 16);
            let p = AttnParams {
                num_kv_heads: 2,
                causal: true,
                ..AttnParams::new(nh, hd)
            };
            let q = t(&o, &g.vec(l * nh * hd, 2.0), l, nh * hd);
            let kv = t(&o, &g.vec(l * 2 * hd, 2.0), l, 2 * hd);
            let (out, st) = o.attention_with_stats(&q, &kv, &kv, &p).unwrap();
            let a = o
                .attention_backward(
                    &q,
                    &kv,
                    &kv,
                    &out,
                    &st,
                    &t(&o, &g.vec(l * nh * hd, 1.0), l, nh * hd),
                    &p,
                )
                .unwrap();
            let ln = o
                .layernorm_backward(
                    &t(&o, &x, m, k),
                    &t(&o, &g.vec(k, 1.0), 1, k),
                    1e-6,
                    &t(&o, &x, m, k),
                    true,
                )
                .unwrap();
            [
                lin.dx.unwrap().data,
                lin.dw.unwrap().data,
                lin.db.unwrap().data,
                a.dq.data,
                a.dk.data,
                a.dv.data,
                ln.dx.data,
                ln.dw.unwrap().data,
            ]
        };
        let pool = |n| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
        };
        let one = pool(1).install(run);
        let three = pool(3).install(run);
        for (i, (a, b)) in one.iter().zip(&three).enumerate() {
            assert!(
                a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "output {i} differs between 1 and 3 threads"
            );
        }
    }

    /// The forward with statistics is the forward.
    #[test]
    fn attention_with_stats_is_the_forward() {
        let o = CpuOps::with_profile(false);
        let mut g = Gen::new(2400);
        let p = AttnParams {
            causal: true,
            ..AttnParams::fused_qkv(3, 8)
        };
        let x = t(&o, &g.vec(70 * 72, 2.0), 70, 72);
        let (out, stats) = o.attention_with_stats(&x, &x, &x, &p).unwrap();
        let want = o.attention(&x, &x, &x, &p).unwrap();
        assert_eq!(stats.dims(), (70, 6));
        let err = rel(&out.data, &wide(&want.data));
        assert!(
            err < 1e-6,
            "attention_with_stats differs from attention by {err:e}"
        );
    }

    #[test]
    fn l1_gradient_is_zero_where_prediction_meets_target() {
        let o = CpuOps::with_profile(false);
        let v = t(&o, &[0.5, -1.0, 2.0, 0.0], 2, 2);
        let l = o.l1_loss(&v, &v, 1.0).unwrap();
        assert_eq!(l.loss.data, vec![0.0]);
        assert!(l.dpred.data.iter().all(|&d| d == 0.0));
        let z = o
            .activation_backward(&t(&o, &[0.0], 1, 1), Act::Relu, &t(&o, &[1.0], 1, 1))
            .unwrap();
        assert_eq!(z.data, vec![0.0], "ReLU's derivative at 0 is PyTorch's 0");
    }

    fn err<T>(r: Result<T>) -> String {
        format!("{:#}", r.map(drop).expect_err("a bad shape was accepted"))
    }

    #[test]
    fn backward_shapes_are_checked() {
        let o = CpuOps::with_profile(false);
        let z = |r, c| o.zeros(r, c).unwrap();
        let (w, _) = wt(&o, DType::BF16, &[0.0; 12], 4, 3);
        assert_eq!(
            err(o.linear_backward(&z(2, 3), &w, &z(2, 5), LinearWants::ALL)),
            "linear_backward: dy is [2, 5], the output [2, 4]"
        );
        assert_eq!(
            err(o.linear_backward(&z(2, 2), &w, &z(2, 4), LinearWants::ALL)),
            "linear: x is [2, 2] but W is [4, 3]"
        );
        let p = AttnParams::new(2, 4);
        assert_eq!(
            err(o.attention_backward(
                &z(3, 8),
                &z(5, 8),
                &z(5, 8),
                &z(3, 8),
                &z(3, 2),
                &z(3, 8),
                &p
            )),
            "attention_backward: stats is [3, 2], the output [3, 4]"
        );
        assert_eq!(
            err(o.concat_tokens_backward(&z(5, 2), &[1, 3])),
            "concat_tokens_backward: parts of [1, 3] rows, dy has 5"
        );
        assert_eq!(
            err(o.gather_rows_backward(&z(2, 3), &[0, 4], 4)),
            "gather_rows: id 4 outside a table of 4 rows"
        );
        assert!(o.slice_tokens_backward(&z(3, 2), 4, 2).is_err());
        assert!(o.mean_tokens_backward(&z(2, 2), 3).is_err());
        let (mut p1, mut m1, mut v1) = (z(1, 3), z(1, 3), z(1, 3));
        assert_eq!(
            err(o.adamw(&mut p1, &z(1, 3), &mut m1, &mut v1, 0, &AdamW::default())),
            "adamw: steps count from 1"
        );
        assert!(o.residual_backward(&z(2, 2), None, &z(2, 2), true).is_err());
    }
}
