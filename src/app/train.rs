//! `tacfilm train`: recorded episodes → a fine-tuned checkpoint directory.

use crate::{DeviceKind, TactileTrainingArg, TrainArgs};
use anyhow::Result;
use std::sync::atomic::Ordering;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::GpuOps;
use tacfilm::runtime::Checkpoint;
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
            let ops = GpuOps::tuned(&a.gpu.options()?)?;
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
