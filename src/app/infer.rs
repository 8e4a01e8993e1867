//! `tacfilm infer`: one policy step on a given observation.

use super::open_checkpoint;
use crate::{DeviceKind, InferArgs};
use anyhow::Result;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::GpuOps;
use tacfilm::model::StepInputs;
use tacfilm::preprocess;
use tacfilm::runtime::load_and_step;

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
