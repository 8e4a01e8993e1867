//! The `tacfilm` command line.

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use tacfilm::gpu::device::{self, AdapterChoice};
use tacfilm::gpu::{GpuOps, GpuOptions};
use tacfilm::parity;

#[derive(Parser)]
#[command(name = "tacfilm", version, about = "Tactile-conditioned VLA policies on any GPU")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct DeviceArgs {
    /// auto | software | a substring of the adapter name (default: $TACFILM_ADAPTER or auto)
    #[arg(long)]
    adapter: Option<String>,
    /// vulkan | metal | dx12 | gl | all (default: $TACFILM_BACKEND, $WGPU_BACKEND or all)
    #[arg(long)]
    backend: Option<String>,
}

impl DeviceArgs {
    fn options(&self) -> Result<GpuOptions> {
        Ok(GpuOptions {
            adapter: AdapterChoice::from_flag_or_env(self.adapter.as_deref()),
            backends: device::backends_from_flag_or_env(self.backend.as_deref())?,
            ..GpuOptions::default()
        })
    }
}

#[derive(Subcommand)]
enum Command {
    /// List every adapter with its backend, type, driver, features and limits.
    Info {
        #[arg(long)]
        json: bool,
        /// vulkan | metal | dx12 | gl | all
        #[arg(long)]
        backend: Option<String>,
    },
    /// Check every GPU kernel against the CPU reference on this adapter and driver.
    Parity {
        #[command(flatten)]
        device: DeviceArgs,
        #[arg(long)]
        json: bool,
        /// Add the full model shapes (default: on a hardware GPU only).
        #[arg(long)]
        real_shapes: bool,
        /// Only the cases whose op name contains this.
        #[arg(long)]
        op: Option<String>,
    },
}

fn main() {
    let cli = Cli::parse();
    let code = match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            1
        }
    };
    std::process::exit(code);
}

fn run(cli: Cli) -> Result<i32> {
    match cli.command {
        Command::Info { json, backend } => info(json, backend.as_deref()),
        Command::Parity { device, json, real_shapes, op } => parity_cmd(&device, json, real_shapes, op),
    }
}

fn info(json: bool, backend: Option<&str>) -> Result<i32> {
    let backends = device::backends_from_flag_or_env(backend)?;
    let reports: Vec<_> = device::enumerate(backends).iter().map(device::report).collect();
    if json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "adapters": reports }))?);
        return Ok(0);
    }
    if reports.is_empty() {
        println!("no adapters found (a Vulkan driver is needed; the software one: apt-get install mesa-vulkan-drivers libvulkan1)");
        return Ok(1);
    }
    for r in &reports {
        println!("{} [{}] {}{}", r.name, r.backend, r.device_type, if r.software { " (software)" } else { "" });
        println!("  driver: {} {}", r.driver, r.driver_info);
        println!("  features: {}", if r.features.is_empty() { "none".into() } else { r.features.join(", ") });
        let l = &r.limits;
        println!(
            "  limits: storage binding {} MiB, buffer {} MiB, {} storage buffers/stage, workgroup storage {} KiB, {} invocations",
            l.max_storage_buffer_binding_size >> 20,
            l.max_buffer_size >> 20,
            l.max_storage_buffers_per_shader_stage,
            l.max_compute_workgroup_storage_size >> 10,
            l.max_compute_invocations_per_workgroup
        );
        if r.subgroup_max_size > 0 {
            println!("  subgroup size: {}..{}", r.subgroup_min_size, r.subgroup_max_size);
        }
    }
    Ok(0)
}

fn parity_cmd(device: &DeviceArgs, json: bool, real_shapes: bool, op: Option<String>) -> Result<i32> {
    let opts = GpuOptions { guard: true, ..device.options()? };
    let gpu = GpuOps::new(&opts)?;
    let real = real_shapes || !gpu.is_software();
    let mut cases = parity::cases(real);
    if let Some(op) = &op {
        cases.retain(|c| c.op().contains(op.as_str()));
    }
    if !json {
        let i = gpu.info();
        println!("parity on {} ({:?}), {} cases{}", i.name, i.backend, cases.len(), if real { ", real model shapes" } else { "" });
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
