use super::CpuTensor;
use crate::ops::check::{self, Dims};
use crate::ops::{rope_table, AttnParams, RopeParams};
use anyhow::Result;
use faer::{linalg::matmul::matmul, Accum, Mat, MatRef, Par};

/// Softmax attention per head with faer products; masked keys get weight exactly zero.
pub fn attention(q: &CpuTensor, k: &CpuTensor, v: &CpuTensor, p: &AttnParams) -> Result<CpuTensor> {
    check::attention(q.dims(), k.dims(), v.dims(), p)?;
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

/// HF `rotate_half` RoPE: `out = x·cos + rotate_half(x)·sin` per head.
pub fn rope(x: &CpuTensor, p: &RopeParams) -> Result<CpuTensor> {
    check::rope(x.dims(), p)?;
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
