//! `tacfilm parity`: every GPU kernel against the CPU reference on this adapter.

use crate::DeviceArgs;
use anyhow::Result;
use tacfilm::gpu::{GpuOps, GpuOptions};
use tacfilm::parity;

pub fn parity(
    device: &DeviceArgs,
    json: bool,
    real_shapes: bool,
    op: Option<String>,
) -> Result<i32> {
    let opts = GpuOptions {
        guard: true,
        ..device.options()?
    };
    let gpu = GpuOps::new(&opts)?;
    let real = real_shapes || !gpu.is_software();
    let mut cases = parity::cases(real);
    if let Some(op) = &op {
        cases.retain(|c| c.op().contains(op.as_str()));
    }
    if !json {
        let i = gpu.info();
        println!(
            "parity on {} ({:?}), {} cases{}",
            i.name,
            i.backend,
            cases.len(),
            if real { ", real model shapes" } else { "" }
        );
    }
    let report = parity::run(&gpu, &cases, |r| {
        if !json {
            println!(
                "{} {:<15} {:<5} {:<60} nmse {:>9.2e}  max_abs {:>9.2e} {:>8.1} ms{}",
                if r.pass { "ok  " } else { "FAIL" },
                r.op,
                r.dtype,
                r.shape,
                r.nmse,
                r.max_abs,
                r.gpu_ms,
                r.error.as_ref().map_or(String::new(), |e| format!("  {e}"))
            );
        }
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let failed = report.cases.iter().filter(|c| !c.pass).count();
        println!("{} passed, {} failed", report.cases.len() - failed, failed);
    }
    Ok(if report.passed { 0 } else { 1 })
}
