//! V4L2 cameras (UVC webcams, a RealSense's RGB node, DIGIT): format negotiation, mmap
//! streaming on a background thread, and the MJPG/YUYV decoders.
//!
//! The ioctls are issued directly through `libc` with the structures of `linux/videodev2.h`
//! mirrored below; the ioctl numbers are derived from the structure sizes exactly as the kernel's
//! `_IOWR` macros do, and the tests pin them to the kernel's values, so a layout mistake shows
//! up without a camera attached.

// Elsewhere only the decoders are live; the device half compiles to a stub.
#![cfg_attr(not(target_os = "linux"), allow(dead_code))]

use super::{Camera, Frame};
use anyhow::{anyhow, bail, Result};
use image::RgbImage;
use std::borrow::Cow;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use super::clock::Clock;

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
// Decoding

/// BT.601 limited range ("studio swing", Y in 16–235, Cb/Cr in 16–240), which is what V4L2
/// YUYV webcams send, in 16.16 fixed point: `R = 1.164(Y−16) + 1.596(V−128)`,
/// `G = 1.164(Y−16) − 0.392(U−128) − 0.813(V−128)`, `B = 1.164(Y−16) + 2.017(U−128)`.
const K_Y: i32 = 76309; // 255/219
const K_RV: i32 = 104597; // 1.402 · 255/224
const K_GU: i32 = 25675; // 0.344136 · 255/224
const K_GV: i32 = 53279; // 0.714136 · 255/224
const K_BU: i32 = 132201; // 1.772 · 255/224

#[inline]
fn clamp_u8(v: i32) -> u8 {
    // Rounds to nearest: the callers add half of 2^16 before the shift.
    (v >> 16).clamp(0, 255) as u8
}

#[inline]
fn yuv_pixel(y: u8, u: u8, v: u8) -> [u8; 3] {
    let c = K_Y * (y as i32 - 16) + (1 << 15);
    let (d, e) = (u as i32 - 128, v as i32 - 128);
    [
        clamp_u8(c + K_RV * e),
        clamp_u8(c - K_GU * d - K_GV * e),
        clamp_u8(c + K_BU * d),
    ]
}

/// Packed YUYV (Y0 U Y1 V per two pixels, rows without padding) to RGB.
pub fn yuyv_to_rgb(data: &[u8], width: u32, height: u32) -> Result<RgbImage> {
    yuyv_to_rgb_strided(data, width, height, width as usize * 2)
}

/// As [`yuyv_to_rgb`] with rows `stride` bytes apart (the driver's `bytesperline`).
pub fn yuyv_to_rgb_strided(
    data: &[u8],
    width: u32,
    height: u32,
    stride: usize,
) -> Result<RgbImage> {
    if width == 0 || height == 0 || width % 2 != 0 {
        bail!("YUYV frame {width}x{height}: the width must be even and the size nonzero");
    }
    let (w, h) = (width as usize, height as usize);
    let row = w * 2;
    if stride < row {
        bail!(
            "YUYV frame {width}x{height}: row stride {stride} is shorter than a row ({row} bytes)"
        );
    }
    let need = stride * (h - 1) + row;
    if data.len() < need {
        bail!(
            "YUYV frame {width}x{height}: {} bytes, need {need} (a truncated frame)",
            data.len()
        );
    }
    let mut out = vec![0u8; w * h * 3];
    for (y, dst) in out.chunks_exact_mut(w * 3).enumerate() {
        let src = &data[y * stride..y * stride + row];
        for (s, d) in src.chunks_exact(4).zip(dst.chunks_exact_mut(6)) {
            d[..3].copy_from_slice(&yuv_pixel(s[0], s[1], s[3]));
            d[3..].copy_from_slice(&yuv_pixel(s[2], s[1], s[3]));
        }
    }
    Ok(RgbImage::from_raw(width, height, out).expect("buffer sized to the image"))
}

/// One MJPG frame to RGB. UVC cameras may leave the Huffman tables out of their frames (the
/// AVI MJPEG convention: the decoder is expected to know the JPEG standard's default tables);
/// those are inserted before decoding.
pub fn mjpg_to_rgb(data: &[u8]) -> Result<RgbImage> {
    let jpeg = with_default_dht(data)?;
    let img = image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg)
        .map_err(|e| anyhow!("MJPG frame ({} bytes): {e}", data.len()))?;
    Ok(img.into_rgb8())
}

/// The frame unchanged if it has a DHT segment before its first scan, else a copy with the
/// standard tables (ITU T.81 Annex K.3) inserted just before the scan.
pub fn with_default_dht(data: &[u8]) -> Result<Cow<'_, [u8]>> {
    if data.len() < 4 || data[0] != 0xFF || data[1] != 0xD8 {
        bail!(
            "MJPG frame ({} bytes): no JPEG start-of-image marker",
            data.len()
        );
    }
    let mut pos = 2;
    while pos + 1 < data.len() {
        if data[pos] != 0xFF {
            // Not at a marker where one must be: leave the diagnosis to the decoder.
            return Ok(Cow::Borrowed(data));
        }
        let marker = data[pos + 1];
        match marker {
            // Fill bytes before a marker.
            0xFF => pos += 1,
            0xC4 => return Ok(Cow::Borrowed(data)),
            0xDA => {
                let mut out = Vec::with_capacity(data.len() + DEFAULT_DHT.len());
                out.extend_from_slice(&data[..pos]);
                out.extend_from_slice(&DEFAULT_DHT);
                out.extend_from_slice(&data[pos..]);
                return Ok(Cow::Owned(out));
            }
            // Markers without a length field.
            0x01 | 0xD0..=0xD8 => pos += 2,
            0xD9 => return Ok(Cow::Borrowed(data)),
            _ => {
                if pos + 3 >= data.len() {
                    break;
                }
                let len = u16::from_be_bytes([data[pos + 2], data[pos + 3]]) as usize;
                pos += 2 + len;
            }
        }
    }
    Ok(Cow::Borrowed(data))
}

/// DHT segment holding the four standard tables: DC luminance (class 0, id 0), AC luminance
/// (1, 0), DC chrominance (0, 1), AC chrominance (1, 1). Each table is 16 code-length counts
/// followed by the symbols.
const DEFAULT_DHT: [u8; 4 + 4 * 17 + 12 + 12 + 162 + 162] = default_dht();

const DC_LUMA_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
const DC_CHROMA_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
const AC_LUMA_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7D];
const AC_LUMA_VALUES: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xA1, 0x08, 0x23, 0x42, 0xB1, 0xC1, 0x15, 0x52, 0xD1, 0xF0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0A, 0x16, 0x17, 0x18, 0x19, 0x1A, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2A, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7,
    0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3, 0xC4, 0xC5,
    0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA, 0xE1, 0xE2,
    0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF1, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];
const AC_CHROMA_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
const AC_CHROMA_VALUES: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xA1, 0xB1, 0xC1, 0x09, 0x23, 0x33, 0x52, 0xF0,
    0x15, 0x62, 0x72, 0xD1, 0x0A, 0x16, 0x24, 0x34, 0xE1, 0x25, 0xF1, 0x17, 0x18, 0x19, 0x1A, 0x26,
    0x27, 0x28, 0x29, 0x2A, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5,
    0xA6, 0xA7, 0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3,
    0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA,
    0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];

const fn default_dht() -> [u8; 4 + 4 * 17 + 12 + 12 + 162 + 162] {
    let mut out = [0u8; 4 + 4 * 17 + 12 + 12 + 162 + 162];
    let len = out.len() - 2;
    out[0] = 0xFF;
    out[1] = 0xC4;
    out[2] = (len >> 8) as u8;
    out[3] = len as u8;
    let mut p = 4;
    let tables: [(u8, &[u8; 16], &[u8]); 4] = [
        (0x00, &DC_LUMA_BITS, &DC_VALUES),
        (0x10, &AC_LUMA_BITS, &AC_LUMA_VALUES),
        (0x01, &DC_CHROMA_BITS, &DC_VALUES),
        (0x11, &AC_CHROMA_BITS, &AC_CHROMA_VALUES),
    ];
    let mut t = 0;
    while t < 4 {
        let (class_id, bits, values) = tables[t];
        out[p] = class_id;
        p += 1;
        let mut i = 0;
        while i < 16 {
            out[p] = bits[i];
            p += 1;
            i += 1;
        }
        let mut i = 0;
        while i < values.len() {
            out[p] = values[i];
            p += 1;
            i += 1;
        }
        t += 1;
    }
    out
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

#[cfg(target_os = "linux")]
mod linux {
    use super::sys::*;
    use super::*;
    use std::ffi::CString;
    use std::io;
    use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
    use std::os::unix::ffi::OsStrExt;
    use std::path::PathBuf;

    /// Buffers the driver fills in turn: enough that the camera never stalls waiting for one
    /// while the newest is being decoded.
    const BUFFERS: u32 = 4;
    /// Frames that may fail to decode in a row (USB glitches corrupt single MJPG frames)
    /// before the stream counts as broken.
    const MAX_BAD_FRAMES: u32 = 30;

    struct Mapping {
        ptr: *mut libc::c_void,
        len: usize,
    }

    /// An open, streaming V4L2 capture device (mmap I/O).
    pub struct V4l2Stream {
        path: PathBuf,
        card: String,
        fd: OwnedFd,
        maps: Vec<Mapping>,
        neg: Negotiated,
        clock: Clock,
        skip_stale: bool,
        bad_frames: u32,
        streaming: bool,
    }

    // The mappings are owned by this value alone and only touched through `&mut self`.
    unsafe impl Send for V4l2Stream {}

    fn xioctl<T>(fd: RawFd, req: u64, arg: &mut T) -> io::Result<()> {
        loop {
            // SAFETY: `arg` is the structure the request expects (sizes are encoded in `req`).
            let r = unsafe { libc::ioctl(fd, req as _, arg as *mut T) };
            if r != -1 {
                return Ok(());
            }
            let e = io::Error::last_os_error();
            if e.raw_os_error() != Some(libc::EINTR) {
                return Err(e);
            }
        }
    }

    fn zeroed<T>() -> T {
        // SAFETY: only used for the plain-integer videodev2 structures below, for which all
        // zero bytes is a valid (and the documented initial) value.
        unsafe { std::mem::zeroed() }
    }

    fn cstr(b: &[u8]) -> String {
        let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
        String::from_utf8_lossy(&b[..end]).into_owned()
    }

    fn monotonic_ns() -> u64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: a valid out-pointer.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    }

    fn errno_msg(e: &io::Error) -> String {
        match e.raw_os_error() {
            Some(libc::ENOENT) | Some(libc::ENODEV) | Some(libc::ENXIO) => "no such device".into(),
            Some(libc::EACCES) | Some(libc::EPERM) => {
                "permission denied (is the user in the `video` group?)".into()
            }
            Some(libc::EBUSY) => "device busy (another program is streaming from it)".into(),
            _ => {
                let s = e.to_string();
                // Drop io::Error's " (os error N)" tail: the sentence says enough.
                s.split(" (os error").next().unwrap_or(&s).to_lowercase()
            }
        }
    }

    impl V4l2Stream {
        /// Open the device, negotiate a format and start streaming.
        pub fn open(
            path: impl AsRef<Path>,
            opts: &V4l2Options,
            clock: Clock,
        ) -> Result<V4l2Stream> {
            let path = path.as_ref().to_path_buf();
            let fail = |msg: String| anyhow!("{}: {msg}", path.display());
            let c = CString::new(path.as_os_str().as_bytes())
                .map_err(|_| fail("invalid path".into()))?;
            // Non-blocking so that DQBUF can drain every finished buffer and report "no more"
            // instead of waiting.
            // SAFETY: a NUL-terminated path.
            let raw = unsafe {
                libc::open(
                    c.as_ptr(),
                    libc::O_RDWR | libc::O_NONBLOCK | libc::O_CLOEXEC,
                )
            };
            if raw < 0 {
                return Err(fail(errno_msg(&io::Error::last_os_error())));
            }
            // SAFETY: a descriptor just opened and owned by nothing else.
            let fd = unsafe { OwnedFd::from_raw_fd(raw) };
            let fdr = fd.as_raw_fd();

            let mut cap: Capability = zeroed();
            if let Err(e) = xioctl(fdr, VIDIOC_QUERYCAP, &mut cap) {
                return Err(match e.raw_os_error() {
                    Some(libc::ENOTTY) | Some(libc::EINVAL) => fail("not a V4L2 device".into()),
                    _ => fail(errno_msg(&e)),
                });
            }
            let caps = if cap.capabilities & CAP_DEVICE_CAPS != 0 {
                cap.device_caps
            } else {
                cap.capabilities
            };
            if caps & CAP_VIDEO_CAPTURE == 0 {
                if caps & CAP_META_CAPTURE != 0 {
                    // UVC cameras expose a metadata node next to the image node.
                    return Err(fail("a metadata node, not a video capture node (the camera's image node is usually the one before it)".into()));
                }
                return Err(fail("not a video capture device".into()));
            }
            if caps & CAP_STREAMING == 0 {
                return Err(fail("does not support streaming I/O".into()));
            }
            let card = cstr(&cap.card);

            let offered = enumerate(fdr);
            let neg = negotiate(fdr, opts, &offered).map_err(fail)?;

            let mut s = V4l2Stream {
                path,
                card,
                fd,
                maps: Vec::new(),
                neg,
                clock,
                skip_stale: false,
                bad_frames: 0,
                streaming: false,
            };
            s.start()
                .map_err(|m| anyhow!("{}: {m}", s.path.display()))?;
            Ok(s)
        }

        fn start(&mut self) -> std::result::Result<(), String> {
            let fd = self.fd.as_raw_fd();
            let mut req: RequestBuffers = zeroed();
            req.count = BUFFERS;
            req.type_ = BUF_TYPE_VIDEO_CAPTURE;
            req.memory = MEMORY_MMAP;
            xioctl(fd, VIDIOC_REQBUFS, &mut req)
                .map_err(|e| format!("cannot allocate buffers: {}", errno_msg(&e)))?;
            if req.count < 2 {
                return Err(format!(
                    "the driver gave {} buffer(s), need at least 2",
                    req.count
                ));
            }
            for i in 0..req.count {
                let mut b: Buffer = zeroed();
                b.index = i;
                b.type_ = BUF_TYPE_VIDEO_CAPTURE;
                b.memory = MEMORY_MMAP;
                xioctl(fd, VIDIOC_QUERYBUF, &mut b)
                    .map_err(|e| format!("cannot query buffer {i}: {}", errno_msg(&e)))?;
                // SAFETY: the offset and length are the driver's for this buffer.
                let ptr = unsafe {
                    libc::mmap(
                        std::ptr::null_mut(),
                        b.length as usize,
                        libc::PROT_READ | libc::PROT_WRITE,
                        libc::MAP_SHARED,
                        fd,
                        b.m.offset as libc::off_t,
                    )
                };
                if ptr == libc::MAP_FAILED {
                    return Err(format!(
                        "cannot map buffer {i}: {}",
                        errno_msg(&io::Error::last_os_error())
                    ));
                }
                self.maps.push(Mapping {
                    ptr,
                    len: b.length as usize,
                });
            }
            for i in 0..req.count {
                self.queue(i)
                    .map_err(|e| format!("cannot queue buffer {i}: {}", errno_msg(&e)))?;
            }
            let mut t = BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
            xioctl(fd, VIDIOC_STREAMON, &mut t)
                .map_err(|e| format!("cannot start streaming: {}", errno_msg(&e)))?;
            self.streaming = true;
            Ok(())
        }

        fn queue(&self, index: u32) -> io::Result<()> {
            let mut b: Buffer = zeroed();
            b.index = index;
            b.type_ = BUF_TYPE_VIDEO_CAPTURE;
            b.memory = MEMORY_MMAP;
            xioctl(self.fd.as_raw_fd(), VIDIOC_QBUF, &mut b)
        }

        pub fn negotiated(&self) -> &Negotiated {
            &self.neg
        }

        /// The driver's name for the device (`card`).
        pub fn card(&self) -> &str {
            &self.card
        }

        /// Decode only the newest of the frames waiting in the driver's queue and hand the
        /// older ones straight back (for consumers that only ever want the newest frame).
        pub fn set_skip_stale(&mut self, on: bool) {
            self.skip_stale = on;
        }

        /// Set a control (`V4L2_CID_*`), e.g. the zoom control that DIGIT uses for its LEDs.
        pub fn set_control(&self, id: u32, value: i32) -> Result<()> {
            let mut c = Control { id, value };
            xioctl(self.fd.as_raw_fd(), VIDIOC_S_CTRL, &mut c).map_err(|e| {
                anyhow!(
                    "{}: cannot set control 0x{id:08x} to {value}: {}",
                    self.path.display(),
                    errno_msg(&e)
                )
            })
        }

        pub fn control(&self, id: u32) -> Result<i32> {
            let mut c = Control { id, value: 0 };
            xioctl(self.fd.as_raw_fd(), VIDIOC_G_CTRL, &mut c).map_err(|e| {
                anyhow!(
                    "{}: cannot read control 0x{id:08x}: {}",
                    self.path.display(),
                    errno_msg(&e)
                )
            })?;
            Ok(c.value)
        }

        fn disconnected(&self) -> anyhow::Error {
            anyhow!("{}: device disconnected", self.path.display())
        }

        fn decode(&self, data: &[u8]) -> Result<RgbImage> {
            match self.neg.format {
                Format::Mjpg => mjpg_to_rgb(data),
                Format::Yuyv => yuyv_to_rgb_strided(
                    data,
                    self.neg.width,
                    self.neg.height,
                    self.neg.bytes_per_line as usize,
                ),
            }
        }
    }

    impl FrameSource for V4l2Stream {
        fn describe(&self) -> String {
            format!(
                "{} ({}): {}",
                self.path.display(),
                self.card,
                self.neg.describe()
            )
        }

        fn grab(&mut self) -> Result<Option<Frame>> {
            let fd = self.fd.as_raw_fd();
            let mut pfd = libc::pollfd {
                fd,
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd.
            let r = unsafe { libc::poll(&mut pfd, 1, 100) };
            if r < 0 {
                let e = io::Error::last_os_error();
                if e.raw_os_error() == Some(libc::EINTR) {
                    return Ok(None);
                }
                bail!("{}: poll failed: {}", self.path.display(), errno_msg(&e));
            }
            if r == 0 {
                return Ok(None);
            }
            let mut newest: Option<Buffer> = None;
            loop {
                let mut b: Buffer = zeroed();
                b.type_ = BUF_TYPE_VIDEO_CAPTURE;
                b.memory = MEMORY_MMAP;
                match xioctl(fd, VIDIOC_DQBUF, &mut b) {
                    Ok(()) => {
                        if b.flags & BUF_FLAG_ERROR != 0 || b.bytesused == 0 {
                            // A frame the driver marks corrupt: give the buffer back unused.
                            self.queue(b.index).map_err(|_| self.disconnected())?;
                            continue;
                        }
                        if let Some(old) = newest.replace(b) {
                            self.queue(old.index).map_err(|_| self.disconnected())?;
                        }
                        if !self.skip_stale {
                            break;
                        }
                    }
                    Err(e) if e.raw_os_error() == Some(libc::EAGAIN) => break,
                    // A queue in error state (the camera was unplugged) answers EIO or ENODEV.
                    Err(e) if matches!(e.raw_os_error(), Some(libc::ENODEV) | Some(libc::EIO)) => {
                        return Err(self.disconnected())
                    }
                    Err(e) => bail!(
                        "{}: cannot dequeue a frame: {}",
                        self.path.display(),
                        errno_msg(&e)
                    ),
                }
            }
            let Some(b) = newest else {
                // Every buffer is queued and the stream is on, so an error condition here
                // means the device went away.
                if pfd.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0 {
                    return Err(self.disconnected());
                }
                return Ok(None);
            };
            let (caller_now, mono_now) = ((self.clock)(), monotonic_ns());
            let buf_mono = (b.flags & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC
                && (b.timestamp.tv_sec > 0 || b.timestamp.tv_usec > 0))
                .then(|| {
                    b.timestamp.tv_sec as u64 * 1_000_000_000 + b.timestamp.tv_usec as u64 * 1_000
                });
            let t_ns = capture_time(caller_now, mono_now, buf_mono);
            let map = &self.maps[b.index as usize];
            // SAFETY: the driver filled `bytesused` bytes of this mapping and will not touch it
            // again until it is queued, which happens after the decode.
            let data = unsafe {
                std::slice::from_raw_parts(
                    map.ptr as *const u8,
                    (b.bytesused as usize).min(map.len),
                )
            };
            let decoded = self.decode(data);
            self.queue(b.index).map_err(|_| self.disconnected())?;
            match decoded {
                Ok(rgb) => {
                    self.bad_frames = 0;
                    Ok(Some(Frame {
                        seq: b.sequence as u64 + 1,
                        t_ns,
                        rgb,
                    }))
                }
                Err(e) => {
                    self.bad_frames += 1;
                    if self.bad_frames >= MAX_BAD_FRAMES {
                        bail!(
                            "{}: {} frames in a row failed to decode ({e})",
                            self.path.display(),
                            self.bad_frames
                        );
                    }
                    Ok(None)
                }
            }
        }
    }

    impl Drop for V4l2Stream {
        fn drop(&mut self) {
            let fd = self.fd.as_raw_fd();
            if self.streaming {
                let mut t = BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
                let _ = xioctl(fd, VIDIOC_STREAMOFF, &mut t);
            }
            for m in self.maps.drain(..) {
                // SAFETY: a mapping made in `start` and not used after this.
                unsafe { libc::munmap(m.ptr, m.len) };
            }
            // The descriptor closes with `fd`, which frees the driver's buffers.
        }
    }

    /// Everything the device offers, for the error message when negotiation fails.
    fn enumerate(fd: RawFd) -> Vec<Offered> {
        let mut out = Vec::new();
        for i in 0.. {
            let mut d: FmtDesc = zeroed();
            d.index = i;
            d.type_ = BUF_TYPE_VIDEO_CAPTURE;
            if xioctl(fd, VIDIOC_ENUM_FMT, &mut d).is_err() {
                break;
            }
            let mut sizes = Vec::new();
            for j in 0.. {
                let mut s: FrmSizeEnum = zeroed();
                s.index = j;
                s.pixel_format = d.pixelformat;
                if xioctl(fd, VIDIOC_ENUM_FRAMESIZES, &mut s).is_err() {
                    break;
                }
                if s.type_ == FRMSIZE_TYPE_DISCRETE {
                    let (w, h) = (s.u[0], s.u[1]);
                    sizes.push(OfferedSize::Discrete {
                        w,
                        h,
                        fps: enumerate_rates(fd, d.pixelformat, w, h),
                    });
                } else {
                    // Continuous/stepwise: min_w, max_w, step_w, min_h, max_h, step_h.
                    sizes.push(OfferedSize::Range {
                        min: (s.u[0], s.u[3]),
                        max: (s.u[1], s.u[4]),
                    });
                    break;
                }
            }
            out.push(Offered {
                fourcc: d.pixelformat,
                sizes,
            });
        }
        out
    }

    fn enumerate_rates(fd: RawFd, fourcc: u32, w: u32, h: u32) -> Vec<f64> {
        let mut fps = Vec::new();
        for k in 0..32 {
            let mut iv: FrmIvalEnum = zeroed();
            iv.index = k;
            iv.pixel_format = fourcc;
            iv.width = w;
            iv.height = h;
            if xioctl(fd, VIDIOC_ENUM_FRAMEINTERVALS, &mut iv).is_err() {
                break;
            }
            if iv.type_ != FRMIVAL_TYPE_DISCRETE {
                // A range: report its fastest end.
                if iv.u[0] > 0 {
                    fps.push(iv.u[1] as f64 / iv.u[0] as f64);
                }
                break;
            }
            if iv.u[0] > 0 {
                fps.push(iv.u[1] as f64 / iv.u[0] as f64);
            }
        }
        fps
    }

    /// Try the preferred format, then the other, at the requested size and rate.
    fn negotiate(
        fd: RawFd,
        opts: &V4l2Options,
        offered: &[Offered],
    ) -> std::result::Result<Negotiated, String> {
        let (w, h, fps) = (opts.width, opts.height, opts.fps);
        let mut size_ok_rate_not = false;
        for format in [opts.prefer, opts.prefer.other()] {
            for &fourcc in format.fourccs() {
                if !offered.iter().any(|o| o.fourcc == fourcc) {
                    continue;
                }
                let mut f: VFormat = zeroed();
                f.type_ = BUF_TYPE_VIDEO_CAPTURE;
                // SAFETY: writing the `pix` member of a zeroed union.
                let pix = unsafe { &mut f.fmt.pix };
                pix.width = w;
                pix.height = h;
                pix.pixelformat = fourcc;
                pix.field = FIELD_ANY;
                if let Err(e) = xioctl(fd, VIDIOC_S_FMT, &mut f) {
                    if e.raw_os_error() == Some(libc::EBUSY) {
                        return Err(errno_msg(&e));
                    }
                    continue;
                }
                // SAFETY: the driver filled `pix` for a video capture format.
                let pix = unsafe { f.fmt.pix };
                if pix.pixelformat != fourcc || pix.width != w || pix.height != h {
                    continue;
                }
                let actual = match set_rate(fd, fps) {
                    Some(a) => a,
                    None => fps as f64,
                };
                if fps > 0 && (actual - fps as f64).abs() > 0.05 * fps as f64 {
                    size_ok_rate_not = true;
                    continue;
                }
                let bytes_per_line = if pix.bytesperline >= w * 2 {
                    pix.bytesperline
                } else {
                    w * 2
                };
                return Ok(Negotiated {
                    format,
                    fourcc,
                    width: w,
                    height: h,
                    bytes_per_line,
                    fps: actual,
                });
            }
        }
        let formats = format!("{}/{}", opts.prefer.name(), opts.prefer.other().name());
        let rate = if size_ok_rate_not {
            format!(" at {fps} fps")
        } else {
            String::new()
        };
        Err(format!(
            "cannot set {w}x{h} {formats}{rate} (offered: {})",
            describe_offered(offered)
        ))
    }

    /// Ask for `fps`; the rate the driver settled on, or None where it cannot set rates.
    fn set_rate(fd: RawFd, fps: u32) -> Option<f64> {
        let mut p: StreamParm = zeroed();
        p.type_ = BUF_TYPE_VIDEO_CAPTURE;
        xioctl(fd, VIDIOC_G_PARM, &mut p).ok()?;
        // SAFETY: the capture member of a capture stream's parameters.
        if unsafe { p.parm.capture.capability } & CAP_TIMEPERFRAME == 0 || fps == 0 {
            return None;
        }
        let mut p: StreamParm = zeroed();
        p.type_ = BUF_TYPE_VIDEO_CAPTURE;
        p.parm.capture.timeperframe = Fract {
            numerator: 1,
            denominator: fps,
        };
        xioctl(fd, VIDIOC_S_PARM, &mut p).ok()?;
        // SAFETY: as above; the driver wrote back what it chose.
        let tpf = unsafe { p.parm.capture.timeperframe };
        (tpf.numerator > 0 && tpf.denominator > 0)
            .then(|| tpf.denominator as f64 / tpf.numerator as f64)
    }
}

/// The subset of `linux/videodev2.h` used here, with the kernel's layouts.
#[cfg(target_os = "linux")]
#[allow(dead_code)]
pub(crate) mod sys {
    use std::mem::size_of;

    // asm-generic ioctl encoding; powerpc, mips and sparc use 3 direction bits and 13 size bits.
    #[cfg(not(any(
        target_arch = "powerpc",
        target_arch = "powerpc64",
        target_arch = "mips",
        target_arch = "mips64",
        target_arch = "sparc",
        target_arch = "sparc64"
    )))]
    mod enc {
        pub const READ: u64 = 2;
        pub const WRITE: u64 = 1;
        pub const DIRSHIFT: u64 = 30;
    }
    #[cfg(any(
        target_arch = "powerpc",
        target_arch = "powerpc64",
        target_arch = "mips",
        target_arch = "mips64",
        target_arch = "sparc",
        target_arch = "sparc64"
    ))]
    mod enc {
        pub const READ: u64 = 2;
        pub const WRITE: u64 = 4;
        pub const DIRSHIFT: u64 = 29;
    }

    const fn ioc(dir: u64, nr: u64, size: usize) -> u64 {
        (dir << enc::DIRSHIFT) | ((size as u64) << 16) | ((b'V' as u64) << 8) | nr
    }
    const fn iowr<T>(nr: u64) -> u64 {
        ioc(enc::READ | enc::WRITE, nr, size_of::<T>())
    }

    pub const VIDIOC_QUERYCAP: u64 = ioc(enc::READ, 0, size_of::<Capability>());
    pub const VIDIOC_ENUM_FMT: u64 = iowr::<FmtDesc>(2);
    pub const VIDIOC_G_FMT: u64 = iowr::<VFormat>(4);
    pub const VIDIOC_S_FMT: u64 = iowr::<VFormat>(5);
    pub const VIDIOC_REQBUFS: u64 = iowr::<RequestBuffers>(8);
    pub const VIDIOC_QUERYBUF: u64 = iowr::<Buffer>(9);
    pub const VIDIOC_QBUF: u64 = iowr::<Buffer>(15);
    pub const VIDIOC_DQBUF: u64 = iowr::<Buffer>(17);
    pub const VIDIOC_STREAMON: u64 = ioc(enc::WRITE, 18, size_of::<libc::c_int>());
    pub const VIDIOC_STREAMOFF: u64 = ioc(enc::WRITE, 19, size_of::<libc::c_int>());
    pub const VIDIOC_G_PARM: u64 = iowr::<StreamParm>(21);
    pub const VIDIOC_S_PARM: u64 = iowr::<StreamParm>(22);
    pub const VIDIOC_G_CTRL: u64 = iowr::<Control>(27);
    pub const VIDIOC_S_CTRL: u64 = iowr::<Control>(28);
    pub const VIDIOC_ENUM_FRAMESIZES: u64 = iowr::<FrmSizeEnum>(74);
    pub const VIDIOC_ENUM_FRAMEINTERVALS: u64 = iowr::<FrmIvalEnum>(75);

    pub const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
    pub const MEMORY_MMAP: u32 = 1;
    pub const FIELD_ANY: u32 = 0;
    pub const CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
    pub const CAP_META_CAPTURE: u32 = 0x0080_0000;
    pub const CAP_STREAMING: u32 = 0x0400_0000;
    pub const CAP_DEVICE_CAPS: u32 = 0x8000_0000;
    pub const CAP_TIMEPERFRAME: u32 = 0x1000;
    pub const BUF_FLAG_ERROR: u32 = 0x0040;
    pub const BUF_FLAG_TIMESTAMP_MASK: u32 = 0xe000;
    pub const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x2000;
    pub const FRMSIZE_TYPE_DISCRETE: u32 = 1;
    pub const FRMIVAL_TYPE_DISCRETE: u32 = 1;

    #[repr(C)]
    pub struct Capability {
        pub driver: [u8; 16],
        pub card: [u8; 32],
        pub bus_info: [u8; 32],
        pub version: u32,
        pub capabilities: u32,
        pub device_caps: u32,
        pub reserved: [u32; 3],
    }

    #[repr(C)]
    pub struct FmtDesc {
        pub index: u32,
        pub type_: u32,
        pub flags: u32,
        pub description: [u8; 32],
        pub pixelformat: u32,
        pub mbus_code: u32,
        pub reserved: [u32; 3],
    }

    #[repr(C)]
    #[derive(Clone, Copy)]
    pub struct PixFormat {
        pub width: u32,
        pub height: u32,
        pub pixelformat: u32,
        pub field: u32,
        pub bytesperline: u32,
        pub sizeimage: u32,
        pub colorspace: u32,
        pub priv_: u32,
        pub flags: u32,
        pub ycbcr_enc: u32,
        pub quantization: u32,
        pub xfer_func: u32,
    }

    /// `struct v4l2_format`: the union is 8-byte aligned in C because one member
    /// (`v4l2_window`) holds pointers, which puts it at offset 8.
    #[repr(C)]
    pub struct VFormat {
        pub type_: u32,
        pub fmt: FormatUnion,
    }

    #[repr(C)]
    pub union FormatUnion {
        pub pix: PixFormat,
        pub raw: [u8; 200],
        _align: [u64; 25],
    }

    #[repr(C)]
    pub struct RequestBuffers {
        pub count: u32,
        pub type_: u32,
        pub memory: u32,
        pub capabilities: u32,
        pub flags: u8,
        pub reserved: [u8; 3],
    }

    #[repr(C)]
    pub struct Timecode {
        pub type_: u32,
        pub flags: u32,
        pub frames: u8,
        pub seconds: u8,
        pub minutes: u8,
        pub hours: u8,
        pub userbits: [u8; 4],
    }

    #[repr(C)]
    pub union BufferM {
        pub offset: u32,
        pub userptr: libc::c_ulong,
        pub planes: *mut libc::c_void,
        pub fd: i32,
    }

    #[repr(C)]
    pub struct Buffer {
        pub index: u32,
        pub type_: u32,
        pub bytesused: u32,
        pub flags: u32,
        pub field: u32,
        pub timestamp: libc::timeval,
        pub timecode: Timecode,
        pub sequence: u32,
        pub memory: u32,
        pub m: BufferM,
        pub length: u32,
        pub reserved2: u32,
        pub request_fd: i32,
    }

    #[repr(C)]
    #[derive(Clone, Copy)]
    pub struct Fract {
        pub numerator: u32,
        pub denominator: u32,
    }

    #[repr(C)]
    #[derive(Clone, Copy)]
    pub struct CaptureParm {
        pub capability: u32,
        pub capturemode: u32,
        pub timeperframe: Fract,
        pub extendedmode: u32,
        pub readbuffers: u32,
        pub reserved: [u32; 4],
    }

    #[repr(C)]
    pub union ParmUnion {
        pub capture: CaptureParm,
        pub raw: [u8; 200],
    }

    #[repr(C)]
    pub struct StreamParm {
        pub type_: u32,
        pub parm: ParmUnion,
    }

    #[repr(C)]
    pub struct Control {
        pub id: u32,
        pub value: i32,
    }

    /// `struct v4l2_frmsizeenum`; `u` is the discrete `{width, height}` or the stepwise
    /// `{min_width, max_width, step_width, min_height, max_height, step_height}`.
    #[repr(C)]
    pub struct FrmSizeEnum {
        pub index: u32,
        pub pixel_format: u32,
        pub type_: u32,
        pub u: [u32; 6],
        pub reserved: [u32; 2],
    }

    /// `struct v4l2_frmivalenum`; `u` is the discrete interval `{numerator, denominator}` or
    /// the stepwise `{min, max, step}` intervals.
    #[repr(C)]
    pub struct FrmIvalEnum {
        pub index: u32,
        pub pixel_format: u32,
        pub width: u32,
        pub height: u32,
        pub type_: u32,
        pub u: [u32; 6],
        pub reserved: [u32; 2],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;
    use std::path::PathBuf;

    fn fixture(name: &str) -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/v4l2")
            .join(name)
    }

    /// The BT.601 limited-range conversion in floating point, as the standard writes it.
    fn reference_pixel(y: u8, u: u8, v: u8) -> [f64; 3] {
        let (y, u, v) = (y as f64 - 16.0, u as f64 - 128.0, v as f64 - 128.0);
        let ky = 255.0 / 219.0;
        let kc = 255.0 / 224.0;
        let (kr, kb) = (0.299, 0.114);
        let kg = 1.0 - kr - kb;
        let r = ky * y + kc * 2.0 * (1.0 - kr) * v;
        let g = ky * y - kc * 2.0 * (1.0 - kb) * kb / kg * u - kc * 2.0 * (1.0 - kr) * kr / kg * v;
        let b = ky * y + kc * 2.0 * (1.0 - kb) * u;
        [r, g, b].map(|c| c.clamp(0.0, 255.0))
    }

    fn reference_yuyv(data: &[u8], w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let i = (y * w * 2 + (x & !1) * 2) as usize;
            let luma = if x % 2 == 0 { data[i] } else { data[i + 2] };
            Rgb(reference_pixel(luma, data[i + 1], data[i + 3]).map(|c| c.round() as u8))
        })
    }

    /// A 32×24 YUYV frame that sweeps luma across x (including the footroom and headroom
    /// outside 16–235) and both chroma channels over their whole range.
    fn synthetic_yuyv() -> Vec<u8> {
        let (w, h) = (32u32, 24u32);
        let mut out = Vec::with_capacity((w * h * 2) as usize);
        for y in 0..h {
            for x in (0..w).step_by(2) {
                let y0 = (x * 255 / (w - 1)) as u8;
                let y1 = ((x + 1) * 255 / (w - 1)) as u8;
                let u = (y * 255 / (h - 1)) as u8;
                let v = (((x / 2) * 37 + y * 11) % 256) as u8;
                out.extend_from_slice(&[y0, u, y1, v]);
            }
        }
        out
    }

    /// A smooth colour pattern (what JPEG reproduces closely) for the MJPG fixture.
    fn synthetic_rgb() -> RgbImage {
        RgbImage::from_fn(32, 24, |x, y| {
            Rgb([
                (40 + x * 5) as u8,
                (60 + y * 6) as u8,
                (200 - x * 2 - y * 2) as u8,
            ])
        })
    }

    fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut pos = 2;
        loop {
            assert_eq!(jpeg[pos], 0xFF);
            let marker = jpeg[pos + 1];
            if marker == 0xDA {
                out.extend_from_slice(&jpeg[pos..]);
                return out;
            }
            let len = u16::from_be_bytes([jpeg[pos + 2], jpeg[pos + 3]]) as usize;
            if marker != 0xC4 {
                out.extend_from_slice(&jpeg[pos..pos + 2 + len]);
            }
            pos += 2 + len;
        }
    }

    /// Rewrites the recorded frames: `cargo test --release --lib io::v4l2::tests::write_fixtures -- --ignored`.
    #[test]
    #[ignore]
    fn write_fixtures() {
        std::fs::create_dir_all(fixture("")).unwrap();
        let yuyv = synthetic_yuyv();
        std::fs::write(fixture("yuyv_32x24.raw"), &yuyv).unwrap();
        reference_yuyv(&yuyv, 32, 24)
            .save(fixture("yuyv_32x24.png"))
            .unwrap();
        let rgb = synthetic_rgb();
        rgb.save(fixture("mjpg_32x24.png")).unwrap();
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&rgb)
            .unwrap();
        std::fs::write(fixture("mjpg_32x24.jpg"), &jpeg).unwrap();
        std::fs::write(fixture("mjpg_32x24_nodht.jpg"), strip_dht(&jpeg)).unwrap();
    }

    #[test]
    fn yuv_kernel_matches_the_reference_everywhere() {
        let mut worst = 0.0f64;
        for y in 0..=255u8 {
            for u in 0..=255u8 {
                for v in 0..=255u8 {
                    let got = yuv_pixel(y, u, v);
                    let want = reference_pixel(y, u, v);
                    for c in 0..3 {
                        worst = worst.max((got[c] as f64 - want[c]).abs());
                    }
                }
            }
        }
        // Rounding alone accounts for 0.5.
        assert!(
            worst <= 0.51,
            "worst deviation from the BT.601 formula: {worst}"
        );
    }

    #[test]
    fn yuyv_fixture_decodes_within_one_level() {
        let data = std::fs::read(fixture("yuyv_32x24.raw")).unwrap();
        assert_eq!(
            data,
            synthetic_yuyv(),
            "the recorded frame is the documented pattern"
        );
        let want = image::open(fixture("yuyv_32x24.png")).unwrap().into_rgb8();
        let got = yuyv_to_rgb(&data, 32, 24).unwrap();
        assert_eq!(got.dimensions(), (32, 24));
        for (g, w) in got.pixels().zip(want.pixels()) {
            for c in 0..3 {
                assert!((g[c] as i32 - w[c] as i32).abs() <= 1, "{g:?} vs {w:?}");
            }
        }
        // Known points: black, white and the clamped extremes.
        assert_eq!(yuv_pixel(16, 128, 128), [0, 0, 0]);
        assert_eq!(yuv_pixel(235, 128, 128), [255, 255, 255]);
        assert_eq!(yuv_pixel(0, 128, 128), [0, 0, 0]);
        assert_eq!(yuv_pixel(255, 128, 128), [255, 255, 255]);
        assert_eq!(yuv_pixel(126, 128, 128), [128, 128, 128]);
    }

    #[test]
    fn yuyv_strided_and_bad_sizes() {
        let data = synthetic_yuyv();
        // The same frame with 8 padding bytes after each row.
        let mut padded = Vec::new();
        for row in data.chunks(64) {
            padded.extend_from_slice(row);
            padded.extend_from_slice(&[0xAA; 8]);
        }
        assert_eq!(
            yuyv_to_rgb_strided(&padded, 32, 24, 72).unwrap(),
            yuyv_to_rgb(&data, 32, 24).unwrap()
        );
        let e = yuyv_to_rgb(&data[..100], 32, 24).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        assert!(yuyv_to_rgb(&data, 31, 24).is_err());
        assert!(yuyv_to_rgb_strided(&data, 32, 24, 10).is_err());
    }

    fn diff_stats(a: &RgbImage, b: &RgbImage) -> (f64, u8) {
        assert_eq!(a.dimensions(), b.dimensions());
        let (mut sum, mut max) = (0u64, 0u8);
        for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
            let d = x.abs_diff(*y);
            sum += d as u64;
            max = max.max(d);
        }
        (sum as f64 / a.as_raw().len() as f64, max)
    }

    #[test]
    fn mjpg_fixture_matches_its_source_within_jpeg_error() {
        let jpeg = std::fs::read(fixture("mjpg_32x24.jpg")).unwrap();
        let want = image::open(fixture("mjpg_32x24.png")).unwrap().into_rgb8();
        assert_eq!(want, synthetic_rgb());
        let got = mjpg_to_rgb(&jpeg).unwrap();
        let (mean, max) = diff_stats(&got, &want);
        assert!(mean < 1.5 && max <= 8, "mean {mean:.2}, max {max}");
        // A frame with its tables is passed through untouched.
        assert!(matches!(with_default_dht(&jpeg).unwrap(), Cow::Borrowed(_)));
    }

    #[test]
    fn mjpg_without_huffman_tables_gets_the_standard_ones() {
        let full = std::fs::read(fixture("mjpg_32x24.jpg")).unwrap();
        let stripped = std::fs::read(fixture("mjpg_32x24_nodht.jpg")).unwrap();
        assert_eq!(stripped, strip_dht(&full));
        assert!(
            !stripped.windows(2).any(|w| w == [0xFF, 0xC4]),
            "the fixture really lacks a DHT segment"
        );
        assert!(
            image::load_from_memory_with_format(&stripped, image::ImageFormat::Jpeg).is_err(),
            "the decoder alone cannot read it"
        );
        let fixed = with_default_dht(&stripped).unwrap();
        assert!(matches!(fixed, Cow::Owned(_)));
        // The encoder used the standard tables, so the repaired frame decodes to the same pixels.
        assert_eq!(mjpg_to_rgb(&stripped).unwrap(), mjpg_to_rgb(&full).unwrap());
    }

    #[test]
    fn default_dht_is_well_formed() {
        let d = &DEFAULT_DHT;
        assert_eq!(&d[..2], &[0xFF, 0xC4]);
        assert_eq!(u16::from_be_bytes([d[2], d[3]]) as usize, d.len() - 2);
        let mut p = 4;
        for class_id in [0x00, 0x10, 0x01, 0x11] {
            assert_eq!(d[p], class_id);
            let n: usize = d[p + 1..p + 17].iter().map(|&b| b as usize).sum();
            p += 17 + n;
        }
        assert_eq!(p, d.len());
    }

    #[test]
    fn mjpg_rejects_non_jpeg() {
        let e = mjpg_to_rgb(b"not a jpeg at all").unwrap_err().to_string();
        assert!(e.contains("start-of-image"), "{e}");
        // A truncated frame gives an error, not a panic.
        let full = std::fs::read(fixture("mjpg_32x24.jpg")).unwrap();
        let _ = mjpg_to_rgb(&full[..full.len() / 2]);
    }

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

    #[cfg(all(
        target_os = "linux",
        target_pointer_width = "64",
        any(
            target_arch = "x86_64",
            target_arch = "aarch64",
            target_arch = "riscv64"
        )
    ))]
    #[test]
    fn ioctl_numbers_and_layouts_match_the_kernel() {
        use std::mem::{offset_of, size_of};
        use sys::*;
        assert_eq!(VIDIOC_QUERYCAP, 0x80685600);
        assert_eq!(VIDIOC_ENUM_FMT, 0xc0405602);
        assert_eq!(VIDIOC_G_FMT, 0xc0d05604);
        assert_eq!(VIDIOC_S_FMT, 0xc0d05605);
        assert_eq!(VIDIOC_REQBUFS, 0xc0145608);
        assert_eq!(VIDIOC_QUERYBUF, 0xc0585609);
        assert_eq!(VIDIOC_QBUF, 0xc058560f);
        assert_eq!(VIDIOC_DQBUF, 0xc0585611);
        assert_eq!(VIDIOC_STREAMON, 0x40045612);
        assert_eq!(VIDIOC_STREAMOFF, 0x40045613);
        assert_eq!(VIDIOC_G_PARM, 0xc0cc5615);
        assert_eq!(VIDIOC_S_PARM, 0xc0cc5616);
        assert_eq!(VIDIOC_G_CTRL, 0xc008561b);
        assert_eq!(VIDIOC_S_CTRL, 0xc008561c);
        assert_eq!(VIDIOC_ENUM_FRAMESIZES, 0xc02c564a);
        assert_eq!(VIDIOC_ENUM_FRAMEINTERVALS, 0xc034564b);
        assert_eq!(offset_of!(VFormat, fmt), 8);
        assert_eq!(offset_of!(Buffer, timestamp), 0x18);
        assert_eq!(offset_of!(Buffer, sequence), 0x38);
        assert_eq!(offset_of!(Buffer, m), 0x40);
        assert_eq!(offset_of!(Buffer, length), 0x48);
        assert_eq!(size_of::<PixFormat>(), 48);
        assert_eq!(size_of::<CaptureParm>(), 40);
        assert_eq!(FOURCC_MJPG, 0x47504a4d);
        assert_eq!(FOURCC_YUYV, 0x56595559);
        assert_eq!(FOURCC_JPEG, 0x4745504a);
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
