//! Sources that replay a recorded episode log: camera and tactile frames from their
//! `foxglove.CompressedImage` topics, on the run's clock.

use super::{Camera, Frame, TactileSensor};
use anyhow::{anyhow, bail, Context, Result};
use base64::Engine as _;
use image::RgbImage;
use mcap::read::{ChunkFlattener, Options};
use mcap::records::Record;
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

/// [`read_images`] with each message's `sequence` field.
pub fn read_image_stream(path: &Path, topic: &str) -> Result<Vec<LoggedImage>> {
    let buf = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    if !buf.starts_with(mcap::MAGIC) {
        bail!("{}: not an MCAP file", path.display());
    }
    let mut channels: HashMap<u16, String> = HashMap::new();
    let mut out = Vec::new();
    for rec in ChunkFlattener::new_with_options(&buf, Options::IgnoreEndMagic.into())? {
        let Ok(rec) = rec else { break };
        match rec {
            Record::Channel(c) => {
                channels.insert(c.id, c.topic.clone());
            }
            Record::Message { header, data }
                if channels.get(&header.channel_id).is_some_and(|t| t == topic) =>
            {
                let v: serde_json::Value = serde_json::from_slice(&data)
                    .with_context(|| format!("{}: image on {topic} is not JSON", path.display()))?;
                let b64 = v["data"]
                    .as_str()
                    .ok_or_else(|| anyhow!("{}: image on {topic} has no data", path.display()))?;
                let bytes = base64::engine::general_purpose::STANDARD
                    .decode(b64)
                    .with_context(|| {
                        format!("{}: image on {topic} is not base64", path.display())
                    })?;
                let img = image::load_from_memory(&bytes)
                    .with_context(|| format!("{}: undecodable image on {topic}", path.display()))?;
                out.push(LoggedImage {
                    t_ns: header.log_time,
                    seq: v["sequence"].as_u64(),
                    rgb: img.to_rgb8(),
                });
            }
            _ => {}
        }
    }
    Ok(out)
}

/// Every image message on each topic, without decoding: topic -> `(log time, sequence)` in
/// log order (for checking a dataset).
pub fn read_image_index(path: &Path) -> Result<HashMap<String, Vec<(u64, Option<u64>)>>> {
    let buf = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    if !buf.starts_with(mcap::MAGIC) {
        bail!("{}: not an MCAP file", path.display());
    }
    let mut channels: HashMap<u16, (String, bool)> = HashMap::new();
    let mut schemas: HashMap<u16, String> = HashMap::new();
    let mut out: HashMap<String, Vec<(u64, Option<u64>)>> = HashMap::new();
    #[derive(serde::Deserialize)]
    struct Seq {
        sequence: Option<u64>,
    }
    for rec in ChunkFlattener::new_with_options(&buf, Options::IgnoreEndMagic.into())? {
        let Ok(rec) = rec else { break };
        match rec {
            Record::Schema { header, .. } => {
                schemas.insert(header.id, header.name.clone());
            }
            Record::Channel(c) => {
                let image = schemas
                    .get(&c.schema_id)
                    .is_some_and(|n| n == "foxglove.CompressedImage");
                channels.insert(c.id, (c.topic.clone(), image));
            }
            Record::Message { header, data } => {
                if let Some((topic, true)) = channels.get(&header.channel_id) {
                    let seq = serde_json::from_slice::<Seq>(&data)
                        .ok()
                        .and_then(|s| s.sequence);
                    out.entry(topic.clone())
                        .or_default()
                        .push((header.log_time, seq));
                }
            }
            _ => {}
        }
    }
    Ok(out)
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
        let frames = read_image_stream(path, crate::log::topics::TACTILE)?;
        let background = read_images(path, "/tactile/background")?
            .into_iter()
            .next()
            .map(|(_, i)| i);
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
