//! The device itself (Linux only): opening the node, format negotiation, the mmap buffers
//! and the ioctls that queue and dequeue them.

use super::sys::*;
use super::*;
use image::RgbImage;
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
    pub fn open(path: impl AsRef<Path>, opts: &V4l2Options, clock: Clock) -> Result<V4l2Stream> {
        let path = path.as_ref().to_path_buf();
        let fail = |msg: String| anyhow!("{}: {msg}", path.display());
        let c =
            CString::new(path.as_os_str().as_bytes()).map_err(|_| fail("invalid path".into()))?;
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

    /// The frame's RGB and, for MJPG, the JPEG it was decoded from (with the standard Huffman
    /// tables inserted where the camera left them out), for the log to keep as received.
    fn decode(&self, data: &[u8]) -> Result<(RgbImage, Option<std::sync::Arc<Vec<u8>>>)> {
        match self.neg.format {
            Format::Mjpg => {
                let jpeg = super::decode::with_default_dht(data)?.into_owned();
                let rgb = mjpg_to_rgb(&jpeg)?;
                Ok((rgb, Some(std::sync::Arc::new(jpeg))))
            }
            Format::Yuyv => Ok((
                yuyv_to_rgb_strided(
                    data,
                    self.neg.width,
                    self.neg.height,
                    self.neg.bytes_per_line as usize,
                )?,
                None,
            )),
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
            std::slice::from_raw_parts(map.ptr as *const u8, (b.bytesused as usize).min(map.len))
        };
        let decoded = self.decode(data);
        self.queue(b.index).map_err(|_| self.disconnected())?;
        match decoded {
            Ok((rgb, jpeg)) => {
                self.bad_frames = 0;
                Ok(Some(Frame {
                    seq: b.sequence as u64 + 1,
                    t_ns,
                    rgb,
                    jpeg,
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
