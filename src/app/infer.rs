//! `tacfilm infer`: one policy step on a given observation.

use super::open_checkpoint;
use super::DeviceKind;
use anyhow::Result;
use std::path::PathBuf;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::load::load_and_step;
use tacfilm::model::StepInputs;
use tacfilm::preprocess;

pub fn infer(a: &InferArgs) -> Result<i32> {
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
            a.center_crop || cfg.image_aug,
        )?);
    }
    if images.is_empty() && random {
        images = vec![vec![128u8; size * size * 3]; cfg.num_images];
    }
    // T3 reads one frame (model.md §3): the earlier one is neither needed nor read.
    let t3 = cfg
        .tactile
        .as_ref()
        .is_some_and(|t| t.tactile == Some(tacfilm::checkpoint::config::TactileKind::T3));
    if t3 && a.tactile_prev.is_some() {
        eprintln!("--tactile-prev is ignored: a T3 encoder reads the current frame alone");
    }
    let tactile = match (&cfg.tactile, &a.tactile, &a.tactile_prev) {
        (Some(t), Some(cur), _) if t3 => {
            let bg = a
                .tactile_bg
                .as_ref()
                .map(|p| preprocess::load_rgb(p))
                .transpose()?;
            let cur = preprocess::load_rgb(cur)?;
            Some(preprocess::tactile_encoder_input(
                t,
                &cur,
                &cur,
                bg.as_ref(),
            )?)
        }
        (Some(t), Some(cur), Some(prev)) => {
            let bg = a
                .tactile_bg
                .as_ref()
                .map(|p| preprocess::load_rgb(p))
                .transpose()?;
            Some(preprocess::tactile_encoder_input(
                t,
                &preprocess::load_rgb(cur)?,
                &preprocess::load_rgb(prev)?,
                bg.as_ref(),
            )?)
        }
        (Some(t), None, None) if random => Some(vec![0.5; t.in_chans * t.img_size * t.img_size]),
        (Some(_), _, _) if cfg.fusion != tacfilm::checkpoint::config::Fusion::None => {
            if t3 {
                anyhow::bail!(
                    "this policy uses touch ({}, a T3 encoder): give --tactile",
                    cfg.fusion.name()
                )
            }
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
    let (chunk, timing, device) = match a.device {
        DeviceKind::Cpu => {
            let ops = CpuOps::new();
            let (c, t) = load_and_step(&ops, &ck, &inputs)?;
            // TACFILM_CPU_PROFILE=1: time per op over the two steps load_and_step runs.
            if let Some(table) = ops.profile_report(2) {
                eprint!("{table}");
            }
            (c, t, tacfilm::ops::Ops::describe(&ops))
        }
        DeviceKind::Gpu => {
            let ops = tacfilm::kernel_check::tuned(&a.gpu.options()?)?;
            let (c, t) = load_and_step(&ops, &ck, &inputs)?;
            let s = ops.stats();
            eprintln!(
                "gpu memory: weights {:.1} MiB, activations peak {:.1} MiB",
                s.weight_bytes as f64 / 1048576.0,
                s.pool_peak_bytes as f64 / 1048576.0
            );
            (c, t, tacfilm::ops::Ops::describe(&ops))
        }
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

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm infer ./my-ckpt --prompt \"insert the peg\" --image cam.png \\\n",
    "      --tactile touch.png --tactile-prev touch-prev.png --json\n",
    "  tacfilm infer --random-weights openvla-7b-sparsh --device cpu\n",
))]
pub struct InferArgs {
    /// Checkpoint directory or Hugging Face repo id org/name[@revision] (omit with --random-weights).
    ///
    /// A directory as published: config.json, safetensors shards, .pt heads,
    /// dataset_statistics.json, tacfilm.json. A repo id `org/name` or `org/name@revision`
    /// (a branch, tag or commit; default: main) is resolved offline from the local Hugging
    /// Face cache ($HF_HUB_CACHE, else $HF_HOME/hub, else $XDG_CACHE_HOME/huggingface/hub,
    /// else ~/.cache/huggingface/hub) and never downloaded; a path that exists wins over a
    /// repo id of the same spelling.
    pub ckpt: Option<PathBuf>,
    /// Seeded random weights instead: tiny-tacfilm, small-tacfilm or openvla-7b-sparsh.
    ///
    /// openvla-7b-sparsh has the real OpenVLA-OFT + Sparsh shapes. Images, tactile frames and
    /// proprio may then be left out: stand-ins of the right shapes are used.
    #[arg(long)]
    pub random_weights: Option<String>,
    /// The language instruction given to the policy.
    #[arg(long, default_value = "pick up the peg and insert it")]
    pub prompt: String,
    /// A camera image (PNG/JPEG, any size); repeat for each view, third-person first.
    ///
    /// Each is resized to the vision tower's input as OpenVLA-OFT does at evaluation time.
    #[arg(long = "image")]
    pub images: Vec<PathBuf>,
    /// The current tactile frame (PNG/JPEG); a Sparsh encoder also needs --tactile-prev, a T3
    /// encoder reads this frame alone.
    #[arg(long)]
    pub tactile: Option<PathBuf>,
    /// The tactile frame `frame_stride` frames before --tactile (PNG/JPEG).
    ///
    /// The stride is the checkpoint's (tacfilm.json's tactile_encoder.frame_stride, default 5).
    #[arg(long)]
    pub tactile_prev: Option<PathBuf>,
    /// A no-contact background frame to subtract (default: the frames are already subtracted).
    #[arg(long)]
    pub tactile_bg: Option<PathBuf>,
    /// Proprio in robot units, comma-separated (normalised with the checkpoint's statistics).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true,
          value_parser = tacfilm::cli::float(-1e4f32, 1e4))]
    pub proprio: Option<Vec<f32>>,
    /// Where the policy runs: gpu (wgpu, on the --adapter) or cpu (faer).
    #[arg(long, value_enum, default_value = "gpu")]
    pub device: DeviceKind,
    #[command(flatten)]
    pub gpu: super::DeviceArgs,
    /// For a checkpoint without tacfilm.json: libero, aloha or bridge.
    ///
    /// Sets the chunk, the action and proprio dims and the normalisation that OpenVLA-OFT
    /// uses on that platform (libero: 8 actions of 7, aloha: 25 of 14, bridge: 5 of 7). A
    /// checkpoint with tacfilm.json declares these itself, and the flag is ignored.
    #[arg(long)]
    pub platform: Option<String>,
    /// Which entry of the checkpoint's dataset statistics un-normalises the actions.
    ///
    /// A key of dataset_statistics.json (or of config.json's norm_stats), e.g. the training
    /// dataset's name. Default: the key tacfilm.json names, else the only entry; statistics
    /// with several entries and no default need this.
    #[arg(long)]
    pub unnorm_key: Option<String>,
    /// Centre-crop 0.9 of the image area (checkpoints trained with crop augmentation).
    ///
    /// The crop (side √0.9, centred) is resized back to the tower's input, as OpenVLA-OFT
    /// evaluates policies trained with random-crop augmentation.
    #[arg(long)]
    pub center_crop: bool,
    /// Fold unmerged LoRA weights (OFT+ vision backbones) into the base weights at load.
    ///
    /// Without it the LoRA factors are kept apart and applied at every step.
    #[arg(long)]
    pub merge_lora: bool,
    /// Print the action chunk (robot units and normalised), timings and device as JSON.
    #[arg(long)]
    pub json: bool,
}
