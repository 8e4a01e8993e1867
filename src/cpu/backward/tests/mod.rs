//! The CPU backward against central finite differences of f64 forwards, and against
//! deliberately broken backwards (each op's check must fail on its own mutation).

mod cases;
mod reference;

use super::*;
use crate::rng::SplitMix64;
use cases::*;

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
            lin.dx.unwrap().into_data(),
            lin.dw.unwrap().into_data(),
            lin.db.unwrap().into_data(),
            a.dq.into_data(),
            a.dk.into_data(),
            a.dv.into_data(),
            ln.dx.into_data(),
            ln.dw.unwrap().into_data(),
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
