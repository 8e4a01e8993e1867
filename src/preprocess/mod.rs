//! Inputs as the policy was trained on them: camera images, DIGIT frames, the prompt.

use anyhow::{anyhow, ensure, Context, Result};
use image::RgbImage;
use std::path::Path;

mod decode;
mod jpeg;
mod resample;

pub use decode::{decode_rgb, encoding_of, Encoding};
pub use jpeg::jpeg_round_trip;
pub use resample::{pil_resize, PilFilter};

/// The largest side of an image we accept: 4× an 8K camera's width, and a quarter of what the
/// JPEG format (and so OFT's resize round trip) can hold.
pub const MAX_IMAGE_SIDE: u32 = 16384;

/// An image file (JPEG or PNG) as RGB, decoded by [`decode_rgb`].
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).with_context(|| format!("reading image {}", path.display()))?;
    decode_rgb(
        &bytes,
        MAX_IMAGE_SIDE,
        &format!("reading image {}", path.display()),
    )
}

/// OFT's eval-time resize (`resize_image_for_policy`, model.md §6): an image already `size²` is
/// untouched; any other goes through a JPEG encode and decode at quality 95 (as its RLDS
/// builder stored frames) and an antialiased Lanczos3 resize. Both are libjpeg-turbo's and
/// PIL's arithmetic to the bit ([`jpeg_round_trip`], [`pil_resize`]), so the PyTorch trainer's
/// PIL path gives these same bytes.
pub fn camera_image(img: &RgbImage, size: usize, center_crop: bool) -> Result<Vec<u8>> {
    ensure!(
        (1..=MAX_IMAGE_SIDE).contains(&img.width()) && (1..=MAX_IMAGE_SIDE).contains(&img.height()),
        "camera image is {}×{} px: each side must be 1 to {MAX_IMAGE_SIDE} px",
        img.width(),
        img.height()
    );
    let side = size as u32;
    let mut img = if img.width() != side || img.height() != side {
        pil_resize(&jpeg_round_trip(img, 95), side, side, PilFilter::Lanczos)
    } else {
        img.clone()
    };
    if center_crop {
        // A centre crop of 0.9 of the area (side √0.9), resized back bilinearly: needed for
        // checkpoints trained with random-crop augmentation.
        let crop_side = ((size as f64) * 0.9f64.sqrt()).round() as u32;
        let off = (side - crop_side) / 2;
        let crop = image::imageops::crop_imm(&img, off, off, crop_side, crop_side).to_image();
        img = pil_resize(&crop, side, side, PilFilter::Bilinear);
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
    // In f64, as numpy computes it (`np.uint8` truncates; the value is never negative).
    for (o, (f, b)) in out.iter_mut().zip(frame.iter().zip(bg.iter())) {
        let v = ((*f as f64 - *b as f64) / 255.0 + 0.5).clamp(0.0, 1.0);
        *o = (v * 255.0) as u8;
    }
    Ok(out)
}

/// One tactile frame to `size²`: rotate a landscape frame 90° clockwise (DIGIT streams 320×240),
/// then Sparsh's resize (torchvision `Resize((size, size), antialias=True)` on a PIL image, i.e.
/// PIL's bilinear filter, see [`pil_resize`]) unless it is already that size.
pub fn tactile_frame(frame: &RgbImage, size: usize) -> RgbImage {
    let f = if frame.width() > frame.height() {
        image::imageops::rotate90(frame)
    } else {
        frame.clone()
    };
    if f.width() as usize == size && f.height() as usize == size {
        f
    } else {
        pil_resize(&f, size as u32, size as u32, PilFilter::Bilinear)
    }
}

/// T3's evaluation transform up to the tensor (alanzjl/t3 `t3/data_loader.py`, no random
/// crop): torchvision `Resize(⌊S·256/224⌋)` (the shorter side, bilinear with antialias, on a
/// PIL image) then `CenterCrop(S)`. A frame already `S²` is untouched.
pub fn t3_frame(frame: &RgbImage, size: usize) -> RgbImage {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    if w == size && h == size {
        return frame.clone();
    }
    let short_to = size * 256 / 224;
    // torchvision: the long side is int(short_to * long / short).
    let (nw, nh) = if w <= h {
        (short_to, short_to * h / w)
    } else {
        (short_to * w / h, short_to)
    };
    let resized = pil_resize(frame, nw as u32, nh as u32, PilFilter::Bilinear);
    // torchvision's centre crop: int(round((side − S) / 2)), Python's round (half to even).
    let off = |side: usize| -> u32 {
        let twice = side.saturating_sub(size);
        let (q, r) = (twice / 2, twice % 2);
        (if r == 1 && q % 2 == 1 { q + 1 } else { q }) as u32
    };
    image::imageops::crop_imm(&resized, off(nw), off(nh), size as u32, size as u32).to_image()
}

/// T3's input `[3, S²]`: [`t3_frame`], `/255`, then `(x − mean)/std` per channel (f32, in
/// torchvision's order of operations).
pub fn t3_input(
    frame: &RgbImage,
    size: usize,
    mean: &[f32; 3],
    std: &[f32; 3],
) -> Result<Vec<f32>> {
    ensure!(
        frame.width() >= 1 && frame.height() >= 1,
        "tactile frame is {}×{} px",
        frame.width(),
        frame.height()
    );
    let f = t3_frame(frame, size);
    let n = size * size;
    let mut out = vec![0.0f32; 3 * n];
    for (i, px) in f.pixels().enumerate() {
        for c in 0..3 {
            out[c * n + i] = (px.0[c] as f32 / 255.0 - mean[c]) / std[c];
        }
    }
    Ok(out)
}

/// The tactile encoder's input for `t`'s kind: Sparsh's frame pair ([`tactile_input`]) or T3's
/// one frame ([`t3_input`]; T3 takes no background and no earlier frame).
pub fn tactile_encoder_input(
    t: &crate::checkpoint::config::VitConfig,
    cur: &RgbImage,
    prev: &RgbImage,
    bg: Option<&RgbImage>,
) -> Result<Vec<f32>> {
    match t.tactile {
        Some(crate::checkpoint::config::TactileKind::T3) => {
            t3_input(cur, t.img_size, &t.mean, &t.std)
        }
        _ => tactile_input(cur, prev, bg, t.img_size),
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
