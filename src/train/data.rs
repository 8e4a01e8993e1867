//! Training samples from episode logs (`training.md` §2): what each control step contributes,
//! the dataset statistics, OFT's `bounds_q99` normalisation and its image augmentation.
//!
//! Everything here runs before any weight is loaded, so a bad dataset is a one-line error
//! naming the file and nothing else is spent.

use crate::checkpoint::config::PolicyConfig;
use crate::io::replay::{frame_at, read_images};
use crate::log::read_episode;
use crate::rng::SplitMix64;
use anyhow::{bail, ensure, Context, Result};
use image::RgbImage;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One episode's steps, prepared up to augmentation.
pub struct EpisodeData {
    pub path: PathBuf,
    pub prompt: String,
    /// The episode's task (the statistics' default key).
    pub task: String,
    /// Per kept step: per camera (third-person first), the frame resized to `img_size²`
    /// (RGB HWC), shared between steps that saw the same frame.
    pub images: Vec<Vec<std::rc::Rc<Vec<u8>>>>,
    /// Per kept step: the tactile encoder's input `[C, S_t²]`, when the policy uses touch.
    pub tactile: Vec<Option<Vec<f32>>>,
    /// Per kept step: raw proprio.
    pub proprio: Vec<Vec<f32>>,
    /// Per kept step: the executed (raw) action.
    pub actions: Vec<Vec<f32>>,
}

impl EpisodeData {
    /// Host bytes the episode's prepared steps hold (a frame shared by steps counted once).
    pub fn host_bytes(&self) -> u64 {
        let mut seen = std::collections::HashSet::new();
        let images: usize = self
            .images
            .iter()
            .flatten()
            .filter(|im| seen.insert(std::rc::Rc::as_ptr(im)))
            .map(|im| im.len())
            .sum();
        let floats: usize = self.tactile.iter().flatten().map(Vec::len).sum::<usize>()
            + self.proprio.iter().map(Vec::len).sum::<usize>()
            + self.actions.iter().map(Vec::len).sum::<usize>();
        (images + 4 * floats) as u64
    }
}

/// The prepared episodes' host memory against the memory budget ([`crate::memory`]), checked
/// as each episode is added: a dataset too big to hold in memory stops at the episode that
/// crosses the budget, saying how far it got, instead of pushing the machine into swap.
pub struct EpisodeMemory {
    budget: crate::memory::MemoryBudget,
    used: u64,
    read: usize,
}

impl EpisodeMemory {
    /// The budget as it stands before the first episode is read.
    pub fn new() -> Result<Self> {
        Ok(EpisodeMemory {
            budget: crate::memory::MemoryBudget::current()?,
            used: 0,
            read: 0,
        })
    }

    /// Count `ep` (episode `read + 1` of `of`); refuse once the total passes the budget.
    pub fn add(&mut self, ep: &EpisodeData, of: usize) -> Result<()> {
        self.used += ep.host_bytes();
        self.read += 1;
        self.budget.check(
            format_args!(
                "holding the training episodes' prepared frames ({} of {of} episodes read so far, \
                 {} steps in the last)",
                self.read,
                ep.actions.len()
            ),
            self.used,
        )
    }
}

/// Where a tactile pair came from, for the note a run prints.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TactilePairing {
    /// The log holds the sensor's full stream: the pair is `frame_stride` frames apart in it.
    SensorStream,
    /// The log holds one frame per control step: the earlier frame is the one logged closest
    /// to `frame_stride` sensor frames (at 60 fps) before, as `replay` pairs them.
    ControlRate,
    /// The log names the pair the policy was given at each step (`/tactile/pair`): exact.
    Logged,
}

pub struct TrainingSet {
    pub episodes: Vec<EpisodeData>,
    /// Episodes given but skipped (labelled failures), with why.
    pub skipped: Vec<(PathBuf, String)>,
    pub tactile_pairing: Option<TactilePairing>,
}

impl TrainingSet {
    pub fn num_samples(&self) -> usize {
        self.episodes.iter().map(|e| e.actions.len()).sum()
    }

    /// `(episode, t)` of every sample, in episode order, `t` ascending.
    pub fn index(&self) -> Vec<(usize, usize)> {
        let mut v = Vec::new();
        for (e, ep) in self.episodes.iter().enumerate() {
            v.extend((0..ep.actions.len()).map(|t| (e, t)));
        }
        v
    }
}

/// Every `.mcap` under the given files and directories (directories searched recursively,
/// a recording session's `discarded/` takes left out), sorted within each directory so that
/// the order is reproducible.
pub fn episode_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("cannot list {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                if p.file_name().is_some_and(|n| n == "discarded") {
                    continue;
                }
                walk(&p, out)?;
            } else if p.extension().is_some_and(|e| e == "mcap") {
                out.push(p);
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            walk(p, &mut out)?;
        } else if p.exists() {
            out.push(p.clone());
        } else {
            bail!("{}: no such episode file or directory", p.display());
        }
    }
    ensure!(
        !out.is_empty(),
        "no episodes: {} holds no .mcap log",
        paths
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(out)
}

/// Read every episode for `cfg`: steps the safety layer held are dropped, failures skipped
/// unless `include_failures`. Any problem is an error naming the file.
pub fn load(paths: &[PathBuf], cfg: &PolicyConfig, include_failures: bool) -> Result<TrainingSet> {
    if let Some(ds) = paths
        .iter()
        .find(|p| crate::dataset::lerobot::is_dataset(p))
    {
        ensure!(
            paths.len() == 1,
            "{}: a LeRobot dataset is trained on alone (give it as the only --data)",
            ds.display()
        );
        return super::lerobot::training_episodes(ds, cfg, include_failures);
    }
    let files = episode_files(paths)?;
    let mut memory = EpisodeMemory::new()?;
    let mut episodes = Vec::new();
    let mut skipped = Vec::new();
    let mut pairing = None;
    for f in &files {
        let what = f.display().to_string();
        let ep = read_episode(f).with_context(|| what.clone())?;
        if let Some(l) = &ep.label {
            if !l.success && !include_failures {
                skipped.push((f.clone(), "labelled failure".to_string()));
                continue;
            }
        }
        let (data, p) = episode(f, &ep, cfg).with_context(|| what.clone())?;
        if p.is_some() {
            pairing = p;
        }
        memory
            .add(&data, files.len())
            .with_context(|| what.clone())?;
        episodes.push(data);
    }
    ensure!(
        !episodes.is_empty(),
        "no episodes to train on: all {} were skipped as failures (--include-failures takes them)",
        files.len()
    );
    Ok(TrainingSet {
        episodes,
        skipped,
        tactile_pairing: pairing,
    })
}

fn episode(
    path: &Path,
    ep: &crate::log::Episode,
    cfg: &PolicyConfig,
) -> Result<(EpisodeData, Option<TactilePairing>)> {
    let prompt = ep
        .meta
        .as_ref()
        .map(|m| m.prompt.clone())
        .unwrap_or_default();
    let task = ep.meta.as_ref().map(|m| m.task.clone()).unwrap_or_default();
    // Steps in order, those the safety layer held dropped as if never recorded.
    let mut steps: Vec<(u64, &crate::log::ObservationRecord, &Vec<f64>)> = Vec::new();
    for (_, a) in &ep.actions {
        if a.held || a.action.is_empty() {
            continue;
        }
        let Some((t, obs)) = ep.observations.iter().find(|(_, o)| o.step == a.step) else {
            continue;
        };
        steps.push((*t, obs, &a.action));
    }
    steps.sort_by_key(|(_, o, _)| o.step);
    ensure!(
        !steps.is_empty(),
        "no executed actions (an episode without actions)"
    );
    for (_, o, a) in &steps {
        ensure!(
            a.len() == cfg.action_dim,
            "step {} has an action of {} values; the policy's action dim is {}",
            o.step,
            a.len(),
            cfg.action_dim
        );
        ensure!(
            a.iter().all(|x| x.is_finite()),
            "step {} has a non-finite action",
            o.step
        );
    }
    let size = cfg.towers[0].img_size;
    let mut cams = vec![read_images(path, "/camera/third_person")?];
    ensure!(
        !cams[0].is_empty(),
        "no /camera/third_person images (a missing camera)"
    );
    if cfg.num_images > 1 {
        let wrist = read_images(path, "/camera/wrist")?;
        ensure!(
            !wrist.is_empty(),
            "the policy takes a wrist camera; the log has no /camera/wrist images"
        );
        cams.push(wrist);
    }
    // Each logged frame resized once, shared by the steps that saw it.
    let mut prepared: Vec<Vec<Option<std::rc::Rc<Vec<u8>>>>> =
        cams.iter().map(|c| vec![None; c.len()]).collect();
    let mut images = Vec::with_capacity(steps.len());
    for (t, _, _) in &steps {
        let mut per = Vec::with_capacity(cams.len());
        for (c, frames) in cams.iter().enumerate() {
            let i = frames
                .partition_point(|(ft, _)| *ft <= *t)
                .saturating_sub(1);
            if prepared[c][i].is_none() {
                prepared[c][i] = Some(std::rc::Rc::new(crate::preprocess::camera_image(
                    &frames[i].1,
                    size,
                    false,
                )?));
            }
            per.push(prepared[c][i].clone().unwrap());
        }
        images.push(per);
    }
    let (tactile, pairing) = match &cfg.tactile {
        Some(tc) if cfg.fusion != crate::checkpoint::config::Fusion::None => {
            let log = crate::io::replay::TactileLog::open(path, &ep.tactile_pairs)?;
            ensure!(
                !log.frames.is_empty(),
                "the policy uses touch; the log has no /tactile images"
            );
            let bg = log.background.clone();
            let logged = log.source() == crate::io::replay::PairSource::Logged;
            let frames: Vec<(u64, RgbImage)> = if logged {
                Vec::new()
            } else {
                log.frames.iter().map(|f| (f.t_ns, f.rgb.clone())).collect()
            };
            let pairing = if logged {
                TactilePairing::Logged
            } else {
                pairing_of(&frames)
            };
            let mut v = Vec::with_capacity(steps.len());
            for (t, o, _) in &steps {
                let (cur, prev) = if logged {
                    // A step the loop logged no pair for (no frame yet) pairs by the stream.
                    log.frames_for(tc, o.step, *t, cfg.frame_stride)?
                } else {
                    tactile_pair(&frames, *t, cfg.frame_stride, pairing)
                };
                v.push(Some(crate::preprocess::tactile_encoder_input(
                    tc,
                    cur,
                    prev,
                    bg.as_ref(),
                )?));
            }
            (v, Some(pairing))
        }
        _ => (vec![None; steps.len()], None),
    };
    let proprio = steps
        .iter()
        .map(|(_, o, _)| crate::io::RobotState::from_observation(o).proprio(cfg.proprio_dim))
        .collect();
    let actions = steps
        .iter()
        .map(|(_, _, a)| a.iter().map(|&x| x as f32).collect())
        .collect();
    Ok((
        EpisodeData {
            path: path.to_path_buf(),
            prompt,
            task,
            images,
            tactile,
            proprio,
            actions,
        },
        pairing,
    ))
}

/// Whether `/tactile` holds the sensor's stream (frames ≲ 1.5/60 s apart) or one per step.
fn pairing_of(frames: &[(u64, RgbImage)]) -> TactilePairing {
    let mut gaps: Vec<u64> = frames.windows(2).map(|w| w[1].0 - w[0].0).collect();
    if gaps.is_empty() {
        return TactilePairing::ControlRate;
    }
    gaps.sort_unstable();
    if (gaps[gaps.len() / 2] as f64) < 1.5e9 / 60.0 {
        TactilePairing::SensorStream
    } else {
        TactilePairing::ControlRate
    }
}

fn tactile_pair(
    frames: &[(u64, RgbImage)],
    t: u64,
    stride: usize,
    pairing: TactilePairing,
) -> (&RgbImage, &RgbImage) {
    let i = frames.partition_point(|(ft, _)| *ft <= t).saturating_sub(1);
    let prev = match pairing {
        TactilePairing::SensorStream | TactilePairing::Logged => {
            &frames[i.saturating_sub(stride)].1
        }
        TactilePairing::ControlRate => {
            let back = (stride as f64 / 60.0 * 1e9) as u64;
            &frame_at(frames, frames[i].0.saturating_sub(back))
                .unwrap()
                .1
        }
    };
    (&frames[i].1, prev)
}

// ---- statistics and normalisation ----------------------------------------------------------

/// One side of `dataset_statistics.json`, as OFT writes it.
#[derive(Clone, Debug, Serialize, serde::Deserialize, PartialEq)]
pub struct Stats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub max: Vec<f32>,
    pub min: Vec<f32>,
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
    pub mask: Vec<bool>,
}

/// numpy's default (`linear`) quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

impl Stats {
    /// Over rows of equal length; `mask` true on every dimension but the last when
    /// `gripper_last` (actions), on all otherwise (proprio).
    pub fn of(rows: &[&[f32]], gripper_last: bool) -> Result<Stats> {
        ensure!(!rows.is_empty(), "no steps to compute statistics over");
        let d = rows[0].len();
        let mut s = Stats {
            mean: Vec::new(),
            std: Vec::new(),
            max: Vec::new(),
            min: Vec::new(),
            q01: Vec::new(),
            q99: Vec::new(),
            mask: (0..d).map(|i| !(gripper_last && i + 1 == d)).collect(),
        };
        for i in 0..d {
            let mut col: Vec<f64> = rows.iter().map(|r| r[i] as f64).collect();
            let n = col.len() as f64;
            let mean = col.iter().sum::<f64>() / n;
            let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
            col.sort_by(|a, b| a.total_cmp(b));
            s.mean.push(mean as f32);
            s.std.push(var.sqrt() as f32);
            s.min.push(col[0] as f32);
            s.max.push(col[col.len() - 1] as f32);
            s.q01.push(quantile(&col, 0.01) as f32);
            s.q99.push(quantile(&col, 0.99) as f32);
        }
        Ok(s)
    }

    /// `training.md` §2: `where(mask, clip(2·(x − q01)/(q99 − q01 + 1e-8) − 1, −1, 1), x)`,
    /// then 0 wherever `min == max`.
    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                if self.min[i] == self.max[i] {
                    return 0.0;
                }
                if self.mask[i] {
                    (2.0 * (v - self.q01[i]) / (self.q99[i] - self.q01[i] + 1e-8) - 1.0)
                        .clamp(-1.0, 1.0)
                } else {
                    v
                }
            })
            .collect()
    }
}

/// The statistics of every step of every episode: `(action, proprio)`.
pub fn statistics(ds: &TrainingSet, proprio_dim: usize) -> Result<(Stats, Option<Stats>)> {
    let actions: Vec<&[f32]> = ds
        .episodes
        .iter()
        .flat_map(|e| e.actions.iter().map(|a| a.as_slice()))
        .collect();
    let proprio: Vec<&[f32]> = ds
        .episodes
        .iter()
        .flat_map(|e| e.proprio.iter().map(|a| a.as_slice()))
        .collect();
    Ok((
        Stats::of(&actions, true)?,
        if proprio_dim > 0 {
            Some(Stats::of(&proprio, false)?)
        } else {
            None
        },
    ))
}

// ---- augmentation ------------------------------------------------------------------------

/// The random draws of one image's augmentation, in the order they are applied.
#[derive(Clone, Copy, Debug)]
pub struct AugDraw {
    /// The crop's top-left corner in [0, 1 − side] of the image (normalised coordinates).
    pub crop_y: f64,
    pub crop_x: f64,
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
    pub hue: f64,
}

/// The crop's side as a fraction of the image's: area 0.9, aspect 1.
pub fn crop_side() -> f64 {
    0.9f64.sqrt()
}

impl AugDraw {
    pub fn sample(rng: &mut SplitMix64) -> AugDraw {
        let side = crop_side();
        let mut u = |lo: f64, hi: f64| lo + (hi - lo) * (rng.uniform() as f64 + 1.0) / 2.0;
        AugDraw {
            crop_y: u(0.0, 1.0 - side),
            crop_x: u(0.0, 1.0 - side),
            brightness: u(-0.2, 0.2),
            contrast: u(0.8, 1.2),
            saturation: u(0.8, 1.2),
            hue: u(-0.05, 0.05),
        }
    }
}

/// OFT's training augmentation of one `size²` RGB image, as TensorFlow's ops in its data
/// pipeline do it (values in [0, 1], clipped after each step): `crop_and_resize` of the box
/// (bilinear, TF's corner-aligned sampling), `adjust_brightness`, `adjust_contrast` (per
/// channel around its mean), `adjust_saturation` and `adjust_hue` (in HSV), then back to 8 bit
/// as `convert_image_dtype` does (`⌊x·255.5⌋`).
pub fn augment(rgb: &[u8], size: usize, d: &AugDraw) -> Vec<u8> {
    let n = size * size;
    let src: Vec<f32> = rgb.iter().map(|&b| b as f32 / 255.0).collect();
    let side = crop_side();
    let (y1, x1) = (d.crop_y, d.crop_x);
    let (y2, x2) = (y1 + side, x1 + side);
    let s1 = (size - 1) as f64;
    let step = if size > 1 { 1.0 / s1 } else { 0.0 };
    let mut img = vec![0f32; n * 3];
    for oy in 0..size {
        let iy = (y1 * s1 + oy as f64 * (y2 - y1) * s1 * step).clamp(0.0, s1);
        let (ty, fy) = (iy.floor() as usize, (iy - iy.floor()) as f32);
        let by = (ty + 1).min(size - 1);
        for ox in 0..size {
            let ix = (x1 * s1 + ox as f64 * (x2 - x1) * s1 * step).clamp(0.0, s1);
            let (lx, fx) = (ix.floor() as usize, (ix - ix.floor()) as f32);
            let rx = (lx + 1).min(size - 1);
            for c in 0..3 {
                let p = |y: usize, x: usize| src[(y * size + x) * 3 + c];
                let top = p(ty, lx) + (p(ty, rx) - p(ty, lx)) * fx;
                let bot = p(by, lx) + (p(by, rx) - p(by, lx)) * fx;
                img[(oy * size + ox) * 3 + c] = (top + (bot - top) * fy).clamp(0.0, 1.0);
            }
        }
    }
    for v in img.iter_mut() {
        *v = (*v + d.brightness as f32).clamp(0.0, 1.0);
    }
    for c in 0..3 {
        let mean = (0..n).map(|i| img[i * 3 + c] as f64).sum::<f64>() / n as f64;
        for i in 0..n {
            let v = &mut img[i * 3 + c];
            *v = (((*v as f64 - mean) * d.contrast + mean) as f32).clamp(0.0, 1.0);
        }
    }
    for px in img.chunks_mut(3) {
        let (h, s, v) = rgb_to_hsv(px[0], px[1], px[2]);
        let (r, g, b) = hsv_to_rgb(h, (s * d.saturation as f32).clamp(0.0, 1.0), v);
        px[0] = r.clamp(0.0, 1.0);
        px[1] = g.clamp(0.0, 1.0);
        px[2] = b.clamp(0.0, 1.0);
    }
    for px in img.chunks_mut(3) {
        let (h, s, v) = rgb_to_hsv(px[0], px[1], px[2]);
        let h = (h + d.hue as f32).rem_euclid(1.0);
        let (r, g, b) = hsv_to_rgb(h, s, v);
        px[0] = r.clamp(0.0, 1.0);
        px[1] = g.clamp(0.0, 1.0);
        px[2] = b.clamp(0.0, 1.0);
    }
    img.iter()
        .map(|&v| (v * 255.5).floor().clamp(0.0, 255.0) as u8)
        .collect()
}

/// Hue in [0, 1), saturation, value.
fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let delta = max - min;
    let s = if max > 0.0 { delta / max } else { 0.0 };
    let h = if delta <= 0.0 {
        0.0
    } else if max == r {
        ((g - b) / delta / 6.0).rem_euclid(1.0)
    } else if max == g {
        ((b - r) / delta + 2.0) / 6.0
    } else {
        ((r - g) / delta + 4.0) / 6.0
    };
    (h, s, max)
}

fn hsv_to_rgb(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let h6 = (h * 6.0).rem_euclid(6.0);
    let i = h6.floor();
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as u32 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_numpy_linear() {
        // numpy.quantile([1, 2, 3, 4, 10], [0.01, 0.99]) = [1.04, 9.76]
        let v = [1.0, 2.0, 3.0, 4.0, 10.0];
        assert!((quantile(&v, 0.01) - 1.04).abs() < 1e-12);
        assert!((quantile(&v, 0.99) - 9.76).abs() < 1e-12);
    }

    #[test]
    fn normalisation_clips_masked_zeroes_constant_keeps_gripper() {
        let rows: Vec<Vec<f32>> = (0..101)
            .map(|i| vec![i as f32, 5.0, if i % 2 == 0 { 0.0 } else { 1.0 }])
            .collect();
        let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
        let s = Stats::of(&refs, true).unwrap();
        assert_eq!(s.mask, vec![true, true, false]);
        assert!((s.q01[0] - 1.0).abs() < 1e-6 && (s.q99[0] - 99.0).abs() < 1e-6);
        let n = s.normalize(&[100.0, 5.0, 1.0]);
        assert_eq!(n, vec![1.0, 0.0, 1.0]);
        let n = s.normalize(&[50.0, 5.0, 0.0]);
        assert!(n[0].abs() < 1e-6 && n[2] == 0.0);
    }

    #[test]
    fn identity_augmentation_is_a_near_identity_crop() {
        // No colour change and a crop at the corner: the output is the top-left 0.9-area box
        // resized back, so a constant image stays constant.
        let size = 16;
        let img = vec![128u8; size * size * 3];
        let d = AugDraw {
            crop_y: 0.0,
            crop_x: 0.0,
            brightness: 0.0,
            contrast: 1.0,
            saturation: 1.0,
            hue: 0.0,
        };
        let out = augment(&img, size, &d);
        assert!(out.iter().all(|&v| v == 128), "{:?}", &out[..6]);
    }

    #[test]
    fn hsv_round_trip() {
        for &(r, g, b) in &[
            (0.2, 0.5, 0.9),
            (0.9, 0.1, 0.3),
            (0.5, 0.5, 0.5),
            (0.0, 0.7, 0.2),
        ] {
            let (h, s, v) = rgb_to_hsv(r, g, b);
            let (r2, g2, b2) = hsv_to_rgb(h, s, v);
            assert!((r - r2).abs() < 1e-6 && (g - g2).abs() < 1e-6 && (b - b2).abs() < 1e-6);
        }
    }
}
