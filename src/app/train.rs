//! `tacfilm train`: recorded episodes → a fine-tuned checkpoint directory.

use super::DeviceKind;
use anyhow::Result;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::load::Checkpoint;
use tacfilm::train::{self, LogRow, TactileTraining, TrainOptions};

pub fn train(a: TrainArgs) -> Result<i32> {
    let opts = TrainOptions {
        out: a.out.clone(),
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        lora_rank: a.lora_rank,
        full: a.full,
        train_tactile: a.train_tactile.map(|t| match t {
            TactileTrainingArg::Full => TactileTraining::Full,
            TactileTrainingArg::Lora => TactileTraining::Lora,
            TactileTrainingArg::Frozen => TactileTraining::Frozen,
        }),
        grad_accum: a.grad_accum,
        warmup: a.warmup,
        decay_after: a.decay_after,
        image_aug: !a.no_image_aug,
        shuffle: !a.no_shuffle,
        seed: a.seed,
        save_every: a.save_every,
        resume: a.resume,
        merge: a.merge,
        clip_grad: a.clip_grad,
        include_failures: a.include_failures,
        dump_batch: a.dump_batch.clone(),
        dump_grads: a.dump_grads.clone(),
        checkpointing: a.checkpointing,
    };
    opts.validate()?;
    // The config first, then the episodes: a bad dataset fails before any weight is read.
    let mut ck = Checkpoint::open(&a.base, &ConfigOverrides::default())?;
    let ds = train::read_dataset(&a.data, &ck.cfg, a.include_failures)?;
    let mut opts = opts;
    if matches!(a.device, DeviceKind::Cpu) {
        // The counted step against the memory budget (the CPU's free memory is known; a GPU
        // adapter does not report its memory through wgpu): activation checkpointing on by
        // default when the step does not fit without it, refused when it fits neither way.
        let budget = tacfilm::memory::MemoryBudget::current()?;
        if let Ok(c) = train::count::count_train_step(&ck.cfg, opts.batch, &opts) {
            if !opts.checkpointing && c.total_bytes > budget.bytes {
                eprintln!(
                    "note: one step needs {}, the memory budget is {} ({budget}): activation \
                     checkpointing on",
                    tacfilm::memory::human(c.total_bytes),
                    tacfilm::memory::human(budget.bytes),
                );
                opts.checkpointing = true;
            }
            let need = if opts.checkpointing {
                c.total_bytes_checkpointed
            } else {
                c.total_bytes
            };
            budget.check(
                format_args!(
                    "one training step of this model at batch {} (weights, gradients, AdamW \
                     state and activations{})",
                    opts.batch,
                    if opts.checkpointing {
                        ", checkpointed"
                    } else {
                        ""
                    }
                ),
                need,
            )?;
        }
    }
    for (p, why) in &ds.skipped {
        eprintln!("skipping {}: {why}", p.display());
    }
    // Ctrl-C: finish the step, save a resumable state, stop.
    let _ = ctrlc::set_handler(|| train::INTERRUPTED.store(true, Ordering::SeqCst));
    let bar = if a.json {
        indicatif::ProgressBar::hidden()
    } else {
        let b = indicatif::ProgressBar::new(opts.steps);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}  ETA {eta}")
                .unwrap(),
        );
        b
    };
    let mut progress = |r: &LogRow, _total: u64| {
        bar.set_position(r.step);
        bar.set_message(format!(
            "loss {:.4}  lr {:.2e}  {:.1} samples/s",
            r.loss, r.lr, r.samples_per_s
        ));
    };
    let summary = match a.device {
        DeviceKind::Cpu => {
            let ops = CpuOps::new();
            let summary = train::train(&ops, &mut ck, &ds, &opts, &mut progress)?;
            // TACFILM_CPU_PROFILE=1: time per op (forward and backward), per optimiser step.
            if let Some(table) = ops.profile_report(summary.steps.max(1) as usize) {
                eprint!("{table}");
            }
            summary
        }
        DeviceKind::Gpu => {
            let ops = tacfilm::kernel_check::tuned(&a.gpu.options()?)?;
            train::train(&ops, &mut ck, &ds, &opts, &mut progress)?
        }
    };
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        for n in &summary.notes {
            eprintln!("note: {n}");
        }
        println!(
            "{} steps on {} samples from {} episode(s) ({}): loss {:.5} → {:.5}, {:.1} samples/s; \
             {} trainable values ({} LoRA modules); written to {}{}",
            summary.steps,
            summary.samples,
            summary.episodes,
            summary.backend,
            summary.first_loss,
            summary.final_loss,
            summary.samples_per_s,
            summary.trainable_params,
            summary.lora_modules,
            summary.out,
            if summary.interrupted {
                " (interrupted: --resume continues)"
            } else {
                ""
            }
        );
    }
    Ok(if summary.interrupted { 130 } else { 0 })
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm train ./base-ckpt --data demos/ --out ./my-policy --steps 2000\n",
    "  tacfilm train ./base-ckpt --data demos/ --out ./my-policy --device cpu --batch 4 --json\n",
    "  tacfilm train ./base-ckpt --data demos/ --out ./my-policy --resume --steps 4000\n",
    "  tacfilm train ./base-ckpt --data ep.mcap --out /tmp/o --no-shuffle --no-image-aug \\\n",
    "      --steps 1 --dump-batch batch.safetensors --dump-grads grads.safetensors\n",
))]
pub struct TrainArgs {
    /// The base checkpoint directory (or Hugging Face repo id); its tacfilm.json picks the
    /// fusion mode.
    ///
    /// Adapters or fusion weights it already holds are trained further; missing LoRA factors
    /// start as peft's gaussian init (A ~ N(0, 1/r²), B = 0).
    pub base: PathBuf,
    /// Episode logs (.mcap from `record` or `run`) or directories searched recursively.
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// The output checkpoint directory (new, or the one --resume continues).
    #[arg(long)]
    pub out: PathBuf,
    /// Optimiser steps.
    #[arg(long, value_parser = tacfilm::cli::int(1u64, 1_000_000_000), default_value_t = 1000)]
    pub steps: u64,
    /// Samples per micro-batch.
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 65536), default_value_t = 8)]
    pub batch: usize,
    /// Peak learning rate.
    #[arg(long, value_parser = tacfilm::cli::float(1e-12, 1.0), default_value_t = 5e-4)]
    pub lr: f64,
    /// LoRA rank r (alpha = min(r, 16), scale alpha/r).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 4096), default_value_t = 32)]
    pub lora_rank: usize,
    /// Train every weight (no LoRA): for small policies trained from scratch.
    #[arg(long)]
    pub full: bool,
    /// How the tactile encoder is trained (default: lora, or full with --full).
    #[arg(long, value_enum)]
    pub train_tactile: Option<TactileTrainingArg>,
    /// Average the gradients of G micro-batches per optimiser step.
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 65536), default_value_t = 1)]
    pub grad_accum: usize,
    /// Linear warm-up from 10 % to 100 % of --lr over N steps.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, 1_000_000_000), default_value_t = 0)]
    pub warmup: u64,
    /// Multiply the learning rate by 0.1 after N steps.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, 1_000_000_000), default_value_t = 100_000)]
    pub decay_after: u64,
    /// No image augmentation (random crop and colour jitter); the output then runs without
    /// the centre crop.
    #[arg(long)]
    pub no_image_aug: bool,
    /// Samples in episode order, t ascending (with --batch = all samples, every step sees the
    /// same batch).
    #[arg(long)]
    pub no_shuffle: bool,
    /// Seed of the shuffling, the augmentation and the LoRA init.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, u64::MAX), default_value_t = 7)]
    pub seed: u64,
    /// Also save the output every N steps (it is always saved at the end and on Ctrl-C).
    #[arg(long, value_parser = tacfilm::cli::int(1u64, 1_000_000_000))]
    pub save_every: Option<u64>,
    /// Continue the run saved in --out (its training_state.safetensors) up to --steps.
    #[arg(long)]
    pub resume: bool,
    /// Fold the adapters into the base and write full shards instead of adapter files.
    #[arg(long)]
    pub merge: bool,
    /// Clip the gradients' global L2 norm to NORM.
    #[arg(long, value_parser = tacfilm::cli::float(1e-6f32, 1e6), value_name = "NORM")]
    pub clip_grad: Option<f32>,
    /// Train on episodes labelled failures too.
    #[arg(long)]
    pub include_failures: bool,
    /// Write the first step's batch as safetensors (images, tactile, proprio, targets, prompt_ids).
    #[arg(long, value_name = "F")]
    pub dump_batch: Option<PathBuf>,
    /// Write the first step's gradients as safetensors, named <file stem>/<key>.
    #[arg(long, value_name = "F")]
    pub dump_grads: Option<PathBuf>,
    /// Activation checkpointing per transformer block: keep each block's input only and
    /// recompute the block in the backward (less memory, one more forward of the blocks).
    ///
    /// `tacfilm bench --train --count-only` shows what it saves for a config.
    #[arg(long)]
    pub checkpointing: bool,
    /// Where training runs: gpu (wgpu, on the --adapter) or cpu (faer).
    #[arg(long, value_enum, default_value = "gpu")]
    pub device: DeviceKind,
    #[command(flatten)]
    pub gpu: super::DeviceArgs,
    /// Print a summary as JSON on stdout (and no progress bar).
    #[arg(long)]
    pub json: bool,
}

/// `--train-tactile`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum TactileTrainingArg {
    Full,
    Lora,
    Frozen,
}
