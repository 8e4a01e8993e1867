use super::CpuTensor;
use crate::ops::{rope_table, AttnParams, RopeParams};
use anyhow::{ensure, Result};
use faer::{linalg::matmul::matmul, Accum, Mat, MatRef, Par};

pub fn check_attention_shapes(
    (lq, qc): (usize, usize),
    (lk, kc): (usize, usize),
    (lv, vc): (usize, usize),
    p: &AttnParams,
) -> Result<()> {
    let (h, hk, hd) = (p.num_heads, p.num_kv_heads, p.head_dim);
    ensure!(
        h > 0 && hk > 0 && h % hk == 0,
        "attention: {h} heads over {hk} kv heads"
    );
    ensure!(
        hd > 0 && hd <= 128,
        "attention: head dim {hd} not in 1..=128"
    );
    ensure!(
        p.q_col + h * hd <= qc,
        "attention: q needs columns up to {}, has {qc}",
        p.q_col + h * hd
    );
    ensure!(
        p.k_col + hk * hd <= kc,
        "attention: k needs columns up to {}, has {kc}",
        p.k_col + hk * hd
    );
    ensure!(
        p.v_col + hk * hd <= vc,
        "attention: v needs columns up to {}, has {vc}",
        p.v_col + hk * hd
    );
    ensure!(lk == lv && lk > 0, "attention: {lk} keys but {lv} values");
    ensure!(lq > 0, "attention: no queries");
    ensure!(
        !p.causal || lk >= lq,
        "attention: causal mask needs Lk >= Lq"
    );
    Ok(())
}

/// Softmax attention per head with faer products; masked keys get weight exactly zero.
pub fn attention(q: &CpuTensor, k: &CpuTensor, v: &CpuTensor, p: &AttnParams) -> Result<CpuTensor> {
    check_attention_shapes((q.rows, q.cols), (k.rows, k.cols), (v.rows, v.cols), p)?;
    let (lq, lk, hd) = (q.rows, k.rows, p.head_dim);
    let group = p.num_heads / p.num_kv_heads;
    let offset = lk - lq.min(lk);
    let mut out = CpuTensor::zeros(lq, p.num_heads * hd);
    for h in 0..p.num_heads {
        let kh = h / group;
        let qm =
            MatRef::from_row_major_slice_with_stride(&q.data[p.q_col + h * hd..], lq, hd, q.cols);
        let km =
            MatRef::from_row_major_slice_with_stride(&k.data[p.k_col + kh * hd..], lk, hd, k.cols);
        let vm =
            MatRef::from_row_major_slice_with_stride(&v.data[p.v_col + kh * hd..], lk, hd, v.cols);
        let mut s = Mat::<f32>::zeros(lq, lk);
        matmul(
            s.as_mut(),
            Accum::Replace,
            qm,
            km.transpose(),
            p.scale,
            Par::rayon(0),
        );
        for i in 0..lq {
            let visible = if p.causal { i + offset + 1 } else { lk };
            let mut mx = f32::NEG_INFINITY;
            for j in 0..visible {
                mx = mx.max(s[(i, j)]);
            }
            let mut sum = 0.0f64;
            for j in 0..lk {
                let e = if j < visible {
                    ((s[(i, j)] - mx) as f64).exp()
                } else {
                    0.0
                };
                s[(i, j)] = e as f32;
                sum += e;
            }
            for j in 0..lk {
                s[(i, j)] = (s[(i, j)] as f64 / sum) as f32;
            }
        }
        let mut o = Mat::<f32>::zeros(lq, hd);
        matmul(
            o.as_mut(),
            Accum::Replace,
            s.as_ref(),
            vm,
            1.0f32,
            Par::rayon(0),
        );
        for i in 0..lq {
            for d in 0..hd {
                out.data[i * p.num_heads * hd + h * hd + d] = o[(i, d)];
            }
        }
    }
    Ok(out)
}

pub fn check_rope_shapes(x: (usize, usize), p: &RopeParams) -> Result<()> {
    ensure!(p.head_dim % 2 == 0, "rope: head dim {} is odd", p.head_dim);
    ensure!(
        x.1 >= p.num_heads * p.head_dim,
        "rope: {} columns, fewer than {} heads × {}",
        x.1,
        p.num_heads,
        p.head_dim
    );
    Ok(())
}

/// HF `rotate_half` RoPE: `out = x·cos + rotate_half(x)·sin` per head.
pub fn rope(x: &CpuTensor, p: &RopeParams) -> Result<CpuTensor> {
    check_rope_shapes((x.rows, x.cols), p)?;
    let half = p.head_dim / 2;
    let (cos, sin) = rope_table(p.theta, p.head_dim, p.pos_offset + x.rows);
    let mut out = x.clone();
    for r in 0..x.rows {
        let pos = p.pos_offset + r;
        for h in 0..p.num_heads {
            let base = r * x.cols + h * p.head_dim;
            for i in 0..half {
                let (c, s) = (cos[pos * half + i], sin[pos * half + i]);
                let x1 = x.data[base + i];
                let x2 = x.data[base + half + i];
                out.data[base + i] = x1 * c - x2 * s;
                out.data[base + half + i] = x2 * c + x1 * s;
            }
        }
    }
    Ok(out)
}
