//! `tacfilm bench`: one policy step per fusion mode on the GPU and the CPU path.

use crate::BenchArgs;
use anyhow::Result;

pub fn bench(args: BenchArgs) -> Result<i32> {
    let BenchArgs {
        config,
        device,
        json,
        quick,
        no_cpu,
        count_only,
        mode,
        reps,
        markdown,
    } = args;
    let opts = tacfilm::bench::BenchOptions {
        config,
        gpu: if count_only {
            None
        } else {
            Some(device.options()?)
        },
        cpu: !no_cpu && !count_only,
        reps: if quick { 3 } else { reps },
        only: mode,
    };
    let report = tacfilm::bench::run(&opts, |m| {
        if !json {
            eprintln!("bench: {m}");
        }
    })?;
    if let Some(p) = &markdown {
        std::fs::write(p, tacfilm::bench::markdown(&report))?;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", tacfilm::bench::markdown(&report));
        for m in report.modes.iter().filter(|m| m.gpu.is_some()) {
            let stages: Vec<String> = m
                .gpu_stages
                .iter()
                .map(|s| format!("{} {:.1}", s.stage, s.ms))
                .collect();
            println!("\n{}: stages (ms, synced) {}", m.mode, stages.join(", "));
            for k in m.kernels.iter().take(6) {
                println!(
                    "  {:<14} {:>4} calls {:>9.2} ms",
                    k.name, k.calls, k.total_ms
                );
            }
        }
    }
    Ok(0)
}
