//! Inputs as the policy was trained on them: camera images, DIGIT frames, the prompt.

use anyhow::{anyhow, ensure, Context, Result};
use image::{imageops::FilterType, RgbImage};
use std::path::Path;

/// The largest side of an image we accept: 4× an 8K camera's width, and a quarter of what the
/// JPEG format (and so OFT's resize round trip) can hold.
pub const MAX_IMAGE_SIDE: u32 = 16384;

pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    let what = || format!("reading image {}", path.display());
    let mut reader = image::ImageReader::open(path)
        .with_context(what)?
        .with_guessed_format()
        .with_context(what)?;
    // The side limit is checked from the header, before any pixel is decoded or allocated.
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| match e {
        image::ImageError::Limits(_) => anyhow::anyhow!(
            "reading image {}: larger than {MAX_IMAGE_SIDE} px on a side",
            path.display()
        ),
        e => anyhow::anyhow!("{}: {e}", what()),
    })?;
    Ok(img.to_rgb8())
}

/// OFT's eval-time resize (`resize_image_for_policy`): an image already `size²` is untouched;
/// otherwise JPEG encode/decode at quality 95 (as its RLDS builder stored frames) and a
/// Lanczos3 resize. Different JPEG and resampling libraries agree only approximately.
pub fn camera_image(img: &RgbImage, size: usize, center_crop: bool) -> Result<Vec<u8>> {
    ensure!(
        (1..=MAX_IMAGE_SIDE).contains(&img.width()) && (1..=MAX_IMAGE_SIDE).contains(&img.height()),
        "camera image is {}×{} px: each side must be 1 to {MAX_IMAGE_SIDE} px",
        img.width(),
        img.height()
    );
    let mut img = img.clone();
    if img.width() as usize != size || img.height() as usize != size {
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
            .encode_image(&img)
            .context("JPEG round trip")?;
        let decoded =
            image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg)?.to_rgb8();
        img = image::imageops::resize(&decoded, size as u32, size as u32, FilterType::Lanczos3);
    }
    if center_crop {
        // A centre crop of 0.9 of the area (side √0.9), resized back bilinearly: needed for
        // checkpoints trained with random-crop augmentation.
        let side = ((size as f64) * 0.9f64.sqrt()).round() as u32;
        let off = (size as u32 - side) / 2;
        let crop = image::imageops::crop_imm(&img, off, off, side, side).to_image();
        img = image::imageops::resize(&crop, size as u32, size as u32, FilterType::Triangle);
    }
    Ok(img.into_raw())
}

/// Sparsh's background subtraction, kept 8-bit as Sparsh does:
/// `d = floor(clip((I − bg)/255 + 0.5, 0, 1)·255)` (so `I = bg` gives 127).
pub fn subtract_background(frame: &RgbImage, bg: &RgbImage) -> Result<RgbImage> {
    ensure!(
        frame.dimensions() == bg.dimensions(),
        "tactile frame is {:?} but the background is {:?}",
        frame.dimensions(),
        bg.dimensions()
    );
    let mut out = frame.clone();
    for (o, (f, b)) in out.iter_mut().zip(frame.iter().zip(bg.iter())) {
        let v = ((*f as f32 - *b as f32) / 255.0 + 0.5).clamp(0.0, 1.0);
        *o = (v * 255.0).floor() as u8;
    }
    Ok(out)
}

/// One tactile frame to `size²`: rotate a landscape frame 90° clockwise (DIGIT streams 320×240),
/// then a bilinear resize unless it is already that size.
pub fn tactile_frame(frame: &RgbImage, size: usize) -> RgbImage {
    let f = if frame.width() > frame.height() {
        image::imageops::rotate90(frame)
    } else {
        frame.clone()
    };
    if f.width() as usize == size && f.height() as usize == size {
        f
    } else {
        image::imageops::resize(&f, size as u32, size as u32, FilterType::Triangle)
    }
}

/// The tactile encoder's input `[6, size²]` in [0, 1]: current frame's channels, then the frame
/// `stride` steps earlier. Without a background the frames are taken as already subtracted.
pub fn tactile_input(
    cur: &RgbImage,
    prev: &RgbImage,
    bg: Option<&RgbImage>,
    size: usize,
) -> Result<Vec<f32>> {
    let prep = |f: &RgbImage| -> Result<RgbImage> {
        let f = match bg {
            Some(b) => subtract_background(f, b)?,
            None => f.clone(),
        };
        Ok(tactile_frame(&f, size))
    };
    let (c, p) = (prep(cur)?, prep(prev)?);
    let n = size * size;
    let mut out = vec![0.0f32; 6 * n];
    for (k, img) in [c, p].iter().enumerate() {
        for (i, px) in img.pixels().enumerate() {
            for ch in 0..3 {
                out[(3 * k + ch) * n + i] = px.0[ch] as f32 / 255.0;
            }
        }
    }
    Ok(out)
}

/// The Llama-2 prompt of OpenVLA-OFT, tokenized with BOS; the empty piece `▁` is appended when
/// the last id is not already it (29871 in Llama-2's vocabulary).
pub struct PromptTokenizer {
    tok: tokenizers::Tokenizer,
    blank_id: u32,
}

impl PromptTokenizer {
    pub fn load(path: &Path) -> Result<Self> {
        let tok = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        let blank_id = tok
            .token_to_id("▁")
            .ok_or_else(|| anyhow!("{}: the vocabulary has no `▁` token", path.display()))?;
        Ok(PromptTokenizer { tok, blank_id })
    }

    pub fn prompt(instruction: &str) -> String {
        format!(
            "In: What action should the robot take to {}?\nOut:",
            instruction.to_lowercase()
        )
    }

    pub fn ids(&self, instruction: &str) -> Result<Vec<u32>> {
        let enc = self
            .tok
            .encode(Self::prompt(instruction), true)
            .map_err(|e| anyhow!("tokenizing the prompt: {e}"))?;
        let mut ids = enc.get_ids().to_vec();
        if ids.last() != Some(&self.blank_id) {
            ids.push(self.blank_id);
        }
        Ok(ids)
    }
}
