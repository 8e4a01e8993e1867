//! The numerical-parity suite: `cargo test -p kernels-test` runs every GPU kernel against the
//! CPU reference (see `tacfilm::parity`) on the software adapter, through wgpu's GL backend,
//! with the optional features switched off, with weights split across bindings, and with
//! deliberately broken kernels to show that the suite catches them.

use tacfilm::gpu::device::AdapterChoice;
use tacfilm::gpu::{GpuOps, GpuOptions};
use tacfilm::parity::{self, Case, Report};

/// Open a GPU backend in guard mode. Without an adapter this fails under `CI=true` (parity must
/// never be skipped silently there) and otherwise returns `None` with a loud message.
pub fn gpu_or_skip(opts: GpuOptions) -> Option<GpuOps> {
    let opts = GpuOptions {
        guard: true,
        ..opts
    };
    match GpuOps::new(&opts) {
        Ok(g) => {
            eprintln!("parity adapter: {}", tacfilm::ops::Ops::describe(&g));
            Some(g)
        }
        Err(e) => {
            if std::env::var("CI").is_ok_and(|v| v == "true") {
                panic!("CI=true and no GPU adapter for {opts:?}: {e:#}");
            }
            eprintln!("SKIPPED (no adapter, and CI is not set): {e:#}");
            None
        }
    }
}

/// Options from `TACFILM_ADAPTER` / `TACFILM_BACKEND`, else auto.
pub fn env_options() -> GpuOptions {
    GpuOptions {
        adapter: AdapterChoice::from_flag_or_env(None),
        backends: tacfilm::gpu::device::backends_from_flag_or_env(None).expect("TACFILM_BACKEND"),
        ..GpuOptions::default()
    }
}

pub fn run_quiet(gpu: &GpuOps, cases: &[Case]) -> Report {
    parity::run(gpu, cases, |_| {})
}

/// Print every failing case and panic if any failed.
pub fn assert_all_pass(report: &Report) {
    let failed: Vec<_> = report.cases.iter().filter(|c| !c.pass).collect();
    let worst = report.cases.iter().filter(|c| c.pass).fold(
        std::collections::BTreeMap::<String, (f64, f64)>::new(),
        |mut m, c| {
            let e = m.entry(c.op.clone()).or_insert((0.0, 0.0));
            e.0 = e.0.max(c.nmse);
            e.1 = e.1.max(c.max_abs);
            m
        },
    );
    for (op, (nmse, max_abs)) in &worst {
        eprintln!("worst {op:<16} nmse {nmse:.2e} max_abs {max_abs:.2e}");
    }
    for c in &failed {
        eprintln!(
            "FAIL {} {} {}: nmse {:e} max_abs {:e} {:?}",
            c.op, c.dtype, c.shape, c.nmse, c.max_abs, c.error
        );
    }
    assert!(
        failed.is_empty(),
        "{} of {} parity cases failed on {}",
        failed.len(),
        report.cases.len(),
        report.backend
    );
    assert!(report.passed);
}
