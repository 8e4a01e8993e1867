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
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum Perturbation {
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
}

#[derive(Clone, Debug, Serialize)]
pub struct ReplayReport {
    pub episode: String,
    pub perturbation: Perturbation,
    pub chunks: usize,
    pub steps: Vec<StepError>,
    pub mean_l1: f64,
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

/// Predict a chunk at every chunk start of the recorded episode (every K executed steps) from
/// the frames and state logged there, and compare with the actions recorded for those steps.
pub fn replay<O: Ops>(
    ops: &O,
    ck: &Checkpoint,
    episode: &Path,
    perturb: Perturbation,
) -> Result<ReplayReport> {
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
    for window in ep.observations.chunks(k) {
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
                Some(crate::preprocess::tactile_encoder_input(
                    tc,
                    cur,
                    prev,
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
                steps.push(StepError { step: o.step, l1 });
            }
        }
    }
    ensure!(
        !steps.is_empty(),
        "{}: no executed actions to compare with",
        episode.display()
    );
    let mean_l1 = steps.iter().map(|s| s.l1).sum::<f64>() / steps.len() as f64;
    Ok(ReplayReport {
        episode: episode.display().to_string(),
        perturbation: perturb,
        chunks,
        steps,
        mean_l1,
    })
}
