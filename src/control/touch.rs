//! What touch a policy is given: its own sensor's pairs, none (no contact: the background as
//! both frames), or the pairs another episode logged (`run --touch`, `replay --touch`). Only the
//! policy's input changes: the log still records the sensor's real frames and pairs, and the
//! safety guard judges staleness by the sensor itself.

use crate::checkpoint::config::VitConfig;
use crate::io::replay::TactileLog;
use anyhow::{bail, ensure, Context, Result};
use image::RgbImage;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// `--touch own|none|shuffled`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TouchMode {
    /// The policy's own touch (no ablation).
    #[default]
    Own,
    /// No contact: the background as both frames of every pair.
    None,
    /// Another episode's touch, at the same step or phase.
    Shuffled,
}

impl TouchMode {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "own" => Ok(TouchMode::Own),
            "none" => Ok(TouchMode::None),
            "shuffled" => Ok(TouchMode::Shuffled),
            _ => bail!("--touch {s:?}: expected own, none or shuffled"),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            TouchMode::Own => "own",
            TouchMode::None => "none",
            TouchMode::Shuffled => "shuffled",
        }
    }
}

/// The no-contact frame: the background itself (borrowed: the closed loop asks for it every
/// step), or a uniform grey (the subtracted no-contact frame) where there is none.
pub fn no_contact_frame(bg: Option<&RgbImage>, w: u32, h: u32) -> std::borrow::Cow<'_, RgbImage> {
    match bg {
        Some(b) => std::borrow::Cow::Borrowed(b),
        None => std::borrow::Cow::Owned(RgbImage::from_pixel(w, h, image::Rgb([127; 3]))),
    }
}

/// Another episode's touch: the pair the policy was given at each of its steps (read with the
/// readers `replay` uses, [`TactileLog`]), and its background.
pub struct TouchSource {
    pub path: PathBuf,
    log: TactileLog,
    /// `(step, t_ns)` of each logged observation, in order.
    steps: Vec<(u64, u64)>,
    stride: usize,
}

impl TouchSource {
    /// Opens an episode's touch; every step's pair is looked up once here, so a log with a
    /// missing frame fails before anything moves.
    pub fn open(path: &Path, stride: usize) -> Result<Self> {
        let ep = crate::log::read_episode(path)
            .with_context(|| format!("--touch-source {}", path.display()))?;
        let log = TactileLog::open(path, &ep.tactile_pairs)?;
        ensure!(
            !log.frames.is_empty(),
            "--touch-source {}: no /tactile images to take touch from",
            path.display()
        );
        let steps: Vec<(u64, u64)> = ep.observations.iter().map(|(t, o)| (o.step, *t)).collect();
        ensure!(
            !steps.is_empty(),
            "--touch-source {}: no observations",
            path.display()
        );
        let src = TouchSource {
            path: path.to_path_buf(),
            log,
            steps,
            stride,
        };
        for j in 0..src.len() {
            src.pair(j)?;
        }
        Ok(src)
    }

    /// Its steps (`m`).
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// The pair (current, earlier) it logged at its `j`-th step, the last one past its end.
    pub fn pair(&self, j: usize) -> Result<(&RgbImage, &RgbImage)> {
        let (step, t) = self.steps[j.min(self.steps.len() - 1)];
        self.log.pair(step, t, self.stride)
    }

    pub fn background(&self) -> Option<&RgbImage> {
        self.log.background.as_ref()
    }
}

/// The episode logs of a file or folder (folders searched recursively, a session's
/// `discarded/` left out), sorted: `run --touch shuffled` takes episode k from file k mod count.
pub fn source_files(path: &Path) -> Result<Vec<PathBuf>> {
    let mut files = crate::train::data::episode_files(&[path.to_path_buf()])
        .with_context(|| format!("--touch-source {}", path.display()))?;
    files.sort();
    files.dedup();
    Ok(files)
}

/// What the closed loop feeds the tactile encoder.
#[derive(Clone, Default)]
pub enum TouchFeed {
    /// The sensor's own pair.
    #[default]
    Own,
    /// The sensor's background as both frames (no contact).
    None,
    /// At control step i, the source's pair of step min(i, m − 1), with its background.
    Shuffled(Arc<TouchSource>),
}

impl std::fmt::Debug for TouchFeed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TouchFeed::Own => write!(f, "Own"),
            TouchFeed::None => write!(f, "None"),
            TouchFeed::Shuffled(s) => write!(f, "Shuffled({})", s.path.display()),
        }
    }
}

impl TouchFeed {
    pub fn mode(&self) -> TouchMode {
        match self {
            TouchFeed::Own => TouchMode::Own,
            TouchFeed::None => TouchMode::None,
            TouchFeed::Shuffled(_) => TouchMode::Shuffled,
        }
    }

    /// The tactile encoder's input at control step `step`, from the sensor's pair and
    /// background.
    pub fn encoder_input(
        &self,
        enc: &VitConfig,
        step: u64,
        cur: &RgbImage,
        prev: &RgbImage,
        bg: Option<&RgbImage>,
    ) -> Result<Vec<f32>> {
        match self {
            TouchFeed::Own => crate::preprocess::tactile_encoder_input(enc, cur, prev, bg),
            TouchFeed::None => {
                let none = no_contact_frame(bg, cur.width(), cur.height());
                crate::preprocess::tactile_encoder_input(enc, &none, &none, bg)
            }
            TouchFeed::Shuffled(src) => {
                let (c, p) = src.pair(usize::try_from(step).unwrap_or(usize::MAX))?;
                crate::preprocess::tactile_encoder_input(enc, c, p, src.background())
            }
        }
    }
}
