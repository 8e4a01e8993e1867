//! V4L2 cameras (UVC webcams, a RealSense's RGB node, DIGIT): format negotiation, mmap
//! streaming on a background thread, and the MJPG/YUYV decoders.
//!
//! The ioctls are issued directly through `libc` with the structures of `linux/videodev2.h`
//! mirrored in `sys`; the ioctl numbers are derived from the structure sizes exactly as the
//! kernel's `_IOWR` macros do, and the tests pin them to the kernel's values, so a layout
//! mistake shows up without a camera attached.
//!
//! The decoders are in `decode` and the device with its ioctls in `linux`; this file holds the
//! public types, the capture thread and the camera built on it.

// Elsewhere only the decoders are live; the device half compiles to a stub.
#![cfg_attr(not(target_os = "linux"), allow(dead_code))]

mod decode;
#[cfg(target_os = "linux")]
mod linux;
#[cfg(target_os = "linux")]
#[allow(dead_code)]
pub(crate) mod sys;

use super::{Camera, Frame};
use anyhow::{anyhow, bail, Result};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use super::clock::Clock;
pub use decode::{mjpg_to_rgb, with_default_dht, yuyv_to_rgb, yuyv_to_rgb_strided};

/// The pixel formats this driver decodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// Motion JPEG: what UVC cameras offer at their larger sizes and higher rates (USB 2.0
    /// cannot carry uncompressed 640×480 at 60 fps).
    Mjpg,
    /// Packed 4:2:2 YUV, uncompressed: no decode cost and no compression artefacts.
    Yuyv,
}

impl Format {
    pub fn name(self) -> &'static str {
        match self {
            Format::Mjpg => "MJPG",
            Format::Yuyv => "YUYV",
        }
    }

    fn other(self) -> Format {
        match self {
            Format::Mjpg => Format::Yuyv,
            Format::Yuyv => Format::Mjpg,
        }
    }

    /// The fourccs that carry this format. A few cameras label their JPEG stream `JPEG`
    /// rather than `MJPG`; the payload is the same.
    fn fourccs(self) -> &'static [u32] {
        match self {
            Format::Mjpg => &[FOURCC_MJPG, FOURCC_JPEG],
            Format::Yuyv => &[FOURCC_YUYV],
        }
    }
}

/// `V4L2_CID_ZOOM_ABSOLUTE` (`V4L2_CID_CAMERA_CLASS_BASE + 13`).
pub const CID_ZOOM_ABSOLUTE: u32 = 0x009a_090d;

pub const FOURCC_MJPG: u32 = fourcc(b"MJPG");
pub const FOURCC_JPEG: u32 = fourcc(b"JPEG");
pub const FOURCC_YUYV: u32 = fourcc(b"YUYV");

const fn fourcc(c: &[u8; 4]) -> u32 {
    (c[0] as u32) | (c[1] as u32) << 8 | (c[2] as u32) << 16 | (c[3] as u32) << 24
}

/// A fourcc as its four characters (non-printable bytes as `?`).
pub fn fourcc_str(f: u32) -> String {
    f.to_le_bytes()
        .iter()
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                b as char
            } else {
                '?'
            }
        })
        .collect::<String>()
        .trim_end()
        .to_string()
}

/// What to ask the camera for. The size must be offered exactly; the frame rate may differ by
/// up to 5 % (UVC cameras report NTSC-style rates such as 29.97 fps).
#[derive(Clone, Debug, PartialEq)]
pub struct V4l2Options {
    pub width: u32,
    pub height: u32,
    pub fps: u32,
    /// Tried first; the other format is the fallback.
    pub prefer: Format,
}

impl Default for V4l2Options {
    fn default() -> Self {
        V4l2Options {
            width: 640,
            height: 480,
            fps: 30,
            prefer: Format::Mjpg,
        }
    }
}

/// What the camera agreed to.
#[derive(Clone, Debug, PartialEq)]
pub struct Negotiated {
    pub format: Format,
    pub fourcc: u32,
    pub width: u32,
    pub height: u32,
    /// Bytes per row of a YUYV frame (drivers may pad rows).
    pub bytes_per_line: u32,
    /// The frame rate the driver reports (the requested one where it cannot set rates).
    pub fps: f64,
}

impl Negotiated {
    pub fn describe(&self) -> String {
        format!(
            "{}x{} {} at {} fps",
            self.width,
            self.height,
            fourcc_str(self.fourcc),
            fmt_fps(self.fps)
        )
    }
}

fn fmt_fps(f: f64) -> String {
    if (f - f.round()).abs() < 0.01 {
        format!("{}", f.round() as i64)
    } else {
        format!("{f:.2}")
    }
}

// ---------------------------------------------------------------------------------------------
// Capture thread

/// A stream of frames for a [`Capture`] thread: a V4L2 device, or a fake in tests.
pub trait FrameSource: Send {
    fn describe(&self) -> String;
    /// Wait up to about 100 ms for the next frame; `Ok(None)` when none came, so the capture
    /// thread can notice it is asked to stop. An error ends the stream.
    fn grab(&mut self) -> Result<Option<Frame>>;
}

/// A thread that pulls frames from a source and hands each to a sink, so that reading a sensor
/// never blocks the control loop. Dropping it stops the thread and closes the source.
pub struct Capture {
    name: String,
    stop: Arc<AtomicBool>,
    error: Arc<Mutex<Option<String>>>,
    handle: Option<JoinHandle<()>>,
}

impl Capture {
    pub fn spawn(
        mut source: Box<dyn FrameSource>,
        mut sink: impl FnMut(Frame) + Send + 'static,
    ) -> Result<Capture> {
        let name = source.describe();
        let stop = Arc::new(AtomicBool::new(false));
        let error = Arc::new(Mutex::new(None));
        let (stop2, error2) = (stop.clone(), error.clone());
        let handle = std::thread::Builder::new()
            .name("capture".into())
            .spawn(move || {
                while !stop2.load(Ordering::Relaxed) {
                    match source.grab() {
                        Ok(Some(f)) => sink(f),
                        Ok(None) => {}
                        Err(e) => {
                            *error2.lock().unwrap() = Some(e.to_string());
                            break;
                        }
                    }
                }
            })
            .map_err(|e| anyhow!("{name}: cannot start the capture thread: {e}"))?;
        Ok(Capture {
            name,
            stop,
            error,
            handle: Some(handle),
        })
    }

    /// Why the stream ended, if it did.
    pub fn error(&self) -> Option<String> {
        if let Some(e) = self.error.lock().unwrap().clone() {
            return Some(e);
        }
        match &self.handle {
            Some(h) if h.is_finished() => Some(format!("{}: capture stopped", self.name)),
            _ => None,
        }
    }
}

impl Drop for Capture {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Maps the driver's capture timestamp (CLOCK_MONOTONIC, taken when the frame started to
/// arrive) onto the caller's clock, so that queueing and decoding delay do not make a frame
/// look newer than it is. Falls back to the dequeue time when the driver gives no usable stamp.
pub(crate) fn capture_time(caller_now: u64, mono_now: u64, buf_mono: Option<u64>) -> u64 {
    match buf_mono {
        Some(t) if t <= mono_now && mono_now - t < 1_000_000_000 => {
            caller_now.saturating_sub(mono_now - t)
        }
        _ => caller_now,
    }
}

// ---------------------------------------------------------------------------------------------
// The camera

/// A V4L2 camera whose capture thread keeps only the newest frame: [`Camera::latest`] never
/// waits for the device and never returns a frame that sat in a queue while a newer one existed.
/// A frame's `t_ns` is its capture time on the clock given to [`V4l2Camera::open`]; `seq` is the
/// driver's frame counter plus one, so gaps show frames the driver dropped or that were skipped
/// because a newer one was already waiting.
pub struct V4l2Camera {
    desc: String,
    newest: Arc<Mutex<Option<Arc<Frame>>>>,
    capture: Capture,
}

impl V4l2Camera {
    /// Open `/dev/videoN`, negotiate the format (see [`V4l2Options`]) and start streaming.
    pub fn open(path: impl AsRef<Path>, opts: &V4l2Options, clock: Clock) -> Result<V4l2Camera> {
        let mut stream = V4l2Stream::open(path, opts, clock)?;
        stream.set_skip_stale(true);
        V4l2Camera::from_source(Box::new(stream))
    }

    /// A camera over any frame source (replay, tests).
    pub fn from_source(source: Box<dyn FrameSource>) -> Result<V4l2Camera> {
        let desc = source.describe();
        let newest: Arc<Mutex<Option<Arc<Frame>>>> = Arc::new(Mutex::new(None));
        let slot = newest.clone();
        let capture = Capture::spawn(source, move |f| *slot.lock().unwrap() = Some(Arc::new(f)))?;
        Ok(V4l2Camera {
            desc,
            newest,
            capture,
        })
    }

    /// Block until a frame has arrived (start-up only: the control loop uses `latest`).
    pub fn wait_for_frame(&self, timeout: Duration) -> Result<Frame> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(f) = self.newest.lock().unwrap().clone() {
                return Ok((*f).clone());
            }
            if let Some(e) = self.capture.error() {
                bail!(e);
            }
            if Instant::now() >= deadline {
                bail!(
                    "{}: no frame within {:.1} s",
                    self.desc,
                    timeout.as_secs_f64()
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Camera for V4l2Camera {
    fn describe(&self) -> String {
        self.desc.clone()
    }

    fn latest(&mut self, _now_ns: u64) -> Result<Option<Frame>> {
        if let Some(e) = self.capture.error() {
            bail!(e);
        }
        // Clone the Arc under the lock and the image outside it, so the capture thread is
        // never held up by the copy.
        let f = self.newest.lock().unwrap().clone();
        Ok(f.map(|f| (*f).clone()))
    }
}

// ---------------------------------------------------------------------------------------------
// The device

/// One formats' sizes, as the device enumerates them (for error messages).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Offered {
    pub fourcc: u32,
    pub sizes: Vec<OfferedSize>,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) enum OfferedSize {
    Discrete { w: u32, h: u32, fps: Vec<f64> },
    Range { min: (u32, u32), max: (u32, u32) },
}

/// `MJPG 1280x720@30, 640x480@30/15; YUYV 640x480@30`.
pub(crate) fn describe_offered(offered: &[Offered]) -> String {
    if offered.is_empty() {
        return "no formats".into();
    }
    offered
        .iter()
        .map(|o| {
            let sizes: Vec<String> = o
                .sizes
                .iter()
                .map(|s| match s {
                    OfferedSize::Discrete { w, h, fps } if fps.is_empty() => format!("{w}x{h}"),
                    OfferedSize::Discrete { w, h, fps } => {
                        format!(
                            "{w}x{h}@{}",
                            fps.iter()
                                .map(|f| fmt_fps(*f))
                                .collect::<Vec<_>>()
                                .join("/")
                        )
                    }
                    OfferedSize::Range { min, max } => {
                        format!("{}x{}-{}x{}", min.0, min.1, max.0, max.1)
                    }
                })
                .collect();
            if sizes.is_empty() {
                fourcc_str(o.fourcc)
            } else {
                format!("{} {}", fourcc_str(o.fourcc), sizes.join(", "))
            }
        })
        .collect::<Vec<_>>()
        .join("; ")
}

#[cfg(target_os = "linux")]
pub use linux::V4l2Stream;

#[cfg(not(target_os = "linux"))]
pub use other::V4l2Stream;

#[cfg(not(target_os = "linux"))]
mod other {
    use super::*;

    /// V4L2 exists only on Linux; elsewhere opening fails with a clear message.
    pub struct V4l2Stream {
        never: std::convert::Infallible,
    }

    impl V4l2Stream {
        pub fn open(
            path: impl AsRef<Path>,
            _opts: &V4l2Options,
            _clock: Clock,
        ) -> Result<V4l2Stream> {
            bail!("{}: V4L2 capture needs Linux", path.as_ref().display())
        }
        pub fn negotiated(&self) -> &Negotiated {
            match self.never {}
        }
        pub fn set_skip_stale(&mut self, _on: bool) {}
        pub fn set_control(&self, _id: u32, _value: i32) -> Result<()> {
            match self.never {}
        }
    }

    impl FrameSource for V4l2Stream {
        fn describe(&self) -> String {
            match self.never {}
        }
        fn grab(&mut self) -> Result<Option<Frame>> {
            match self.never {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgb, RgbImage};

    fn clock() -> Clock {
        let t0 = Instant::now();
        Arc::new(move || t0.elapsed().as_nanos() as u64)
    }

    #[test]
    fn missing_device_is_one_line_naming_it() {
        let path = "/dev/video-tacfilm-absent";
        let e = V4l2Camera::open(path, &V4l2Options::default(), clock())
            .err()
            .unwrap();
        assert_eq!(format!("{e:#}"), format!("{path}: no such device"));
        for n in [7, 63, 255] {
            let p = format!("/dev/video{n}");
            if !Path::new(&p).exists() {
                let e = V4l2Camera::open(&p, &V4l2Options::default(), clock())
                    .err()
                    .unwrap();
                assert_eq!(format!("{e:#}"), format!("{p}: no such device"));
            }
        }
    }

    #[test]
    fn a_file_that_is_no_camera_is_one_line() {
        let e = V4l2Camera::open("/dev/null", &V4l2Options::default(), clock())
            .err()
            .unwrap();
        assert_eq!(format!("{e:#}"), "/dev/null: not a V4L2 device");
    }

    #[test]
    fn offered_formats_read_as_one_line() {
        let offered = vec![
            Offered {
                fourcc: FOURCC_MJPG,
                sizes: vec![
                    OfferedSize::Discrete {
                        w: 1280,
                        h: 720,
                        fps: vec![30.0],
                    },
                    OfferedSize::Discrete {
                        w: 640,
                        h: 480,
                        fps: vec![30.0, 15.0],
                    },
                ],
            },
            Offered {
                fourcc: FOURCC_YUYV,
                sizes: vec![OfferedSize::Discrete {
                    w: 640,
                    h: 480,
                    fps: vec![29.97],
                }],
            },
            Offered {
                fourcc: fourcc(b"GREY"),
                sizes: vec![OfferedSize::Range {
                    min: (16, 16),
                    max: (1920, 1080),
                }],
            },
        ];
        assert_eq!(
            describe_offered(&offered),
            "MJPG 1280x720@30, 640x480@30/15; YUYV 640x480@29.97; GREY 16x16-1920x1080"
        );
        assert_eq!(describe_offered(&[]), "no formats");
        assert_eq!(fourcc_str(FOURCC_YUYV), "YUYV");
        assert_eq!(fourcc_str(fourcc(b"Y8  ")), "Y8");
    }

    #[test]
    fn capture_time_is_the_driver_stamp_on_the_callers_clock() {
        // Dequeued 3 ms after the driver stamped it: the frame is 3 ms older than "now".
        assert_eq!(
            capture_time(10_000_000, 5_000_000_000, Some(4_997_000_000)),
            7_000_000
        );
        // No stamp, a stamp from the future or an implausibly old one: the dequeue time.
        assert_eq!(capture_time(10_000_000, 5_000_000_000, None), 10_000_000);
        assert_eq!(
            capture_time(10_000_000, 5_000_000_000, Some(5_000_000_001)),
            10_000_000
        );
        assert_eq!(
            capture_time(10_000_000, 5_000_000_000, Some(1_000_000_000)),
            10_000_000
        );
        // Never before the caller's epoch.
        assert_eq!(capture_time(1_000, 5_000_000_000, Some(4_999_000_000)), 0);
    }

    /// Produces `total` frames as fast as asked, then nothing; optionally fails after them.
    struct FakeSource {
        next: u64,
        total: u64,
        fail_after: bool,
        period: Duration,
    }

    impl FrameSource for FakeSource {
        fn describe(&self) -> String {
            "fake camera".into()
        }
        fn grab(&mut self) -> Result<Option<Frame>> {
            if self.next >= self.total {
                if self.fail_after {
                    bail!("fake camera: device disconnected");
                }
                std::thread::sleep(Duration::from_millis(5));
                return Ok(None);
            }
            std::thread::sleep(self.period);
            self.next += 1;
            Ok(Some(Frame {
                seq: self.next,
                t_ns: self.next * 1000,
                rgb: RgbImage::from_pixel(4, 3, Rgb([self.next as u8, 0, 0])),
                jpeg: None,
            }))
        }
    }

    #[test]
    fn latest_serves_only_the_newest_frame_without_blocking() {
        let src = FakeSource {
            next: 0,
            total: 200,
            fail_after: false,
            period: Duration::from_micros(200),
        };
        let mut cam = V4l2Camera::from_source(Box::new(src)).unwrap();
        let first = cam.wait_for_frame(Duration::from_secs(5)).unwrap();
        assert!(first.seq >= 1);
        let mut last_seq = 0;
        let deadline = Instant::now() + Duration::from_secs(5);
        while last_seq < 200 && Instant::now() < deadline {
            let t = Instant::now();
            let f = cam.latest(0).unwrap().unwrap();
            assert!(
                t.elapsed() < Duration::from_millis(250),
                "latest() must not wait for the device"
            );
            assert!(
                f.seq >= last_seq,
                "never an older frame than the one served before"
            );
            assert_eq!(f.rgb[(0, 0)][0], f.seq as u8);
            last_seq = f.seq;
            std::thread::sleep(Duration::from_millis(3));
        }
        // Polled every 3 ms while frames came every 0.2 ms: most were superseded unseen, and
        // the one left is the last.
        assert_eq!(last_seq, 200);
        assert_eq!(cam.latest(0).unwrap().unwrap().seq, 200);
    }

    #[test]
    fn a_dead_stream_turns_into_an_error() {
        let src = FakeSource {
            next: 0,
            total: 3,
            fail_after: true,
            period: Duration::ZERO,
        };
        let mut cam = V4l2Camera::from_source(Box::new(src)).unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        let err = loop {
            match cam.latest(0) {
                Err(e) => break e.to_string(),
                Ok(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(2)),
                Ok(_) => panic!("no error surfaced"),
            }
        };
        assert_eq!(err, "fake camera: device disconnected");
    }

    /// `cargo test --release --lib io::v4l2::tests::hardware -- --ignored` with a camera on
    /// /dev/video0 (or V4L2_TEST_DEVICE).
    #[test]
    #[ignore]
    fn hardware_camera_streams() {
        let path = std::env::var("V4L2_TEST_DEVICE").unwrap_or_else(|_| "/dev/video0".into());
        if !Path::new(&path).exists() {
            eprintln!("{path} not present; skipping");
            return;
        }
        let clk = clock();
        let mut cam = V4l2Camera::open(&path, &V4l2Options::default(), clk.clone()).unwrap();
        eprintln!("{}", cam.describe());
        let f0 = cam.wait_for_frame(Duration::from_secs(5)).unwrap();
        assert_eq!(f0.rgb.dimensions(), (640, 480));
        std::thread::sleep(Duration::from_millis(500));
        let now = clk();
        let f1 = cam.latest(now).unwrap().unwrap();
        assert!(f1.seq > f0.seq, "frames keep coming");
        assert!(
            f1.t_ns <= clk() && now - f1.t_ns.min(now) < 200_000_000,
            "fresh and stamped on our clock"
        );
    }
}
