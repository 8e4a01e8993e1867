//! `tacfilm replay`: run a policy on a recorded episode and compare its actions with the
//! recorded ones, optionally under the paper's camera perturbations.

use crate::io::replay::{frame_at, read_images};
use crate::io::RobotState;
use crate::log::{read_episode, ObservationRecord};
use crate::model::{Policy, StepInputs};
use crate::ops::Ops;
use crate::runtime::Checkpoint;
use anyhow::{bail, ensure, Result};
use image::RgbImage;
use serde::Serialize;
use std::path::Path;

/// The paper's camera tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub enum Perturbation {
    #[default]
    None,
    /// Scale the camera images' brightness down by this fraction (`dim=0.8`: 80 % dimmer).
    Dim(f32),
    /// Only a `1 − p` fraction of the camera frames update (`freeze=0.5`: every other frame
    /// repeats the previous one).
    Freeze(f32),
}

impl Perturbation {
    pub fn parse(s: &str) -> Result<Self> {
        let (k, v) = s.split_once('=').ok_or_else(|| {
            anyhow::anyhow!("--perturb {s:?}: expected dim=F or freeze=F (drop=F)")
        })?;
        let v: f32 = v
            .parse()
            .map_err(|_| anyhow::anyhow!("--perturb {s:?}: {v:?} is not a number"))?;
        ensure!(
            (0.0..1.0).contains(&v),
            "--perturb {s:?}: the fraction must be in [0, 1)"
        );
        match k {
            "dim" => Ok(Perturbation::Dim(v)),
            // A dropped frame never arrives: the previous one stays the newest (live cameras).
            "freeze" | "drop" => Ok(Perturbation::Freeze(v)),
            _ => bail!("--perturb {s:?}: expected dim=F or freeze=F (drop=F)"),
        }
    }

    /// Applies the perturbation to a run of consecutive frames (a live camera passes one
    /// at a time for `Dim`; `Freeze` needs the run, see `io::perturb`).
    pub fn apply(&self, frames: &mut [(u64, RgbImage)]) {
        match *self {
            Perturbation::None => {}
            Perturbation::Dim(f) => {
                for (_, img) in frames.iter_mut() {
                    for p in img.iter_mut() {
                        *p = (*p as f32 * (1.0 - f)).round() as u8;
                    }
                }
            }
            Perturbation::Freeze(p) => {
                let period = (1.0 / (1.0 - p as f64)).round().max(1.0) as usize;
                for i in 0..frames.len() {
                    let keep = i - i % period;
                    if keep != i {
                        frames[i].1 = frames[keep].1.clone();
                    }
                }
            }
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct StepError {
    pub step: u64,
    /// Mean |predicted − recorded| over the action dimensions.
    pub l1: f64,
    /// The logged contact force |F| (N) at the observation the step's chunk was predicted from.
    pub force_n: f64,
}

/// The logged force above which a step counts as in contact (`contact_l1`).
pub const CONTACT_FORCE_N: f64 = 1.0;

/// How `replay` runs the policy over an episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct ReplayOptions {
    pub perturbation: Perturbation,
    /// Show the policy no contact: each tactile pair replaced by a no-contact one.
    pub no_touch: bool,
    /// Predict a chunk at every step, not every K: one entry per step, the chunk's mean L1
    /// over the K recorded actions from there (the training loss of that sample).
    pub every_step: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct ReplayReport {
    pub episode: String,
    pub perturbation: Perturbation,
    /// The policy saw no contact: each tactile pair replaced by the background (`--no-touch`).
    pub no_touch: bool,
    /// A chunk at every step (`--every-step`), each entry its chunk's mean L1.
    pub every_step: bool,
    pub chunks: usize,
    pub steps: Vec<StepError>,
    pub mean_l1: f64,
    /// Mean L1 over the steps whose chunk was predicted in contact (|F| > `CONTACT_FORCE_N`),
    /// where touch has something to say; `None` when the episode has none.
    pub contact_l1: Option<f64>,
    pub contact_steps: usize,
}

pub(crate) fn state_of(o: &ObservationRecord) -> RobotState {
    RobotState {
        q: o.q,
        dq: o.dq,
        o_t_ee: o.ee_pose,
        o_f_ext_hat_k: o.wrench,
        gripper_width: o.gripper_width,
        gripper_closed: o.gripper_closed,
    }
}

/// Predict a chunk at every chunk start of the recorded episode (every K executed steps, or
/// every step with `every_step`) from the frames and state logged there, and compare with the
/// actions recorded for those steps.
///
/// With `no_touch`, every tactile pair is replaced by a no-contact one (the background as both
/// frames; a uniform grey, the subtracted no-contact frame, where the log has no background):
/// against a plain replay, how much the policy's actions depend on what it touches.
pub fn replay<O: Ops>(
    ops: &O,
    ck: &Checkpoint,
    episode: &Path,
    opts: &ReplayOptions,
) -> Result<ReplayReport> {
    let ReplayOptions {
        perturbation: perturb,
        no_touch,
        every_step,
    } = *opts;
    let cfg = &ck.cfg;
    let ep = read_episode(episode)?;
    ensure!(
        !ep.observations.is_empty(),
        "{}: no observations",
        episode.display()
    );
    let instruction = ep
        .meta
        .as_ref()
        .map(|m| m.prompt.clone())
        .unwrap_or_default();
    let mut cams = read_images(episode, "/camera/third_person")?;
    ensure!(
        !cams.is_empty(),
        "{}: no /camera/third_person images",
        episode.display()
    );
    perturb.apply(&mut cams);
    let mut wrist = read_images(episode, "/camera/wrist")?;
    perturb.apply(&mut wrist);
    ensure!(
        cfg.num_images == 1 || !wrist.is_empty(),
        "{}: the policy needs a wrist camera; the log has none",
        episode.display()
    );
    // The exact pair of each step where the log names it (see `TactileLog::pair`).
    let tactile = crate::io::replay::TactileLog::open(episode, &ep.tactile_pairs)?;
    let bar = crate::runtime::LoadBar::new();
    let policy = Policy::load_observed(ops, &ck.store, cfg, ck.merge_lora, &bar);
    bar.finish(policy.is_ok());
    let policy = policy?;
    let prompt_ids = ck.prompt_ids(&instruction)?;
    let k = cfg.chunk;
    let size = cfg.towers[0].img_size;
    let mut steps = Vec::new();
    let mut chunks = 0;
    let n_obs = ep.observations.len();
    let starts: Vec<usize> = (0..n_obs).step_by(if every_step { 1 } else { k }).collect();
    for start in starts {
        let window = &ep.observations[start..(start + k).min(n_obs)];
        let (t, obs) = &window[0];
        let mut images = vec![crate::preprocess::camera_image(
            &frame_at(&cams, *t).unwrap().1,
            size,
            cfg.image_aug,
        )?];
        if cfg.num_images > 1 {
            images.push(crate::preprocess::camera_image(
                &frame_at(&wrist, *t).unwrap().1,
                size,
                cfg.image_aug,
            )?);
        }
        let tac = match &cfg.tactile {
            Some(tc) if !tactile.frames.is_empty() => {
                let (cur, prev) = tactile.pair(obs.step, *t, cfg.frame_stride)?;
                let (cur, prev) = if no_touch {
                    let (w, h) = cur.dimensions();
                    let none = tactile
                        .background
                        .clone()
                        .unwrap_or_else(|| RgbImage::from_pixel(w, h, image::Rgb([127; 3])));
                    (none.clone(), none)
                } else {
                    (cur.clone(), prev.clone())
                };
                Some(crate::preprocess::tactile_encoder_input(
                    tc,
                    &cur,
                    &prev,
                    tactile.background.as_ref(),
                )?)
            }
            Some(_) => bail!(
                "{}: the policy uses touch; the log has no /tactile images",
                episode.display()
            ),
            None => None,
        };
        let proprio = (cfg.proprio_dim > 0)
            .then(|| crate::control::proprio_from_state(&state_of(obs), cfg.proprio_dim));
        let chunk = policy.step(
            ops,
            &StepInputs {
                images,
                tactile: tac,
                proprio,
                prompt_ids: prompt_ids.clone(),
            },
        )?;
        chunks += 1;
        let force_n = state_of(obs).force_norm();
        let mut chunk_l1 = Vec::new();
        for (i, (_, o)) in window.iter().enumerate() {
            let rec = ep
                .actions
                .iter()
                .find(|(_, a)| a.step == o.step && !a.held && !a.action.is_empty());
            if let (Some((_, rec)), Some(pred)) = (rec, chunk.actions.get(i)) {
                let n = pred.len().min(rec.action.len());
                let l1 = (0..n)
                    .map(|d| (pred[d] as f64 - rec.action[d]).abs())
                    .sum::<f64>()
                    / n as f64;
                chunk_l1.push((o.step, l1));
            }
        }
        if every_step {
            if !chunk_l1.is_empty() {
                steps.push(StepError {
                    step: obs.step,
                    l1: chunk_l1.iter().map(|c| c.1).sum::<f64>() / chunk_l1.len() as f64,
                    force_n,
                });
            }
        } else {
            steps.extend(
                chunk_l1
                    .into_iter()
                    .map(|(step, l1)| StepError { step, l1, force_n }),
            );
        }
    }
    ensure!(
        !steps.is_empty(),
        "{}: no executed actions to compare with",
        episode.display()
    );
    let mean_l1 = steps.iter().map(|s| s.l1).sum::<f64>() / steps.len() as f64;
    let contact: Vec<f64> = steps
        .iter()
        .filter(|s| s.force_n > CONTACT_FORCE_N)
        .map(|s| s.l1)
        .collect();
    Ok(ReplayReport {
        episode: episode.display().to_string(),
        perturbation: perturb,
        no_touch,
        every_step,
        chunks,
        steps,
        mean_l1,
        contact_l1: (!contact.is_empty())
            .then(|| contact.iter().sum::<f64>() / contact.len() as f64),
        contact_steps: contact.len(),
    })
}
