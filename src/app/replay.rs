//! `tacfilm replay`: a policy on a recorded episode, per-step L1 against its actions.

use super::open_checkpoint;
use crate::{DeviceKind, ReplayArgs};
use anyhow::Result;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::GpuOps;

pub fn replay(args: ReplayArgs) -> Result<i32> {
    let ReplayArgs {
        ckpt,
        ckpt_flag,
        random_weights,
        episode,
        perturb,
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
        no_touch,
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
        for s in &r.steps {
            println!("step {:>4}  L1 {:.5}  |F| {:.2} N", s.step, s.l1, s.force_n);
        }
        println!(
            "{} chunks, {} steps, mean L1 {:.5} ({:?}{})",
            r.chunks,
            r.steps.len(),
            r.mean_l1,
            r.perturbation,
            if r.no_touch { ", no touch" } else { "" }
        );
        if r.every_step {
            println!("(a chunk at every step; each L1 is its chunk's mean)");
        }
        match r.contact_l1 {
            Some(c) => println!("{} steps in contact, their mean L1 {c:.5}", r.contact_steps),
            None => println!("no step in contact"),
        }
    }
    Ok(0)
}
