//! Small f64 forwards written from `model.md`: what the finite differences differentiate.

use super::*;

pub(super) fn act64(act: Act, x: f64) -> f64 {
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
pub(super) fn lin64(
    x: &[f64],
    m: usize,
    k: usize,
    w: &[f64],
    n: usize,
    b: Option<&[f64]>,
) -> Vec<f64> {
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

pub(super) fn ln64(x: &[f64], k: usize, w: &[f64], b: &[f64], eps: f64) -> Vec<f64> {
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

pub(super) fn rms64(x: &[f64], k: usize, w: &[f64], eps: f64) -> Vec<f64> {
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
pub(super) fn attn64(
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
pub(super) fn rope64(x: &[f64], cols: usize, p: &RopeParams) -> Vec<f64> {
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
