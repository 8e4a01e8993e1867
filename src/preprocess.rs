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
    // In f64, as numpy computes it (`np.uint8` truncates; the value is never negative).
    for (o, (f, b)) in out.iter_mut().zip(frame.iter().zip(bg.iter())) {
        let v = ((*f as f64 - *b as f64) / 255.0 + 0.5).clamp(0.0, 1.0);
        *o = (v * 255.0) as u8;
    }
    Ok(out)
}

/// One tactile frame to `size²`: rotate a landscape frame 90° clockwise (DIGIT streams 320×240),
/// then Sparsh's resize (torchvision `Resize((size, size), antialias=True)` on a PIL image, i.e.
/// PIL's bilinear filter, see [`pil_resize_bilinear`]) unless it is already that size.
pub fn tactile_frame(frame: &RgbImage, size: usize) -> RgbImage {
    let f = if frame.width() > frame.height() {
        image::imageops::rotate90(frame)
    } else {
        frame.clone()
    };
    if f.width() as usize == size && f.height() as usize == size {
        f
    } else {
        pil_resize_bilinear(&f, size as u32, size as u32)
    }
}

/// PIL's `Image.resize(..., BILINEAR)` on an 8-bit RGB image, to the bit: what torchvision's
/// `Resize` does to a PIL image, and so what Sparsh's and T3's loaders feed their encoders.
/// PIL resamples separably through an 8-bit intermediate (horizontal pass first unless the
/// height shrinks much more than the width, Pillow's order), with a triangle
/// filter whose support widens by the scale when shrinking (antialiasing), weights normalised
/// per output pixel in f64 and then applied as 22-bit fixed point with rounding.
pub fn pil_resize_bilinear(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    let (iw, ih) = img.dimensions();
    if (iw, ih) == (w, h) {
        return img.clone();
    }
    const BITS: u32 = 22;
    // Per output pixel along one axis: the first input index and the fixed-point weights.
    let coeffs = |in_size: u32, out_size: u32| -> Vec<(usize, Vec<i32>)> {
        let scale = in_size as f64 / out_size as f64;
        let filterscale = scale.max(1.0);
        let support = filterscale; // the bilinear filter's support is 1
        (0..out_size)
            .map(|xx| {
                let center = (xx as f64 + 0.5) * scale;
                let ss = 1.0 / filterscale;
                // C's (int) truncates toward zero.
                let xmin = ((center - support + 0.5) as i64).max(0) as usize;
                let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
                let n = xmax.saturating_sub(xmin);
                let mut k: Vec<f64> = (0..n)
                    .map(|x| {
                        let t = ((x + xmin) as f64 - center + 0.5) * ss;
                        let t = t.abs();
                        if t < 1.0 {
                            1.0 - t
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let ww: f64 = k.iter().sum();
                if ww != 0.0 {
                    k.iter_mut().for_each(|v| *v /= ww);
                }
                let fixed = k
                    .iter()
                    .map(|&v| {
                        let v = v * (1u32 << BITS) as f64;
                        if v < 0.0 {
                            (v - 0.5) as i32
                        } else {
                            (v + 0.5) as i32
                        }
                    })
                    .collect();
                (xmin, fixed)
            })
            .collect()
    };
    let clip8 = |acc: i64| -> u8 { (acc >> BITS).clamp(0, 255) as u8 };
    let half = 1i64 << (BITS - 1);
    // One pass along x: `src` is `sw × sh`, the result `w × sh`.
    let horizontal = |src: &[u8], sw: u32, sh: u32| -> Vec<u8> {
        let cx = coeffs(sw, w);
        let mut out = vec![0u8; (w * sh * 3) as usize];
        for y in 0..sh as usize {
            let row = &src[y * sw as usize * 3..(y + 1) * sw as usize * 3];
            for (x, (xmin, k)) in cx.iter().enumerate() {
                for c in 0..3 {
                    let mut acc = half;
                    for (j, &kj) in k.iter().enumerate() {
                        acc += row[(xmin + j) * 3 + c] as i64 * kj as i64;
                    }
                    out[(y * w as usize + x) * 3 + c] = clip8(acc);
                }
            }
        }
        out
    };
    // One pass along y: `src` is `sw × sh`, the result `sw × h`.
    let vertical = |src: &[u8], sw: u32, sh: u32| -> Vec<u8> {
        let cy = coeffs(sh, h);
        let stride = sw as usize * 3;
        let mut out = vec![0u8; stride * h as usize];
        for (y, (ymin, k)) in cy.iter().enumerate() {
            for i in 0..stride {
                let mut acc = half;
                for (j, &kj) in k.iter().enumerate() {
                    acc += src[(ymin + j) * stride + i] as i64 * kj as i64;
                }
                out[y * stride + i] = clip8(acc);
            }
        }
        out
    };
    let src = img.as_raw();
    let (need_h, need_v) = (w != iw, h != ih);
    // Pillow runs the vertical pass first when the height shrinks by more than twice what the
    // width does (a speed heuristic that also changes the 8-bit intermediate, so it is kept).
    let vertical_first = ih > h && (ih as i64 - h as i64) > 2 * (iw as i64 - w as i64);
    let out = match (need_h, need_v) {
        (true, true) if vertical_first => horizontal(&vertical(src, iw, ih), iw, h),
        (true, true) => vertical(&horizontal(src, iw, ih), w, ih),
        (true, false) => horizontal(src, iw, ih),
        (false, true) => vertical(src, iw, ih),
        (false, false) => src.clone(),
    };
    RgbImage::from_raw(w, h, out).expect("sized above")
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
    let resized = pil_resize_bilinear(frame, nw as u32, nh as u32);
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
