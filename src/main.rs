//! The `tacfilm` command line.

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::device::{self, AdapterChoice};
use tacfilm::gpu::{GpuOps, GpuOptions};
use tacfilm::model::StepInputs;
use tacfilm::parity;
use tacfilm::preprocess;
use tacfilm::runtime::{load_and_step, Checkpoint};

#[derive(Parser)]
#[command(
    name = "tacfilm",
    version,
    about = "Tactile-conditioned VLA policies on any GPU"
)]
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
    /// Describe a checkpoint: towers, dims, fusion, chunk, parameters and bytes per component.
    Inspect {
        /// Checkpoint directory (as published: config.json, safetensors shards, .pt heads, ...).
        ckpt: PathBuf,
        #[arg(long)]
        json: bool,
        #[arg(long)]
        platform: Option<String>,
    },
    /// Run the policy once on the given observation and print the action chunk.
    Infer(InferArgs),
    /// Closed loop on a robot: observe, infer chunks, execute them under the safety guard, log.
    Run(RunArgs),
    /// Record demonstrations by teleoperation (SpaceMouse), in the same log layout as `run`.
    Record(RunArgs),
    /// Ten seconds of closed loop on the built-in simulated arm with synthetic sensors and a
    /// small built-in TacFiLM (random weights: it shows the loop, not a skill).
    Demo {
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        #[arg(long, default_value = "tacfilm-demo.mcap")]
        log: PathBuf,
        /// gpu | cpu (gpu falls back to cpu when no adapter is found)
        #[arg(long, default_value = "gpu")]
        device: String,
        #[command(flatten)]
        gpu: DeviceArgs,
    },
    /// The paper's metrics per task and method from episode logs: success %, direct %,
    /// max force, completion time.
    Eval {
        /// Episode logs (.mcap) or directories of them.
        #[arg(required = true)]
        logs: Vec<PathBuf>,
        #[arg(long)]
        json: bool,
        /// Write force-over-time and completion-time plots to this PNG.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Label an episode log after the fact (the latest label wins).
    Label {
        log: PathBuf,
        #[arg(long, group = "verdict")]
        success: bool,
        #[arg(long, group = "verdict")]
        direct: bool,
        #[arg(long, group = "verdict")]
        fail: bool,
        #[arg(long)]
        note: Option<String>,
    },
    /// Run a policy on a recorded episode and report per-step L1 error against its actions.
    Replay {
        /// Checkpoint directory (omit with --random-weights).
        #[arg(long)]
        ckpt: Option<PathBuf>,
        #[arg(long)]
        random_weights: Option<String>,
        episode: PathBuf,
        /// dim=0.8 (80 % dimmer camera) or freeze=0.5 (half of the frames update)
        #[arg(long)]
        perturb: Option<String>,
        /// gpu | cpu
        #[arg(long, default_value = "gpu")]
        device: String,
        #[command(flatten)]
        gpu: DeviceArgs,
        #[arg(long)]
        json: bool,
    },
    /// Time one policy step per fusion mode (random weights) on the GPU and the faer CPU path.
    Bench {
        /// tiny | small | openvla-7b-sparsh
        #[arg(long, default_value = "tiny")]
        config: String,
        #[command(flatten)]
        device: DeviceArgs,
        #[arg(long)]
        json: bool,
        /// Fewer repetitions; finishes in under a minute on the software adapter.
        #[arg(long)]
        quick: bool,
        /// Skip the faer CPU path.
        #[arg(long)]
        no_cpu: bool,
        /// Only count FLOPs, parameters and tokens per mode (no GPU, no timing): seconds, at
        /// any config, on any machine.
        #[arg(long)]
        count_only: bool,
        /// Only modes whose name contains this.
        #[arg(long)]
        mode: Option<String>,
        #[arg(long, default_value_t = 10)]
        reps: usize,
        /// Also write the markdown table to this file.
        #[arg(long)]
        markdown: Option<PathBuf>,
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

#[derive(Args, Clone)]
struct RunArgs {
    /// Checkpoint directory (omit with --random-weights).
    ckpt: Option<PathBuf>,
    /// Seeded random weights of a named config instead: tiny-tacfilm, openvla-7b-sparsh.
    #[arg(long)]
    random_weights: Option<String>,
    /// franka://HOST[?fci=5|10] or sim
    #[arg(long, default_value = "sim")]
    robot: String,
    /// v4l2:/dev/videoN, replay:FILE.mcap or synthetic
    #[arg(long, default_value = "synthetic")]
    camera: String,
    #[arg(long)]
    wrist_camera: Option<String>,
    /// digit:SERIAL, v4l2:/dev/videoN, replay:FILE.mcap or synthetic
    #[arg(long, default_value = "synthetic")]
    tactile: String,
    #[arg(long, default_value = "insert the peg into the hole")]
    prompt: String,
    #[arg(long, default_value = "episode.mcap")]
    log: PathBuf,
    /// Control rate (Hz), 1 to 100.
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    /// Actions of each chunk to execute (default: the whole chunk).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    execute_steps: Option<u32>,
    /// Episode length limit (s), at most a day.
    #[arg(long, default_value_t = 60.0)]
    max_seconds: f64,
    /// ee_delta | ee_abs
    #[arg(long, default_value = "ee_delta")]
    action_space: String,
    /// gpu | cpu
    #[arg(long, default_value = "gpu")]
    device: String,
    #[command(flatten)]
    gpu: DeviceArgs,
    /// Safety limits from a TOML file (fields of SafetyLimits; flags below override).
    #[arg(long)]
    safety: Option<PathBuf>,
    /// Stop when the external force exceeds this (N).
    #[arg(long)]
    max_force: Option<f64>,
    /// Hold when a sensor's newest frame is older than this (ms).
    #[arg(long)]
    stale_ms: Option<f64>,
    /// Accept safety limits beyond the arm's published envelope (force over 100 N, speed over
    /// 1.7 m/s or 2.5 rad/s, sensors staler than 1 s); the overrides are written to the log.
    #[arg(long)]
    override_envelope: bool,
    /// (franka) Run the robot's automatic error recovery on connect.
    #[arg(long)]
    recover_errors: bool,
    /// (franka) No gripper is attached (or it is not to be used).
    #[arg(long)]
    no_gripper: bool,
    /// Task and method names for `tacfilm eval`.
    #[arg(long, default_value = "task")]
    task: String,
    #[arg(long)]
    method: Option<String>,
    /// The operator's verdict, when not asked interactively: y (success), d (direct), n (fail).
    #[arg(long, value_parser = ["y", "d", "n"])]
    label: Option<String>,
    /// (record) The operator's device: spacemouse (found by vendor id), spacemouse:/dev/hidrawN,
    /// or scripted (a fixed motion, for dry runs).
    #[arg(long, default_value = "spacemouse")]
    teleop: String,
    /// (record) Translation gain: metres per step at full deflection.
    #[arg(long, default_value_t = 0.01)]
    teleop_translation_gain: f64,
    /// (record) Rotation gain: radians per step at full deflection.
    #[arg(long, default_value_t = 0.04)]
    teleop_rotation_gain: f64,
    /// Simulator fault injection: STEP:NEWTONS adds a pressing force from that step on.
    #[arg(long, hide = true)]
    sim_inject_force: Option<String>,
    /// Simulator fault injection: the synthetic tactile sensor stops after N frames.
    #[arg(long, hide = true)]
    sim_tactile_stop_after: Option<u64>,
    /// Simulator fault injection: the robot reports a reflex from this step on.
    #[arg(long, hide = true)]
    sim_fail_at_step: Option<u64>,
}

#[derive(Args)]
struct InferArgs {
    /// Checkpoint directory (omit with --random-weights).
    ckpt: Option<PathBuf>,
    /// Real model shapes with seeded random weights instead of a checkpoint: openvla-7b-sparsh.
    #[arg(long)]
    random_weights: Option<String>,
    #[arg(long, default_value = "pick up the peg and insert it")]
    prompt: String,
    /// Camera image(s), third-person first (PNG/JPEG, any size).
    #[arg(long = "image")]
    images: Vec<PathBuf>,
    /// Current tactile frame.
    #[arg(long)]
    tactile: Option<PathBuf>,
    /// Tactile frame `frame_stride` frames earlier.
    #[arg(long)]
    tactile_prev: Option<PathBuf>,
    /// No-contact background frame; without it the frames are taken as background-subtracted.
    #[arg(long)]
    tactile_bg: Option<PathBuf>,
    /// Proprio, comma-separated.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    proprio: Option<Vec<f32>>,
    /// gpu | cpu
    #[arg(long, default_value = "gpu")]
    device: String,
    #[command(flatten)]
    gpu: DeviceArgs,
    /// libero | aloha | bridge (checkpoints without tacfilm.json)
    #[arg(long)]
    platform: Option<String>,
    #[arg(long)]
    unnorm_key: Option<String>,
    /// Centre-crop 0.9 of the area (checkpoints trained with crop augmentation).
    #[arg(long)]
    center_crop: bool,
    /// Fold unmerged LoRA weights (OFT+ vision backbones) into the base weights at load.
    #[arg(long)]
    merge_lora: bool,
    #[arg(long)]
    json: bool,
}

fn main() {
    // Mesa's Vulkan loader complains on every adapter query without a runtime dir; give it one
    // (before any thread exists).
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
    }
    let cli = Cli::parse();
    let code = match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            1
        }
    };
    std::process::exit(code);
}

/// An error and its causes on one line. Some libraries' messages already include their source
/// (the image crate's do) or span lines: a cause the line already holds is not repeated, and
/// line breaks become spaces, so every error is one line a log or a script can take.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let msg = cause
            .to_string()
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ");
        if msg.is_empty() || line.contains(&msg) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&msg);
    }
    line
}

fn run(cli: Cli) -> Result<i32> {
    match cli.command {
        Command::Info { json, backend } => info(json, backend.as_deref()),
        Command::Parity {
            device,
            json,
            real_shapes,
            op,
        } => parity_cmd(&device, json, real_shapes, op),
        Command::Inspect {
            ckpt,
            json,
            platform,
        } => inspect(&ckpt, json, platform),
        Command::Infer(args) => infer(&args),
        Command::Run(args) => run_loop(&args, false),
        Command::Record(args) => run_loop(&args, true),
        Command::Replay {
            ckpt,
            random_weights,
            episode,
            perturb,
            device,
            gpu,
            json,
        } => {
            let perturb = match &perturb {
                Some(p) => tacfilm::offline::Perturbation::parse(p)?,
                None => tacfilm::offline::Perturbation::None,
            };
            let ck = open_checkpoint(
                ckpt.as_ref(),
                random_weights.as_deref(),
                &ConfigOverrides::default(),
            )?;
            let r = match device.as_str() {
                "cpu" => tacfilm::offline::replay(&CpuOps::new(), &ck, &episode, perturb)?,
                "gpu" => tacfilm::offline::replay(
                    &GpuOps::tuned(&gpu.options()?)?,
                    &ck,
                    &episode,
                    perturb,
                )?,
                other => anyhow::bail!("--device {other:?}: expected gpu or cpu"),
            };
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                for s in &r.steps {
                    println!("step {:>4}  L1 {:.5}", s.step, s.l1);
                }
                println!(
                    "{} chunks, {} steps, mean L1 {:.5} ({:?})",
                    r.chunks,
                    r.steps.len(),
                    r.mean_l1,
                    r.perturbation
                );
            }
            Ok(0)
        }
        Command::Eval { logs, json, plot } => tacfilm::log::eval_cli(&logs, json, plot.as_deref()),
        Command::Label {
            log,
            success,
            direct,
            fail,
            note,
        } => {
            let kind = match (success, direct, fail) {
                (true, _, _) => tacfilm::log::LabelKind::Success,
                (_, true, _) => tacfilm::log::LabelKind::Direct,
                (_, _, true) => tacfilm::log::LabelKind::Fail,
                _ => anyhow::bail!("give one of --success, --direct, --fail"),
            };
            tacfilm::log::label_cli(&log, kind, note.as_deref())
        }
        Command::Bench {
            config,
            device,
            json,
            quick,
            no_cpu,
            count_only,
            mode,
            reps,
            markdown,
        } => {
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
        Command::Demo {
            seconds,
            log,
            device,
            gpu,
        } => {
            // The demo's log is its own output: a rerun replaces it (`run` never overwrites).
            if log.exists() {
                std::fs::remove_file(&log)?;
            }
            // The demo is `run` with its defaults and the built-in small model: parsed from
            // the same flags, so a default changed in RunArgs changes here too.
            let m = <RunArgs as clap::Args>::augment_args(clap::Command::new("demo"))
                .try_get_matches_from([
                    "demo",
                    "--random-weights",
                    "tiny-tacfilm",
                    "--robot",
                    "sim",
                    "--task",
                    "demo",
                    "--label",
                    "n",
                ])?;
            let args = RunArgs {
                log,
                max_seconds: seconds,
                device,
                gpu,
                ..<RunArgs as clap::FromArgMatches>::from_arg_matches(&m)?
            };
            run_loop(&args, false)
        }
    }
}

fn info(json: bool, backend: Option<&str>) -> Result<i32> {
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
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({ "adapters": reports, "linear_tuning": tunings })
            )?
        );
        return Ok(0);
    }
    if reports.is_empty() {
        println!("no adapters found (a Vulkan driver is needed; the software one: apt-get install mesa-vulkan-drivers libvulkan1)");
        return Ok(1);
    }
    for (r, tuning) in reports.iter().zip(&tunings) {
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
    }
    Ok(0)
}

fn parity_cmd(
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

fn open_checkpoint(
    ckpt: Option<&PathBuf>,
    random: Option<&str>,
    ov: &ConfigOverrides,
) -> Result<Checkpoint> {
    match (ckpt, random) {
        (_, Some(name)) => Checkpoint::random(name, 0x7AC),
        (Some(dir), None) => Checkpoint::open(dir, ov),
        (None, None) => anyhow::bail!("give a checkpoint directory or --random-weights NAME"),
    }
}

fn inspect(ckpt: &PathBuf, json: bool, platform: Option<String>) -> Result<i32> {
    let ck = Checkpoint::open(
        ckpt,
        &ConfigOverrides {
            platform,
            unnorm_key: None,
        },
    )?;
    let c = &ck.cfg;
    let comps: Vec<_> = tacfilm::model::names::COMPONENTS
        .iter()
        .filter_map(|(name, prefix)| {
            let (bytes, params) = ck.store.totals(prefix);
            (params > 0).then(|| {
                let dtypes: Vec<&str> = ck.store.dtypes(prefix).iter().map(|d| d.name()).collect();
                serde_json::json!({"component": name, "params": params, "bytes": bytes, "dtypes": dtypes})
            })
        })
        .collect();
    let towers: Vec<_> = c
        .towers
        .iter()
        .map(|t| serde_json::json!({"embed_dim": t.embed_dim, "depth": t.depth, "heads": t.num_heads, "mlp_hidden": t.mlp_hidden,
            "patch": t.patch_size, "img_size": t.img_size, "prefix_tokens": t.num_prefix(), "layerscale": t.layerscale}))
        .collect();
    // OFT+ checkpoints carry their FiLM (language-conditioned) in the vision backbone file.
    let fusion_name = if tacfilm::model::names::has_language_film(&ck.store) {
        "language_film (OFT+, post_attn, every block)".to_string()
    } else {
        c.fusion.name()
    };
    let film_blocks = match &c.fusion {
        tacfilm::checkpoint::config::Fusion::Film { blocks, .. } => serde_json::json!(blocks),
        _ => serde_json::Value::Null,
    };
    let doc = serde_json::json!({
        "towers": towers,
        "llm": {"hidden": c.llm.hidden, "layers": c.llm.layers, "heads": c.llm.heads, "kv_heads": c.llm.kv_heads,
                "intermediate": c.llm.intermediate, "vocab": c.llm.vocab},
        "tactile_encoder": c.tactile.as_ref().map(|t| serde_json::json!({"kind": "sparsh", "embed_dim": t.embed_dim, "depth": t.depth, "heads": t.num_heads, "patch": t.patch_size, "in_chans": t.in_chans})),
        "fusion": fusion_name,
        "film_blocks": film_blocks,
        "chunk": c.chunk, "action_dim": c.action_dim, "proprio_dim": c.proprio_dim, "num_images": c.num_images,
        "unnorm_key": c.unnorm_key,
        "components": comps,
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!("{}", ckpt.display());
        for (i, t) in c.towers.iter().enumerate() {
            println!(
                "  tower {i}: ViT d={} depth={} heads={} mlp={} patch={} img={} prefix={}",
                t.embed_dim,
                t.depth,
                t.num_heads,
                t.mlp_hidden,
                t.patch_size,
                t.img_size,
                t.num_prefix()
            );
        }
        println!(
            "  llm: d={} layers={} heads={}/{} ffn={} vocab={}",
            c.llm.hidden,
            c.llm.layers,
            c.llm.heads,
            c.llm.kv_heads,
            c.llm.intermediate,
            c.llm.vocab
        );
        if let Some(t) = &c.tactile {
            println!(
                "  tactile: sparsh d={} depth={} heads={} patch={}",
                t.embed_dim, t.depth, t.num_heads, t.patch_size
            );
        }
        println!(
            "  fusion: {}  {}",
            c.fusion.name(),
            if film_blocks.is_null() {
                String::new()
            } else {
                format!("blocks {film_blocks}")
            }
        );
        println!(
            "  actions: chunk {} × {} dims, proprio {}, images {}",
            c.chunk, c.action_dim, c.proprio_dim, c.num_images
        );
        for comp in &comps {
            println!(
                "  {:<26} {:>14} params {:>10.1} MiB {}",
                comp["component"].as_str().unwrap(),
                comp["params"],
                comp["bytes"].as_u64().unwrap() as f64 / 1048576.0,
                comp["dtypes"]
            );
        }
    }
    Ok(0)
}

fn infer(a: &InferArgs) -> Result<i32> {
    let ov = ConfigOverrides {
        platform: a.platform.clone(),
        unnorm_key: a.unnorm_key.clone(),
    };
    let mut ck = open_checkpoint(a.ckpt.as_ref(), a.random_weights.as_deref(), &ov)?;
    ck.merge_lora = a.merge_lora;
    let cfg = &ck.cfg;
    let size = cfg.towers[0].img_size;
    let random = ck.store.is_random();
    // Images: as given; random-weight runs may omit them (mid-grey stand-ins of the right size).
    let mut images = Vec::new();
    for p in &a.images {
        images.push(preprocess::camera_image(
            &preprocess::load_rgb(p)?,
            size,
            a.center_crop,
        )?);
    }
    if images.is_empty() && random {
        images = vec![vec![128u8; size * size * 3]; cfg.num_images];
    }
    let tactile = match (&cfg.tactile, &a.tactile, &a.tactile_prev) {
        (Some(t), Some(cur), Some(prev)) => {
            let bg = a
                .tactile_bg
                .as_ref()
                .map(|p| preprocess::load_rgb(p))
                .transpose()?;
            Some(preprocess::tactile_input(
                &preprocess::load_rgb(cur)?,
                &preprocess::load_rgb(prev)?,
                bg.as_ref(),
                t.img_size,
            )?)
        }
        (Some(t), None, None) if random => Some(vec![0.5; t.in_chans * t.img_size * t.img_size]),
        (Some(_), _, _) if cfg.fusion != tacfilm::checkpoint::config::Fusion::None => {
            anyhow::bail!(
                "this policy uses touch ({}): give --tactile and --tactile-prev",
                cfg.fusion.name()
            )
        }
        _ => None,
    };
    let proprio = a
        .proprio
        .clone()
        .or_else(|| (random && cfg.proprio_dim > 0).then(|| vec![0.0; cfg.proprio_dim]));
    let inputs = StepInputs {
        images,
        tactile,
        proprio,
        prompt_ids: ck.prompt_ids(&a.prompt)?,
    };
    let (chunk, timing, device) = match a.device.as_str() {
        "cpu" => {
            let ops = CpuOps::new();
            let (c, t) = load_and_step(&ops, &ck, &inputs)?;
            (c, t, tacfilm::ops::Ops::describe(&ops))
        }
        "gpu" => {
            let ops = GpuOps::tuned(&a.gpu.options()?)?;
            let (c, t) = load_and_step(&ops, &ck, &inputs)?;
            let s = ops.stats();
            eprintln!(
                "gpu memory: weights {:.1} MiB, activations peak {:.1} MiB",
                s.weight_bytes as f64 / 1048576.0,
                s.pool_peak_bytes as f64 / 1048576.0
            );
            (c, t, tacfilm::ops::Ops::describe(&ops))
        }
        other => anyhow::bail!("--device {other:?}: expected gpu or cpu"),
    };
    if a.json {
        let doc = serde_json::json!({
            "actions": chunk.actions,
            "normalized_actions": chunk.normalized,
            "timing_ms": timing,
            "device": device,
            "fusion": cfg.fusion.name(),
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!(
            "{device}, fusion {}: load {:.0} ms, first step {:.1} ms, step {:.1} ms",
            cfg.fusion.name(),
            timing.load_ms,
            timing.first_step_ms,
            timing.step_ms
        );
        for (i, row) in chunk.actions.iter().enumerate() {
            println!(
                "  action {i}: {}",
                row.iter()
                    .map(|v| format!("{v:+.4}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
    }
    Ok(0)
}

fn run_loop(a: &RunArgs, record: bool) -> Result<i32> {
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;
    use tacfilm::control::{self, safety, ActionSpace, LoopConfig};
    use tacfilm::io::sim::SimConfig;
    use tacfilm::io::sources;
    use tacfilm::runtime::{checkpoint_hash, spawn_worker, DeviceChoice};

    let action_space = match a.action_space.as_str() {
        "ee_delta" => ActionSpace::EeDelta,
        "ee_abs" => ActionSpace::EeAbs,
        other => anyhow::bail!("--action-space {other:?}: expected ee_delta or ee_abs"),
    };
    let mut limits = match &a.safety {
        Some(p) => safety::SafetyLimits::from_toml_file(p)?,
        None => safety::SafetyLimits::default(),
    };
    if let Some(f) = a.max_force {
        limits.max_force = f;
    }
    if let Some(s) = a.stale_ms {
        limits.stale_ms = s;
    }
    anyhow::ensure!(
        (1.0..=100.0).contains(&a.hz),
        "--hz {}: the control rate must be between 1 and 100 Hz",
        a.hz
    );
    anyhow::ensure!(
        a.max_seconds > 0.0 && a.max_seconds <= 86_400.0,
        "--max-seconds {}: must be positive and at most a day (86400 s)",
        a.max_seconds
    );
    // The limits are checked before anything connects or loads: a run that would not be
    // guarded never starts.
    let guard = safety::SafetyGuard::new(limits, a.hz, a.override_envelope).map_err(|e| {
        let from = a.safety.as_ref().map_or(String::new(), |p| {
            format!(" (from {} and the flags)", p.display())
        });
        anyhow::anyhow!("{e:#}{from}")
    })?;
    for o in &guard.overrides {
        eprintln!("warning: safety limit beyond the arm's envelope (--override-envelope): {o}");
    }

    // Devices first: an unreachable robot or a missing sensor fails before the model loads.
    let clock = tacfilm::io::clock::run_clock();
    let mut sim_cfg = SimConfig {
        fail_at_step: a.sim_fail_at_step,
        ..SimConfig::default()
    };
    if let Some(spec) = &a.sim_inject_force {
        let (s, f) = spec
            .split_once(':')
            .ok_or_else(|| anyhow::anyhow!("--sim-inject-force STEP:NEWTONS"))?;
        sim_cfg.inject_force = Some((s.parse()?, f.parse()?));
    }
    let franka_opts = tacfilm::io::franka::FrankaOptions {
        recover_errors: a.recover_errors,
        gripper: !a.no_gripper,
        ..Default::default()
    };
    let (mut robot, world) = sources::robot(&a.robot, sim_cfg, &franka_opts, clock.clone())?;
    let mut teleop: Option<Box<dyn control::Teleop>> = None;
    if record {
        let gains = tacfilm::io::spacemouse::TeleopGains {
            translation: a.teleop_translation_gain,
            rotation: a.teleop_rotation_gain,
            ..Default::default()
        };
        teleop = Some(sources::teleop(&a.teleop, gains)?);
    }
    let ov = ConfigOverrides::default();
    // Recording needs no policy: the tiny config only sizes the sensors' inputs.
    let ck = if record {
        Checkpoint::random("tiny-tacfilm", 0)?
    } else {
        open_checkpoint(a.ckpt.as_ref(), a.random_weights.as_deref(), &ov)?
    };
    let cfg = ck.cfg.clone();
    let prompt_ids = ck.prompt_ids(&a.prompt)?;
    let ck_name = if record {
        "teleop".to_string()
    } else {
        a.ckpt.as_ref().map_or_else(
            || format!("random:{}", a.random_weights.clone().unwrap_or_default()),
            |p| p.display().to_string(),
        )
    };
    let hash = if record {
        String::new()
    } else {
        checkpoint_hash(&ck)
    };
    let cam_size = (cfg.towers[0].img_size as u32).max(64);
    let mut camera = sources::camera(&a.camera, false, &world, cam_size, &clock)?;
    let wrist_spec = a
        .wrist_camera
        .clone()
        .or_else(|| (cfg.num_images > 1).then(|| a.camera.clone()));
    let mut wrist = wrist_spec
        .map(|w| sources::camera(&w, true, &world, cam_size, &clock))
        .transpose()?;
    // Recording logs touch whatever the policy it feeds will use.
    let mut tactile = match &cfg.tactile {
        None if !record => None,
        _ => Some(sources::tactile(
            &a.tactile,
            &world,
            a.sim_tactile_stop_after,
            &clock,
        )?),
    };

    let device = match a.device.as_str() {
        "cpu" => DeviceChoice::Cpu,
        "gpu" => DeviceChoice::Gpu(a.gpu.options()?),
        other => anyhow::bail!("--device {other:?}: expected gpu or cpu"),
    };
    let is_demo = a.task == "demo";
    let (worker, describe) = if let Some(t) = &teleop {
        (None, t.describe())
    } else {
        let (w, d, _handle) = match spawn_worker(ck, device.clone(), true) {
            Ok(w) => w,
            Err(e) if is_demo && matches!(device, DeviceChoice::Gpu(_)) => {
                eprintln!("no GPU available ({e:#}); running the demo on the CPU");
                let ck = open_checkpoint(None, a.random_weights.as_deref(), &ov)?;
                spawn_worker(ck, DeviceChoice::Cpu, true)?
            }
            Err(e) => return Err(e),
        };
        eprintln!(
            "policy ready on {d}: warm-up step {:.1} s (compiles the kernels on a cold cache)",
            w.warmup_ms / 1e3
        );
        (Some(w), d)
    };
    let method = a.method.clone().unwrap_or_else(|| {
        if record {
            "teleop".into()
        } else {
            cfg.fusion.name()
        }
    });
    let meta = tacfilm::log::EpisodeMeta {
        task: a.task.clone(),
        method: method.clone(),
        prompt: a.prompt.clone(),
        checkpoint: ck_name,
        checkpoint_hash: hash,
        robot: robot.describe(),
        hz: a.hz,
        started_unix_ns: clock(),
        extra: [
            ("device".to_string(), describe.clone()),
            ("action_space".to_string(), a.action_space.clone()),
            (
                "safety_limits".to_string(),
                serde_json::to_string(&guard.limits)?,
            ),
            ("envelope_overrides".to_string(), guard.overrides.join("; ")),
        ]
        .into_iter()
        .collect(),
    };
    let mut log = tacfilm::log::EpisodeLog::create(&a.log, &meta)?;
    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        let _ = ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst));
    }
    let loop_cfg = LoopConfig {
        hz: a.hz,
        execute_steps: a.execute_steps.map(|n| n as usize),
        max_seconds: a.max_seconds,
        action_space,
        img_size: cfg.towers[0].img_size,
        tactile_size: cfg.tactile.as_ref().map(|t| t.img_size),
        frame_stride: cfg.frame_stride,
        proprio_dim: if cfg.proprio_bounds.is_some() {
            cfg.proprio_dim
        } else {
            0
        },
        num_images: cfg.num_images,
        prompt_ids,
    };
    let what = if record {
        "recording".to_string()
    } else {
        format!("running {}", cfg.fusion.name())
    };
    eprintln!(
        "{what} on {describe} at {} Hz for up to {} s; logging to {}",
        a.hz,
        a.max_seconds,
        a.log.display()
    );
    let devices = control::Devices {
        robot: robot.as_mut(),
        camera: camera.as_mut(),
        wrist: wrist
            .as_deref_mut()
            .map(|w| w as &mut dyn tacfilm::io::Camera),
        tactile: tactile
            .as_deref_mut()
            .map(|t| t as &mut dyn tacfilm::io::TactileSensor),
    };
    let clock_fn = clock.clone();
    let result = control::run_episode(
        &loop_cfg,
        devices,
        worker.as_ref(),
        teleop.as_deref_mut().map(|t| t as &mut dyn control::Teleop),
        &guard,
        &mut log,
        &move || clock_fn(),
        &interrupted,
    );
    // The arm is already stopped (run_episode guarantees it); now the label and the footer.
    let now = clock();
    let summary = match result {
        Ok(s) => s,
        Err(e) => {
            let _ = log.safety(
                now,
                &tacfilm::log::SafetyEvent {
                    step: 0,
                    kind: "stop".into(),
                    reason: format!("error: {e:#}"),
                },
            );
            let _ = log.finish();
            return Err(e);
        }
    };
    let label = match a.label.as_deref() {
        Some(l) => Some(l.to_string()),
        None if std::io::IsTerminal::is_terminal(&std::io::stdin()) => loop {
            // Asked until the answer is one of the three (or skipped): the episode has run, a
            // typo must not lose its label or leave its log unfinished.
            eprint!("outcome? [y] success  [d] direct success  [n] failure  (enter to skip): ");
            let mut line = String::new();
            if std::io::stdin().read_line(&mut line).unwrap_or(0) == 0 {
                break None;
            }
            match line.trim() {
                "" => break None,
                l @ ("y" | "d" | "n") => break Some(l.to_string()),
                other => eprintln!("{other:?} is not y, d or n"),
            }
        },
        None => None,
    };
    if let Some(l) = label {
        let (success, direct) = match l.as_str() {
            "y" => (true, false),
            "d" => (true, true),
            "n" => (false, false),
            other => anyhow::bail!("label {other:?}: expected y, d or n"),
        };
        log.label(
            clock(),
            &tacfilm::log::Label {
                success,
                direct,
                note: String::new(),
            },
        )?;
    }
    log.finish()?;
    let p = |x: &control::Percentiles| {
        format!(
            "p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
            x.p50, x.p99, x.max
        )
    };
    println!(
        "{} steps, {} chunks in {:.1} s; stopped: {}",
        summary.steps, summary.chunks, summary.seconds, summary.stop_reason
    );
    println!("  step period:        {}", p(&summary.period_ms));
    println!("  observe → command:  {}", p(&summary.obs_to_cmd_ms));
    println!("  inference / chunk:  {}", p(&summary.inference_ms));
    println!(
        "  safety: {} holds, {} clamps",
        summary.holds, summary.clamps
    );
    println!("log: {}", a.log.display());
    Ok(if summary.fault { 3 } else { 0 })
}
