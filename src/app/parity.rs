//! `tacfilm parity`: every GPU kernel, forward and backward, against the CPU reference on this
//! adapter.

use super::DeviceArgs;
use anyhow::Result;
use serde::Serialize;
use tacfilm::gpu::{verify, GpuOps, GpuOptions};
use tacfilm::parity::{self, backward as parity_backward, Mode};

/// Which kernels `--only` keeps.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Only {
    /// The inference kernels (`Ops`).
    Forward,
    /// The training kernels (`Backward`: gradients, loss, optimiser).
    Backward,
}

/// `--json`'s document: the forward cases under `cases` (as before the backward existed), the
/// backward ones under `backward_cases`, and `passed` for both.
#[derive(Serialize)]
struct JsonReport<'a> {
    adapter: &'a tacfilm::gpu::device::AdapterReport,
    cases: &'a [parity::CaseResult],
    backward_cases: &'a [parity::CaseResult],
    /// Every kernel variant the runtime can pick, checked by its first-run cases.
    kernel_variants: &'a [verify::VariantStatus],
    passed: bool,
}

#[allow(clippy::too_many_arguments)]
fn line(
    pass: bool,
    op: &str,
    dtype: &str,
    shape: &str,
    nmse: f64,
    max_abs: f64,
    ms: f64,
    error: Option<&str>,
) {
    println!(
        "{} {:<24} {:<5} {:<60} nmse {:>9.2e}  max_abs {:>9.2e} {:>8.1} ms{}",
        if pass { "ok  " } else { "FAIL" },
        op,
        dtype,
        shape,
        nmse,
        max_abs,
        ms,
        error.map_or(String::new(), |e| format!("  {e}"))
    );
}

pub fn parity(
    device: &DeviceArgs,
    json: bool,
    real_shapes: bool,
    op: Option<String>,
    only: Option<Only>,
) -> Result<i32> {
    let opts = GpuOptions {
        guard: true,
        ..device.options()?
    };
    let gpu = GpuOps::new(&opts)?;
    let real = real_shapes || !gpu.is_software();
    let keep = |name: &str| op.as_deref().is_none_or(|op| name.contains(op));
    let mut forward = if only == Some(Only::Backward) {
        Vec::new()
    } else {
        parity::cases(real)
    };
    forward.retain(|c| keep(c.op(Mode::Forward).unwrap_or_default()));
    let mut backward = if only == Some(Only::Forward) {
        Vec::new()
    } else {
        parity_backward::cases(real)
    };
    backward.retain(|c| keep(c.op(Mode::Backward).unwrap_or_default()));
    if !json {
        let i = gpu.info();
        println!(
            "parity on {} ({:?}), {} forward and {} backward cases{}",
            i.name,
            i.backend,
            forward.len(),
            backward.len(),
            if real { ", real model shapes" } else { "" }
        );
    }
    let fwd = parity::run(&gpu, &forward, |r| {
        if !json {
            let e = r.error.as_deref();
            line(
                r.pass, &r.op, &r.dtype, &r.shape, r.nmse, r.max_abs, r.gpu_ms, e,
            );
        }
    });
    let bwd = parity_backward::run(&gpu, &backward, |r| {
        if !json {
            let e = r.error.as_deref();
            line(
                r.pass, &r.op, &r.dtype, &r.shape, r.nmse, r.max_abs, r.gpu_ms, e,
            );
        }
    });
    // Each variant forced through its own cases (the ones the runtime checks at its first run
    // on an adapter), with guard bytes here; the verdicts refresh the cache.
    let variants = if only == Some(Only::Backward) {
        Vec::new()
    } else {
        // `--op` keeps a variant by its op or by its name (`--op linear_reg`).
        let name_has = |name: &str| op.as_deref().is_none_or(|op| name.contains(op));
        tacfilm::kernel_check::verify_all(&gpu, &|v| keep(v.op) || name_has(&v.name))
    };
    if !json {
        for s in &variants {
            let ok = !matches!(s.verdict, verify::Verdict::Failed { .. });
            println!(
                "{} variant {:<36} {}",
                if ok { "ok  " } else { "FAIL" },
                s.name,
                s.verdict
            );
        }
    }
    let variants_ok = variants
        .iter()
        .all(|s| !matches!(s.verdict, verify::Verdict::Failed { .. }));
    let passed = fwd.passed && bwd.passed && variants_ok;
    if json {
        let doc = JsonReport {
            adapter: &gpu.report(),
            cases: &fwd.cases,
            backward_cases: &bwd.cases,
            kernel_variants: &variants,
            passed,
        };
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        let count =
            |fails: usize, total: usize| format!("{} passed, {} failed", total - fails, fails);
        let ff = fwd.cases.iter().filter(|c| !c.pass).count();
        let bf = bwd.cases.iter().filter(|c| !c.pass).count();
        let vf = variants
            .iter()
            .filter(|s| matches!(s.verdict, verify::Verdict::Failed { .. }))
            .count();
        println!(
            "forward: {}; backward: {}; kernel variants: {}",
            count(ff, fwd.cases.len()),
            count(bf, bwd.cases.len()),
            count(vf, variants.len())
        );
    }
    Ok(if passed { 0 } else { 1 })
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm parity\n",
    "  tacfilm parity --adapter software --op linear --json\n",
    "  # Only the training kernels, only attention's\n",
    "  tacfilm parity --only backward --op attention\n",
))]
pub struct ParityArgs {
    #[command(flatten)]
    pub device: DeviceArgs,
    /// Print every case and the verdict as JSON on stdout (exit status 1 if one fails).
    #[arg(long)]
    pub json: bool,
    /// Also the full model shapes on the software adapter (a hardware GPU always runs them).
    #[arg(long)]
    pub real_shapes: bool,
    /// Only the cases whose op name contains this (linear, attention, rope, film, adamw,
    /// l1_loss, ...; `_backward` selects every gradient op).
    #[arg(long)]
    pub op: Option<String>,
    /// Only the forward kernels or only the backward ones (default: both).
    #[arg(long, value_enum)]
    pub only: Option<Only>,
}
