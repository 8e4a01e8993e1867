//! One checking function per op: its cases, each analytic gradient against central finite
//! differences of the f64 forward; returns the worst relative error.

use super::reference::*;
use super::*;

pub(super) fn case_linear(o: &CpuOps) -> f64 {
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

pub(super) fn case_lora(o: &CpuOps) -> f64 {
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

pub(super) fn case_linear_residual(o: &CpuOps) -> f64 {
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

pub(super) fn case_patch_embed(o: &CpuOps) -> f64 {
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
                                        * img64[ch * hh * ww + (py * p + dy) * ww + px * p + dx];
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

pub(super) fn case_layernorm(o: &CpuOps) -> f64 {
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

pub(super) fn case_layernorm_film(o: &CpuOps) -> f64 {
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

pub(super) fn case_rmsnorm(o: &CpuOps) -> f64 {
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

pub(super) fn case_attention(o: &CpuOps) -> f64 {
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

pub(super) fn case_rope(o: &CpuOps) -> f64 {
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

pub(super) fn case_activation(o: &CpuOps) -> f64 {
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

pub(super) fn case_silu_mul(o: &CpuOps) -> f64 {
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

pub(super) fn case_residual(o: &CpuOps) -> f64 {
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
                .map(|i| r64[i] * (v[0][i] + if with_scale { v[2][i % k] } else { 1.0 } * v[1][i]))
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

pub(super) fn case_film(o: &CpuOps) -> f64 {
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

pub(super) fn case_mean_tokens(o: &CpuOps) -> f64 {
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

pub(super) fn case_concat_tokens(o: &CpuOps) -> f64 {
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

pub(super) fn case_concat_channels(o: &CpuOps) -> f64 {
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

pub(super) fn case_slice_tokens(o: &CpuOps) -> f64 {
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

pub(super) fn case_gather_rows(o: &CpuOps) -> f64 {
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

pub(super) fn case_l1_loss(o: &CpuOps) -> f64 {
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
pub(super) fn case_adamw(o: &CpuOps) -> f64 {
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

pub(super) fn case_clip_grad_norm(o: &CpuOps) -> f64 {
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
pub(super) fn case_accumulate(o: &CpuOps) -> f64 {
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
