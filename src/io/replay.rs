//! Sources that replay a recorded episode log: camera and tactile frames from their
//! `foxglove.CompressedImage` topics, on the run's clock.

use super::{Camera, Frame, TactileSensor};
use crate::log::topics::{TACTILE, TACTILE_BACKGROUND};
use crate::log::{decode_logged_image, read_log_images, ImageBytes, LogImages, RawImage};
use anyhow::{anyhow, bail, Result};
use image::RgbImage;
use std::collections::HashMap;
use std::path::Path;

/// Every image on `topic`, in log order: `(log time ns, decoded RGB)`. Reads logs that lost
/// their footer too (the scan stops at a truncated tail).
pub fn read_images(path: &Path, topic: &str) -> Result<Vec<(u64, RgbImage)>> {
    Ok(read_image_stream(path, topic)?
        .into_iter()
        .map(|f| (f.t_ns, f.rgb))
        .collect())
}

/// One logged image: its log time (for a sensor stream, the sensor's timestamp), the source's
/// `sequence` number when the log holds one, and the decoded pixels.
#[derive(Clone, Debug)]
pub struct LoggedImage {
    pub t_ns: u64,
    pub seq: Option<u64>,
    pub rgb: RgbImage,
}

/// [`read_images`] with each message's `sequence` field. Read through the log's bounded scan
/// ([`crate::log::read_log_images`]): a damaged log gives the images of its intact chunks.
pub fn read_image_stream(path: &Path, topic: &str) -> Result<Vec<LoggedImage>> {
    let images = read_log_images(path, Some(&[topic]), ImageBytes::Keep)?;
    decode_stream(path, topic, images.on(topic))
}

/// Decodes one topic's raw images (from [`crate::log::read_log_images`]).
pub fn decode_stream(path: &Path, topic: &str, raw: &[RawImage]) -> Result<Vec<LoggedImage>> {
    // What the frames will take decoded, from their headers, against the memory budget: a
    // long log of small JPEGs expands about 30-fold.
    let need: u64 = raw
        .iter()
        .filter_map(|r| crate::log::decoded_image_bytes(&r.bytes))
        .sum();
    crate::memory::MemoryBudget::current()?.check(
        format_args!(
            "{}: decoding the {} images on {topic}",
            path.display(),
            raw.len()
        ),
        need,
    )?;
    raw.iter()
        .map(|r| {
            let what = format!("{}: image on {topic} at {} ns", path.display(), r.t_ns);
            Ok(LoggedImage {
                t_ns: r.t_ns,
                seq: r.seq,
                rgb: decode_logged_image(&r.bytes, &what)?,
            })
        })
        .collect()
}

/// Every image message on each topic, without decoding: topic -> `(log time, sequence)` in
/// log order (for checking a dataset).
pub fn read_image_index(path: &Path) -> Result<HashMap<String, Vec<(u64, Option<u64>)>>> {
    let images = read_log_images(path, None, ImageBytes::Drop)?;
    Ok(images
        .topics
        .into_iter()
        .map(|(topic, v)| (topic, v.into_iter().map(|r| (r.t_ns, r.seq)).collect()))
        .collect())
}

/// The frame shown at `t`: the newest one logged at or before it (the first one before any).
pub fn frame_at(frames: &[(u64, RgbImage)], t: u64) -> Option<&(u64, RgbImage)> {
    let i = frames.partition_point(|(ft, _)| *ft <= t);
    frames.get(i.saturating_sub(1))
}

/// A camera playing a logged topic back, its first frame aligned with the first call.
pub struct ReplayCamera {
    name: String,
    frames: Vec<(u64, RgbImage)>,
    start: Option<(u64, u64)>,
}

impl ReplayCamera {
    pub fn open(path: &Path, topic: &str) -> Result<Self> {
        let frames = read_images(path, topic)?;
        if frames.is_empty() {
            bail!("{}: no images on {topic}", path.display());
        }
        Ok(ReplayCamera {
            name: format!("replay {} {topic}", path.display()),
            frames,
            start: None,
        })
    }
}

impl Camera for ReplayCamera {
    fn describe(&self) -> String {
        self.name.clone()
    }

    fn latest(&mut self, now_ns: u64) -> Result<Option<Frame>> {
        let (run0, log0) = *self.start.get_or_insert((now_ns, self.frames[0].0));
        let t = log0 + now_ns.saturating_sub(run0);
        let i = self
            .frames
            .partition_point(|(ft, _)| *ft <= t)
            .saturating_sub(1);
        let (ft, img) = &self.frames[i];
        // The end of the recording: no newer frames (the staleness check then holds the arm).
        Ok(Some(Frame {
            seq: i as u64 + 1,
            t_ns: run0 + (ft - log0),
            rgb: img.clone(),
            jpeg: None,
        }))
    }
}

/// How a log's tactile pairs are found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PairSource {
    /// `/tactile/pair` names the two frames the policy was given at each step.
    Logged,
    /// `/tactile` is the sensor's stream (frames with sequence numbers): the pair is the newest
    /// frame and the one `frame_stride` before it in the stream.
    Stream,
    /// An older log with one frame per control step: the earlier frame is the one logged
    /// closest to `frame_stride` sensor frames (at 60 fps) before.
    ControlRate,
}

/// A log's touch: every `/tactile` frame, the background, and the pair of each step.
pub struct TactileLog {
    pub path: std::path::PathBuf,
    pub frames: Vec<LoggedImage>,
    pub background: Option<RgbImage>,
    /// step -> (seq, prev_seq), from `/tactile/pair`.
    pairs: HashMap<u64, (u64, u64)>,
    by_seq: HashMap<u64, usize>,
}

impl TactileLog {
    /// Reads `/tactile`, `/tactile/background` and the pairs (`ep.tactile_pairs` of the same
    /// file's [`crate::log::read_episode`]).
    pub fn open(path: &Path, pairs: &[(u64, crate::log::TactilePairRecord)]) -> Result<Self> {
        let images = read_log_images(path, Some(&[TACTILE, TACTILE_BACKGROUND]), ImageBytes::Keep)?;
        Self::from_images(path, &images, pairs)
    }

    /// [`TactileLog::open`] from the file's images already read (`/tactile` and
    /// `/tactile/background` of `images`).
    pub fn from_images(
        path: &Path,
        images: &LogImages,
        pairs: &[(u64, crate::log::TactilePairRecord)],
    ) -> Result<Self> {
        let frames = decode_stream(path, TACTILE, images.on(TACTILE))?;
        let background = images
            .on(TACTILE_BACKGROUND)
            .first()
            .map(|r| {
                let what = format!("{}: image on {TACTILE_BACKGROUND}", path.display());
                decode_logged_image(&r.bytes, &what)
            })
            .transpose()?;
        let by_seq = frames
            .iter()
            .enumerate()
            .filter_map(|(i, f)| f.seq.map(|s| (s, i)))
            .collect();
        Ok(TactileLog {
            path: path.to_path_buf(),
            frames,
            background,
            pairs: pairs
                .iter()
                .map(|(_, p)| (p.step, (p.seq, p.prev_seq)))
                .collect(),
            by_seq,
        })
    }

    pub fn source(&self) -> PairSource {
        if !self.pairs.is_empty() {
            PairSource::Logged
        } else if !self.frames.is_empty() && self.frames.iter().all(|f| f.seq.is_some()) {
            PairSource::Stream
        } else {
            PairSource::ControlRate
        }
    }

    /// The frame with this sequence number.
    pub fn by_seq(&self, seq: u64) -> Option<&LoggedImage> {
        self.by_seq.get(&seq).map(|&i| &self.frames[i])
    }

    /// The pair the policy was given at control step `step` (observed at log time `t`): the
    /// logged pair when the log names one (an error if its frames are missing), else the
    /// newest frame at or before `t` and the one `stride` before it in the stream.
    pub fn pair(&self, step: u64, t: u64, stride: usize) -> Result<(&RgbImage, &RgbImage)> {
        if self.frames.is_empty() {
            bail!("{}: no /tactile images", self.path.display());
        }
        if let Some(&(seq, prev)) = self.pairs.get(&step) {
            let get = |s: u64| {
                self.by_seq(s).map(|f| &f.rgb).ok_or_else(|| {
                    anyhow!(
                        "{}: step {step}'s tactile frame {s} is not in /tactile (a missing frame)",
                        self.path.display()
                    )
                })
            };
            return Ok((get(seq)?, get(prev)?));
        }
        let i = self
            .frames
            .partition_point(|f| f.t_ns <= t)
            .saturating_sub(1);
        let prev = match self.source() {
            PairSource::ControlRate => {
                let back = (stride as f64 / 60.0 * 1e9) as u64;
                let want = self.frames[i].t_ns.saturating_sub(back);
                let j = self
                    .frames
                    .partition_point(|f| f.t_ns <= want)
                    .saturating_sub(1);
                &self.frames[j].rgb
            }
            _ => &self.frames[i.saturating_sub(stride)].rgb,
        };
        Ok((&self.frames[i].rgb, prev))
    }

    /// The frames `enc`'s input is made of at this step: [`Self::pair`] for Sparsh, the current
    /// frame alone for T3 (model.md §3: one frame), so a T3 policy needs no earlier frame in
    /// the log (given twice, as `tactile_encoder_input` takes a pair and reads one of them).
    pub fn frames_for(
        &self,
        enc: &crate::checkpoint::config::VitConfig,
        step: u64,
        t: u64,
        stride: usize,
    ) -> Result<(&RgbImage, &RgbImage)> {
        if enc.tactile != Some(crate::checkpoint::config::TactileKind::T3) {
            return self.pair(step, t, stride);
        }
        if self.frames.is_empty() {
            bail!("{}: no /tactile images", self.path.display());
        }
        let cur = match self.pairs.get(&step) {
            Some(&(seq, _)) => self.by_seq(seq).map(|f| &f.rgb).ok_or_else(|| {
                anyhow!(
                    "{}: step {step}'s tactile frame {seq} is not in /tactile (a missing frame)",
                    self.path.display()
                )
            })?,
            None => {
                let i = self
                    .frames
                    .partition_point(|f| f.t_ns <= t)
                    .saturating_sub(1);
                &self.frames[i].rgb
            }
        };
        Ok((cur, cur))
    }
}

/// A tactile sensor playing `/tactile` back, with the background logged at the start. A log
/// that holds the sensor's stream replays it frame for frame (the pair `stride` frames apart
/// in the stream, or the logged pair of the frame); an older one-frame-per-step log pairs by
/// time.
pub struct ReplayTactile {
    name: String,
    log: TactileLog,
    /// seq of the newest frame -> the logged pair's earlier frame.
    logged: HashMap<u64, u64>,
    start: Option<(u64, u64)>,
    /// Index of the newest frame `pair` returned.
    served: Option<usize>,
}

impl ReplayTactile {
    pub fn open(path: &Path) -> Result<Self> {
        let ep = crate::log::read_episode(path)?;
        let log = TactileLog::open(path, &ep.tactile_pairs)?;
        if log.frames.is_empty() {
            bail!("{}: no images on /tactile", path.display());
        }
        Ok(ReplayTactile {
            name: format!("replay {} /tactile", path.display()),
            logged: ep
                .tactile_pairs
                .iter()
                .map(|(_, p)| (p.seq, p.prev_seq))
                .collect(),
            log,
            start: None,
            served: None,
        })
    }

    fn frame(&self, i: usize, run0: u64, log0: u64) -> Frame {
        let f = &self.log.frames[i];
        Frame {
            seq: f.seq.unwrap_or(i as u64 + 1),
            t_ns: run0 + f.t_ns.saturating_sub(log0),
            rgb: f.rgb.clone(),
            jpeg: None,
        }
    }

    fn newest(&mut self, now_ns: u64) -> (usize, u64, u64) {
        let (run0, log0) = *self.start.get_or_insert((now_ns, self.log.frames[0].t_ns));
        let t = log0 + now_ns.saturating_sub(run0);
        let i = self
            .log
            .frames
            .partition_point(|f| f.t_ns <= t)
            .saturating_sub(1);
        (i, run0, log0)
    }
}

impl TactileSensor for ReplayTactile {
    fn describe(&self) -> String {
        self.name.clone()
    }

    fn background(&self) -> Option<&RgbImage> {
        self.log.background.as_ref()
    }

    fn pair(&mut self, now_ns: u64, stride: usize) -> Result<Option<(Frame, Frame)>> {
        let (i, run0, log0) = self.newest(now_ns);
        self.served = Some(i);
        let cur = self.frame(i, run0, log0);
        let j = match self.log.source() {
            PairSource::ControlRate => {
                let back = (stride as f64 / 60.0 * 1e9) as u64;
                let want = self.log.frames[i].t_ns.saturating_sub(back);
                self.log
                    .frames
                    .partition_point(|f| f.t_ns <= want)
                    .saturating_sub(1)
            }
            _ => {
                let logged = self.log.frames[i]
                    .seq
                    .and_then(|s| self.logged.get(&s))
                    .and_then(|p| self.log.by_seq.get(p).copied());
                logged.unwrap_or(i.saturating_sub(stride))
            }
        };
        Ok(Some((cur, self.frame(j, run0, log0))))
    }

    /// The stream up to the newest frame served by `pair`.
    fn frames_after(&mut self, after: u64) -> Vec<Frame> {
        let (Some((run0, log0)), Some(served)) = (self.start, self.served) else {
            return Vec::new();
        };
        let mut first = served + 1;
        let seq_of = |k: usize| self.log.frames[k].seq.unwrap_or(k as u64 + 1);
        while first > 0 && seq_of(first - 1) > after {
            first -= 1;
        }
        (first..=served)
            .map(|k| self.frame(k, run0, log0))
            .collect()
    }
}
