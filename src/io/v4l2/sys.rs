//! The subset of `linux/videodev2.h` used here, with the kernel's layouts.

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

#[cfg(test)]
mod tests {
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
        use super::super::{FOURCC_JPEG, FOURCC_MJPG, FOURCC_YUYV};
        use super::*;
        use std::mem::{offset_of, size_of};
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
}
