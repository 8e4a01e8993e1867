//! `tacfilm replay`: a policy on a recorded episode, per-step L1 against its actions.

use super::open_checkpoint;
use crate::{DeviceKind, ReplayArgs};
use anyhow::Result;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::control::touch::TouchMode;
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::GpuOps;

pub fn replay(args: ReplayArgs) -> Result<i32> {
    let ReplayArgs {
        ckpt,
        ckpt_flag,
        random_weights,
        episode,
        perturb,
        touch,
        touch_source,
        no_touch,
        every_step,
        device,
        gpu,
        json,
    } = args;
    let opts = tacfilm::offline::ReplayOptions {
        perturbation: match &perturb {
            Some(p) => tacfilm::offline::Perturbation::parse(p)?,
            None => tacfilm::offline::Perturbation::None,
        },
        touch: if no_touch {
            TouchMode::None
        } else {
            TouchMode::parse(&touch)?
        },
        touch_source,
        every_step,
    };
    let ckpt = ckpt.or(ckpt_flag);
    let ck = open_checkpoint(
        ckpt.as_ref(),
        random_weights.as_deref(),
        &ConfigOverrides::default(),
    )?;
    let r = match device {
        DeviceKind::Cpu => tacfilm::offline::replay(&CpuOps::new(), &ck, &episode, &opts)?,
        DeviceKind::Gpu => {
            tacfilm::offline::replay(&GpuOps::tuned(&gpu.options()?)?, &ck, &episode, &opts)?
        }
    };
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        let ablated = r.touch != TouchMode::Own;
        for s in &r.steps {
            match (s.delta_mm, s.delta_rad) {
                (Some(mm), Some(rad)) => println!(
                    "step {:>4}  L1 {:.5}  |F| {:.2} N  Δ {mm:.3} mm {rad:.4} rad",
                    s.step, s.l1, s.force_n
                ),
                _ => println!("step {:>4}  L1 {:.5}  |F| {:.2} N", s.step, s.l1, s.force_n),
            }
        }
        let touch = match (r.touch, &r.touch_source) {
            (TouchMode::Own, _) => String::new(),
            (TouchMode::Shuffled, Some(src)) => format!(", touch shuffled from {src}"),
            (t, _) => format!(", touch {}", t.name()),
        };
        println!(
            "{} chunks, {} steps, mean L1 {:.5} ({:?}{touch})",
            r.chunks,
            r.steps.len(),
            r.mean_l1,
            r.perturbation,
        );
        if r.every_step {
            println!("(a chunk at every step; each L1 is its chunk's mean)");
        }
        match r.contact_l1 {
            Some(c) => println!("{} steps in contact, their mean L1 {c:.5}", r.contact_steps),
            None => println!("no step in contact"),
        }
        if ablated {
            let f = |v: Option<f64>, unit: &str, digits: usize| {
                v.map_or_else(|| "-".to_string(), |x| format!("{x:.digits$} {unit}"))
            };
            let what = match r.touch {
                TouchMode::Shuffled => "shuffled touch",
                _ => "no touch",
            };
            println!(
                "own touch vs {what} ({}): tool position Δ median {}, in contact {}, mean {}",
                r.action_space,
                f(r.median_delta_mm, "mm", 3),
                f(r.median_delta_mm_contact, "mm", 3),
                f(r.mean_delta_mm, "mm", 3),
            );
            println!(
                "own touch vs {what} ({}): orientation Δ median {}, in contact {}, mean {}",
                r.action_space,
                f(r.median_delta_rad, "rad", 4),
                f(r.median_delta_rad_contact, "rad", 4),
                f(r.mean_delta_rad, "rad", 4),
            );
        }
    }
    Ok(0)
}
