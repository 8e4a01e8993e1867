//! DIGIT vision-based tactile sensors: a UVC camera looking at a lit elastomer gel. Found by
//! serial number in the udev database, streamed through [`V4l2Stream`], with a no-contact
//! background taken at start and a ring of recent frames so the policy can see frame `t` next
//! to frame `t − stride`.

use super::v4l2::{
    Capture, Clock, Format, FrameSource, V4l2Options, V4l2Stream, CID_ZOOM_ABSOLUTE,
};
use super::{Frame, TactileSensor};
use anyhow::{anyhow, bail, Result};
use image::RgbImage;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// The streams DIGIT offers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DigitMode {
    /// 320×240 at 60 fps: the sensor's default and the rate contact dynamics need.
    #[default]
    Qvga60,
    Qvga30,
    /// 640×480 at 30 fps.
    Vga30,
    Vga15,
}

impl DigitMode {
    pub fn size(self) -> (u32, u32) {
        match self {
            DigitMode::Qvga60 | DigitMode::Qvga30 => (320, 240),
            DigitMode::Vga30 | DigitMode::Vga15 => (640, 480),
        }
    }

    pub fn fps(self) -> u32 {
        match self {
            DigitMode::Qvga60 => 60,
            DigitMode::Qvga30 | DigitMode::Vga30 => 30,
            DigitMode::Vga15 => 15,
        }
    }
}

/// How a [`Digit`] is started.
#[derive(Clone, Debug, PartialEq)]
pub struct DigitOptions {
    pub mode: DigitMode,
    /// Frames discarded after streaming starts before the background is taken, while the
    /// camera's exposure and white balance settle (15 frames: 0.25 s at 60 fps).
    pub settle_frames: usize,
    /// No-contact frames averaged into the background (averaging removes sensor noise from
    /// every later difference image); 1 takes a single frame.
    pub background_frames: usize,
    /// LED intensity per channel `[r, g, b]`, each 0–15 (firmware 2.00 on; DIGIT takes it
    /// through the zoom control as `r<<8 | g<<4 | b`). None leaves the LEDs as they are.
    pub led: Option<[u8; 3]>,
    /// Rotate frames 90° counter-clockwise to portrait (240×320 in QVGA), the orientation in
    /// which digit-interface's `get_frame` returns them, for policies trained on such data.
    pub portrait: bool,
    /// How long `open` waits for the background frames.
    pub start_timeout: Duration,
    /// A background taken before (`tacfilm digit-background`, `--tactile-bg`): used as it is,
    /// nothing averaged at open. It must have the frames' size.
    pub background: Option<RgbImage>,
}

impl Default for DigitOptions {
    fn default() -> Self {
        DigitOptions {
            mode: DigitMode::Qvga60,
            settle_frames: 15,
            background_frames: 10,
            led: None,
            portrait: false,
            start_timeout: Duration::from_secs(5),
            background: None,
        }
    }
}

/// Frames kept for [`TactileSensor::pair`]: over a second at 60 fps, enough for the largest
/// `frame_stride` a config may ask for.
pub const RING_LEN: usize = crate::checkpoint::config::MAX_FRAME_STRIDE + 1;

/// The last `cap` frames, oldest first.
#[derive(Clone, Debug)]
pub struct FrameRing {
    frames: VecDeque<Frame>,
    cap: usize,
}

impl FrameRing {
    pub fn new(cap: usize) -> FrameRing {
        assert!(cap > 0, "a ring holds at least one frame");
        FrameRing {
            frames: VecDeque::with_capacity(cap),
            cap,
        }
    }

    pub fn push(&mut self, f: Frame) {
        if self.frames.len() == self.cap {
            self.frames.pop_front();
        }
        self.frames.push_back(f);
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn newest(&self) -> Option<&Frame> {
        self.frames.back()
    }

    /// The newest frame and the one `stride` frames before it, or the oldest kept when fewer
    /// frames have arrived (so a policy can start before the ring is full). The stride counts
    /// frames received; `seq` tells where the driver dropped one in between.
    pub fn pair(&self, stride: usize) -> Option<(Frame, Frame)> {
        let cur = self.frames.back()?.clone();
        let prev = self.frames[self.frames.len().saturating_sub(1 + stride)].clone();
        Some((cur, prev))
    }

    /// The frames kept whose `seq` is above `after`, oldest first.
    pub fn after(&self, after: u64) -> Vec<Frame> {
        self.frames
            .iter()
            .filter(|f| f.seq > after)
            .cloned()
            .collect()
    }
}

/// Averages `need` frames after skipping `skip`, with rounding, into the background.
#[derive(Clone, Debug)]
pub struct BackgroundAverager {
    skip: usize,
    need: usize,
    sum: Vec<u32>,
    n: usize,
    size: (u32, u32),
}

impl BackgroundAverager {
    pub fn new(skip: usize, need: usize) -> BackgroundAverager {
        BackgroundAverager {
            skip,
            need: need.max(1),
            sum: Vec::new(),
            n: 0,
            size: (0, 0),
        }
    }

    /// Feed one frame; the background once enough have been averaged.
    pub fn push(&mut self, img: &RgbImage) -> Option<RgbImage> {
        if self.skip > 0 {
            self.skip -= 1;
            return None;
        }
        if self.n == 0 || self.size != img.dimensions() {
            // A size change mid-way (a mode switch) restarts the average.
            self.size = img.dimensions();
            self.sum = vec![0; img.as_raw().len()];
            self.n = 0;
        }
        for (s, &p) in self.sum.iter_mut().zip(img.as_raw()) {
            *s += p as u32;
        }
        self.n += 1;
        if self.n < self.need {
            return None;
        }
        let n = self.n as u32;
        let px: Vec<u8> = self.sum.iter().map(|&s| ((s + n / 2) / n) as u8).collect();
        self.n = 0;
        RgbImage::from_raw(self.size.0, self.size.1, px)
    }
}

// ---------------------------------------------------------------------------------------------
// Finding a DIGIT

/// A DIGIT as the udev database describes it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DigitInfo {
    pub serial: String,
    pub path: PathBuf,
    /// udev's `ID_REVISION` (the firmware version, e.g. `0200`).
    pub revision: Option<String>,
}

/// Connected DIGITs, one per serial (their image node), by device number.
pub fn list_digits() -> Vec<DigitInfo> {
    list_digits_in(Path::new("/sys"), Path::new("/run/udev"))
}

/// As [`list_digits`] over other sysfs and udev roots (`<sys_root>/class/video4linux/videoN/dev`
/// gives `major:minor`, `<udev_root>/data/c<major>:<minor>` the device's `E:KEY=VALUE`
/// properties), so the lookup needs no libudev.
pub fn list_digits_in(sys_root: &Path, udev_root: &Path) -> Vec<DigitInfo> {
    let Ok(dir) = std::fs::read_dir(sys_root.join("class/video4linux")) else {
        return Vec::new();
    };
    let mut nodes: Vec<(u32, String)> = dir
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.strip_prefix("video")
                .and_then(|n| n.parse::<u32>().ok())
                .map(|n| (n, name))
        })
        .collect();
    nodes.sort();
    let mut out: Vec<DigitInfo> = Vec::new();
    for (_, name) in nodes {
        let node = sys_root.join("class/video4linux").join(&name);
        let Ok(dev) = std::fs::read_to_string(node.join("dev")) else {
            continue;
        };
        let Ok(db) =
            std::fs::read_to_string(udev_root.join("data").join(format!("c{}", dev.trim())))
        else {
            continue;
        };
        let prop = |key: &str| {
            db.lines()
                .filter_map(|l| l.strip_prefix("E:"))
                .find_map(|l| l.strip_prefix(key).and_then(|r| r.strip_prefix('=')))
                .map(str::to_string)
        };
        if prop("ID_MODEL").as_deref() != Some("DIGIT") {
            continue;
        }
        let Some(serial) = prop("ID_SERIAL_SHORT") else {
            continue;
        };
        // Newer kernels give each UVC camera a second, metadata-only node with the same
        // properties: keep the image node, known from v4l_id's capabilities or, without
        // those, from being the device's first node.
        let is_capture = match prop("ID_V4L_CAPABILITIES") {
            Some(caps) => caps.contains(":capture:"),
            None => std::fs::read_to_string(node.join("index"))
                .map(|i| i.trim() == "0")
                .unwrap_or(true),
        };
        if !is_capture || out.iter().any(|d| d.serial == serial) {
            continue;
        }
        out.push(DigitInfo {
            serial,
            path: PathBuf::from("/dev").join(&name),
            revision: prop("ID_REVISION"),
        });
    }
    out
}

/// The image node of the DIGIT with this serial (`D20001`, or `digit:D20001`).
pub fn find_digit(serial: &str) -> Result<PathBuf> {
    find_digit_in(serial, Path::new("/sys"), Path::new("/run/udev"))
}

pub fn find_digit_in(serial: &str, sys_root: &Path, udev_root: &Path) -> Result<PathBuf> {
    let serial = serial.strip_prefix("digit:").unwrap_or(serial);
    let all = list_digits_in(sys_root, udev_root);
    if let Some(d) = all.iter().find(|d| d.serial == serial) {
        return Ok(d.path.clone());
    }
    if all.is_empty() {
        bail!("DIGIT {serial} not found (no DIGIT connected)");
    }
    let others: Vec<String> = all
        .iter()
        .map(|d| format!("{} at {}", d.serial, d.path.display()))
        .collect();
    bail!(
        "DIGIT {serial} not found (connected DIGITs: {})",
        others.join(", ")
    )
}

// ---------------------------------------------------------------------------------------------
// The sensor

struct State {
    ring: FrameRing,
    averager: Option<BackgroundAverager>,
    background: Option<RgbImage>,
    frames: u64,
}

/// A streaming DIGIT. Its background is the average of `background_frames` frames taken after
/// `settle_frames` at start, so it must be opened while nothing touches the gel.
pub struct Digit {
    desc: String,
    background: RgbImage,
    shared: Arc<(Mutex<State>, Condvar)>,
    capture: Capture,
}

impl Digit {
    /// `spec` is `digit:<serial>` (looked up in the udev database) or `v4l2:/dev/videoN`.
    pub fn open(spec: &str, opts: &DigitOptions, clock: Clock) -> Result<Digit> {
        let (path, serial) = if let Some(serial) = spec.strip_prefix("digit:") {
            (find_digit(serial)?, Some(serial))
        } else if let Some(p) = spec.strip_prefix("v4l2:") {
            (PathBuf::from(p), None)
        } else {
            bail!("tactile source {spec:?}: expected digit:<serial> or v4l2:/dev/videoN");
        };
        let (width, height) = opts.mode.size();
        let vopts = V4l2Options {
            width,
            height,
            fps: opts.mode.fps(),
            prefer: Format::Mjpg,
        };
        let stream = V4l2Stream::open(&path, &vopts, clock)?;
        if let Some([r, g, b]) = opts.led {
            if r > 15 || g > 15 || b > 15 {
                bail!(
                    "{}: LED intensities are 0-15 per channel, got [{r}, {g}, {b}]",
                    path.display()
                );
            }
            let v = (r as i32) << 8 | (g as i32) << 4 | b as i32;
            stream
                .set_control(CID_ZOOM_ABSOLUTE, v)
                .map_err(|e| anyhow!("{e} (DIGIT's LED intensity)"))?;
        }
        let name = match serial {
            Some(s) => format!("DIGIT {s} ({})", stream.describe()),
            None => format!("DIGIT ({})", stream.describe()),
        };
        Digit::from_source(name, Box::new(stream), opts)
    }

    /// A DIGIT over any frame source (replay, tests). Blocks until the background is taken.
    pub fn from_source(
        desc: String,
        source: Box<dyn FrameSource>,
        opts: &DigitOptions,
    ) -> Result<Digit> {
        let given = opts.background.clone();
        let state = State {
            ring: FrameRing::new(RING_LEN),
            averager: match given {
                Some(_) => None,
                None => Some(BackgroundAverager::new(
                    opts.settle_frames,
                    opts.background_frames,
                )),
            },
            background: None,
            frames: 0,
        };
        let shared = Arc::new((Mutex::new(state), Condvar::new()));
        let sink_shared = shared.clone();
        let portrait = opts.portrait;
        let capture = Capture::spawn(source, move |mut f: Frame| {
            if portrait {
                f.rgb = image::imageops::rotate270(&f.rgb);
                // The delivered JPEG is the landscape frame: the log encodes the rotated one.
                f.jpeg = None;
            }
            let (m, cv) = &*sink_shared;
            let mut s = m.lock().unwrap();
            s.frames += 1;
            if let Some(bg) = s.averager.as_mut().and_then(|a| a.push(&f.rgb)) {
                s.background = Some(bg);
                s.averager = None;
                cv.notify_all();
            }
            s.ring.push(f);
        })?;

        let deadline = Instant::now() + opts.start_timeout;
        let (m, cv) = &*shared;
        let mut s = m.lock().unwrap();
        let background = loop {
            if let Some(bg) = s.background.clone() {
                break bg;
            }
            // A given background: the stream is up once a frame came, and it must match.
            if let (Some(bg), Some(f)) = (&given, s.ring.frames.back()) {
                let (fw, fh) = f.rgb.dimensions();
                if bg.dimensions() != (fw, fh) {
                    bail!(
                        "{desc}: the given background is {}×{}, the sensor's frames {fw}×{fh}",
                        bg.width(),
                        bg.height()
                    );
                }
                break bg.clone();
            }
            if let Some(e) = capture.error() {
                bail!(e);
            }
            let now = Instant::now();
            if now >= deadline {
                bail!(
                    "{desc}: no background within {:.1} s ({} frames arrived, {} needed)",
                    opts.start_timeout.as_secs_f64(),
                    s.frames,
                    opts.settle_frames + opts.background_frames.max(1)
                );
            }
            // Wake periodically as well, to notice a stream that died without a frame.
            s = cv
                .wait_timeout(s, (deadline - now).min(Duration::from_millis(50)))
                .unwrap()
                .0;
        };
        drop(s);
        Ok(Digit {
            desc,
            background,
            shared,
            capture,
        })
    }

    /// Frames received since the start.
    pub fn frames_received(&self) -> u64 {
        self.shared.0.lock().unwrap().frames
    }
}

impl TactileSensor for Digit {
    fn describe(&self) -> String {
        self.desc.clone()
    }

    fn background(&self) -> Option<&RgbImage> {
        Some(&self.background)
    }

    fn pair(&mut self, _now_ns: u64, stride: usize) -> Result<Option<(Frame, Frame)>> {
        if let Some(e) = self.capture.error() {
            bail!(e);
        }
        Ok(self.shared.0.lock().unwrap().ring.pair(stride))
    }

    fn frames_after(&mut self, after: u64) -> Vec<Frame> {
        self.shared.0.lock().unwrap().ring.after(after)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    fn frame(seq: u64) -> Frame {
        Frame {
            seq,
            t_ns: seq * 16_666_667,
            rgb: RgbImage::from_pixel(4, 3, Rgb([seq as u8, 0, 0])),
            jpeg: None,
        }
    }

    #[test]
    fn ring_keeps_the_last_frames_and_clamps_the_stride() {
        let mut ring = FrameRing::new(RING_LEN);
        assert!(ring.pair(0).is_none());
        ring.push(frame(1));
        let (a, b) = ring.pair(5).unwrap();
        assert_eq!((a.seq, b.seq), (1, 1), "a single frame pairs with itself");
        for s in 2..=3 {
            ring.push(frame(s));
        }
        let (a, b) = ring.pair(5).unwrap();
        assert_eq!((a.seq, b.seq), (3, 1), "clamped to the oldest available");
        for s in 4..=100 {
            ring.push(frame(s));
        }
        assert_eq!(ring.len(), RING_LEN);
        assert_eq!(ring.newest().unwrap().seq, 100);
        for (stride, want) in [(0, 100), (1, 99), (4, 96), (63, 37), (64, 37), (1000, 37)] {
            let (a, b) = ring.pair(stride).unwrap();
            assert_eq!((a.seq, b.seq), (100, want), "stride {stride}");
            assert_eq!(b.rgb[(0, 0)][0], want as u8);
        }
    }

    #[test]
    fn background_is_the_rounded_mean_after_settling() {
        let img = |v: u8| RgbImage::from_pixel(2, 2, Rgb([v, v / 2, 255 - v]));
        let mut avg = BackgroundAverager::new(2, 3);
        assert!(avg.push(&img(200)).is_none(), "settling frames are skipped");
        assert!(avg.push(&img(200)).is_none());
        assert!(avg.push(&img(10)).is_none());
        assert!(avg.push(&img(11)).is_none());
        let bg = avg.push(&img(13)).unwrap();
        // (10 + 11 + 13) / 3 = 11.33; (5 + 5 + 6) / 3 = 5.33; (245 + 244 + 242) / 3 = 243.67.
        assert_eq!(bg[(1, 1)].0, [11, 5, 244]);
        let mut one = BackgroundAverager::new(0, 1);
        assert_eq!(one.push(&img(77)).unwrap(), img(77));
        let mut zero = BackgroundAverager::new(0, 0);
        assert!(
            zero.push(&img(5)).is_some(),
            "0 frames means a single frame"
        );
    }

    /// Frames whose red channel is their sequence number, one every `period`; optionally an
    /// error after `fail_after` frames.
    struct FakeDigit {
        next: u64,
        period: Duration,
        fail_after: Option<u64>,
        silent: bool,
    }

    impl FrameSource for FakeDigit {
        fn describe(&self) -> String {
            "fake DIGIT".into()
        }
        fn grab(&mut self) -> Result<Option<Frame>> {
            std::thread::sleep(self.period);
            if self.silent {
                return Ok(None);
            }
            if self.fail_after.is_some_and(|n| self.next >= n) {
                bail!("fake DIGIT: device disconnected");
            }
            self.next += 1;
            Ok(Some(Frame {
                seq: self.next,
                t_ns: self.next * 1_000_000,
                rgb: RgbImage::from_pixel(32, 24, Rgb([self.next as u8, 100, 50])),
                jpeg: None,
            }))
        }
    }

    fn opts() -> DigitOptions {
        DigitOptions {
            settle_frames: 2,
            background_frames: 3,
            start_timeout: Duration::from_secs(5),
            ..DigitOptions::default()
        }
    }

    #[test]
    fn digit_takes_the_background_then_serves_strided_pairs() {
        let src = FakeDigit {
            next: 0,
            period: Duration::from_millis(1),
            fail_after: None,
            silent: false,
        };
        let mut d = Digit::from_source("fake DIGIT".into(), Box::new(src), &opts()).unwrap();
        // Frames 3, 4 and 5 averaged.
        assert_eq!(d.background().unwrap()[(0, 0)].0, [4, 100, 50]);
        let deadline = Instant::now() + Duration::from_secs(5);
        while d.frames_received() < 80 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        let (cur, prev) = d.pair(0, 4).unwrap().unwrap();
        assert_eq!(cur.seq - prev.seq, 4);
        assert_eq!(prev.rgb[(0, 0)][0], prev.seq as u8);
        let (cur, prev) = d.pair(0, 500).unwrap().unwrap();
        assert_eq!(
            cur.seq - prev.seq,
            RING_LEN as u64 - 1,
            "clamped to the ring"
        );
    }

    #[test]
    fn a_stored_background_is_used_as_given_and_must_match_the_frames() {
        let src = || FakeDigit {
            next: 0,
            period: Duration::from_millis(1),
            fail_after: None,
            silent: false,
        };
        let stored = RgbImage::from_pixel(32, 24, Rgb([9, 8, 7]));
        let o = DigitOptions {
            background: Some(stored.clone()),
            ..opts()
        };
        let d = Digit::from_source("fake DIGIT".into(), Box::new(src()), &o).unwrap();
        // Nothing averaged: the stored one, whatever the gel shows now.
        assert_eq!(d.background().unwrap(), &stored);
        let o = DigitOptions {
            background: Some(RgbImage::from_pixel(16, 12, Rgb([9, 8, 7]))),
            ..opts()
        };
        let e = Digit::from_source("fake DIGIT".into(), Box::new(src()), &o)
            .err()
            .expect("a background of another size");
        assert!(e.to_string().contains("16×12"), "{e}");
    }

    #[test]
    fn portrait_rotates_like_digit_interface() {
        let src = FakeDigit {
            next: 0,
            period: Duration::from_millis(1),
            fail_after: None,
            silent: false,
        };
        let o = DigitOptions {
            portrait: true,
            ..opts()
        };
        let mut d = Digit::from_source("fake DIGIT".into(), Box::new(src), &o).unwrap();
        assert_eq!(d.background().unwrap().dimensions(), (24, 32));
        assert_eq!(d.pair(0, 1).unwrap().unwrap().0.rgb.dimensions(), (24, 32));
        // transpose + vertical flip: output (row r, col c) is input (row c, col W−1−r).
        let src = RgbImage::from_fn(4, 3, |x, y| Rgb([x as u8, y as u8, 0]));
        let rot = image::imageops::rotate270(&src);
        for r in 0..4u32 {
            for c in 0..3u32 {
                assert_eq!(rot[(c, r)], src[(3 - r, c)]);
            }
        }
    }

    #[test]
    fn a_failing_or_silent_sensor_errors() {
        let src = FakeDigit {
            next: 0,
            period: Duration::ZERO,
            fail_after: Some(1),
            silent: false,
        };
        let e = Digit::from_source("fake DIGIT".into(), Box::new(src), &opts())
            .err()
            .unwrap();
        assert_eq!(e.to_string(), "fake DIGIT: device disconnected");

        let src = FakeDigit {
            next: 0,
            period: Duration::from_millis(5),
            fail_after: None,
            silent: true,
        };
        let o = DigitOptions {
            start_timeout: Duration::from_millis(200),
            ..opts()
        };
        let e = Digit::from_source("fake DIGIT".into(), Box::new(src), &o)
            .err()
            .unwrap();
        assert_eq!(
            e.to_string(),
            "fake DIGIT: no background within 0.2 s (0 frames arrived, 5 needed)"
        );

        let src = FakeDigit {
            next: 0,
            period: Duration::from_millis(1),
            fail_after: Some(10),
            silent: false,
        };
        let mut d = Digit::from_source("fake DIGIT".into(), Box::new(src), &opts()).unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        let e = loop {
            match d.pair(0, 1) {
                Err(e) => break e.to_string(),
                Ok(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(2)),
                Ok(_) => panic!("no error surfaced"),
            }
        };
        assert_eq!(e, "fake DIGIT: device disconnected");
    }

    /// A sysfs + udev tree as a machine with these nodes would have it.
    struct FakeTree {
        root: PathBuf,
    }

    impl FakeTree {
        fn new(name: &str) -> FakeTree {
            let root =
                std::env::temp_dir().join(format!("tacfilm-digit-{name}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&root);
            std::fs::create_dir_all(root.join("sys/class/video4linux")).unwrap();
            std::fs::create_dir_all(root.join("udev/data")).unwrap();
            FakeTree { root }
        }

        fn node(&self, n: u32, index: u32, props: &[(&str, &str)]) {
            let dir = self.root.join(format!("sys/class/video4linux/video{n}"));
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(dir.join("dev"), format!("81:{n}\n")).unwrap();
            std::fs::write(dir.join("index"), format!("{index}\n")).unwrap();
            let mut db = format!(
                "S:v4l/by-path/pci-0000:00:14.0-usb-0:1:1.0-video-index{index}\nI:1234567\n"
            );
            for (k, v) in props {
                db.push_str(&format!("E:{k}={v}\n"));
            }
            db.push_str("G:uaccess\n");
            std::fs::write(self.root.join(format!("udev/data/c81:{n}")), db).unwrap();
        }

        fn digit(&self, n: u32, index: u32, serial: &str, caps: Option<&str>) {
            let mut props = vec![
                ("ID_VENDOR", "YCB"),
                ("ID_MODEL", "DIGIT"),
                ("ID_REVISION", "0200"),
                ("ID_SERIAL_SHORT", serial),
            ];
            if let Some(c) = caps {
                props.push(("ID_V4L_CAPABILITIES", c));
            }
            self.node(n, index, &props);
        }

        fn find(&self, serial: &str) -> Result<PathBuf> {
            find_digit_in(serial, &self.root.join("sys"), &self.root.join("udev"))
        }
    }

    impl Drop for FakeTree {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.root);
        }
    }

    #[test]
    fn udev_lookup_finds_the_image_node_by_serial() {
        let t = FakeTree::new("found");
        t.node(
            0,
            0,
            &[
                ("ID_MODEL", "HD_Webcam"),
                ("ID_SERIAL_SHORT", "D20001"),
                ("ID_V4L_CAPABILITIES", ":capture:"),
            ],
        );
        t.node(
            1,
            1,
            &[("ID_MODEL", "HD_Webcam"), ("ID_V4L_CAPABILITIES", ":")],
        );
        // D20001's image node and its metadata node; D20002 without v4l_id's capabilities.
        t.digit(2, 0, "D20001", Some(":capture:"));
        t.digit(3, 1, "D20001", Some(":"));
        t.digit(10, 0, "D20002", None);
        t.digit(11, 1, "D20002", None);
        assert_eq!(t.find("D20001").unwrap(), PathBuf::from("/dev/video2"));
        assert_eq!(
            t.find("digit:D20002").unwrap(),
            PathBuf::from("/dev/video10")
        );
        let all = list_digits_in(&t.root.join("sys"), &t.root.join("udev"));
        assert_eq!(all.len(), 2);
        assert_eq!(
            all[0],
            DigitInfo {
                serial: "D20001".into(),
                path: "/dev/video2".into(),
                revision: Some("0200".into())
            }
        );
    }

    #[test]
    fn udev_lookup_lists_the_others_when_not_found() {
        let t = FakeTree::new("others");
        t.digit(4, 0, "D20003", Some(":capture:"));
        t.digit(2, 0, "D20002", Some(":capture:"));
        t.digit(3, 1, "D20002", Some(":"));
        let e = t.find("D20001").unwrap_err().to_string();
        assert_eq!(e, "DIGIT D20001 not found (connected DIGITs: D20002 at /dev/video2, D20003 at /dev/video4)");
    }

    #[test]
    fn udev_lookup_with_no_digit() {
        let t = FakeTree::new("none");
        t.node(
            0,
            0,
            &[("ID_MODEL", "HD_Webcam"), ("ID_SERIAL_SHORT", "SN1")],
        );
        assert_eq!(
            t.find("D20001").unwrap_err().to_string(),
            "DIGIT D20001 not found (no DIGIT connected)"
        );
        // No video4linux class at all (a machine without cameras or without sysfs).
        let e = find_digit_in("D20001", &t.root.join("nowhere"), &t.root.join("udev"))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "DIGIT D20001 not found (no DIGIT connected)");
    }

    #[test]
    fn bad_specs_are_rejected() {
        let clk: Clock = Arc::new(|| 0);
        let e = Digit::open("D20001", &DigitOptions::default(), clk.clone())
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("expected digit:<serial> or v4l2:/dev/videoN"),
            "{e}"
        );
        let e = Digit::open(
            "v4l2:/dev/video-tacfilm-absent",
            &DigitOptions::default(),
            clk,
        )
        .err()
        .unwrap()
        .to_string();
        assert_eq!(e, "/dev/video-tacfilm-absent: no such device");
    }

    #[test]
    fn modes() {
        assert_eq!(
            (DigitMode::default().size(), DigitMode::default().fps()),
            ((320, 240), 60)
        );
        assert_eq!(
            (DigitMode::Vga30.size(), DigitMode::Vga30.fps()),
            ((640, 480), 30)
        );
    }

    /// `DIGIT_SERIAL=D20001 cargo test --release --lib io::digit::tests::hardware -- --ignored`
    /// (or the first DIGIT found), with nothing touching the gel.
    #[test]
    #[ignore]
    fn hardware_digit_streams() {
        let serial = match std::env::var("DIGIT_SERIAL") {
            Ok(s) => s,
            Err(_) => match list_digits().first() {
                Some(d) => d.serial.clone(),
                None => {
                    eprintln!("no DIGIT connected; skipping");
                    return;
                }
            },
        };
        let t0 = Instant::now();
        let clk: Clock = Arc::new(move || t0.elapsed().as_nanos() as u64);
        let mut d = Digit::open(&format!("digit:{serial}"), &DigitOptions::default(), clk).unwrap();
        eprintln!("{}", d.describe());
        assert_eq!(d.background().unwrap().dimensions(), (320, 240));
        std::thread::sleep(Duration::from_millis(500));
        let (cur, prev) = d.pair(0, 5).unwrap().unwrap();
        assert!(cur.seq > prev.seq && cur.t_ns > prev.t_ns);
        // About 5 frame periods at 60 fps apart (seq counts the driver's frames, drops included).
        let dt = (cur.t_ns - prev.t_ns) as f64 / 1e6;
        if cur.seq - prev.seq == 5 {
            assert!((50.0..150.0).contains(&dt), "{dt} ms for 5 frames");
        }
        assert!(d.frames_received() > 20);
    }
}
