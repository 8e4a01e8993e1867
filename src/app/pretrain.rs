//! `tacfilm pretrain-tactile`: the small tactile encoder pretrained on the logs' sensor frames.

use super::DeviceKind;
use anyhow::{ensure, Result};
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use tacfilm::checkpoint::config::PolicyConfig;
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::GpuOps;
use tacfilm::train::pretrain::{self, Objective, PretrainOptions};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum ObjectiveArg {
    /// Masked autoencoding: reconstruct the pixels of dropped patches.
    Mae,
    /// Regress each patch's contact intensity.
    Contact,
    /// Regress the logged wrench and (in the simulator) the in-hand pose from the pooled z.
    Supervised,
}

#[derive(Args, Debug)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm pretrain-tactile --data demos/ --out tactile_encoder.safetensors --steps 500\n",
    "  tacfilm pretrain-tactile --data demos/ --out enc.safetensors --objective contact --json\n",
))]
pub struct PretrainArgs {
    /// Episode logs, or folders of them, whose /tactile frames to learn from.
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// The encoder file to write (a folder: tactile_encoder.safetensors in it).
    #[arg(long)]
    pub out: PathBuf,
    /// The built-in config whose tactile encoder shape to train (tiny-tacfilm, small-tacfilm).
    #[arg(long, default_value = "tiny-tacfilm")]
    pub config: String,
    /// Encoder input side (a multiple of its patch size).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 4096))]
    pub img_size: Option<usize>,
    /// Sensor frames between the two frames of a pair.
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 1000))]
    pub frame_stride: Option<usize>,
    /// What the encoder learns: reconstruct dropped patches (mae), regress each patch's
    /// contact (contact), or regress the wrench and in-hand pose from z (supervised).
    #[arg(long, value_enum, default_value = "mae")]
    pub objective: ObjectiveArg,
    /// Optimiser steps.
    #[arg(long, value_parser = tacfilm::cli::int(1u64, 1_000_000_000), default_value_t = 500)]
    pub steps: u64,
    /// Frames per step.
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 65536), default_value_t = 16)]
    pub batch: usize,
    /// AdamW's learning rate.
    #[arg(long, value_parser = tacfilm::cli::float(1e-12, 1.0), default_value_t = 1e-3)]
    pub lr: f64,
    /// Share of patches dropped (mae).
    #[arg(long, value_parser = tacfilm::cli::float(0.01, 0.99), default_value_t = 0.75)]
    pub mask_ratio: f64,
    /// Width of the light decoder (mae).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 65536), default_value_t = 32)]
    pub decoder_dim: usize,
    /// At most this many frames, evenly spaced over the logs.
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 100_000_000), default_value_t = 4000)]
    pub max_frames: usize,
    /// Seed of the initial weights, the frames drawn and the masks.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, u64::MAX), default_value_t = 7)]
    pub seed: u64,
    /// Where to train.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceKind,
    /// Train on the input as model.md builds it, not standardised per channel.
    #[arg(long)]
    pub no_normalize: bool,
    /// MAE: every dropped patch's error counts the same, not by its deviation from grey.
    #[arg(long)]
    pub no_contact_weight: bool,
    /// Exit 0 even when a gate misses (the file records the verdict either way).
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn pretrain_tactile(a: &PretrainArgs) -> Result<i32> {
    let base = PolicyConfig::named(&a.config)?;
    let mut cfg = base
        .tactile
        .clone()
        .ok_or_else(|| anyhow::anyhow!("{} has no tactile encoder", a.config))?;
    if let Some(s) = a.img_size {
        ensure!(
            s > 0 && s % cfg.patch_size == 0,
            "--img-size {s} is not a multiple of the patch size {}",
            cfg.patch_size
        );
        cfg.img_size = s;
    }
    let stride = a.frame_stride.unwrap_or(base.frame_stride);
    ensure!(stride >= 1, "--frame-stride must be at least 1");
    let logs = tacfilm::train::data::episode_files(&a.data)?;
    let frames = pretrain::load_samples(&logs, &cfg, stride, a.max_frames)?;
    let o = PretrainOptions {
        out: a.out.clone(),
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        objective: match a.objective {
            ObjectiveArg::Mae => Objective::Mae,
            ObjectiveArg::Contact => Objective::Contact,
            ObjectiveArg::Supervised => Objective::Supervised,
        },
        mask_ratio: a.mask_ratio,
        decoder_dim: a.decoder_dim,
        seed: a.seed,
        max_frames: a.max_frames,
        normalize: !a.no_normalize,
        mae_contact_weight: !a.no_contact_weight,
    };
    let mut log = String::from("step,loss\n");
    let quiet = a.json;
    let mut progress = |s: u64, l: f64| {
        log.push_str(&format!("{s},{l}\n"));
        if !quiet && (s == 1 || s % 50 == 0 || s == a.steps) {
            eprintln!("step {s}/{}: loss {l:.5}", a.steps);
        }
    };
    let s = match a.device {
        DeviceKind::Cpu => pretrain::pretrain(
            &CpuOps::new(),
            &cfg,
            stride,
            &frames,
            logs.len(),
            &o,
            &mut progress,
        )?,
        DeviceKind::Gpu => {
            let ops = GpuOps::new(&Default::default())?;
            pretrain::pretrain(&ops, &cfg, stride, &frames, logs.len(), &o, &mut progress)?
        }
    };
    tacfilm::files::write_atomic(
        &pretrain::log_path(std::path::Path::new(&s.out)),
        log.as_bytes(),
    )?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!(
            "{} steps ({:?}) on {} frames of {} log(s) ({}): loss {:.5} → {:.5} (first/last tenth \
             {:.5} → {:.5}), {:.1} s; {} encoder parameters written to {}",
            s.steps,
            s.objective,
            s.frames,
            s.logs,
            s.backend,
            s.first_loss,
            s.final_loss,
            s.first_tenth_loss,
            s.last_tenth_loss,
            s.seconds,
            s.encoder_params,
            s.out
        );
        eprintln!("tacfilm.json \"tactile_encoder\": {}", s.block);
        let g = &s.gates;
        let f = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |x| format!("{x:.3}"));
        println!(
            "gates on {} held-out episode(s), {} frames: in-hand offset R² {} (≥ {}), rotation R² {}, \
             wrench error {} (≤ {}), z motion across in-hand poses {} (≥ {}), z motion in contact {}: {}",
            g.heldout_episodes,
            g.heldout_frames,
            f(g.offset_r2),
            pretrain::GATE_OFFSET_R2,
            f(g.rot_r2),
            f(g.wrench_err),
            pretrain::GATE_WRENCH_ERR,
            f(g.z_motion),
            pretrain::GATE_Z_MOTION,
            f(g.z_contact_motion),
            if g.passed { "passed" } else { "FAILED" }
        );
    }
    if !s.gates.passed {
        for f in &s.gates.failures {
            eprintln!("gate missed: {f}");
        }
        if a.force {
            eprintln!("--force: the encoder is kept; its file records the missed gates");
        } else {
            eprintln!(
                "the encoder is written with its verdict, but a policy should not be fine-tuned on \
                 it: `init --tactile-encoder` refuses it without --force"
            );
            return Ok(1);
        }
    }
    Ok(0)
}
