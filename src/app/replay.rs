//! `tacfilm replay`: a policy on a recorded episode, per-step L1 against its actions.

use super::open_checkpoint;
use super::DeviceKind;
use anyhow::Result;
use std::path::PathBuf;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::control::touch::TouchMode;
use tacfilm::cpu::CpuOps;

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
    let opts = tacfilm::open_loop::ReplayOptions {
        perturbation: match &perturb {
            Some(p) => tacfilm::open_loop::Perturbation::parse(p)?,
            None => tacfilm::open_loop::Perturbation::None,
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
        DeviceKind::Cpu => tacfilm::open_loop::replay(&CpuOps::new(), &ck, &episode, &opts)?,
        DeviceKind::Gpu => tacfilm::open_loop::replay(
            &tacfilm::kernel_check::tuned(&gpu.options()?)?,
            &ck,
            &episode,
            &opts,
        )?,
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

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm replay demo-01.mcap ./my-ckpt --perturb dim=0.8\n",
    "  tacfilm replay demo-01.mcap ./my-ckpt --touch none --every-step   # touch replaced by no contact\n",
    "  tacfilm replay demo-01.mcap ./my-ckpt --touch shuffled --touch-source demo-02.mcap\n",
    "  tacfilm replay demo-01.mcap --random-weights tiny-tacfilm --device cpu --json\n",
))]
pub struct ReplayArgs {
    /// The recorded episode (.mcap): the policy sees its observations and is scored on its actions.
    pub episode: PathBuf,
    /// Checkpoint directory or Hugging Face repo id org/name[@revision] (omit with --random-weights).
    ///
    /// A directory as published: config.json, safetensors shards, .pt heads,
    /// dataset_statistics.json, tacfilm.json. A repo id `org/name` or `org/name@revision`
    /// (a branch, tag or commit; default: main) is resolved offline from the local Hugging
    /// Face cache ($HF_HUB_CACHE, else $HF_HOME/hub, else $XDG_CACHE_HOME/huggingface/hub,
    /// else ~/.cache/huggingface/hub) and never downloaded; a path that exists wins over a
    /// repo id of the same spelling.
    pub ckpt: Option<PathBuf>,
    /// The checkpoint as a flag, as before it was positional.
    #[arg(long = "ckpt", hide = true, conflicts_with = "ckpt")]
    pub ckpt_flag: Option<PathBuf>,
    /// Seeded random weights instead: tiny-tacfilm, small-tacfilm or openvla-7b-sparsh.
    #[arg(long)]
    pub random_weights: Option<String>,
    /// A camera perturbation: dim=F or freeze=F, F in [0, 1) (default: none).
    ///
    /// dim=0.8: the images 80 % dimmer; freeze=0.5: only half of the camera frames update
    /// (every other one repeats the previous). The tactile frames are left as recorded.
    #[arg(long)]
    pub perturb: Option<String>,
    /// What touch the policy sees: own (as logged), none or shuffled.
    ///
    /// none: every tactile pair replaced by the log's background (no contact); shuffled: at
    /// step i of the episode's n, the pair --touch-source logged at step round(i·(m−1)/(n−1))
    /// of its m (the same phase of another episode), with its background. With none or
    /// shuffled the policy also runs on its own touch from the same inputs, and each step
    /// reports delta_mm and delta_rad: how far apart the tool poses of the two chunks are.
    #[arg(long, value_name = "own|none|shuffled", default_value = "own",
          value_parser = clap::builder::PossibleValuesParser::new(["own", "none", "shuffled"]))]
    pub touch: String,
    /// The episode (.mcap) whose touch --touch shuffled shows.
    #[arg(long, value_name = "EP.mcap")]
    pub touch_source: Option<PathBuf>,
    /// The same as --touch none (the flag's former name).
    #[arg(long, hide = true, conflicts_with = "touch")]
    pub no_touch: bool,
    /// Predict a chunk at every step instead of every K: one entry per step, the mean L1 of
    /// its chunk over the K recorded actions from there (the training loss of that sample).
    #[arg(long)]
    pub every_step: bool,
    /// Where the policy runs: gpu (wgpu, on the --adapter) or cpu (faer).
    #[arg(long, value_enum, default_value = "gpu")]
    pub device: DeviceKind,
    #[command(flatten)]
    pub gpu: super::DeviceArgs,
    /// Print the per-step L1 errors and their mean as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}
