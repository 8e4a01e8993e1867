//! The GPU backward of the matrix ops (`linear`, `lora_linear`, `linear_residual`,
//! `patch_embed`) and the optimiser ops (`weight_from_tensor`, `zeros`, `accumulate`,
//! `scale_in_place`, `sum_squares`, `adamw`, `l1_loss`) against the CPU reference
//! (`tacfilm::cpu::backward`), from the same seeded inputs, over odd and round shapes and every
//! weight dtype, in guard mode (every output bracketed by NaN guards and starting as NaN).
//!
//! Tolerances, each with its reason:
//! - products (dx, dW, dA, dB): NMSE ≤ 1e-9, max-abs ≤ 1e-4 — the forward `linear`'s: f32 dot
//!   products in another summation order (relative error ~√R·2⁻²⁴), with two orders of margin;
//! - column sums (db, dscale): NMSE ≤ 1e-11, max-abs ≤ 3e-5 — f32 sums of ≤ M/16 terms then a
//!   16-way tree against the reference's f64 sums, of sums of magnitude ~10 here (f32 ulp
//!   ~1e-6); dscale also carries the error of the GPU's recomputed `x·Wᵀ + b`;
//! - zeros, copies, accumulation, scaling, the L1 gradient: exact — one f32 operation per element
//!   as the reference's, and the L1 gradient's `grad_scale/n` rounded once as the reference's;
//! - AdamW (p, m, v): max error ≤ 1e-6 of the tensor's largest magnitude — the reference
//!   computes in f64 and rounds once; the kernel rounds 3–5 times in f32 (β₁, 1 − β₁ and the
//!   step's scalars as f32 too), sqrt and division within 3 ulp on Vulkan; measured relative to
//!   the tensor's scale because m's update cancels to nearly zero in places;
//! - the L1 loss and Σg²: ≤ 1e-6 relative — f32 sums (2048-element partials, a 256-way tree)
//!   against f64 sums.
//! Each test prints the worst error it measured per op and dtype.

use kernels_test::{env_options, gpu_or_skip};
use std::cell::RefCell;
use std::collections::BTreeMap;
use tacfilm::cpu::{CpuOps, CpuTensor, CpuWeight};
use tacfilm::dtype::DType;
use tacfilm::gpu::{GpuOps, GpuOptions, GpuTensor, GpuWeight};
use tacfilm::ops::backward::{AdamW, Backward, LinearWants};
use tacfilm::ops::{Act, HostWeight, Ops};
use tacfilm::parity::compare;
use tacfilm::rng::SplitMix64;

#[derive(Clone, Copy, Debug)]
enum Tol {
    /// NMSE and max-abs bounds.
    Abs(f64, f64),
    /// Bit-for-bit.
    Exact,
    /// Max error relative to the reference tensor's largest magnitude.
    Rel(f64),
}

const PRODUCT: Tol = Tol::Abs(1e-9, 1e-4);
const COLSUM: Tol = Tol::Abs(1e-11, 3e-5);
const OPTIM: Tol = Tol::Rel(1e-6);

struct Bench {
    gpu: GpuOps,
    cpu: CpuOps,
    rng: RefCell<SplitMix64>,
    /// (op, dtype) → (worst NMSE, worst max-abs or max-relative error).
    worst: RefCell<BTreeMap<(String, String), (f64, f64)>>,
}

/// `max |got − want| / max |want|`: the error relative to the tensor's scale (an element-wise
/// relative error would blow up where AdamW's moment update cancels to nearly zero).
fn max_rel(got: &[f32], want: &[f32]) -> f64 {
    let scale = want.iter().fold(0.0f64, |m, &b| m.max((b as f64).abs()));
    let diff = got
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (&a, &b)| m.max((a as f64 - b as f64).abs()));
    if scale == 0.0 {
        diff
    } else {
        diff / scale
    }
}

impl Bench {
    fn new(opts: GpuOptions) -> Option<Bench> {
        let gpu = gpu_or_skip(opts)?;
        Some(Bench {
            gpu,
            cpu: CpuOps::new(),
            rng: RefCell::new(SplitMix64::new(0x5EED_BAC4)),
            worst: RefCell::default(),
        })
    }

    fn vals(&self, n: usize, scale: f32) -> Vec<f32> {
        self.rng.borrow_mut().vec(n, scale)
    }

    fn tensor(&self, v: &[f32], r: usize, c: usize) -> (GpuTensor, CpuTensor) {
        (
            self.gpu.upload(v, r, c).unwrap(),
            self.cpu.upload(v, r, c).unwrap(),
        )
    }

    fn rand(&self, r: usize, c: usize, scale: f32) -> (GpuTensor, CpuTensor) {
        let v = self.vals(r * c, scale);
        self.tensor(&v, r, c)
    }

    fn weight(&self, dt: DType, r: usize, c: usize, scale: f32) -> (GpuWeight, CpuWeight) {
        let v = self.vals(r * c, scale);
        let h = HostWeight::from_f32(dt, r, c, &v);
        (
            self.gpu.upload_weight(&h).unwrap(),
            self.cpu.upload_weight(&h).unwrap(),
        )
    }

    /// Compare one GPU output with the reference's, check its guards, record the error.
    fn check(&self, op: &str, dt: &str, shape: &str, g: &GpuTensor, c: &CpuTensor, tol: Tol) {
        self.gpu
            .check_output(g)
            .unwrap_or_else(|e| panic!("{op} {dt} {shape}: {e:#}"));
        assert_eq!((g.rows, g.cols), (c.rows, c.cols), "{op} {dt} {shape}");
        let got = self.gpu.download(g).unwrap();
        let want = &c.data;
        let (nmse, max_abs, finite) = compare(&got, want);
        assert!(finite, "{op} {dt} {shape}: a non-finite output");
        let (pass, second) = match tol {
            Tol::Abs(n, a) => (nmse <= n && max_abs <= a, max_abs),
            Tol::Exact => {
                let same = got.iter().zip(want).all(|(a, b)| a == b);
                (same, max_abs)
            }
            Tol::Rel(r) => {
                let rel = max_rel(&got, want);
                (rel <= r, rel)
            }
        };
        assert!(
            pass,
            "{op} {dt} {shape}: nmse {nmse:e} max_abs {max_abs:e} (second {second:e}) over {tol:?}"
        );
        let mut w = self.worst.borrow_mut();
        let e = w.entry((op.to_string(), dt.to_string())).or_default();
        e.0 = e.0.max(nmse);
        e.1 = e.1.max(second);
    }

    fn report(&self, what: &str) {
        eprintln!("{what} on {}", self.gpu.describe());
        for ((op, dt), (nmse, second)) in self.worst.borrow().iter() {
            eprintln!("  worst {op:<28} {dt:<5} nmse {nmse:.2e}  max {second:.2e}");
        }
    }
}

/// Shapes (M, K, N): off the 64-tile and 16-step grid, round ones, M = 1, a long reduction.
const SHAPES: &[(usize, usize, usize)] = &[
    (7, 33, 19),
    (64, 64, 64),
    (1, 5, 3),
    (130, 70, 67),
    (9, 128, 200),
    (40, 300, 1100),
];

fn linear_cases(b: &Bench, shapes: &[(usize, usize, usize)], want: LinearWants) {
    for &dt in &DType::ALL {
        for &(m, k, n) in shapes {
            let shape = format!("{m}x{k}x{n}");
            let (xg, xc) = b.rand(m, k, 1.0);
            let (wg, wc) = b.weight(dt, n, k, 0.5);
            let (dyg, dyc) = b.rand(m, n, 1.0);
            let g = b.gpu.linear_backward(&xg, &wg, &dyg, want).unwrap();
            let c = b.cpu.linear_backward(&xc, &wc, &dyc, want).unwrap();
            let name = dt.to_string();
            assert_eq!(g.dx.is_some(), want.dx);
            assert_eq!(g.dw.is_some(), want.dw);
            assert_eq!(g.db.is_some(), want.db);
            if let (Some(g), Some(c)) = (&g.dx, &c.dx) {
                b.check("linear dx", &name, &shape, g, c, PRODUCT);
            }
            if let (Some(g), Some(c)) = (&g.dw, &c.dw) {
                b.check("linear dW", &name, &shape, g, c, PRODUCT);
            }
            if let (Some(g), Some(c)) = (&g.db, &c.db) {
                b.check("linear db", &name, &shape, g, c, COLSUM);
            }
        }
    }
}

fn lora_cases(b: &Bench, shapes: &[(usize, usize, usize)], ranks: &[usize], want_dx: bool) {
    for &dt in &DType::ALL {
        for &(m, k, n) in shapes {
            // Factors in the base's dtype, and f32 factors (trained ones) on a 16-bit base.
            let factors: &[DType] = if dt == DType::F32 {
                &[DType::F32]
            } else {
                &[dt, DType::F32]
            };
            for (&r, &fdt) in ranks
                .iter()
                .flat_map(|r| factors.iter().map(move |f| (r, f)))
            {
                let shape = format!("{m}x{k}x{n} r{r} factors {fdt}");
                let (xg, xc) = b.rand(m, k, 1.0);
                let (wg, wc) = b.weight(dt, n, k, 0.5);
                let (ag, ac) = b.weight(fdt, r, k, 0.5);
                let (bg, bc) = b.weight(fdt, n, r, 0.5);
                let (dyg, dyc) = b.rand(m, n, 1.0);
                let s = 2.0;
                let g = b
                    .gpu
                    .lora_linear_backward(&xg, &wg, &ag, &bg, s, &dyg, want_dx, true)
                    .unwrap();
                let c = b
                    .cpu
                    .lora_linear_backward(&xc, &wc, &ac, &bc, s, &dyc, want_dx, true)
                    .unwrap();
                let name = if fdt == dt {
                    dt.to_string()
                } else {
                    format!("{dt}/{fdt}")
                };
                b.check("lora dA", &name, &shape, &g.da, &c.da, PRODUCT);
                b.check("lora dB", &name, &shape, &g.db_lora, &c.db_lora, PRODUCT);
                assert_eq!(g.dx.is_some(), want_dx);
                if let (Some(g), Some(c)) = (&g.dx, &c.dx) {
                    b.check("lora dx", &name, &shape, g, c, PRODUCT);
                }
                let (g, c) = (g.dbias.unwrap(), c.dbias.unwrap());
                b.check("lora dbias", &name, &shape, &g, &c, COLSUM);
            }
        }
    }
}

fn linear_residual_cases(b: &Bench, shapes: &[(usize, usize, usize)], want: LinearWants) {
    for &dt in &DType::ALL {
        for &(m, k, n) in shapes {
            for (bias, scale) in [(true, true), (false, true), (true, false)] {
                let shape = format!("{m}x{k}x{n} bias {bias} scale {scale}");
                let (xg, xc) = b.rand(m, k, 1.0);
                let (wg, wc) = b.weight(dt, n, k, 0.5);
                let (bg, bc) = b.rand(1, n, 0.5);
                let (sg, sc) = b.rand(1, n, 0.5);
                let (dyg, dyc) = b.rand(m, n, 1.0);
                let g = b
                    .gpu
                    .linear_residual_backward(
                        &xg,
                        &wg,
                        bias.then_some(&bg),
                        scale.then_some(&sg),
                        &dyg,
                        want,
                        scale,
                    )
                    .unwrap();
                let c = b
                    .cpu
                    .linear_residual_backward(
                        &xc,
                        &wc,
                        bias.then_some(&bc),
                        scale.then_some(&sc),
                        &dyc,
                        want,
                        scale,
                    )
                    .unwrap();
                let name = dt.to_string();
                if let (Some(g), Some(c)) = (&g.dx, &c.dx) {
                    b.check("linear_residual dx", &name, &shape, g, c, PRODUCT);
                }
                if let (Some(g), Some(c)) = (&g.dw, &c.dw) {
                    b.check("linear_residual dW", &name, &shape, g, c, PRODUCT);
                }
                if let (Some(g), Some(c)) = (&g.db, &c.db) {
                    b.check("linear_residual db", &name, &shape, g, c, COLSUM);
                }
                assert_eq!(g.dscale.is_some(), scale);
                if let (Some(g), Some(c)) = (&g.dscale, &c.dscale) {
                    b.check("linear_residual dscale", &name, &shape, g, c, COLSUM);
                }
            }
        }
    }
}

#[test]
fn linear_backward_matches_the_reference() {
    let Some(b) = Bench::new(env_options()) else {
        return;
    };
    linear_cases(&b, SHAPES, LinearWants::ALL);
    linear_cases(&b, &[(7, 33, 19)], LinearWants::DX);
    b.report("linear_backward");
}

#[test]
fn lora_linear_backward_matches_the_reference() {
    let Some(b) = Bench::new(env_options()) else {
        return;
    };
    lora_cases(&b, &SHAPES[..5], &[5, 16], true);
    lora_cases(&b, &[(7, 33, 19)], &[5], false);
    b.report("lora_linear_backward");
}

#[test]
fn linear_residual_backward_matches_the_reference() {
    let Some(b) = Bench::new(env_options()) else {
        return;
    };
    linear_residual_cases(&b, &SHAPES[..5], LinearWants::ALL);
    b.report("linear_residual_backward");
}

#[test]
fn patch_embed_backward_matches_the_reference() {
    let Some(b) = Bench::new(env_options()) else {
        return;
    };
    // (channels, height, width, patch, D)
    for &dt in &DType::ALL {
        for (c, h, w, p, d) in [(3, 12, 8, 4, 19), (3, 28, 28, 14, 32), (1, 6, 6, 3, 5)] {
            let shape = format!("C{c} {h}x{w} p{p} D{d}");
            let (img_g, img_c) = b.rand(c, h * w, 1.0);
            let (wg, wc) = b.weight(dt, d, c * p * p, 0.5);
            let (dyg, dyc) = b.rand((h / p) * (w / p), d, 1.0);
            let (gw, gb) = b
                .gpu
                .patch_embed_backward(&img_g, h, w, p, &wg, &dyg)
                .unwrap();
            let (cw, cb) = b
                .cpu
                .patch_embed_backward(&img_c, h, w, p, &wc, &dyc)
                .unwrap();
            b.check("patch_embed dW", &dt.to_string(), &shape, &gw, &cw, PRODUCT);
            b.check("patch_embed db", &dt.to_string(), &shape, &gb, &cb, COLSUM);
        }
    }
    b.report("patch_embed_backward");
}

/// Weights split across many bindings (a 512-byte cap): `dx = dy·W` adds the chunks' blocks of
/// the reduction in order. (dW is never read from W; with the cap no [N, K] gradient would fit
/// one tensor, so only dx, the LoRA grads and the per-channel ones are checked here.)
#[test]
fn dx_matches_with_weights_split_across_bindings() {
    let Some(b) = Bench::new(GpuOptions {
        max_binding: Some(512),
        ..env_options()
    }) else {
        return;
    };
    let (wg, _) = b.weight(DType::BF16, 60, 20, 0.5);
    assert!(wg.chunks.len() >= 5, "{} chunks", wg.chunks.len());
    let shapes = &[(2, 20, 60), (1, 7, 61)];
    linear_cases(
        &b,
        shapes,
        LinearWants {
            dx: true,
            dw: false,
            db: true,
        },
    );
    lora_cases(&b, shapes, &[2], true);
    linear_residual_cases(
        &b,
        shapes,
        LinearWants {
            dx: true,
            dw: false,
            db: true,
        },
    );
    b.report("split weights");
}

/// The products through the fallback paths: f16 unpacked from u32 words without SHADER_F16.
#[test]
fn products_match_without_shader_f16() {
    let Some(b) = Bench::new(GpuOptions {
        disable_features: wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP,
        ..env_options()
    }) else {
        return;
    };
    assert!(!b.gpu.has(wgpu::Features::SHADER_F16));
    linear_cases(&b, &SHAPES[..4], LinearWants::ALL);
    lora_cases(&b, &SHAPES[..2], &[5], true);
    b.report("without SHADER_F16");
}

/// Through wgpu's GL backend (on llvmpipe: no SHADER_F16, no subgroups, another compiler).
#[test]
fn backward_matches_on_the_gl_backend() {
    let Some(b) = Bench::new(GpuOptions {
        backends: Some(wgpu::Backends::GL),
        ..Default::default()
    }) else {
        return;
    };
    linear_cases(&b, &SHAPES[..2], LinearWants::ALL);
    lora_cases(&b, &SHAPES[..1], &[5], true);
    linear_residual_cases(&b, &SHAPES[..1], LinearWants::ALL);
    optimiser_cases(&b);
    b.report("GL backend");
}

fn optimiser_cases(b: &Bench) {
    for (r, c) in [(7, 33), (1, 1), (300, 1000), (64, 64)] {
        let shape = format!("{r}x{c}");
        let f = "f32";
        // zeros
        let z = b.gpu.zeros(r, c).unwrap();
        b.check(
            "zeros",
            f,
            &shape,
            &z,
            &b.cpu.zeros(r, c).unwrap(),
            Tol::Exact,
        );
        // accumulate, twice (a fresh accumulator, then a non-zero one)
        let (mut ag, mut ac) = (z, b.cpu.zeros(r, c).unwrap());
        for _ in 0..2 {
            let (gg, gc) = b.rand(r, c, 1.0);
            b.gpu.accumulate(&mut ag, &gg).unwrap();
            b.cpu.accumulate(&mut ac, &gc).unwrap();
            b.check("accumulate", f, &shape, &ag, &ac, Tol::Exact);
        }
        // scale_in_place
        b.gpu.scale_in_place(&mut ag, 0.37).unwrap();
        b.cpu.scale_in_place(&mut ac, 0.37).unwrap();
        b.check("scale_in_place", f, &shape, &ag, &ac, Tol::Exact);
        // weight_from_tensor: the forward with it is the forward with the same values uploaded
        let wg = b.gpu.weight_from_tensor(&ag).unwrap();
        assert_eq!((wg.rows, wg.cols, wg.dtype), (r, c, DType::F32));
        let host = b.gpu.download(&ag).unwrap();
        let up = b
            .gpu
            .upload_weight(&HostWeight::from_f32(DType::F32, r, c, &host))
            .unwrap();
        let (xg, _) = b.rand(3, c, 1.0);
        let y1 = b.gpu.linear(&xg, &wg, None, Act::None).unwrap();
        let y2 = b.gpu.linear(&xg, &up, None, Act::None).unwrap();
        let y2c = CpuTensor::new(b.gpu.download(&y2).unwrap(), 3, r).unwrap();
        b.check("weight_from_tensor", f, &shape, &y1, &y2c, Tol::Exact);
        // sum_squares over several tensors, the CPU's in f64
        let (s1g, s1c) = b.rand(r, c, 1.0);
        let (s2g, s2c) = b.rand(5, 3, 2.0);
        let gs = b.gpu.sum_squares(&[&s1g, &ag, &s2g]).unwrap();
        let cs = b.cpu.sum_squares(&[&s1c, &ac, &s2c]).unwrap();
        let rel = (gs - cs).abs() / cs;
        assert!(rel <= 1e-6, "sum_squares {shape}: {gs} vs {cs} ({rel:e})");
        record(b, "sum_squares", &shape, rel);
        // adamw: three steps from zero moments, each backend on its own state
        let hp = AdamW {
            lr: 1e-3,
            ..AdamW::default()
        };
        let (mut pg, mut pc) = b.rand(r, c, 1.0);
        let (mut mg, mut mc) = (b.gpu.zeros(r, c).unwrap(), b.cpu.zeros(r, c).unwrap());
        let (mut vg, mut vc) = (b.gpu.zeros(r, c).unwrap(), b.cpu.zeros(r, c).unwrap());
        for step in 1..=3 {
            let (gg, gc) = b.rand(r, c, 1.0);
            b.gpu
                .adamw(&mut pg, &gg, &mut mg, &mut vg, step, &hp)
                .unwrap();
            b.cpu
                .adamw(&mut pc, &gc, &mut mc, &mut vc, step, &hp)
                .unwrap();
            b.check("adamw p", f, &shape, &pg, &pc, OPTIM);
            b.check("adamw m", f, &shape, &mg, &mc, OPTIM);
            b.check("adamw v", f, &shape, &vg, &vc, OPTIM);
        }
        // l1_loss, with some predictions equal to their targets (sign(0) = 0)
        let mut pred = b.vals(r * c, 1.0);
        let target = b.vals(r * c, 1.0);
        for i in (0..pred.len()).step_by(3) {
            pred[i] = target[i];
        }
        let (pg, pc) = b.tensor(&pred, r, c);
        let (tg, tc) = b.tensor(&target, r, c);
        for scale in [1.0, 0.25] {
            let g = b.gpu.l1_loss(&pg, &tg, scale).unwrap();
            let c = b.cpu.l1_loss(&pc, &tc, scale).unwrap();
            b.check("l1_loss dpred", f, &shape, &g.dpred, &c.dpred, Tol::Exact);
            b.check("l1_loss loss", f, &shape, &g.loss, &c.loss, OPTIM);
        }
    }
}

fn record(b: &Bench, op: &str, _shape: &str, rel: f64) {
    let mut w = b.worst.borrow_mut();
    let e = w.entry((op.to_string(), "f32".into())).or_default();
    e.1 = e.1.max(rel);
}

#[test]
fn optimiser_ops_match_the_reference() {
    let Some(b) = Bench::new(env_options()) else {
        return;
    };
    optimiser_cases(&b);
    b.report("optimiser");
}

/// The in-place ops never write a buffer that a clone still shares (copy-on-write), and
/// AdamW's moments may start as one shared zero tensor.
#[test]
fn in_place_ops_leave_clones_alone() {
    let Some(b) = Bench::new(env_options()) else {
        return;
    };
    let (r, c) = (5, 7);
    let (mut acc, _) = b.rand(r, c, 1.0);
    let before = b.gpu.download(&acc).unwrap();
    let alias = acc.clone();
    let (g, _) = b.rand(r, c, 1.0);
    b.gpu.accumulate(&mut acc, &g).unwrap();
    assert_eq!(b.gpu.download(&alias).unwrap(), before);
    let gv = b.gpu.download(&g).unwrap();
    let sum: Vec<f32> = before.iter().zip(&gv).map(|(a, b)| a + b).collect();
    assert_eq!(b.gpu.download(&acc).unwrap(), sum);
    // Accumulating a tensor into itself doubles it.
    let mut twice = acc.clone();
    b.gpu.accumulate(&mut twice, &acc).unwrap();
    let doubled: Vec<f32> = sum.iter().map(|v| v + v).collect();
    assert_eq!(b.gpu.download(&twice).unwrap(), doubled);
    // One zero tensor as both moments, and the gradient as the parameter's clone.
    let zero = b.gpu.zeros(r, c).unwrap();
    let (mut m, mut v) = (zero.clone(), zero.clone());
    let mut p = g.clone();
    b.gpu
        .adamw(&mut p, &g, &mut m, &mut v, 1, &AdamW::default())
        .unwrap();
    assert_eq!(b.gpu.download(&zero).unwrap(), vec![0.0; r * c]);
    assert_eq!(b.gpu.download(&g).unwrap(), gv);
    let (mut pc, gc) = (
        b.cpu.upload(&gv, r, c).unwrap(),
        b.cpu.upload(&gv, r, c).unwrap(),
    );
    let (mut mc, mut vc) = (b.cpu.zeros(r, c).unwrap(), b.cpu.zeros(r, c).unwrap());
    b.cpu
        .adamw(&mut pc, &gc, &mut mc, &mut vc, 1, &AdamW::default())
        .unwrap();
    b.check("adamw p (aliased)", "f32", "5x7", &p, &pc, OPTIM);
    b.check("adamw m (aliased)", "f32", "5x7", &m, &mc, OPTIM);
    b.check("adamw v (aliased)", "f32", "5x7", &v, &vc, OPTIM);
}

/// A product kernel that drops the last reduction value of a partial tile fails these checks.
#[test]
fn a_broken_tile_edge_is_caught() {
    let Some(b) = Bench::new(env_options()) else {
        return;
    };
    let src = tacfilm::gpu::shader::source("backward/matmul").unwrap();
    let from = "if (gi < p.m && gk < p.r) {";
    assert!(src.contains(from));
    b.gpu.override_shader(
        "backward/matmul",
        src.replacen(from, "if (gi < p.m && gk + 1u < p.r) {", 1),
    );
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        linear_cases(&b, &[(7, 33, 19)], LinearWants::ALL)
    }));
    let msg = r.expect_err("a broken matmul passed");
    let msg = msg.downcast_ref::<String>().cloned().unwrap_or_default();
    assert!(msg.contains("linear d"), "{msg}");
}

/// The backward ops run the shape contract first: a wrong dy is refused with the CPU's text.
#[test]
fn shapes_are_checked_as_on_the_cpu() {
    let Some(b) = Bench::new(env_options()) else {
        return;
    };
    let (xg, xc) = b.rand(4, 6, 1.0);
    let (wg, wc) = b.weight(DType::F32, 5, 6, 1.0);
    let (dyg, dyc) = b.rand(4, 4, 1.0);
    let eg = b
        .gpu
        .linear_backward(&xg, &wg, &dyg, LinearWants::ALL)
        .err()
        .unwrap();
    let ec = b
        .cpu
        .linear_backward(&xc, &wc, &dyc, LinearWants::ALL)
        .err()
        .unwrap();
    assert_eq!(format!("{eg:#}"), format!("{ec:#}"));
    let (pg, pc) = b.rand(2, 3, 1.0);
    let (tg, tc) = b.rand(3, 2, 1.0);
    let eg = b.gpu.l1_loss(&pg, &tg, 1.0).err().unwrap();
    let ec = b.cpu.l1_loss(&pc, &tc, 1.0).err().unwrap();
    assert_eq!(format!("{eg:#}"), format!("{ec:#}"));
    let mut m = b.gpu.zeros(2, 3).unwrap();
    let mut v = b.gpu.zeros(2, 3).unwrap();
    let mut p = pg.clone();
    assert!(b
        .gpu
        .adamw(&mut p, &pg, &mut m, &mut v, 0, &AdamW::default())
        .is_err());
    let mut acc = pg.clone();
    assert!(b.gpu.accumulate(&mut acc, &tg).is_err());
}

/// Timings on this adapter, not a check: the forward `linear` (the adapter's default kernel and
/// the tiled one that hardware GPUs run) next to its backward (dx; dx, dW and db).
/// `cargo test --release -p kernels-test --test backward_matrix -- --ignored --nocapture`.
#[test]
#[ignore]
fn time_linear_backward() {
    let open = |linear_direct| {
        GpuOps::new(&GpuOptions {
            linear_direct,
            ..env_options()
        })
    };
    let (gpu, tiled) = match (open(None), open(Some(false))) {
        (Ok(g), Ok(t)) => (g, t),
        (Err(e), _) | (_, Err(e)) => {
            eprintln!("SKIPPED (no adapter): {e:#}");
            return;
        }
    };
    let mut rng = SplitMix64::new(7);
    let (m, k, n) = (256, 1024, 1024);
    for dt in [DType::F32, DType::BF16] {
        let (xv, wv, dyv) = (
            rng.vec(m * k, 1.0),
            rng.vec(n * k, 0.5),
            rng.vec(m * n, 1.0),
        );
        let hw = HostWeight::from_f32(dt, n, k, &wv);
        let time = |g: &GpuOps, f: &dyn Fn(&GpuOps, &GpuTensor, &GpuWeight, &GpuTensor)| {
            let x = g.upload(&xv, m, k).unwrap();
            let w = g.upload_weight(&hw).unwrap();
            let dy = g.upload(&dyv, m, n).unwrap();
            f(g, &x, &w, &dy);
            g.sync().unwrap();
            let t = std::time::Instant::now();
            for _ in 0..3 {
                f(g, &x, &w, &dy);
            }
            g.sync().unwrap();
            t.elapsed().as_secs_f64() / 3.0
        };
        let fwd = |g: &GpuOps, x: &GpuTensor, w: &GpuWeight, _: &GpuTensor| {
            drop(g.linear(x, w, None, Act::None).unwrap())
        };
        let bwd = |want| {
            move |g: &GpuOps, x: &GpuTensor, w: &GpuWeight, dy: &GpuTensor| {
                drop(g.linear_backward(x, w, dy, want).unwrap())
            }
        };
        let gflop = 2.0 * (m * k * n) as f64 / 1e9;
        let f_default = time(&gpu, &fwd);
        let f_tiled = time(&tiled, &fwd);
        let dx = time(&gpu, &bwd(LinearWants::DX));
        let all = time(&gpu, &bwd(LinearWants::ALL));
        eprintln!(
            "{m}x{k}x{n} {dt} on {}: forward {:.1} GFLOP/s (tiled {:.1}), backward dx {:.1} \
             GFLOP/s, dx+dW+db {:.1} GFLOP/s",
            gpu.describe(),
            gflop / f_default,
            gflop / f_tiled,
            gflop / dx,
            2.0 * gflop / all,
        );
    }
}
