//! The pixel-format decoders: YUYV (BT.601 limited range, fixed point) and MJPG, with the
//! JPEG standard's Huffman tables for the frames that leave them out.

use anyhow::{bail, Result};
use image::RgbImage;
use std::borrow::Cow;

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
    crate::log::decode_logged_image(&jpeg, &format!("MJPG frame ({} bytes)", data.len()))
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

    /// Rewrites the recorded frames: `cargo test --release --lib io::v4l2::decode::tests::write_fixtures -- --ignored`.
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
}
