//! `tacfilm replay`: run a policy on a recorded episode and compare its actions with the
//! recorded ones, optionally under the paper's camera perturbations.

use crate::control::touch::{no_contact_frame, TouchMode, TouchSource};
use crate::control::ActionSpace;
use crate::io::replay::{frame_at, read_images, TactileLog};
use crate::io::RobotState;
use crate::load::Checkpoint;
use crate::log::read_episode;
use crate::model::{Policy, StepInputs};
use crate::ops::Ops;
use anyhow::{bail, ensure, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};

pub use crate::io::perturb::Perturbation;

#[derive(Clone, Debug, Serialize)]
pub struct StepError {
    pub step: u64,
    /// Mean |predicted − recorded| over the action dimensions.
    pub l1: f64,
    /// The logged contact force |F| (N) at the observation the step's chunk was predicted from.
    pub force_n: f64,
    /// The chunk this entry's step was scored on, `[K][A]` in the log's action space and robot
    /// units (metres, radians, the gripper as the head gives it): what the closed loop would
    /// command, as a log's `/chunk` `actions`.
    pub chunk: Vec<Vec<f64>>,
    /// With `--touch none|shuffled`: the largest distance (mm) between the tool positions the
    /// policy's chunk with its own touch and this chunk would command, over the K actions.
    pub delta_mm: Option<f64>,
    /// The same for the tool orientations (rad).
    pub delta_rad: Option<f64>,
}

/// The logged force above which a step counts as in contact (`contact_l1`).
pub const CONTACT_FORCE_N: f64 = 1.0;

/// How `replay` runs the policy over an episode.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ReplayOptions {
    pub perturbation: Perturbation,
    /// What touch the policy sees: the episode's own, none (each tactile pair replaced by the
    /// no-contact one), or `touch_source`'s at the same phase.
    pub touch: TouchMode,
    /// The episode whose touch `TouchMode::Shuffled` shows.
    pub touch_source: Option<PathBuf>,
    /// Predict a chunk at every step, not every K: one entry per step, the chunk's mean L1
    /// over the K recorded actions from there (the training loss of that sample).
    pub every_step: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct ReplayReport {
    pub episode: String,
    pub perturbation: Perturbation,
    /// What touch the policy saw: "own", "none" or "shuffled".
    pub touch: TouchMode,
    /// The episode whose touch it saw (`--touch shuffled`).
    pub touch_source: Option<String>,
    /// The policy saw no contact (`--touch none`).
    pub no_touch: bool,
    /// A chunk at every step (`--every-step`), each entry its chunk's mean L1.
    pub every_step: bool,
    /// The episode's action space (its metadata's `action_space`, default ee_delta).
    pub action_space: String,
    pub chunks: usize,
    pub steps: Vec<StepError>,
    pub mean_l1: f64,
    /// Mean L1 over the steps whose chunk was predicted in contact (|F| > `CONTACT_FORCE_N`),
    /// where touch has something to say; `None` when the episode has none.
    pub contact_l1: Option<f64>,
    pub contact_steps: usize,
    /// With `--touch none|shuffled`, over the steps: the median and mean of `delta_mm`, and the
    /// median over the steps in contact (`None` without any).
    pub median_delta_mm: Option<f64>,
    pub median_delta_mm_contact: Option<f64>,
    pub mean_delta_mm: Option<f64>,
    pub median_delta_rad: Option<f64>,
    pub median_delta_rad_contact: Option<f64>,
    pub mean_delta_rad: Option<f64>,
}

/// The step of an episode of `m` steps at the phase of step `i` of one of `n` steps:
/// round(i·(m−1)/(n−1)), the first step when either has only one.
pub fn phase_step(i: usize, n: usize, m: usize) -> usize {
    if n <= 1 || m <= 1 {
        return 0;
    }
    let j = (i.min(n - 1) as f64 * (m - 1) as f64 / (n - 1) as f64).round() as usize;
    j.min(m - 1)
}

/// The angle wrapped to [−π, π].
fn wrap_angle(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let w = (a + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI;
    if w < -std::f64::consts::PI {
        w + tau
    } else {
        w
    }
}

/// How far apart the tool poses two chunks would command are: the largest distance over the
/// chunk's actions between the positions (mm) and between the orientations (rad).
///
/// `ee_delta` actions (`[dx, dy, dz, droll, dpitch, dyaw, gripper]`, each from the pose the
/// previous one reached) add up: the k-th pose differs by |Σ_{j≤k} (a − b)_j| on the xyz part
/// (and on the rpy part, to first order, for the orientation). `ee_abs` actions are poses:
/// the difference of each pair of actions, the angles' wrapped to [−π, π].
pub fn chunk_delta(space: ActionSpace, a: &[Vec<f64>], b: &[Vec<f64>]) -> (f64, f64) {
    let part = |x: &[f64], y: &[f64], range: std::ops::Range<usize>| -> [f64; 3] {
        let mut d = [0.0; 3];
        for (slot, i) in range.enumerate() {
            if let (Some(u), Some(v)) = (x.get(i), y.get(i)) {
                d[slot] = u - v;
            }
        }
        d
    };
    let norm = |d: &[f64; 3]| (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let (mut pos, mut rot) = ([0.0f64; 3], [0.0f64; 3]);
    let (mut mm, mut rad) = (0.0f64, 0.0f64);
    for (x, y) in a.iter().zip(b) {
        let (dp, dr) = (part(x, y, 0..3), part(x, y, 3..6));
        match space {
            ActionSpace::EeDelta => {
                for i in 0..3 {
                    pos[i] += dp[i];
                    rot[i] += dr[i];
                }
            }
            ActionSpace::EeAbs => {
                pos = dp;
                rot = dr.map(wrap_angle);
            }
        }
        mm = mm.max(norm(&pos) * 1e3);
        rad = rad.max(norm(&rot));
    }
    (mm, rad)
}

/// The action space an episode was recorded in: its metadata's `action_space` (ee_delta when
/// it names none).
pub fn episode_action_space(meta: Option<&crate::log::EpisodeMeta>) -> Result<ActionSpace> {
    match meta
        .and_then(|m| m.extra.get("action_space"))
        .map(|s| s.as_str())
    {
        None | Some("") | Some("ee_delta") => Ok(ActionSpace::EeDelta),
        Some("ee_abs") => Ok(ActionSpace::EeAbs),
        Some(other) => bail!("the episode's action_space {other:?} is neither ee_delta nor ee_abs"),
    }
}

fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    Some(if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    })
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Predict a chunk at every chunk start of the recorded episode (every K executed steps, or
/// every step with `every_step`) from the frames and state logged there, and compare with the
/// actions recorded for those steps.
///
/// With `TouchMode::None`, every tactile pair is replaced by a no-contact one (the background
/// as both frames; a uniform grey, the subtracted no-contact frame, where the log has no
/// background); with `TouchMode::Shuffled`, step i of the episode's n gets the pair
/// `touch_source` logged at step [`phase_step`]`(i, n, m)` of its m, with that log's
/// background. Either way the policy also runs on its own touch from the same inputs, and each
/// step reports how far the two chunks' commanded poses are apart ([`chunk_delta`]).
pub fn replay<O: Ops>(
    ops: &O,
    ck: &Checkpoint,
    episode: &Path,
    opts: &ReplayOptions,
) -> Result<ReplayReport> {
    let ReplayOptions {
        perturbation: perturb,
        touch,
        touch_source,
        every_step,
    } = opts.clone();
    let cfg = &ck.cfg;
    ensure!(
        touch == TouchMode::Own || cfg.tactile.is_some(),
        "--touch {}: the policy does not use touch (no tactile encoder); there is nothing to ablate",
        touch.name()
    );
    let source = match (touch, &touch_source) {
        (TouchMode::Shuffled, Some(p)) => Some(TouchSource::open(p, cfg.frame_stride)?),
        (TouchMode::Shuffled, None) => {
            bail!("--touch shuffled needs --touch-source EP.mcap: the episode whose touch to show")
        }
        (_, Some(_)) => bail!("--touch-source is for --touch shuffled"),
        (_, None) => None,
    };
    let ep = read_episode(episode)?;
    if ep.report.damaged() {
        // Scored on what could be read; the user should know the episode is not whole.
        eprintln!(
            "warning: {}: {}; replaying the steps that were read",
            episode.display(),
            ep.report.describe()
        );
    }
    ensure!(
        !ep.observations.is_empty(),
        "{}: no observations",
        episode.display()
    );
    let space = episode_action_space(ep.meta.as_ref())
        .map_err(|e| anyhow::anyhow!("{}: {e}", episode.display()))?;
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
    let tactile = TactileLog::open(episode, &ep.tactile_pairs)?;
    let bar = crate::load::LoadBar::new();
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
    let as_f64 = |c: &[Vec<f32>]| -> Vec<Vec<f64>> {
        c.iter()
            .map(|r| r.iter().map(|&v| v as f64).collect())
            .collect()
    };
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
        // The tactile input shown, and the policy's own where it differs.
        let (tac, own_tac) = match &cfg.tactile {
            Some(tc) if !tactile.frames.is_empty() => {
                let (cur, prev) = tactile.frames_for(tc, obs.step, *t, cfg.frame_stride)?;
                let bg = tactile.background.as_ref();
                let own = crate::preprocess::tactile_encoder_input(tc, cur, prev, bg)?;
                match touch {
                    TouchMode::Own => (Some(own), None),
                    TouchMode::None => {
                        let none = no_contact_frame(bg, cur.width(), cur.height());
                        let x = crate::preprocess::tactile_encoder_input(tc, &none, &none, bg)?;
                        (Some(x), Some(own))
                    }
                    TouchMode::Shuffled => {
                        let src = source.as_ref().expect("opened above");
                        let (c2, p2) = src.pair(phase_step(start, n_obs, src.len()))?;
                        let x =
                            crate::preprocess::tactile_encoder_input(tc, c2, p2, src.background())?;
                        (Some(x), Some(own))
                    }
                }
            }
            Some(_) => bail!(
                "{}: the policy uses touch; the log has no /tactile images",
                episode.display()
            ),
            None => (None, None),
        };
        let proprio = (cfg.proprio_dim > 0)
            .then(|| RobotState::from_observation(obs).proprio(cfg.proprio_dim));
        let mut inputs = StepInputs {
            images,
            tactile: tac,
            proprio,
            prompt_ids: prompt_ids.clone(),
        };
        let chunk = policy.step(ops, &inputs)?;
        let actions = as_f64(&chunk.actions);
        let (delta_mm, delta_rad) = match own_tac {
            Some(own) => {
                inputs.tactile = Some(own);
                let own_chunk = policy.step(ops, &inputs)?;
                let (mm, rad) = chunk_delta(space, &as_f64(&own_chunk.actions), &actions);
                (Some(mm), Some(rad))
            }
            None => (None, None),
        };
        chunks += 1;
        let force_n = RobotState::from_observation(obs).force_norm();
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
        let entry = |step: u64, l1: f64| StepError {
            step,
            l1,
            force_n,
            chunk: actions.clone(),
            delta_mm,
            delta_rad,
        };
        if every_step {
            if !chunk_l1.is_empty() {
                let l1 = chunk_l1.iter().map(|c| c.1).sum::<f64>() / chunk_l1.len() as f64;
                steps.push(entry(obs.step, l1));
            }
        } else {
            steps.extend(chunk_l1.into_iter().map(|(step, l1)| entry(step, l1)));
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
    let deltas = |f: fn(&StepError) -> Option<f64>, contact_only: bool| -> Vec<f64> {
        steps
            .iter()
            .filter(|s| !contact_only || s.force_n > CONTACT_FORCE_N)
            .filter_map(f)
            .collect()
    };
    let (mm, mm_contact) = (deltas(|s| s.delta_mm, false), deltas(|s| s.delta_mm, true));
    let (rad, rad_contact) = (
        deltas(|s| s.delta_rad, false),
        deltas(|s| s.delta_rad, true),
    );
    Ok(ReplayReport {
        episode: episode.display().to_string(),
        perturbation: perturb,
        touch,
        touch_source: source.as_ref().map(|s| s.path.display().to_string()),
        no_touch: touch == TouchMode::None,
        every_step,
        action_space: match space {
            ActionSpace::EeDelta => "ee_delta".into(),
            ActionSpace::EeAbs => "ee_abs".into(),
        },
        chunks,
        mean_l1,
        contact_l1: mean(&contact),
        contact_steps: contact.len(),
        median_delta_mm: median(&mm),
        median_delta_mm_contact: median(&mm_contact),
        mean_delta_mm: mean(&mm),
        median_delta_rad: median(&rad),
        median_delta_rad_contact: median(&rad_contact),
        mean_delta_rad: mean(&rad),
        steps,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn ee_delta_chunks_differ_by_their_cumulative_sum() {
        // Per step dx of +1, +1, −3 mm (and droll +0.01 rad each): the poses reached differ by
        // 1, 2, −1 mm (0.01, 0.02, 0.03 rad); the gripper is not a pose.
        let a = vec![
            vec![0.001, 0.0, 0.0, 0.01, 0.0, 0.0, 1.0],
            vec![0.001, 0.0, 0.0, 0.01, 0.0, 0.0, -1.0],
            vec![-0.003, 0.0, 0.0, 0.01, 0.0, 0.0, 1.0],
        ];
        let b = vec![vec![0.0; 7]; 3];
        let (mm, rad) = chunk_delta(ActionSpace::EeDelta, &a, &b);
        assert!(close(mm, 2.0), "{mm}");
        assert!(close(rad, 0.03), "{rad}");
        // The same actions as absolute poses: the largest single difference.
        let (mm, rad) = chunk_delta(ActionSpace::EeAbs, &a, &b);
        assert!(close(mm, 3.0), "{mm}");
        assert!(close(rad, 0.01), "{rad}");
        // Identical chunks: nothing moved.
        assert_eq!(chunk_delta(ActionSpace::EeDelta, &a, &a), (0.0, 0.0));
    }

    #[test]
    fn chunk_delta_is_a_distance_in_three_dimensions() {
        // 3 mm in x and 4 mm in y: 5 mm; the sums cancel on the second step.
        let a = vec![
            vec![0.003, 0.004, 0.0, 0.0, 0.0, 0.0, 0.0],
            vec![-0.003, -0.004, 0.0, 0.0, 0.0, 0.0, 0.0],
        ];
        let b = vec![vec![0.0; 7]; 2];
        let (mm, _) = chunk_delta(ActionSpace::EeDelta, &a, &b);
        assert!(close(mm, 5.0), "{mm}");
        // ee_abs: a yaw of π − 0.01 and −π + 0.01 are 0.02 rad apart, not 2π − 0.02.
        let pi = std::f64::consts::PI;
        let (mm, rad) = chunk_delta(
            ActionSpace::EeAbs,
            &[vec![0.5, 0.0, 0.3, 0.0, 0.0, pi - 0.01, 0.0]],
            &[vec![0.5, 0.0, 0.3, 0.0, 0.0, -pi + 0.01, 0.0]],
        );
        assert!(close(mm, 0.0) && (rad - 0.02).abs() < 1e-9, "{mm} {rad}");
    }

    #[test]
    fn phase_step_maps_to_the_same_phase_of_another_episode() {
        // The ends map to the ends, the middle to the middle.
        assert_eq!(phase_step(0, 11, 21), 0);
        assert_eq!(phase_step(5, 11, 21), 10);
        assert_eq!(phase_step(10, 11, 21), 20);
        // Rounded to the nearest step: 5 steps onto 3.
        let m: Vec<usize> = (0..5).map(|i| phase_step(i, 5, 3)).collect();
        assert_eq!(m, vec![0, 1, 1, 2, 2]);
        // A longer source: 3 onto 100.
        assert_eq!(
            (0..3).map(|i| phase_step(i, 3, 100)).collect::<Vec<_>>(),
            vec![0, 50, 99]
        );
        // One step on either side: the first.
        assert_eq!(phase_step(0, 1, 40), 0);
        assert_eq!(phase_step(7, 9, 1), 0);
    }

    #[test]
    fn medians_of_odd_and_even_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
        assert_eq!(mean(&[1.0, 2.0]), Some(1.5));
    }
}
