//! `tacfilm bench`: one policy step per fusion mode on the GPU and the CPU path.

use anyhow::Result;
use std::path::PathBuf;

pub fn bench(args: BenchArgs) -> Result<i32> {
    let BenchArgs {
        config,
        device,
        json,
        quick,
        no_cpu,
        no_gpu,
        count_only,
        mode,
        reps,
        markdown,
        train,
        train_batch,
        tactile_encoder,
        sweep,
        csv,
        plot,
    } = args;
    if let Some(axes) = sweep {
        use tacfilm::bench::sweep;
        let opts = sweep::SweepOptions {
            config,
            axes: sweep::Axis::parse(&axes)?,
            reps: if quick { 2 } else { reps.min(10) },
            cpu: !no_cpu,
            gpu: if no_gpu {
                None
            } else {
                Some(device.options()?)
            },
        };
        let report = sweep::run(&opts, |p| {
            if !json {
                eprintln!("sweep: {p}");
            }
        })?;
        let table = sweep::markdown(&report);
        if let Some(p) = &markdown {
            tacfilm::files::write_atomic(p, table.as_bytes())?;
        }
        if let Some(p) = &csv {
            tacfilm::files::write_atomic(p, sweep::csv(&report).as_bytes())?;
        }
        if let Some(p) = &plot {
            sweep::plot(&report, p)?;
        }
        if json {
            println!("{}", serde_json::to_string_pretty(&report)?);
        } else {
            print!("{table}");
        }
        return Ok(0);
    }
    anyhow::ensure!(
        csv.is_none() && plot.is_none(),
        "--csv and --plot are for --sweep"
    );
    if train {
        return bench_train(
            &config,
            count_only,
            mode.as_deref(),
            train_batch,
            if quick { 2 } else { reps.min(5) },
            !no_cpu,
            !no_gpu,
            &device,
            json,
        );
    }
    anyhow::ensure!(!no_gpu, "--no-gpu is for --train and --sweep");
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
        tactile_encoders: tactile_encoder,
    };
    let report = tacfilm::bench::run(&opts, |m| {
        if !json {
            eprintln!("bench: {m}");
        }
    })?;
    if let Some(p) = &markdown {
        tacfilm::files::write_atomic(p, tacfilm::bench::markdown(&report).as_bytes())?;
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

/// `bench --train`: one training step per fusion mode, counted or timed.
#[allow(clippy::too_many_arguments)]
fn bench_train(
    config: &str,
    count_only: bool,
    only: Option<&str>,
    batch: usize,
    reps: usize,
    cpu: bool,
    gpu: bool,
    device: &super::DeviceArgs,
    json: bool,
) -> Result<i32> {
    use tacfilm::train::count;
    let base = tacfilm::checkpoint::config::PolicyConfig::named(config)?;
    let modes: Vec<_> = tacfilm::bench::modes(&base)?
        .into_iter()
        .filter(|(m, _)| only.is_none_or(|o| m.contains(o)))
        .collect();
    anyhow::ensure!(!modes.is_empty(), "no fusion mode matches {only:?}");
    // GiB above one, MiB below.
    let mem = |b: u64| {
        let g = b as f64 / (1u64 << 30) as f64;
        if g >= 1.0 {
            format!("{g:.2} GiB")
        } else {
            format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64)
        }
    };
    if count_only {
        let opts = tacfilm::train::TrainOptions::default();
        let mut all = Vec::new();
        for (m, cfg) in &modes {
            for b in [1usize, 8] {
                let c = count::count_train_step(cfg, b, &opts)?;
                all.push(serde_json::json!({"mode": m, "count": c}));
                if !json {
                    println!(
                        "{m:<15} batch {b}: {:>10.2} GFLOP ({:.2} with checkpointing), {:.2} M trainable; \
                         memory {} = weights {} + trainable state {} + activations {} \
                         | checkpointed {} (activations {})",
                        c.flops / 1e9,
                        c.flops_checkpointed / 1e9,
                        c.trainable_params as f64 / 1e6,
                        mem(c.total_bytes),
                        mem(c.weight_bytes),
                        mem(c.trainable_state_bytes),
                        mem(c.activation_bytes),
                        mem(c.total_bytes_checkpointed),
                        mem(c.activation_bytes_checkpointed),
                    );
                }
            }
        }
        if json {
            println!("{}", serde_json::to_string_pretty(&all)?);
        }
        return Ok(0);
    }
    let mut all = Vec::new();
    let gpu = if gpu {
        Some(tacfilm::kernel_check::tuned(&device.options()?)?)
    } else {
        None
    };
    for (m, cfg) in &modes {
        let mut rows = Vec::new();
        if let Some(gpu) = &gpu {
            rows.push(count::time_train_step(gpu, cfg, batch, reps)?);
        }
        if cpu {
            let ops = tacfilm::cpu::CpuOps::new();
            rows.push(count::time_train_step(&ops, cfg, batch, reps)?);
            // TACFILM_CPU_PROFILE=1: time and page faults per op, per step (warm-up included).
            if let Some(table) = ops.profile_report(reps + 1) {
                eprintln!("{m}: CPU training step profile\n{table}");
            }
        }
        for r in &rows {
            if !json {
                println!(
                    "{m:<15} {:<40} batch {}: step {:>9.1} ms (forward {:.1}, backward {:.1}, AdamW {:.1}), {:.2} samples/s, {:.0} page faults/step, peak RSS {:.0} MiB",
                    r.backend, r.batch, r.step_ms, r.forward_ms, r.backward_ms, r.optimizer_ms, r.samples_per_s,
                    r.minor_faults_per_step, r.peak_rss_bytes as f64 / 1048576.0
                );
            }
        }
        all.push(serde_json::json!({"mode": m, "timings": rows}));
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&all)?);
    }
    Ok(0)
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm bench --quick\n",
    "  tacfilm bench --count-only --config openvla-7b-sparsh\n",
    "  tacfilm bench --config small-tacfilm --mode film --reps 20 --markdown bench.md\n",
    "  tacfilm bench --config small-tacfilm --sweep all --no-gpu --csv sweep.csv --plot sweep.png\n",
))]
pub struct BenchArgs {
    /// The model config to time: tiny-tacfilm, small-tacfilm or openvla-7b-sparsh.
    #[arg(long, default_value = "tiny-tacfilm")]
    pub config: String,
    #[command(flatten)]
    pub device: super::DeviceArgs,
    /// Print the report as JSON on stdout (and no progress lines).
    #[arg(long)]
    pub json: bool,
    /// 3 repetitions, whatever --reps says; under a minute on the software adapter.
    #[arg(long)]
    pub quick: bool,
    /// Skip the faer CPU path.
    #[arg(long)]
    pub no_cpu: bool,
    /// Skip the GPU (--train, --sweep: time the CPU path alone).
    #[arg(long, conflicts_with = "no_cpu")]
    pub no_gpu: bool,
    /// Only count FLOPs, parameters and tokens per mode: no GPU, no timing.
    ///
    /// Needs no GPU and no weights, so it runs at any config (openvla-7b-sparsh too) on any
    /// machine.
    #[arg(long)]
    pub count_only: bool,
    /// Time (or with --count-only, count) one training step instead of one inference step.
    ///
    /// Per fusion mode: forward, backward and AdamW of the default recipe (LoRA r = 32 on the
    /// backbone, fusion and head fully) on random weights. With --count-only: FLOPs, trainable
    /// parameters and the memory of one step at batch 1 and 8, with and without activation
    /// checkpointing, by running the step on a counting backend (no GPU, no weights).
    #[arg(long)]
    pub train: bool,
    /// Samples per timed training step (--train).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 1024), default_value_t = 1)]
    pub train_batch: usize,
    /// Only the fusion modes whose name contains this (none, film_all, concat_pooled, ...).
    ///
    /// The modes: none, film_all, film_early, film_middle, film_late, concat_pooled,
    /// concat_patches, cross_attn.
    #[arg(long)]
    pub mode: Option<String>,
    /// Timed steps per mode on the GPU, each paired with the vision-only policy (CPU: at most 3).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 100_000), default_value_t = 10)]
    pub reps: usize,
    /// Also write the markdown table to this file.
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// Run the fusion modes with this tactile encoder at its published size (sparsh-base,
    /// t3-medium; repeat or comma-separate for several): FLOPs and latency per encoder.
    #[arg(long, value_delimiter = ',')]
    pub tactile_encoder: Vec<String>,
    /// Cost curves: grow one thing at a time and time each point (comma-separated axes, or
    /// `all`): images, tactile-tokens, chunk, film-blocks, lora-rank, batch (the last two time
    /// training steps).
    ///
    /// Each point reports step time, FLOPs, peak memory and (GPU) dispatches per step; each
    /// axis its fitted growth (the exponent e of a + b·valueᵉ for time and FLOPs, log-log
    /// slopes, and the rate of the extra work). --reps timed policy steps per point (at most 10; on the CPU in rounds over the
    /// axis's points, all loaded at once), training steps at most 3.
    #[arg(long, value_name = "AXES", conflicts_with_all = ["train", "count_only"])]
    pub sweep: Option<String>,
    /// With --sweep: write the points as CSV to this file.
    #[arg(long, requires = "sweep")]
    pub csv: Option<PathBuf>,
    /// With --sweep: draw the curves (time and FLOPs relative to each axis's first point) to
    /// this PNG.
    #[arg(long, requires = "sweep")]
    pub plot: Option<PathBuf>,
}
