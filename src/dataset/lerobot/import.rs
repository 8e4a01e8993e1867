//! A LeRobot v3.0 dataset back to episode logs (`tacfilm import`), all or nothing.

use super::export::new_dir;
use super::{self as lr};
use crate::log::{ActionRecord, EpisodeLog, EpisodeMeta, Label, TactilePairRecord};
use anyhow::{anyhow, bail, ensure, Context, Result};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

fn image_format(bytes: &[u8]) -> Result<&'static str> {
    if bytes.starts_with(b"\x89PNG") {
        Ok("png")
    } else if bytes.starts_with(&[0xFF, 0xD8]) {
        Ok("jpeg")
    } else {
        bail!("an image is neither PNG nor JPEG")
    }
}

/// What an import wrote.
#[derive(Serialize, Debug)]
pub struct ImportSummary {
    pub out: PathBuf,
    pub episodes: Vec<PathBuf>,
    pub frames: usize,
}

/// Writes the episodes of the LeRobot dataset at `ds_root` as episode logs in the new (or
/// empty) folder `out` (`tacfilm import`): all of them, or none.
pub fn import(ds_root: &Path, out: &Path) -> Result<ImportSummary> {
    let ds = lr::Dataset::open(ds_root)?;
    ensure!(
        ds.video_keys().is_empty(),
        "{}: {} are video features, which tacfilm does not decode (import reads image features)",
        ds_root.join(lr::INFO_PATH).display(),
        ds.video_keys().join(", ")
    );
    let feats = ds.info.features.clone();
    let cams = ds.camera_keys();
    let created = !out.exists();
    new_dir(out)?;
    let lock = crate::files::OutputLock::acquire(out, "import")?;
    let fps = ds.info.fps.max(1) as f64;
    // All or nothing: every episode is written under a temporary name and renamed into place
    // only once all of them have been; a frame that fails to decode midway leaves no logs.
    let mut pending: Vec<(PathBuf, PathBuf)> = Vec::new();
    let mut written = Vec::new();
    let mut frames_total = 0;
    let mut names = std::collections::BTreeSet::new();
    let imported = ds.for_each_episode(None, |row, fr| {
        let what = format!("{} episode {}", ds_root.display(), row.episode_index);
        let n = fr.rows;
        let first_task = row.tasks.first().cloned().unwrap_or_default();
        let meta: EpisodeMeta = match row.meta.as_deref() {
            Some(m) => serde_json::from_str(m)
                .with_context(|| format!("{what}: tacfilm/meta is not episode metadata"))?,
            None => EpisodeMeta {
                task: first_task.clone(),
                method: "lerobot".into(),
                prompt: first_task.clone(),
                robot: ds.info.robot_type.clone().unwrap_or_default(),
                hz: fps,
                ..Default::default()
            },
        };
        let name = row
            .source
            .clone()
            .filter(|s| {
                s.ends_with(".mcap")
                    && !s.contains('/')
                    && !s.contains('\\')
                    && !s.starts_with('.')
                    && !names.contains(s)
            })
            .unwrap_or_else(|| format!("episode_{:06}.mcap", row.episode_index));
        names.insert(name.clone());
        let path = out.join(&name);
        let ts = fr.col("timestamp").map(|c| c.as_f64()).unwrap_or_default();
        let times: Vec<u64> = match fr.i64s(lr::LOG_TIME) {
            Some(t) => t.iter().map(|&t| t as u64).collect(),
            None => (0..n)
                .map(|i| {
                    meta.started_unix_ns
                        + (ts.get(i).copied().unwrap_or(i as f64 / fps) * 1e9).round() as u64
                })
                .collect(),
        };
        let steps: Vec<u64> = match fr.i64s(lr::STEP) {
            Some(s) => s.iter().map(|&s| s as u64).collect(),
            None => (0..n as u64).collect(),
        };
        let action = fr
            .col(lr::ACTION)
            .ok_or_else(|| anyhow!("{what}: no action feature"))?
            .as_f64();
        let adim = feats[lr::ACTION].width();
        let tmp = crate::files::temp_for(&path);
        pending.push((tmp.clone(), path.clone()));
        let mut log = EpisodeLog::create(&tmp, &meta)?;
        if let Some(bg) = &row.background {
            log.image(
                "/tactile/background",
                times[0],
                "tactile",
                image_format(bg)?,
                bg,
            )?;
        }
        let touch = ds.has_touch();
        // The pairs' frames, each once, in the sensor's order: (seq, prev_seq, t, prev_t).
        let mut pair_of = Vec::new();
        if touch {
            let mut stream: BTreeMap<(u64, u64), &[u8]> = BTreeMap::new();
            let (cur, prev) = (
                fr.images(lr::TACTILE).unwrap(),
                fr.images(lr::TACTILE_PREV).unwrap(),
            );
            for i in 0..n {
                let (seq, prev_seq) = match fr.i64s(lr::TACTILE_SEQ) {
                    Some(s) if s[2 * i] >= 0 && s[2 * i + 1] >= 0 => {
                        (s[2 * i] as u64, s[2 * i + 1] as u64)
                    }
                    _ => (2 * i as u64 + 1, 2 * i as u64),
                };
                let (tc, tp) = match fr.i64s(lr::TACTILE_T) {
                    Some(v) => (v[2 * i] as u64, v[2 * i + 1] as u64),
                    None => (times[i], times[i].saturating_sub((1e9 / fps) as u64)),
                };
                stream.entry((tp, prev_seq)).or_insert(&prev[i]);
                stream.entry((tc, seq)).or_insert(&cur[i]);
                pair_of.push((seq, prev_seq, tc, tp));
            }
            let mut seen = std::collections::HashSet::new();
            for ((t, seq), b) in stream {
                if seen.insert(seq) {
                    let format =
                        image_format(b).with_context(|| format!("{what}: tactile frame {seq}"))?;
                    log.image_seq("/tactile", t, "tactile", format, b, Some(seq))?;
                }
            }
        }
        let mut last_cam: HashMap<&str, &[u8]> = HashMap::new();
        for i in 0..n {
            let t = times[i];
            for cam in &cams {
                let b = &fr.images(cam).unwrap()[i];
                if last_cam
                    .get(cam.as_str())
                    .is_some_and(|l| *l == b.as_slice())
                {
                    continue;
                }
                last_cam.insert(cam, b);
                let topic = format!("/camera/{}", cam.trim_start_matches(lr::IMAGE_PREFIX));
                let format =
                    image_format(b).with_context(|| format!("{what}: frame {i} of {cam}"))?;
                log.image(&topic, t, topic.trim_start_matches('/'), format, b)?;
            }
            if touch {
                let (seq, prev_seq, t_ns, prev_t_ns) = pair_of[i];
                log.tactile_pair(
                    t,
                    &TactilePairRecord {
                        step: steps[i],
                        seq,
                        prev_seq,
                        t_ns,
                        prev_t_ns,
                    },
                )?;
            }
            let obs = match fr.f64s(lr::ROBOT_STATE) {
                Some(v) => lr::observation_of(steps[i], &v[i * 38..(i + 1) * 38]),
                None => {
                    let w = feats.get(lr::STATE).map_or(0, |f| f.width());
                    let s: Vec<f32> = match fr.col(lr::STATE) {
                        Some(c) => c.as_f64()[i * w..(i + 1) * w]
                            .iter()
                            .map(|&x| x as f32)
                            .collect(),
                        None => Vec::new(),
                    };
                    lr::observation_from_state(steps[i], &s)
                }
            };
            log.observation(t, &obs)?;
            let a: Vec<f64> = action[i * adim..(i + 1) * adim].to_vec();
            log.action(
                t,
                &ActionRecord {
                    step: steps[i],
                    chunk: 0,
                    index_in_chunk: 0,
                    gripper: a.last().copied().unwrap_or(0.0),
                    action: a,
                    target_pose: obs.ee_pose,
                    held: false,
                },
            )?;
        }
        if row.success.is_some() || row.outcome.is_some() {
            let o = row.outcome.as_deref().unwrap_or("");
            log.label(
                times[n - 1],
                &Label {
                    success: row.success.unwrap_or(o == "success" || o == "direct"),
                    direct: row.direct.unwrap_or(o == "direct"),
                    note: row.note.clone().unwrap_or_default(),
                },
            )?;
        }
        log.finish()?;
        frames_total += n;
        written.push(path);
        Ok(())
    });
    if let Err(e) = imported {
        for (tmp, _) in &pending {
            let _ = std::fs::remove_file(tmp);
        }
        drop(lock);
        if created {
            let _ = std::fs::remove_dir(out);
        }
        return Err(e.context(format!("nothing was written to {}", out.display())));
    }
    for (tmp, path) in &pending {
        crate::files::commit_temp(tmp, path)?;
    }
    drop(lock);
    let summary = ImportSummary {
        out: out.to_path_buf(),
        episodes: written,
        frames: frames_total,
    };
    Ok(summary)
}
