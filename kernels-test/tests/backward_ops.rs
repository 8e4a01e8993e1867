//! The GPU backward kernels of the norm, attention, pointwise and token groups against the CPU
//! reference (`tacfilm::cpu::backward`): seeded inputs over odd shapes (rows 7, 33 columns,
//! 13 queries over 9 keys, grouped-query heads, fused QKV column offsets, head dims 8 and 64)
//! and round ones, every output in guard mode. Each op's tolerance says why it is what it is.

use kernels_test::{env_options, gpu_or_skip};
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::{GpuOps, GpuOptions};
use tacfilm::ops::backward::Backward;
use tacfilm::ops::{Act, AttnParams, Ops, RopeParams};
use tacfilm::rng::SplitMix64;

/// How far one op's GPU output may be from the CPU's: normalised mean squared error
/// (`Σ(a − r)² / Σ r²`) and the largest absolute difference relative to `max |r|`.
#[derive(Clone, Copy)]
struct Tol {
    nmse: f64,
    max_rel: f64,
}

impl Tol {
    const EXACT: Tol = Tol {
        nmse: 0.0,
        max_rel: 0.0,
    };
    const fn new(nmse: f64, max_rel: f64) -> Tol {
        Tol { nmse, max_rel }
    }
}

/// f32 row reductions (tree or subgroup order) against the reference's f64 ones.
const NORM: Tol = Tol::new(1e-10, 1e-5);
/// f32 scores, exponentials and products against the reference's f64 softmax.
const ATTN: Tol = Tol::new(1e-10, 2e-5);
/// Two f32 products per element (one fma) against f64.
const ROPE: Tol = Tol::new(1e-12, 1e-6);
/// f32 derivative formulas (erf's fit is good to 1.2e-7) against f64.
const ACT: Tol = Tol::new(1e-11, 1e-5);
/// A few f32 operations per element against f64.
const POINT: Tol = Tol::new(1e-12, 1e-6);
/// f32 column sums in blocks of 64 rows against f64 sums down the rows.
const COLSUM: Tol = Tol::new(1e-11, 1e-5);
/// One correctly rounded f32 division against f64's product with the reciprocal.
const MEAN: Tol = Tol::new(1e-14, 1e-7);

struct Checker {
    gpu: GpuOps,
    cpu: CpuOps,
    /// Worst (nmse, max_rel, max_abs) per op, and failures.
    worst: std::collections::BTreeMap<&'static str, (f64, f64, f64)>,
    failures: Vec<String>,
}

impl Checker {
    fn new(opts: GpuOptions) -> Option<Checker> {
        Some(Checker {
            gpu: gpu_or_skip(opts)?,
            cpu: CpuOps::new(),
            worst: Default::default(),
            failures: Vec::new(),
        })
    }

    fn pair(&self, data: &[f32], rows: usize, cols: usize) -> (Vec<f32>, T2) {
        let g = self.gpu.upload(data, rows, cols).unwrap();
        let c = self.cpu.upload(data, rows, cols).unwrap();
        (data.to_vec(), T2 { g, c })
    }

    fn rand(&self, rng: &mut SplitMix64, rows: usize, cols: usize, scale: f32) -> T2 {
        self.pair(&rng.vec(rows * cols, scale), rows, cols).1
    }

    /// Compare one GPU output with the CPU's under `tol`.
    fn check(
        &mut self,
        op: &'static str,
        what: &str,
        g: &tacfilm::gpu::GpuTensor,
        c: &tacfilm::cpu::CpuTensor,
        tol: Tol,
    ) {
        let case = format!("{op} {what}");
        if self.gpu.shape(g) != self.cpu.shape(c) {
            self.failures.push(format!(
                "{case}: GPU {:?}, CPU {:?}",
                self.gpu.shape(g),
                self.cpu.shape(c)
            ));
            return;
        }
        if let Err(e) = self.gpu.check_output(g) {
            self.failures.push(format!("{case}: {e:#}"));
        }
        let got = self.gpu.download(g).unwrap();
        let want = self.cpu.download(c).unwrap();
        let (mut num, mut den, mut max_abs, mut max_ref) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        let mut finite = true;
        for (&a, &r) in got.iter().zip(&want) {
            finite &= a.is_finite();
            let d = a as f64 - r as f64;
            num += d * d;
            den += r as f64 * r as f64;
            max_abs = max_abs.max(d.abs());
            max_ref = max_ref.max((r as f64).abs());
        }
        let nmse = if num == 0.0 {
            0.0
        } else {
            num / den.max(1e-300)
        };
        let max_rel = if max_abs == 0.0 {
            0.0
        } else {
            max_abs / max_ref.max(1e-30)
        };
        let w = self.worst.entry(op).or_insert((0.0, 0.0, 0.0));
        w.0 = w.0.max(nmse);
        w.1 = w.1.max(max_rel);
        w.2 = w.2.max(max_abs);
        if !finite || nmse > tol.nmse || max_rel > tol.max_rel {
            self.failures.push(format!(
                "{case}: nmse {nmse:.3e} (≤ {:.0e}), max_abs/max|ref| {max_rel:.3e} (≤ {:.0e}), \
                 max_abs {max_abs:.3e}{}",
                tol.nmse,
                tol.max_rel,
                if finite { "" } else { ", non-finite values" }
            ));
        }
    }

    fn finish(self) {
        let adapter = self.gpu.describe();
        eprintln!("backward checks on {adapter}");
        for (op, (nmse, max_rel, max_abs)) in &self.worst {
            eprintln!(
                "worst {op:<30} nmse {nmse:.2e} max_abs {max_abs:.2e} max_abs/max|ref| {max_rel:.2e}"
            );
        }
        for f in &self.failures {
            eprintln!("FAIL {f}");
        }
        assert!(
            self.failures.is_empty(),
            "{} backward checks failed on {adapter}",
            self.failures.len()
        );
    }
}

/// One tensor on both backends.
struct T2 {
    g: tacfilm::gpu::GpuTensor,
    c: tacfilm::cpu::CpuTensor,
}

fn opt2(
    g: Option<tacfilm::gpu::GpuTensor>,
    c: Option<tacfilm::cpu::CpuTensor>,
) -> Option<(tacfilm::gpu::GpuTensor, tacfilm::cpu::CpuTensor)> {
    match (g, c) {
        (Some(g), Some(c)) => Some((g, c)),
        (None, None) => None,
        (g, c) => panic!(
            "GPU has the gradient: {}, CPU has it: {}",
            g.is_some(),
            c.is_some()
        ),
    }
}

fn norms(ck: &mut Checker, seed: u64) {
    let mut rng = SplitMix64::new(seed);
    // (rows, cols): odd, one row, round, and more rows than one block of the column sums.
    for (rows, cols) in [(7, 33), (1, 5), (64, 256), (130, 48), (300, 1000)] {
        let x = ck.rand(&mut rng, rows, cols, 2.0);
        // Offset rows, so that the mean matters.
        let xs: Vec<f32> = ck
            .cpu
            .download(&x.c)
            .unwrap()
            .iter()
            .enumerate()
            .map(|(i, v)| v + 0.5 * ((i / cols) % 3) as f32)
            .collect();
        let x = ck.pair(&xs, rows, cols).1;
        let w = ck.rand(&mut rng, 1, cols, 1.5);
        let b = ck.rand(&mut rng, 1, cols, 0.5);
        let gamma = ck.rand(&mut rng, 1, cols, 0.5);
        let dy = ck.rand(&mut rng, rows, cols, 1.0);
        let eps = 1e-5;
        let shape = format!("[{rows}, {cols}]");
        for want in [true, false] {
            let tag = format!("{shape} params={want}");
            let g = ck
                .gpu
                .layernorm_backward(&x.g, &w.g, eps, &dy.g, want)
                .unwrap();
            let c = ck
                .cpu
                .layernorm_backward(&x.c, &w.c, eps, &dy.c, want)
                .unwrap();
            norm_grads(ck, "layernorm_backward", &tag, g, c);
            let g = ck
                .gpu
                .layernorm_film_backward(&x.g, &w.g, &b.g, &gamma.g, eps, &dy.g, want)
                .unwrap();
            let c = ck
                .cpu
                .layernorm_film_backward(&x.c, &w.c, &b.c, &gamma.c, eps, &dy.c, want)
                .unwrap();
            norm_grads(ck, "layernorm_film_backward", &tag, g, c);
            let g = ck
                .gpu
                .rmsnorm_backward(&x.g, &w.g, eps, &dy.g, want)
                .unwrap();
            let c = ck
                .cpu
                .rmsnorm_backward(&x.c, &w.c, eps, &dy.c, want)
                .unwrap();
            norm_grads(ck, "rmsnorm_backward", &tag, g, c);
        }
    }
}

fn norm_grads(
    ck: &mut Checker,
    op: &'static str,
    tag: &str,
    g: tacfilm::ops::backward::NormGrads<tacfilm::gpu::GpuTensor>,
    c: tacfilm::ops::backward::NormGrads<tacfilm::cpu::CpuTensor>,
) {
    ck.check(op, &format!("{tag} dx"), &g.dx, &c.dx, NORM);
    for (name, gg, cc) in [
        ("dw", g.dw, c.dw),
        ("db", g.db, c.db),
        ("dgamma", g.dgamma, c.dgamma),
        ("dbeta", g.dbeta, c.dbeta),
    ] {
        if let Some((gg, cc)) = opt2(gg, cc) {
            ck.check(op, &format!("{tag} {name}"), &gg, &cc, NORM);
        }
    }
}

struct AttnCase {
    lq: usize,
    lk: usize,
    heads: usize,
    kv_heads: usize,
    hd: usize,
    causal: bool,
    /// q, k and v as column views of one fused `[L, (H + 2·Hkv)·hd]` tensor (self-attention).
    fused: bool,
}

fn attention_case(ck: &mut Checker, a: &AttnCase, seed: u64) {
    let mut rng = SplitMix64::new(seed);
    let (h, hk, hd) = (a.heads, a.kv_heads, a.hd);
    let mut p = AttnParams::new(h, hd);
    p.num_kv_heads = hk;
    p.causal = a.causal;
    let tag = format!(
        "Lq {} Lk {} H {h}/{hk} hd {hd}{}{}",
        a.lq,
        a.lk,
        if a.causal { " causal" } else { "" },
        if a.fused { " fused" } else { "" }
    );
    let (q, k, v);
    if a.fused {
        assert_eq!(a.lq, a.lk);
        let qkv = ck.rand(&mut rng, a.lq, (h + 2 * hk) * hd, 1.5);
        p.q_col = 0;
        p.k_col = h * hd;
        p.v_col = (h + hk) * hd;
        q = qkv;
        k = T2 {
            g: q.g.clone(),
            c: q.c.clone(),
        };
        v = T2 {
            g: q.g.clone(),
            c: q.c.clone(),
        };
    } else {
        // Extra columns around the heads, so that the column offsets are exercised here too.
        q = ck.rand(&mut rng, a.lq, h * hd + 3, 1.5);
        k = ck.rand(&mut rng, a.lk, hk * hd + 5, 1.5);
        v = ck.rand(&mut rng, a.lk, hk * hd + 1, 1.5);
        p.q_col = 3;
        p.k_col = 5;
        p.v_col = 0;
    }
    let (og, sg) = ck.gpu.attention_with_stats(&q.g, &k.g, &v.g, &p).unwrap();
    let (oc, sc) = ck.cpu.attention_with_stats(&q.c, &k.c, &v.c, &p).unwrap();
    ck.check(
        "attention_with_stats",
        &format!("{tag} out"),
        &og,
        &oc,
        ATTN,
    );
    ck.check(
        "attention_with_stats",
        &format!("{tag} stats"),
        &sg,
        &sc,
        ATTN,
    );
    let dout = ck.rand(&mut rng, a.lq, h * hd, 1.0);
    // The same forward results on both sides, so that only the backward is compared.
    let o_on_gpu = ck
        .gpu
        .upload(&ck.cpu.download(&oc).unwrap(), a.lq, h * hd)
        .unwrap();
    let s_on_gpu = ck
        .gpu
        .upload(&ck.cpu.download(&sc).unwrap(), a.lq, 2 * h)
        .unwrap();
    let g = ck
        .gpu
        .attention_backward(&q.g, &k.g, &v.g, &o_on_gpu, &s_on_gpu, &dout.g, &p)
        .unwrap();
    let c = ck
        .cpu
        .attention_backward(&q.c, &k.c, &v.c, &oc, &sc, &dout.c, &p)
        .unwrap();
    ck.check(
        "attention_backward",
        &format!("{tag} dq"),
        &g.dq,
        &c.dq,
        ATTN,
    );
    ck.check(
        "attention_backward",
        &format!("{tag} dk"),
        &g.dk,
        &c.dk,
        ATTN,
    );
    ck.check(
        "attention_backward",
        &format!("{tag} dv"),
        &g.dv,
        &c.dv,
        ATTN,
    );
    // The GPU's own forward statistics feed its backward as well as the CPU's do.
    let g2 = ck
        .gpu
        .attention_backward(&q.g, &k.g, &v.g, &og, &sg, &dout.g, &p)
        .unwrap();
    let op = "attention_backward (GPU stats)";
    ck.check(op, &format!("{tag} dq"), &g2.dq, &c.dq, ATTN);
    ck.check(op, &format!("{tag} dk"), &g2.dk, &c.dk, ATTN);
    ck.check(op, &format!("{tag} dv"), &g2.dv, &c.dv, ATTN);
}

fn attention(ck: &mut Checker) {
    let case = |lq, lk, heads, kv_heads, hd, causal, fused| AttnCase {
        lq,
        lk,
        heads,
        kv_heads,
        hd,
        causal,
        fused,
    };
    let cases = [
        // Cross attention, odd lengths, three query heads over one kv head.
        case(13, 9, 3, 1, 8, false, false),
        case(13, 9, 3, 1, 64, false, false),
        // Causal with fewer queries than keys (a decode-like offset of 8).
        case(5, 13, 3, 1, 8, true, false),
        case(13, 13, 3, 1, 64, true, true),
        // Fused QKV, grouped-query heads, bidirectional and causal.
        case(13, 13, 4, 2, 8, false, true),
        case(13, 13, 4, 2, 8, true, true),
        // More than one block of queries and of keys; odd head dims.
        case(70, 100, 4, 2, 16, false, false),
        case(70, 100, 4, 2, 5, true, false),
        case(37, 37, 2, 1, 33, true, true),
        // Round shapes, and the largest head dim (smaller query tiles in the dK/dV kernel).
        case(64, 64, 4, 4, 64, true, true),
        case(40, 70, 2, 2, 128, false, false),
        case(33, 33, 2, 1, 128, true, true),
    ];
    for (i, a) in cases.iter().enumerate() {
        attention_case(ck, a, 100 + i as u64);
    }
}

fn pointwise(ck: &mut Checker, seed: u64) {
    let mut rng = SplitMix64::new(seed);
    // rope: odd (pass-through columns, a position offset) and round.
    for (rows, heads, hd, extra, pos) in [(7, 3, 8, 5, 5), (64, 4, 64, 0, 0), (9, 2, 6, 16, 1000)] {
        let dy = ck.rand(&mut rng, rows, heads * hd + extra, 1.0);
        let p = RopeParams {
            num_heads: heads,
            head_dim: hd,
            theta: 10000.0,
            pos_offset: pos,
        };
        let g = ck.gpu.rope_backward(&dy.g, &p).unwrap();
        let c = ck.cpu.rope_backward(&dy.c, &p).unwrap();
        let tag = format!("[{rows}, {}] hd {hd} pos {pos}", heads * hd + extra);
        ck.check("rope_backward", &tag, &g, &c, ROPE);
    }
    for (rows, cols) in [(7, 33), (64, 256)] {
        let tag = format!("[{rows}, {cols}]");
        let mut xs = rng.vec(rows * cols, 4.0);
        // ReLU's kink: the derivative at 0 is 0.
        xs[0] = 0.0;
        xs[cols + 1] = -0.0;
        let x = ck.pair(&xs, rows, cols).1;
        let dy = ck.rand(&mut rng, rows, cols, 1.0);
        for act in [Act::None, Act::Gelu, Act::GeluTanh, Act::Relu, Act::Silu] {
            let g = ck.gpu.activation_backward(&x.g, act, &dy.g).unwrap();
            let c = ck.cpu.activation_backward(&x.c, act, &dy.c).unwrap();
            let tol = if matches!(act, Act::None | Act::Relu) {
                // dy times exactly 1 or 0.
                Tol::EXACT
            } else {
                ACT
            };
            ck.check(
                "activation_backward",
                &format!("{tag} {act:?}"),
                &g,
                &c,
                tol,
            );
        }
        let gu = ck.rand(&mut rng, rows, 2 * cols, 4.0);
        let g = ck.gpu.silu_mul_backward(&gu.g, &dy.g).unwrap();
        let c = ck.cpu.silu_mul_backward(&gu.c, &dy.c).unwrap();
        ck.check("silu_mul_backward", &tag, &g, &c, ACT);
    }
    for (rows, cols) in [(7, 33), (130, 48), (64, 256)] {
        let tag = format!("[{rows}, {cols}]");
        let y = ck.rand(&mut rng, rows, cols, 1.0);
        let s = ck.rand(&mut rng, 1, cols, 0.5);
        let dout = ck.rand(&mut rng, rows, cols, 1.0);
        for (scale, want) in [(true, true), (true, false), (false, false)] {
            let sg = scale.then_some(&s.g);
            let sc = scale.then_some(&s.c);
            let g = ck.gpu.residual_backward(&y.g, sg, &dout.g, want).unwrap();
            let c = ck.cpu.residual_backward(&y.c, sc, &dout.c, want).unwrap();
            let t = format!("{tag} scale={scale}");
            // One f32 product per element on both sides (or a copy).
            ck.check(
                "residual_backward",
                &format!("{t} dy"),
                &g.dy,
                &c.dy,
                Tol::EXACT,
            );
            if let Some((gg, cc)) = opt2(g.dscale, c.dscale) {
                ck.check(
                    "residual_backward",
                    &format!("{t} dscale"),
                    &gg,
                    &cc,
                    COLSUM,
                );
            }
        }
        let x = ck.rand(&mut rng, rows, cols, 1.0);
        let g = ck.gpu.film_backward(&x.g, &s.g, &dout.g).unwrap();
        let c = ck.cpu.film_backward(&x.c, &s.c, &dout.c).unwrap();
        ck.check("film_backward", &format!("{tag} dx"), &g.dx, &c.dx, POINT);
        ck.check(
            "film_backward",
            &format!("{tag} dgamma"),
            &g.dgamma,
            &c.dgamma,
            COLSUM,
        );
        ck.check(
            "film_backward",
            &format!("{tag} dbeta"),
            &g.dbeta,
            &c.dbeta,
            COLSUM,
        );
    }
}

fn tokens(ck: &mut Checker, seed: u64) {
    let mut rng = SplitMix64::new(seed);
    for (rows, cols) in [(13, 33), (1, 7), (64, 256)] {
        let dy = ck.rand(&mut rng, 1, cols, 1.0);
        let g = ck.gpu.mean_tokens_backward(&dy.g, rows).unwrap();
        let c = ck.cpu.mean_tokens_backward(&dy.c, rows).unwrap();
        ck.check(
            "mean_tokens_backward",
            &format!("[{rows}, {cols}]"),
            &g,
            &c,
            MEAN,
        );
    }
    // Data movement: exact.
    for (parts, cols) in [(vec![3, 1, 5], 33), (vec![64, 64], 256)] {
        let dy = ck.rand(&mut rng, parts.iter().sum(), cols, 1.0);
        let g = ck.gpu.concat_tokens_backward(&dy.g, &parts).unwrap();
        let c = ck.cpu.concat_tokens_backward(&dy.c, &parts).unwrap();
        assert_eq!(g.len(), c.len());
        for (i, (g, c)) in g.iter().zip(&c).enumerate() {
            let t = format!("{parts:?} x {cols} part {i}");
            ck.check("concat_tokens_backward", &t, g, c, Tol::EXACT);
        }
    }
    for (rows, parts) in [(7, vec![8, 1, 24]), (64, vec![128, 64, 64])] {
        let dy = ck.rand(&mut rng, rows, parts.iter().sum(), 1.0);
        let g = ck.gpu.concat_channels_backward(&dy.g, &parts).unwrap();
        let c = ck.cpu.concat_channels_backward(&dy.c, &parts).unwrap();
        assert_eq!(g.len(), c.len());
        for (i, (g, c)) in g.iter().zip(&c).enumerate() {
            let t = format!("{rows} x {parts:?} part {i}");
            ck.check("concat_channels_backward", &t, g, c, Tol::EXACT);
        }
    }
    for (rows, start, len, cols) in [(13, 4, 7, 33), (13, 0, 13, 5), (256, 192, 64, 64)] {
        let dy = ck.rand(&mut rng, len, cols, 1.0);
        let g = ck.gpu.slice_tokens_backward(&dy.g, rows, start).unwrap();
        let c = ck.cpu.slice_tokens_backward(&dy.c, rows, start).unwrap();
        let t = format!("rows {rows} start {start} len {len} cols {cols}");
        ck.check("slice_tokens_backward", &t, &g, &c, Tol::EXACT);
    }
    // Repeated ids add up in the order of the ids on both sides: exact.
    let many: Vec<u32> = (0..200).map(|_| rng.below(37) as u32).collect();
    for (table, ids, cols) in [
        (11, vec![3, 0, 3, 10, 3, 7, 0], 33),
        (1, vec![0, 0, 0], 4),
        (300, many, 64),
    ] {
        let dy = ck.rand(&mut rng, ids.len(), cols, 1.0);
        let g = ck.gpu.gather_rows_backward(&dy.g, &ids, table).unwrap();
        let c = ck.cpu.gather_rows_backward(&dy.c, &ids, table).unwrap();
        let t = format!("table {table} x {cols}, {} ids", ids.len());
        ck.check("gather_rows_backward", &t, &g, &c, Tol::EXACT);
    }
}

/// Every op of the four groups on the default adapter (the software Vulkan adapter in CI).
#[test]
fn backward_ops_match_the_cpu_reference() {
    let Some(mut ck) = Checker::new(env_options()) else {
        return;
    };
    norms(&mut ck, 1);
    attention(&mut ck);
    pointwise(&mut ck, 2);
    tokens(&mut ck, 3);
    ck.finish();
}

/// The same through wgpu's GL backend (on llvmpipe: no subgroups, GLSL from naga).
#[test]
fn backward_ops_match_on_the_gl_backend() {
    let opts = GpuOptions {
        adapter: tacfilm::gpu::device::AdapterChoice::Auto,
        backends: Some(wgpu::Backends::GL),
        ..Default::default()
    };
    let Some(mut ck) = Checker::new(opts) else {
        return;
    };
    norms(&mut ck, 9);
    attention(&mut ck);
    pointwise(&mut ck, 10);
    tokens(&mut ck, 11);
    ck.finish();
}

/// The norms' row reductions through workgroup memory instead of one subgroup.
#[test]
fn norms_match_without_subgroups() {
    let opts = GpuOptions {
        disable_features: wgpu::Features::SUBGROUP,
        ..env_options()
    };
    let Some(mut ck) = Checker::new(opts) else {
        return;
    };
    assert!(ck.gpu.fixed_subgroup_size().is_none());
    norms(&mut ck, 4);
    ck.finish();
}

/// Shape contracts run before anything is dispatched: the CPU's error text on the GPU too.
#[test]
fn bad_shapes_are_refused_as_on_the_cpu() {
    let Some(ck) = Checker::new(env_options()) else {
        return;
    };
    let mut rng = SplitMix64::new(5);
    let x = ck.rand(&mut rng, 4, 8, 1.0);
    let w = ck.rand(&mut rng, 1, 8, 1.0);
    let dy = ck.rand(&mut rng, 4, 7, 1.0);
    let g = ck
        .gpu
        .layernorm_backward(&x.g, &w.g, 1e-5, &dy.g, true)
        .err()
        .expect("a bad dy passed on the GPU");
    let c = ck
        .cpu
        .layernorm_backward(&x.c, &w.c, 1e-5, &dy.c, true)
        .err()
        .expect("a bad dy passed on the CPU");
    assert_eq!(format!("{g:#}"), format!("{c:#}"));
    let g = ck.gpu.gather_rows_backward(&x.g, &[0, 1, 2, 9], 5).err();
    let c = ck.cpu.gather_rows_backward(&x.c, &[0, 1, 2, 9], 5).err();
    assert_eq!(
        g.map(|e| format!("{e:#}")),
        c.map(|e| format!("{e:#}")),
        "an id past the table"
    );
}

/// A kernel broken on purpose fails its op's checks: the cases reach what the mutation breaks.
#[test]
fn broken_kernels_are_caught() {
    let groups: [(&str, fn(&mut Checker)); 4] = [
        ("norms", |ck| norms(ck, 6)),
        ("attention", attention),
        ("pointwise", |ck| pointwise(ck, 7)),
        ("tokens", |ck| tokens(ck, 8)),
    ];
    let mutations = [
        // D dropped from dS in the dK pass.
        (
            "backward/attention_dkv",
            "let ds = pr * (dp - dds[r]);",
            "let ds = pr * dp;",
            "attention",
        ),
        // The causal start one query late.
        (
            "backward/attention_dkv",
            "- p.causal_offset;",
            "- p.causal_offset + 1u;",
            "attention",
        ),
        (
            "backward/attention_dq",
            "acc[d] * p.scale",
            "acc[d]",
            "attention",
        ),
        // The last key tile of a causal block never loaded.
        (
            "backward/attention_dq",
            "min(wid.x * BQ + BQ, p.lq) + p.causal_offset",
            "min(wid.x * BQ + BQ, p.lq) + p.causal_offset - 1u",
            "attention",
        ),
        (
            "attention",
            "+ p.num_heads + head] = l;",
            "+ p.num_heads + head] = m;",
            "attention",
        ),
        (
            "backward/norm",
            "rstd * (g - sums.x - h * sums.y)",
            "rstd * (g - sums.x)",
            "norms",
        ),
        ("backward/norm", "fma(d, gamma[c], d)", "d", "norms"),
        (
            "backward/norm_params",
            "min(r0 + p.block, p.rows)",
            "min(r0 + p.block, p.rows - 1u)",
            "norms",
        ),
        (
            "backward/col_sum",
            "var r = r0;",
            "var r = r0 + 1u;",
            "pointwise",
        ),
        (
            "rope",
            "fma(x1, c, x2 * s)",
            "fma(x1, c, -(x2 * s))",
            "pointwise",
        ),
        ("backward/activation", "x > 0.0", "x >= 0.0", "pointwise"),
        ("backward/silu_mul", "d * u * ", "d * ", "pointwise"),
        (
            "backward/scale_channels",
            "fma(v, s[e % p.cols], v)",
            "v",
            "pointwise",
        ),
        ("backward/scatter_rows", "s += dy[", "s = dy[", "tokens"),
        (
            "backward/pad_rows",
            "dy[e - p.start * p.cols]",
            "dy[e - r * p.cols]",
            "tokens",
        ),
        ("backward/broadcast_row", "/ f32(p.rows)", "", "tokens"),
    ];
    for (kernel, from, to, group) in mutations {
        let Some(mut ck) = Checker::new(env_options()) else {
            return;
        };
        let src = tacfilm::gpu::shader::source(kernel).unwrap();
        assert!(
            src.contains(from),
            "mutation target {from:?} not found in {kernel}"
        );
        ck.gpu.override_shader(kernel, src.replacen(from, to, 1));
        let run = groups.iter().find(|g| g.0 == group).unwrap().1;
        run(&mut ck);
        assert!(
            !ck.failures.is_empty(),
            "{kernel} with {from:?} → {to:?} passed the {group} checks"
        );
    }
}
