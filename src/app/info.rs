//! `tacfilm info`: every adapter with its backend, type, driver, features and limits.

use anyhow::Result;
use tacfilm::gpu::device::{self};
use tacfilm::gpu::verify;

pub fn info(json: bool, backend: Option<&str>) -> Result<i32> {
    let backends = device::backends_from_flag_or_env(backend)?;
    let adapters = device::enumerate(backends);
    let reports: Vec<_> = adapters.iter().map(device::report).collect();
    // What `linear` will use on each adapter: the cached tuning, if it was measured already.
    let tunings: Vec<_> = adapters
        .iter()
        .map(|a| {
            let info = a.get_info();
            tacfilm::gpu::tune::cache_dir()
                .and_then(|d| tacfilm::gpu::tune::cached(&d, &info))
                .map(|(t, path)| serde_json::json!({ "tuning": t, "cache": path }))
        })
        .collect();
    // Every kernel variant and what is known of it there: the verdict of its first-run check
    // (cached beside the tuning), or why it cannot run.
    let disabled = verify::disabled_from_env();
    let variants: Vec<_> = adapters
        .iter()
        .map(|a| verify::cached_statuses(a, tacfilm::gpu::tune::cache_dir().as_deref(), &disabled))
        .collect();
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "adapters": reports,
                "linear_tuning": tunings,
                "kernel_variants": variants,
            }))?
        );
        return Ok(0);
    }
    if reports.is_empty() {
        println!("no adapters found (a Vulkan driver is needed; the software one: apt-get install mesa-vulkan-drivers libvulkan1)");
        return Ok(1);
    }
    for ((r, tuning), variants) in reports.iter().zip(&tunings).zip(&variants) {
        println!(
            "{} [{}] {}{}",
            r.name,
            r.backend,
            r.device_type,
            if r.software { " (software)" } else { "" }
        );
        println!("  driver: {} {}", r.driver, r.driver_info);
        println!(
            "  features: {}",
            if r.features.is_empty() {
                "none".into()
            } else {
                r.features.join(", ")
            }
        );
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
            println!(
                "  subgroup size: {}..{}",
                r.subgroup_min_size, r.subgroup_max_size
            );
        }
        match tuning {
            Some(t) => println!(
                "  linear tuning: {} (cached in {})",
                t["tuning"], t["cache"]
            ),
            None => println!("  linear tuning: not measured yet (measured at the first run)"),
        }
        println!(
            "  kernel variants (checked at the first tuned run; `tacfilm parity` checks all):"
        );
        let width = variants.iter().map(|v| v.name.len()).max().unwrap_or(0);
        for v in variants {
            println!("    {:<width$}  {}", v.name, v.verdict);
        }
    }
    Ok(0)
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm info\n",
    "  tacfilm info --backend vulkan --json\n",
))]
pub struct InfoArgs {
    /// Print the adapters and their cached matmul tuning as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Only the adapters of this graphics API: vulkan, metal, dx12, gl or all.
    ///
    /// Default: $TACFILM_BACKEND, else $WGPU_BACKEND, else all.
    #[arg(long)]
    pub backend: Option<String>,
}
