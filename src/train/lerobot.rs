//! Training episodes from a LeRobot dataset (`train --data DATASET`): the dataset's frames
//! prepared as [`super::data::load`] prepares an episode log's.

use crate::dataset::lerobot::{
    decode_image, is_failure, Dataset, ACTION, INFO_PATH, STATE, TACTILE, TACTILE_PREV,
};
use anyhow::{anyhow, ensure, Context, Result};
use std::path::Path;

/// The training episodes of a LeRobot dataset, as [`super::data::load`] makes them from
/// logs: cameras `third_person` (or the first camera feature) then `wrist` (or the second),
/// `observation.state` as proprio (its first `proprio_dim` values, zero-padded), `action`, and
/// the tactile pair with the episode's background when the policy uses touch. Episodes whose
/// outcome is a failure are skipped unless `include_failures`.
pub fn training_episodes(
    root: &Path,
    cfg: &crate::checkpoint::config::PolicyConfig,
    include_failures: bool,
) -> Result<super::data::TrainingSet> {
    use super::data::{EpisodeData, TactilePairing};
    use crate::checkpoint::config::Fusion;
    use std::rc::Rc;
    let ds = Dataset::open(root)?;
    let info_path = root.join(INFO_PATH);
    let feats = &ds.info.features;
    let cams = ds.camera_keys();
    ensure!(
        cams.len() >= cfg.num_images,
        "{}: the policy takes {} camera(s); the dataset has {} image feature(s) ({}){}",
        info_path.display(),
        cfg.num_images,
        cams.len(),
        if cams.is_empty() {
            "no observation.images.<camera>".to_string()
        } else {
            cams.join(", ")
        },
        if ds.video_keys().is_empty() {
            String::new()
        } else {
            format!(
                " and video features ({}), which tacfilm does not decode",
                ds.video_keys().join(", ")
            )
        }
    );
    let cams = cams[..cfg.num_images].to_vec();
    let act = feats
        .get(ACTION)
        .ok_or_else(|| anyhow!("{}: no action feature", info_path.display()))?;
    ensure!(
        act.width() == cfg.action_dim && act.dtype.starts_with("float"),
        "{}: action is {} of shape {:?}; the policy's action dim is {}",
        info_path.display(),
        act.dtype,
        act.shape,
        cfg.action_dim
    );
    let state = feats.get(STATE);
    if cfg.proprio_dim > 0 {
        let st = state.ok_or_else(|| {
            anyhow!(
                "{}: the policy takes proprio ({} values); the dataset has no observation.state",
                info_path.display(),
                cfg.proprio_dim
            )
        })?;
        ensure!(
            st.dtype.starts_with("float"),
            "{}: observation.state is {}",
            info_path.display(),
            st.dtype
        );
    }
    let touch = match &cfg.tactile {
        Some(tc) if cfg.fusion != Fusion::None => Some(tc),
        _ => None,
    };
    if touch.is_some() {
        ensure!(
            ds.has_touch(),
            "{}: the policy uses touch ({:?} fusion); the dataset has no {TACTILE} and \
             {TACTILE_PREV} features (a vision-only policy trains on it)",
            info_path.display(),
            cfg.fusion
        );
    }
    let mut keys: Vec<String> = cams.clone();
    keys.push(ACTION.into());
    if state.is_some() {
        keys.push(STATE.into());
    }
    if touch.is_some() {
        keys.push(TACTILE.into());
        keys.push(TACTILE_PREV.into());
    }
    let size = cfg.towers[0].img_size;
    let mut episodes = Vec::new();
    let mut skipped = Vec::new();
    let mut memory = super::data::EpisodeMemory::new()?;
    let of = ds.episodes.len();
    ds.for_each_episode(Some(keys.as_slice()), |row, frames| {
        let name = root.join(format!("episode_{:06}", row.episode_index));
        let what = format!("{} episode {}", root.display(), row.episode_index);
        if is_failure(row) && !include_failures {
            skipped.push((name, "labelled failure".to_string()));
            return Ok(());
        }
        let meta: Option<crate::log::EpisodeMeta> = row
            .meta
            .as_deref()
            .and_then(|m| serde_json::from_str(m).ok());
        let first_task = row.tasks.first().cloned().unwrap_or_default();
        let prompt = meta
            .as_ref()
            .map(|m| m.prompt.clone())
            .unwrap_or_else(|| first_task.clone());
        let task = meta
            .as_ref()
            .map(|m| m.task.clone())
            .unwrap_or_else(|| first_task.clone());
        let n = frames.rows;
        ensure!(n > 0, "{what}: no frames");
        let actions_raw = frames.col(ACTION).unwrap().as_f64();
        let actions: Vec<Vec<f32>> = actions_raw
            .chunks(cfg.action_dim)
            .map(|a| a.iter().map(|&x| x as f32).collect())
            .collect();
        for (t, a) in actions.iter().enumerate() {
            ensure!(
                a.iter().all(|x| x.is_finite()),
                "{what}: frame {t} has a non-finite action"
            );
        }
        let proprio: Vec<Vec<f32>> = match frames.col(STATE) {
            Some(c) => {
                let w = feats[STATE].width();
                c.as_f64()
                    .chunks(w)
                    .map(|s| {
                        let mut v: Vec<f32> = s.iter().map(|&x| x as f32).collect();
                        v.resize(cfg.proprio_dim, 0.0);
                        v
                    })
                    .collect()
            }
            None => vec![Vec::new(); n],
        };
        let mut images = vec![Vec::with_capacity(cams.len()); n];
        for cam in &cams {
            let bytes = frames.images(cam).unwrap();
            let mut last: Option<(&[u8], Rc<Vec<u8>>)> = None;
            for (t, b) in bytes.iter().enumerate() {
                let img = match &last {
                    Some((lb, img)) if *lb == b.as_slice() => img.clone(),
                    _ => {
                        let rgb = decode_image(b, &feats[cam], &format!("{what} frame {t} {cam}"))?;
                        Rc::new(crate::preprocess::camera_image(&rgb, size, false)?)
                    }
                };
                last = Some((b.as_slice(), img.clone()));
                images[t].push(img);
            }
        }
        let tactile = match touch {
            Some(tc) => {
                let bg = match &row.background {
                    Some(b) => Some(crate::log::decode_logged_image(
                        b,
                        &format!("{what}: the tactile background"),
                    )?),
                    None => None,
                };
                let (cur, prev) = (
                    frames.images(TACTILE).unwrap(),
                    frames.images(TACTILE_PREV).unwrap(),
                );
                let mut v = Vec::with_capacity(n);
                for t in 0..n {
                    let c = decode_image(
                        &cur[t],
                        &feats[TACTILE],
                        &format!("{what} frame {t} {TACTILE}"),
                    )?;
                    let p = decode_image(
                        &prev[t],
                        &feats[TACTILE_PREV],
                        &format!("{what} frame {t} {TACTILE_PREV}"),
                    )?;
                    v.push(Some(crate::preprocess::tactile_encoder_input(
                        tc,
                        &c,
                        &p,
                        bg.as_ref(),
                    )?));
                }
                v
            }
            None => vec![None; n],
        };
        let ep = EpisodeData {
            path: name,
            prompt,
            task,
            images,
            tactile,
            proprio,
            actions,
        };
        memory.add(&ep, of).with_context(|| what.clone())?;
        episodes.push(ep);
        Ok(())
    })?;
    ensure!(
        !episodes.is_empty(),
        "{}: no episodes to train on: all {} were skipped as failures (--include-failures takes them)",
        root.display(),
        ds.episodes.len()
    );
    Ok(super::data::TrainingSet {
        episodes,
        skipped,
        tactile_pairing: touch.map(|_| TactilePairing::Logged),
    })
}
