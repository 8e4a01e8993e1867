//! One decoder for every image the runtime reads: logged frames, LeRobot datasets, files given
//! on the command line, a UVC camera's MJPG. JPEG goes through libjpeg-turbo's decoder (its
//! defaults: accurate integer IDCT, fancy upsampling), so a frame gives the pixels PIL gives the
//! PyTorch trainer, and TensorFlow gives OFT's data builder; PNG is lossless, so any decoder
//! agrees and the `image` crate's is used.

use anyhow::{anyhow, bail, ensure, Result};
use image::RgbImage;

/// What the bytes say they are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoding {
    Jpeg,
    Png,
}

pub fn encoding_of(bytes: &[u8]) -> Option<Encoding> {
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(Encoding::Jpeg)
    } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(Encoding::Png)
    } else {
        None
    }
}

/// Decodes a JPEG or PNG image to RGB. A header that claims more than `max_side` pixels on a
/// side is refused before any pixel is allocated; a JPEG stream cut short is refused (libjpeg
/// would fill the missing rows with grey and only warn). `what` names the image in the error.
pub fn decode_rgb(bytes: &[u8], max_side: u32, what: &str) -> Result<RgbImage> {
    match encoding_of(bytes) {
        Some(Encoding::Jpeg) => decode_jpeg(bytes, max_side, what),
        Some(Encoding::Png) => {
            let mut reader = image::ImageReader::with_format(
                std::io::Cursor::new(bytes),
                image::ImageFormat::Png,
            );
            let mut limits = image::Limits::default();
            limits.max_image_width = Some(max_side);
            limits.max_image_height = Some(max_side);
            reader.limits(limits);
            let img = reader.decode().map_err(|e| match e {
                image::ImageError::Limits(_) => {
                    anyhow!("{what}: larger than {max_side} px on a side")
                }
                e => anyhow!("{what}: undecodable image ({e})"),
            })?;
            Ok(img.to_rgb8())
        }
        None => bail!("{what}: undecodable image (neither JPEG nor PNG)"),
    }
}

/// The stream holds an end-of-image marker after its last scan header. Neither marker can
/// occur inside entropy-coded data (a 0xFF byte there is stuffed as FF 00), so this tells a
/// complete stream from one cut short.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let last_scan = bytes.windows(2).rposition(|w| w == [0xFF, 0xDA]);
    let last_end = bytes.windows(2).rposition(|w| w == [0xFF, 0xD9]);
    matches!((last_scan, last_end), (Some(s), Some(e)) if e > s)
}

fn decode_jpeg(bytes: &[u8], max_side: u32, what: &str) -> Result<RgbImage> {
    ensure!(
        jpeg_is_complete(bytes),
        "{what}: undecodable image (a JPEG stream cut short: no end-of-image marker after its \
         last scan, {} bytes)",
        bytes.len()
    );
    // libjpeg reports a fatal error by unwinding out of its error handler; it is caught here and
    // becomes this image's error.
    let decoded = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<RgbImage> {
        let d = mozjpeg::Decompress::new_mem(bytes)?;
        let (w, h) = d.size();
        ensure!(
            w >= 1 && h >= 1,
            "{what}: undecodable image (a {w}×{h} JPEG)"
        );
        ensure!(
            w as u64 <= max_side as u64 && h as u64 <= max_side as u64,
            "{what}: larger than {max_side} px on a side ({w}×{h})"
        );
        let mut rgb = d.rgb()?;
        let px: Vec<[u8; 3]> = rgb.read_scanlines()?;
        rgb.finish()?;
        let raw: Vec<u8> = bytemuck::cast_vec(px);
        RgbImage::from_raw(w as u32, h as u32, raw)
            .ok_or_else(|| anyhow!("{what}: the decoder returned fewer rows than {h}"))
    }));
    match decoded {
        Ok(r) => r.map_err(|e| {
            if e.to_string().starts_with(what) {
                e
            } else {
                anyhow!("{what}: undecodable image ({e})")
            }
        }),
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "libjpeg stopped".into());
            bail!("{what}: undecodable image ({msg})")
        }
    }
}
