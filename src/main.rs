//! The `tacfilm` command line.

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use tacfilm::gpu::device::{self, AdapterChoice};
use tacfilm::gpu::{GpuOps, GpuOptions};
use std::path::PathBuf;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::model::StepInputs;
use tacfilm::parity;
use tacfilm::preprocess;
use tacfilm::runtime::{load_and_step, Checkpoint};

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
    #[arg(long)]
    json: bool,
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
        Command::Inspect { ckpt, json, platform } => inspect(&ckpt, json, platform),
        Command::Infer(args) => infer(&args),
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

fn open_checkpoint(ckpt: Option<&PathBuf>, random: Option<&str>, ov: &ConfigOverrides) -> Result<Checkpoint> {
    match (ckpt, random) {
        (_, Some(name)) => Checkpoint::random(name, 0x7AC),
        (Some(dir), None) => Checkpoint::open(dir, ov),
        (None, None) => anyhow::bail!("give a checkpoint directory or --random-weights NAME"),
    }
}

fn inspect(ckpt: &PathBuf, json: bool, platform: Option<String>) -> Result<i32> {
    let ck = Checkpoint::open(ckpt, &ConfigOverrides { platform, unnorm_key: None })?;
    let c = &ck.cfg;
    let parts = [
        ("featurizer", "vision_backbone.featurizer."),
        ("fused_featurizer", "vision_backbone.fused_featurizer."),
        ("projector", "projector."),
        ("language_model", "language_model."),
        ("action_head", "action_head."),
        ("proprio_projector", "proprio_projector."),
        ("tactile_encoder", "tactile."),
        ("fusion.film", "film."),
        ("fusion.tactile_projector", "tactile_projector."),
        ("fusion.cross_attn", "cross_attn."),
    ];
    let comps: Vec<_> = parts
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
    let film_blocks = match &c.fusion {
        tacfilm::checkpoint::config::Fusion::Film { blocks, .. } => serde_json::json!(blocks),
        _ => serde_json::Value::Null,
    };
    let doc = serde_json::json!({
        "towers": towers,
        "llm": {"hidden": c.llm.hidden, "layers": c.llm.layers, "heads": c.llm.heads, "kv_heads": c.llm.kv_heads,
                "intermediate": c.llm.intermediate, "vocab": c.llm.vocab},
        "tactile_encoder": c.tactile.as_ref().map(|t| serde_json::json!({"kind": "sparsh", "embed_dim": t.embed_dim, "depth": t.depth, "heads": t.num_heads, "patch": t.patch_size, "in_chans": t.in_chans})),
        "fusion": c.fusion.name(),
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
            println!("  tower {i}: ViT d={} depth={} heads={} mlp={} patch={} img={} prefix={}", t.embed_dim, t.depth, t.num_heads, t.mlp_hidden, t.patch_size, t.img_size, t.num_prefix());
        }
        println!("  llm: d={} layers={} heads={}/{} ffn={} vocab={}", c.llm.hidden, c.llm.layers, c.llm.heads, c.llm.kv_heads, c.llm.intermediate, c.llm.vocab);
        if let Some(t) = &c.tactile {
            println!("  tactile: sparsh d={} depth={} heads={} patch={}", t.embed_dim, t.depth, t.num_heads, t.patch_size);
        }
        println!("  fusion: {}  {}", c.fusion.name(), if film_blocks.is_null() { String::new() } else { format!("blocks {film_blocks}") });
        println!("  actions: chunk {} × {} dims, proprio {}, images {}", c.chunk, c.action_dim, c.proprio_dim, c.num_images);
        for comp in &comps {
            println!("  {:<26} {:>14} params {:>10.1} MiB {}", comp["component"].as_str().unwrap(), comp["params"], comp["bytes"].as_u64().unwrap() as f64 / 1048576.0, comp["dtypes"]);
        }
    }
    Ok(0)
}

fn infer(a: &InferArgs) -> Result<i32> {
    let ov = ConfigOverrides { platform: a.platform.clone(), unnorm_key: a.unnorm_key.clone() };
    let ck = open_checkpoint(a.ckpt.as_ref(), a.random_weights.as_deref(), &ov)?;
    let cfg = &ck.cfg;
    let size = cfg.towers[0].img_size;
    let random = ck.store.is_random();
    // Images: as given; random-weight runs may omit them (mid-grey stand-ins of the right size).
    let mut images = Vec::new();
    for p in &a.images {
        images.push(preprocess::camera_image(&preprocess::load_rgb(p)?, size, a.center_crop)?);
    }
    if images.is_empty() && random {
        images = vec![vec![128u8; size * size * 3]; cfg.num_images];
    }
    let tactile = match (&cfg.tactile, &a.tactile, &a.tactile_prev) {
        (Some(t), Some(cur), Some(prev)) => {
            let bg = a.tactile_bg.as_ref().map(|p| preprocess::load_rgb(p)).transpose()?;
            Some(preprocess::tactile_input(&preprocess::load_rgb(cur)?, &preprocess::load_rgb(prev)?, bg.as_ref(), t.img_size)?)
        }
        (Some(t), None, None) if random => Some(vec![0.5; t.in_chans * t.img_size * t.img_size]),
        (Some(_), _, _) if cfg.fusion != tacfilm::checkpoint::config::Fusion::None => {
            anyhow::bail!("this policy uses touch ({}): give --tactile and --tactile-prev", cfg.fusion.name())
        }
        _ => None,
    };
    let proprio = a.proprio.clone().or_else(|| (random && cfg.proprio_dim > 0).then(|| vec![0.0; cfg.proprio_dim]));
    let inputs = StepInputs { images, tactile, proprio, prompt_ids: ck.prompt_ids(&a.prompt)? };
    let (chunk, timing, device) = match a.device.as_str() {
        "cpu" => {
            let ops = CpuOps::new();
            let (c, t) = load_and_step(&ops, &ck, &inputs)?;
            (c, t, tacfilm::ops::Ops::describe(&ops))
        }
        "gpu" => {
            let ops = GpuOps::new(&a.gpu.options()?)?;
            let (c, t) = load_and_step(&ops, &ck, &inputs)?;
            let s = ops.stats();
            eprintln!("gpu memory: weights {:.1} MiB, activations peak {:.1} MiB", s.weight_bytes as f64 / 1048576.0, s.pool_peak_bytes as f64 / 1048576.0);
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
        println!("{device}, fusion {}: load {:.0} ms, first step {:.1} ms, step {:.1} ms", cfg.fusion.name(), timing.load_ms, timing.first_step_ms, timing.step_ms);
        for (i, row) in chunk.actions.iter().enumerate() {
            println!("  action {i}: {}", row.iter().map(|v| format!("{v:+.4}")).collect::<Vec<_>>().join(" "));
        }
    }
    Ok(0)
}
