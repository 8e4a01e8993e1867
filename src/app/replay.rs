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
        device,
        gpu,
        json,
    } = args;
    let perturb = match &perturb {
        Some(p) => tacfilm::offline::Perturbation::parse(p)?,
        None => tacfilm::offline::Perturbation::None,
    };
    let ckpt = ckpt.or(ckpt_flag);
    let ck = open_checkpoint(
        ckpt.as_ref(),
        random_weights.as_deref(),
        &ConfigOverrides::default(),
    )?;
    let r = match device {
        DeviceKind::Cpu => tacfilm::offline::replay(&CpuOps::new(), &ck, &episode, perturb)?,
        DeviceKind::Gpu => {
            tacfilm::offline::replay(&GpuOps::tuned(&gpu.options()?)?, &ck, &episode, perturb)?
        }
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
