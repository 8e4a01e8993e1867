//! The backward ops' parity: every [`Backward`] method on the GPU against the CPU reference.
//!
//! The forward harness's method ([`super`]) applied to training: each case builds its
//! inputs from one seed on both backends (uploaded identically; attention's saved output and
//! softmax statistics come from the CPU reference on both sides, so the backward kernel is
//! judged on its own), runs one backward op, reads back every gradient it returns and checks
//! each against the CPU's with NMSE and max-abs error against the op's line in [`tolerance`],
//! for NaN/Inf (in guard mode every fresh GPU output is NaN-filled, so an element never written
//! fails), and through [`crate::ops::Ops::check_output`] for guard bytes around every output (an
//! out-of-bounds write fails the case). A gradient returned that was not asked for, or missing
//! when asked for, fails too. One rule differs from the forward's: a gradient that is zero by
//! the math (a one-key attention's dq) is rounding noise on both sides, so where every reference
//! value is within the op's absolute bound of zero, that bound alone judges it.
//!
//! The cases are the forward's ([`super::cases::all`]), one list: every case whose op has a
//! backward runs it, at the same shape and weight dtype, with the gradients the case asks for;
//! the list's training shapes add grouped-query and cross attention with fused QKV, repeated
//! ids, one realistic width (K = N = 1024) per matrix op, the loss, AdamW over several steps,
//! accumulation, scaling, the global norm and clipping. The harness is generic over the
//! backend under test, so it runs (and is tested) with [`CpuOps`] on both sides too. Used by
//! `tacfilm parity` and `cargo test -p kernels-test --test parity_backward`.

use super::case::{in_mode, Case, Mode};
use super::{compare, CaseResult, OutputResult, Report, Tolerance};
use crate::cpu::CpuOps;
use crate::ops::backward::Backward;
use anyhow::Result;

/// Every [`Backward`] method, for what is said per op: tolerances, reports, `--op`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum BackwardOp {
    LinearBackward,
    LoraLinearBackward,
    LinearResidualBackward,
    PatchEmbedBackward,
    LayerNormBackward,
    LayerNormFilmBackward,
    RmsNormBackward,
    AttentionWithStats,
    AttentionBackward,
    RopeBackward,
    ActivationBackward,
    SiluMulBackward,
    ResidualBackward,
    FilmBackward,
    MeanTokensBackward,
    ConcatTokensBackward,
    ConcatChannelsBackward,
    SliceTokensBackward,
    GatherRowsBackward,
    L1Loss,
    AdamW,
    Accumulate,
    ScaleInPlace,
    SumSquares,
    ClipGradNorm,
    Zeros,
    WeightFromTensor,
}

impl BackwardOp {
    pub const ALL: [BackwardOp; 27] = [
        BackwardOp::LinearBackward,
        BackwardOp::LoraLinearBackward,
        BackwardOp::LinearResidualBackward,
        BackwardOp::PatchEmbedBackward,
        BackwardOp::LayerNormBackward,
        BackwardOp::LayerNormFilmBackward,
        BackwardOp::RmsNormBackward,
        BackwardOp::AttentionWithStats,
        BackwardOp::AttentionBackward,
        BackwardOp::RopeBackward,
        BackwardOp::ActivationBackward,
        BackwardOp::SiluMulBackward,
        BackwardOp::ResidualBackward,
        BackwardOp::FilmBackward,
        BackwardOp::MeanTokensBackward,
        BackwardOp::ConcatTokensBackward,
        BackwardOp::ConcatChannelsBackward,
        BackwardOp::SliceTokensBackward,
        BackwardOp::GatherRowsBackward,
        BackwardOp::L1Loss,
        BackwardOp::AdamW,
        BackwardOp::Accumulate,
        BackwardOp::ScaleInPlace,
        BackwardOp::SumSquares,
        BackwardOp::ClipGradNorm,
        BackwardOp::Zeros,
        BackwardOp::WeightFromTensor,
    ];

    /// The name of the [`Backward`] method.
    pub fn name(self) -> &'static str {
        use BackwardOp::*;
        match self {
            LinearBackward => "linear_backward",
            LoraLinearBackward => "lora_linear_backward",
            LinearResidualBackward => "linear_residual_backward",
            PatchEmbedBackward => "patch_embed_backward",
            LayerNormBackward => "layernorm_backward",
            LayerNormFilmBackward => "layernorm_film_backward",
            RmsNormBackward => "rmsnorm_backward",
            AttentionWithStats => "attention_with_stats",
            AttentionBackward => "attention_backward",
            RopeBackward => "rope_backward",
            ActivationBackward => "activation_backward",
            SiluMulBackward => "silu_mul_backward",
            ResidualBackward => "residual_backward",
            FilmBackward => "film_backward",
            MeanTokensBackward => "mean_tokens_backward",
            ConcatTokensBackward => "concat_tokens_backward",
            ConcatChannelsBackward => "concat_channels_backward",
            SliceTokensBackward => "slice_tokens_backward",
            GatherRowsBackward => "gather_rows_backward",
            L1Loss => "l1_loss",
            AdamW => "adamw",
            Accumulate => "accumulate",
            ScaleInPlace => "scale_in_place",
            SumSquares => "sum_squares",
            ClipGradNorm => "clip_grad_norm",
            Zeros => "zeros",
            WeightFromTensor => "weight_from_tensor",
        }
    }
}

impl std::fmt::Display for BackwardOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for BackwardOp {
    type Err = anyhow::Error;

    /// The op named exactly so; any other name is an error.
    fn from_str(s: &str) -> Result<BackwardOp> {
        BackwardOp::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = BackwardOp::ALL.iter().map(|k| k.name()).collect();
                anyhow::anyhow!("no backward op named {s:?} (ops: {})", names.join(", "))
            })
    }
}

/// The per-op thresholds of the backward, all in one place, applied to every gradient the op
/// returns. As in the forward, both backends read the same (widened) weight values, inputs are
/// scaled so that gradients are O(1) (upstream gradients feeding a sum over rows are scaled by
/// 1/√rows), and what remains is f32 rounding in another order (the CPU reference sums
/// reductions over rows in f64, a GPU in f32) and the GPU's transcendental functions. The match
/// is exhaustive, so a new op must be given its own line.
pub fn tolerance(op: BackwardOp) -> Tolerance {
    use BackwardOp::*;
    let t = |nmse, max_abs| Tolerance { nmse, max_abs };
    match op {
        // Three products per op (dx = dy·W of length N, dW = dyᵀ·x and db = Σ dy of length M),
        // each f32 dot products in another order: the forward's bound (relative √len·2⁻²⁴,
        // NMSE its square, two orders of margin at 11008), while a dropped row of a reduction or
        // a tile off by one is NMSE ≳ 1e-4. LoRA chains two (u = dy·B, then uᵀ·x), which only
        // rounds u once more; linear_residual's dscale recomputes the branch (length K) and sums
        // it over M.
        LinearBackward | LoraLinearBackward | LinearResidualBackward | PatchEmbedBackward => {
            t(1e-9, 1e-4)
        }
        // Four row reductions per row (mean, variance, mean(g), mean(g⊙x̂)) in f32 trees against
        // f64, the recomputed 1/σ through the GPU's inverseSqrt (a few ulp), a difference of
        // O(1) terms in dx, and column sums over up to 600 rows for the parameters: the
        // forward's NMSE and 2.5× its absolute bound.
        LayerNormBackward | LayerNormFilmBackward | RmsNormBackward => t(1e-10, 5e-5),
        // The output is the forward's (NMSE 1e-10); the statistics hold the row max (a dot
        // product, exact up to its rounding) and the row sum l = Σ exp(s − m), which reaches Lk
        // (257 in the suite) and carries the GPU exp's few ulp per term: 5e-4 absolute is 2e-6
        // relative at the largest l. NMSE keeps the output as tight as the forward's.
        AttentionWithStats => t(1e-10, 5e-4),
        // P = exp(s − m)/l recomputed with the GPU's exp from the saved statistics, D = Σ dO⊙O,
        // then three products of length hd, Lk and Lq (dQ over keys, dK and dV over every query
        // block): the matrix products' bound. A key block skipped, a query block missing from
        // dK/dV or a mask off by one is NMSE ≳ 1e-4.
        AttentionBackward => t(1e-9, 1e-4),
        // The transposed rotation from the same host cos/sin table: two products and a sum per
        // element, as the forward.
        RopeBackward => t(1e-12, 1e-6),
        // The derivatives use the forward's functions (erf fit accurate to 1.2e-7 relative,
        // exp, tanh) on inputs up to |x| = 8, GELU-tanh's 1 − tanh² cancelling near saturation:
        // the forward's bound.
        ActivationBackward => t(1e-10, 1e-5),
        // silu'(g) = σ(g)(1 + g(1 − σ(g))) from one exp, times u and dy (up to 4 each): a few
        // ulp of values up to ~20.
        SiluMulBackward => t(1e-11, 5e-6),
        // One product per element (exact in f32 on both sides) and a column sum of products
        // over at most a few hundred rows in f32 against f64.
        ResidualBackward | FilmBackward => t(1e-12, 1e-6),
        // dy/rows broadcast: one division (WGSL allows 2.5 ulp) against f64-then-rounded.
        MeanTokensBackward => t(1e-12, 1e-6),
        // Pure data movement, zero fill, and a scatter-add that the contract orders by ids
        // (f32 additions in the same order as the reference): bit-identical.
        ConcatTokensBackward
        | ConcatChannelsBackward
        | SliceTokensBackward
        | GatherRowsBackward => t(0.0, 0.0),
        // dpred = ±grad_scale/n rounded once either side; the loss is an f32 reduction over up
        // to 14k elements on a GPU (≈√n·2⁻²⁴ relative, 7e-6 at 14k if summed sequentially)
        // against f64.
        L1Loss => t(1e-10, 1e-5),
        // Per step: moments in f32 (β as f32 on a GPU against f64 on the CPU: an ulp or two),
        // sqrt and a division of a few ulp each, the update at most lr in size; parameters are
        // O(1), so a few steps stay within ~10 ulp. A missing bias correction moves p by ~lr.
        AdamW => t(1e-12, 1e-6),
        // f32 additions and products are correctly rounded everywhere: bit-identical.
        Accumulate | ScaleInPlace => t(0.0, 0.0),
        // WGSL has no f64: Σ g² (scaled to ≈ 1/3 here) is an f32 reduction on the GPU against
        // f64 in a fixed order on the CPU, and clipping scales every gradient by a coefficient
        // derived from it. 5e-6 is ~40 ulp of the sum, NMSE 1e-11 a relative 3e-6.
        SumSquares | ClipGradNorm => t(1e-11, 5e-6),
        // Exact zeros; the f32 values of a tensor copied into a weight and read back by
        // gather_rows (itself exact in the forward's parity).
        Zeros | WeightFromTensor => t(0.0, 0.0),
    }
}

mod run;
#[cfg(test)]
mod tests;

pub use run::{Output, Value};

/// The backward cases: every case of [`super::cases::all`] with a training op, each once.
pub fn cases(real_shapes: bool) -> Vec<Case> {
    in_mode(super::cases::all(real_shapes), Mode::Backward)
}

/// Compare one value with the reference's: NMSE and max-abs error against the op's line in
/// [`tolerance`], except that NMSE is not judged where every reference value is within the
/// absolute bound of zero (see below).
fn judge(op: BackwardOp, got: &Output, reference: &Output) -> Option<OutputResult> {
    let tol = tolerance(op);
    let name = reference.name.clone();
    let mut res = OutputResult {
        name: name.clone(),
        rows: 0,
        cols: 0,
        nmse: f64::NAN,
        max_abs: f64::NAN,
        pass: false,
        error: None,
    };
    let (g, r) = match (&got.value, &reference.value) {
        (None, None) => return None,
        (None, Some(r)) => {
            (res.rows, res.cols) = (r.rows, r.cols);
            res.error = Some(format!("{name}: not returned"));
            return Some(res);
        }
        (Some(g), None) => {
            (res.rows, res.cols) = (g.rows, g.cols);
            res.error = Some(format!("{name}: returned, but not asked for"));
            return Some(res);
        }
        (Some(g), Some(r)) => (g, r),
    };
    (res.rows, res.cols) = (r.rows, r.cols);
    if (g.rows, g.cols) != (r.rows, r.cols) || g.data.len() != r.data.len() {
        res.error = Some(format!(
            "{name}: [{}, {}] with {} values, the reference [{}, {}]",
            g.rows,
            g.cols,
            g.data.len(),
            r.rows,
            r.cols
        ));
        return Some(res);
    }
    let (nmse, max_abs, finite) = compare(&g.data, &r.data);
    res.nmse = nmse;
    res.max_abs = max_abs;
    if !finite {
        res.error = Some(format!(
            "{name}: NaN or Inf in the output (an element never written?)"
        ));
    } else if !r.data.iter().all(|v| v.is_finite()) {
        res.error = Some(format!("{name}: the reference has NaN or Inf"));
    } else {
        // A gradient that is zero by the math (a one-key attention's dq and dk, a one-column
        // norm's dx) is rounding noise on both sides, and its NMSE noise over noise: where
        // every reference value is within the absolute bound of zero, that bound alone judges.
        let at_noise_floor =
            tol.max_abs > 0.0 && r.data.iter().all(|v| (v.abs() as f64) <= tol.max_abs);
        res.pass = (nmse <= tol.nmse || at_noise_floor) && max_abs <= tol.max_abs;
        if !res.pass {
            res.error = Some(format!(
                "{name}: over tolerance (nmse {nmse:.2e} ≤ {:e}, max_abs {max_abs:.2e} ≤ {:e})",
                tol.nmse, tol.max_abs
            ));
        }
    }
    Some(res)
}

/// Run one case on the backend under test and on the CPU reference, and judge every output.
pub fn check_case<G: Backward>(gpu: &G, cpu: &CpuOps, case: &Case, seed: u64) -> CaseResult {
    check_case_with(gpu, cpu, case, seed, &|_| {})
}

/// [`check_case`] with `tamper` applied to the outputs under test before they are judged (the
/// harness's own tests break outputs this way).
pub(crate) fn check_case_with<G: Backward>(
    gpu: &G,
    cpu: &CpuOps,
    case: &Case,
    seed: u64,
    tamper: &dyn Fn(&mut Vec<Output>),
) -> CaseResult {
    let mut res = CaseResult {
        op: case.op(Mode::Backward).unwrap_or("none").to_string(),
        dtype: case.dtype(Mode::Backward).to_string(),
        shape: case.shape(Mode::Backward),
        nmse: f64::NAN,
        max_abs: f64::NAN,
        pass: false,
        gpu_ms: 0.0,
        outputs: Some(Vec::new()),
        error: None,
    };
    let Some(kind) = case.backward_op() else {
        res.error = Some("the case has no training op".into());
        return res;
    };
    let t0 = std::time::Instant::now();
    let got = case.run_backward(gpu, cpu, seed);
    res.gpu_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut got = match got {
        Ok(g) => g,
        Err(e) => {
            res.error = Some(format!("{e:#}"));
            return res;
        }
    };
    tamper(&mut got);
    let reference = match case.run_backward(cpu, cpu, seed) {
        Ok(r) => r,
        Err(e) => {
            res.error = Some(format!("the CPU reference failed: {e:#}"));
            return res;
        }
    };
    let names = |v: &[Output]| v.iter().map(|o| o.name.clone()).collect::<Vec<_>>();
    if names(&got) != names(&reference) {
        res.error = Some(format!(
            "returned {:?}, the reference {:?}",
            names(&got),
            names(&reference)
        ));
        return res;
    }
    let outputs: Vec<OutputResult> = got
        .iter()
        .zip(&reference)
        .filter_map(|(g, r)| judge(kind, g, r))
        .collect();
    let worst = |f: fn(&OutputResult) -> f64| {
        outputs.iter().map(f).fold(0.0f64, |a, b| {
            if b.is_nan() || a.is_nan() {
                f64::NAN
            } else {
                a.max(b)
            }
        })
    };
    res.nmse = worst(|o| o.nmse);
    res.max_abs = worst(|o| o.max_abs);
    res.pass = !outputs.is_empty() && outputs.iter().all(|o| o.pass);
    let errors: Vec<&str> = outputs.iter().filter_map(|o| o.error.as_deref()).collect();
    if !errors.is_empty() {
        res.error = Some(errors.join("; "));
    } else if outputs.is_empty() {
        res.error = Some("the case returned nothing to compare".into());
    }
    res.outputs = Some(outputs);
    res
}

/// Run `cases` on `gpu` against the CPU reference and build the report.
pub fn run<G: Backward>(gpu: &G, cases: &[Case], mut progress: impl FnMut(&CaseResult)) -> Report {
    let cpu = CpuOps::new();
    let mut results = Vec::with_capacity(cases.len());
    for (i, case) in cases.iter().enumerate() {
        let r = check_case(gpu, &cpu, case, 0xBAC_C0DE + i as u64);
        progress(&r);
        results.push(r);
    }
    let passed = results.iter().all(|r| r.pass);
    Report {
        backend: gpu.describe(),
        cases: results,
        passed,
    }
}
