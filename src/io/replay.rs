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
                out.push((header.log_time, img.to_rgb8()));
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
        }))
    }
}

/// A tactile sensor playing `/tactile` back, with the background logged at the start.
pub struct ReplayTactile {
    cam: ReplayCamera,
    bg: Option<RgbImage>,
    history: Vec<Frame>,
}

impl ReplayTactile {
    pub fn open(path: &Path) -> Result<Self> {
        let bg = read_images(path, "/tactile/background")?
            .into_iter()
            .next()
            .map(|(_, i)| i);
        Ok(ReplayTactile {
            cam: ReplayCamera::open(path, "/tactile")?,
            bg,
            history: Vec::new(),
        })
    }
}

impl TactileSensor for ReplayTactile {
    fn describe(&self) -> String {
        self.cam.describe()
    }

    fn background(&self) -> Option<&RgbImage> {
        self.bg.as_ref()
    }

    /// The log holds the tactile frame seen at each control step, not the sensor's full stream,
    /// so `t − stride` is the logged frame closest to `stride` sensor frames (at 60 fps) earlier.
    fn pair(&mut self, now_ns: u64, stride: usize) -> Result<Option<(Frame, Frame)>> {
        let Some(cur) = self.cam.latest(now_ns)? else {
            return Ok(None);
        };
        if self.history.last().is_none_or(|f| f.seq != cur.seq) {
            self.history.push(cur.clone());
        }
        let back = (stride as f64 / 60.0 * 1e9) as u64;
        let want = cur.t_ns.saturating_sub(back);
        let prev = self
            .history
            .iter()
            .rev()
            .find(|f| f.t_ns <= want)
            .unwrap_or(&self.history[0])
            .clone();
        Ok(Some((cur, prev)))
    }
}
