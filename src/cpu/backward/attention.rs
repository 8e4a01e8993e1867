//! Attention's backward, one kv head at a time, recomputed from the forward's saved row max
//! and sum statistics one block of [`super::QUERY_BLOCK`] queries at a time.

use super::*;

/// Rows of one head of `t`: `[rows, hd]` starting at row `r0`, column `col`.
pub(super) fn head_rows(
    t: &CpuTensor,
    r0: usize,
    rows: usize,
    col: usize,
    hd: usize,
) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice_with_stride(&t.data[r0 * t.cols + col..], rows, hd, t.cols)
}

/// Keys visible to query `i` (the forward's mask: `j <= i + (Lk − Lq)` when causal).
pub(super) fn visible(p: &AttnParams, i: usize, lq: usize, lk: usize) -> usize {
    if p.causal {
        (i + (lk - lq.min(lk)) + 1).min(lk)
    } else {
        lk
    }
}

/// One head of attention's forward with statistics: `(o [Lq, hd], max [Lq], sum [Lq])`.
pub(super) fn attn_head_forward(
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
    let mut o = pool::zeroed(lq * hd);
    let (mut mx, mut sm) = (vec![0.0f32; lq], vec![0.0f32; lq]);
    let mut s = pool::uninit(QUERY_BLOCK.min(lq) * lk);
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
            let (m, sum) = crate::cpu::fastmath::softmax_in_place(row, vis);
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
    pool::recycle(s);
    (o, mx, sm)
}

/// The backward of the heads sharing kv head `kh`: `(dk [Lk, hd], dv [Lk, hd], dq per head)`.
#[allow(clippy::too_many_arguments)]
pub(super) fn attn_kv_head_backward(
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
    let mut dk = pool::zeroed(lk * hd);
    let mut dv = pool::zeroed(lk * hd);
    let mut dqs = Vec::with_capacity(group);
    let cap = QUERY_BLOCK.min(lq) * lk;
    // One block's probabilities and score gradients.
    let (mut pb, mut ds) = (pool::uninit(cap), pool::uninit(cap));
    let mut first = true;
    for h in kh * group..(kh + 1) * group {
        let mut dq = pool::zeroed(lq * hd);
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
                crate::cpu::fastmath::softmax_from_stats(prow, vis, m, l);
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
    pool::recycle(pb);
    pool::recycle(ds);
    (dk, dv, dqs)
}

/// Copy a contiguous `[rows, hd]` block into columns `[col, col + hd)` of `dst [rows, cols]`.
pub(super) fn put_cols(dst: &mut [f32], cols: usize, col: usize, src: &[f32], hd: usize) {
    for (drow, srow) in dst.chunks_exact_mut(cols).zip(src.chunks_exact(hd)) {
        drow[col..col + hd].copy_from_slice(srow);
    }
}
