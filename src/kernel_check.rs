//! The runtime self-check's cases: which parity cases a GPU kernel variant is run through on
//! the user's adapter before the selection may use it, and with which tolerance
//! (`crate::gpu::verify` holds the variants, their verdicts and the cache; this module the
//! checks, so that the backend does not depend on the parity harness). [`autotune`] and
//! [`tuned`] are how the runtime gets a tuned GPU backend whose reachable variants have passed.

use crate::cpu::CpuOps;
use crate::dtype::DType;
use crate::gpu::kernels::LinearKernel;
use crate::gpu::tune::{RegKernel, TuningSource};
use crate::gpu::verify::{self, Force, Variant, VariantStatus, Verdict, F16_PRODUCTS};
use crate::gpu::{GpuOps, GpuOptions};
use crate::ops::Act;
use crate::parity::{self, AttnShape, Case, CaseResult, Mode, Tolerance};
use anyhow::Result;

/// [`GpuOps::autotune`] with the parity cases as the variants' check: the cached verdicts,
/// else every reachable variant checked now, then `linear`'s blocking tuned.
pub fn autotune(ops: &GpuOps) -> TuningSource {
    ops.autotune(&verdict)
}

/// `GpuOps::new` then [`autotune`]: for the callers that run the model for speed (the
/// runtime's policy worker, `infer`, `replay`, `train`, the benches).
pub fn tuned(opts: &GpuOptions) -> Result<GpuOps> {
    let ops = GpuOps::new(opts)?;
    autotune(&ops);
    Ok(ops)
}

/// Every supported variant `keep` keeps, checked now (`tacfilm parity`).
pub fn verify_all(ops: &GpuOps, keep: &dyn Fn(&Variant) -> bool) -> Vec<VariantStatus> {
    verify::verify_all(ops, keep, &verdict)
}

/// The verdict alone, as `gpu::verify` asks for it (the kernel already forced).
fn verdict(ops: &GpuOps, v: &Variant) -> Verdict {
    run_cases(ops, v).0
}

/// The parity cases a variant is checked with: small, off every tile grid, each weight dtype
/// and epilogue once (f32 with GELU and odd K, bf16 with the residual and LayerScale, f16 with
/// LoRA, q8_0 and q4_0), and M ≤ 8 for the matrix-vector kernel; for attention, causal and
/// not, grouped-query heads, a fused QKV input, head dims 16 to 72.
pub fn cases_for(v: &Variant) -> Vec<Case> {
    match v.force {
        Force::Linear(kern) => {
            let small = kern == LinearKernel::Matvec;
            let (m1, m2, m3, m4, m5) = if small {
                (1, 3, 5, 8, 2)
            } else {
                (33, 19, 40, 65, 9)
            };
            vec![
                Case::linear(m1, 37, 70, DType::F32, Act::Gelu, true),
                Case::linear_residual(m2, 64, 70, DType::BF16, true),
                Case::lora(m3, 64, 72, 8, DType::F16),
                Case::linear(m4, 96, 130, DType::Q8_0, Act::None, true),
                Case::linear(m5, 100, 33, DType::Q4_0, Act::Silu, true),
            ]
        }
        Force::Attention(_) => [
            (7, 7, 2, 2, 64, false, true),
            (20, 20, 2, 2, 16, true, false),
            (5, 12, 4, 2, 16, true, false),
            (33, 33, 3, 3, 72, false, true),
            (9, 9, 2, 2, 12, true, true),
        ]
        .into_iter()
        .map(|(lq, lk, heads, kv_heads, hd, causal, fused)| {
            Case::Attention(AttnShape::new(lq, lk, heads, kv_heads, hd, causal, fused))
        })
        .collect(),
    }
}

/// The tolerance of `case` for variant `v`: the parity suite's, except for f16 products.
pub fn tolerance_for(v: &Variant, case: &Case) -> Tolerance {
    match v.force {
        Force::Linear(LinearKernel::Reg(RegKernel { f16: true, .. })) => F16_PRODUCTS,
        Force::Linear(LinearKernel::Coop(c)) => c.tolerance(),
        _ => case.tolerance(Mode::Forward).expect("a forward case"),
    }
}

/// One case on both backends, judged against `tol` (as `parity::check_case` does with the
/// op's own tolerance).
pub fn judge(gpu: &GpuOps, cpu: &CpuOps, case: &Case, seed: u64, tol: Tolerance) -> CaseResult {
    parity::check_case_within(gpu, cpu, case, seed, tol)
}

/// Run `v`'s cases on `ops` with the variant forced; the verdict and each case's result.
pub fn check(ops: &GpuOps, v: &Variant) -> (Verdict, Vec<CaseResult>) {
    verify::forced(ops, v, || run_cases(ops, v))
}

/// [`check`] on a `ops` that already runs `v`'s kernel ([`verify::forced`]).
fn run_cases(ops: &GpuOps, v: &Variant) -> (Verdict, Vec<CaseResult>) {
    let cpu = CpuOps::new();
    let mut results = Vec::new();
    for (i, case) in cases_for(v).iter().enumerate() {
        let r = judge(
            ops,
            &cpu,
            case,
            0x7AC_F11A + i as u64,
            tolerance_for(v, case),
        );
        results.push(r);
    }
    let verdict = match results.iter().find(|r| !r.pass) {
        Some(r) => Verdict::Failed {
            why: format!(
                "{} {} {}: {} (nmse {:.1e}, max_abs {:.1e})",
                r.op,
                r.dtype,
                r.shape,
                r.error.as_deref().unwrap_or("failed"),
                r.nmse,
                r.max_abs
            ),
        },
        None => Verdict::Passed {
            cases: results.len(),
            worst_nmse: results.iter().map(|r| r.nmse).fold(0.0, f64::max),
            worst_max_abs: results.iter().map(|r| r.max_abs).fold(0.0, f64::max),
        },
    };
    (verdict, results)
}
