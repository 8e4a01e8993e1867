//! A DIGIT's no-contact background, taken on purpose and stored per sensor.
//!
//! The policy's tactile input is each frame less the background (`model.md` §3). Sparsh takes
//! one background per sensor with nothing touching the gel; taken at open with an object
//! already in hand, the background would hold the object's imprint and subtract away exactly
//! what touch carries (where the object sits in the hand). `tacfilm digit-background` averages
//! frames of the bare gel, refuses them when they look like contact, and stores the result per
//! serial, where `run` and `record` find it ([`stored_path`]); `--tactile-bg FILE` overrides,
//! `--tactile-bg at-open` keeps the old behaviour.

use anyhow::{bail, Context, Result};
use image::RgbImage;
use std::path::{Path, PathBuf};

/// The folder of stored backgrounds: `$TACFILM_DIGIT_BACKGROUNDS`, else
/// `$XDG_DATA_HOME/tacfilm/digit-backgrounds`, else `~/.local/share/tacfilm/digit-backgrounds`.
pub fn store_dir() -> Option<PathBuf> {
    let env = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    if let Some(d) = env("TACFILM_DIGIT_BACKGROUNDS") {
        return Some(d);
    }
    let data = env("XDG_DATA_HOME").or_else(|| env("HOME").map(|h| h.join(".local/share")))?;
    Some(data.join("tacfilm").join("digit-backgrounds"))
}

/// Where the background of the DIGIT with `serial` is stored (`SERIAL.png`).
pub fn stored_path(serial: &str) -> Option<PathBuf> {
    // A serial is a udev ID_SERIAL_SHORT: letters and digits. Anything else is not a file name.
    if serial.is_empty()
        || !serial
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-')
    {
        return None;
    }
    Some(store_dir()?.join(format!("{serial}.png")))
}

/// Reads a background image (PNG or JPEG) as RGB.
pub fn load(path: &Path) -> Result<RgbImage> {
    crate::preprocess::load_rgb(path)
        .with_context(|| format!("tactile background {}", path.display()))
}

/// Where a sensor's background comes from (`--tactile-bg`).
#[derive(Clone, Debug, PartialEq)]
pub enum BackgroundChoice {
    /// The stored one of the sensor's serial, else taken at open (with a warning).
    Default,
    /// `--tactile-bg at-open`: averaged at open, whatever touches the gel then.
    AtOpen,
    /// `--tactile-bg FILE`.
    File(PathBuf),
}

impl BackgroundChoice {
    pub fn parse(arg: Option<&str>) -> BackgroundChoice {
        match arg {
            None => BackgroundChoice::Default,
            Some("at-open") => BackgroundChoice::AtOpen,
            Some(p) => BackgroundChoice::File(PathBuf::from(p)),
        }
    }
}

/// The share of pixels differing from the last stored background by more than
/// [`STORED_DIFF_LEVEL`] (on any channel) above which a new background is refused: a press
/// changes a patch strongly, a drift of the LEDs changes everything a little.
pub const STORED_DIFF_SHARE: f64 = 0.01;
pub const STORED_DIFF_LEVEL: u8 = 25;
/// The share of pixels whose brightness gradient (Sobel on the grey image, 3×3 box-smoothed
/// first, per pixel) exceeds [`GRADIENT_LEVEL`] above which the frame is taken to show an
/// imprint: the bare gel's illumination varies smoothly, a contact's rim does not.
pub const GRADIENT_SHARE: f64 = 0.003;
pub const GRADIENT_LEVEL: f64 = 12.0;

/// Why `bg` looks like the gel is being touched, or `None` when it looks bare. `previous` is
/// the sensor's last stored background, if any.
pub fn contact_reason(bg: &RgbImage, previous: Option<&RgbImage>) -> Option<String> {
    let (w, h) = bg.dimensions();
    if let Some(p) = previous.filter(|p| p.dimensions() == (w, h)) {
        let changed = bg
            .pixels()
            .zip(p.pixels())
            .filter(|(a, b)| (0..3).any(|c| a.0[c].abs_diff(b.0[c]) > STORED_DIFF_LEVEL))
            .count();
        let share = changed as f64 / (w as f64 * h as f64);
        if share > STORED_DIFF_SHARE {
            return Some(format!(
                "{:.1} % of its pixels differ from the sensor's last stored background by more \
                 than {STORED_DIFF_LEVEL}/255 (more than {:.0} %: something presses the gel)",
                100.0 * share,
                100.0 * STORED_DIFF_SHARE
            ));
        }
    }
    let share = steep_share(bg);
    if share > GRADIENT_SHARE {
        return Some(format!(
            "{:.2} % of its pixels lie on a steep brightness edge (more than {:.1} %: the rim of \
             an imprint)",
            100.0 * share,
            100.0 * GRADIENT_SHARE
        ));
    }
    None
}

/// The share of interior pixels whose gradient magnitude exceeds [`GRADIENT_LEVEL`].
pub fn steep_share(img: &RgbImage) -> f64 {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w < 5 || h < 5 {
        return 0.0;
    }
    let grey: Vec<f64> = img
        .pixels()
        .map(|p| (p.0[0] as f64 + p.0[1] as f64 + p.0[2] as f64) / 3.0)
        .collect();
    // 3×3 box smoothing: sensor noise alone is not an edge.
    let mut s = vec![0.0; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let mut acc = 0.0;
            for dy in 0..3 {
                for dx in 0..3 {
                    acc += grey[(y + dy - 1) * w + x + dx - 1];
                }
            }
            s[y * w + x] = acc / 9.0;
        }
    }
    let mut steep = 0usize;
    let mut n = 0usize;
    for y in 2..h - 2 {
        for x in 2..w - 2 {
            let at = |dx: isize, dy: isize| {
                s[(y as isize + dy) as usize * w + (x as isize + dx) as usize]
            };
            let gx = (at(1, -1) + 2.0 * at(1, 0) + at(1, 1))
                - (at(-1, -1) + 2.0 * at(-1, 0) + at(-1, 1));
            let gy = (at(-1, 1) + 2.0 * at(0, 1) + at(1, 1))
                - (at(-1, -1) + 2.0 * at(0, -1) + at(1, -1));
            // Sobel's kernel weighs 8 pixel steps: per pixel, the brightness change.
            if (gx * gx + gy * gy).sqrt() / 8.0 > GRADIENT_LEVEL {
                steep += 1;
            }
            n += 1;
        }
    }
    steep as f64 / n.max(1) as f64
}

/// Writes `bg` as PNG to `path` (its folder made), through a temporary file so a reader never
/// sees half of one.
pub fn store(bg: &RgbImage, path: &Path) -> Result<()> {
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let mut png = Vec::new();
    bg.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .with_context(|| format!("encoding {}", path.display()))?;
    crate::files::write_atomic(path, &png)
}

/// What [`resolve`] decided: the background to use (`None`: take it at open), where it came
/// from in words (the log's `tactile_background_source`), and a warning to print once the
/// sensor has opened (taking it at open by default loses the in-hand pose).
pub struct Resolved {
    pub background: Option<RgbImage>,
    pub source: String,
    pub warning: Option<String>,
}

/// The background a DIGIT spec gets under `choice`.
pub fn resolve(spec: &str, choice: &BackgroundChoice) -> Result<Resolved> {
    let plain = |background, source: String| Resolved {
        background,
        source,
        warning: None,
    };
    match choice {
        BackgroundChoice::AtOpen => Ok(plain(None, "at-open".into())),
        BackgroundChoice::File(p) => Ok(plain(Some(load(p)?), format!("file:{}", p.display()))),
        BackgroundChoice::Default => {
            let stored = spec
                .strip_prefix("digit:")
                .and_then(stored_path)
                .filter(|p| p.is_file());
            match stored {
                Some(p) => Ok(plain(Some(load(&p)?), format!("stored:{}", p.display()))),
                None => Ok(Resolved {
                    background: None,
                    source: "at-open".into(),
                    warning: Some(format!(
                        "tactile: no stored background for {spec}: taken at open, so whatever \
                         touches the gel now is subtracted from every frame (an object in hand \
                         hides its own pose). Take one with `tacfilm digit-background --tactile \
                         {spec}` while nothing touches the gel, or pass --tactile-bg FILE."
                    )),
                }),
            }
        }
    }
}

/// Refuses a `--tactile-bg` for a sensor that takes none.
pub fn check_applies(spec: &str, choice: &BackgroundChoice) -> Result<()> {
    if *choice != BackgroundChoice::Default
        && !(spec.starts_with("digit:") || spec.starts_with("v4l2:"))
    {
        bail!("--tactile-bg is for a DIGIT (digit:SERIAL or v4l2:/dev/videoN), not {spec:?}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bare gel: the LEDs' smooth colour ramps plus ±2 of noise.
    fn bare(w: u32, h: u32) -> RgbImage {
        let mut seed = 1u64;
        RgbImage::from_fn(w, h, |x, y| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let n = ((seed >> 33) % 5) as i32 - 2;
            let v = |base: f64| (base + n as f64).clamp(0.0, 255.0) as u8;
            image::Rgb([
                v(90.0 + 60.0 * x as f64 / w as f64),
                v(110.0 + 40.0 * y as f64 / h as f64),
                v(130.0 - 30.0 * x as f64 / w as f64),
            ])
        })
    }

    /// The bare gel with a pressed disc: brighter inside, a sharp rim.
    fn pressed(w: u32, h: u32, r: f64) -> RgbImage {
        let mut img = bare(w, h);
        let (cx, cy) = (w as f64 * 0.55, h as f64 * 0.45);
        for (x, y, p) in img.enumerate_pixels_mut() {
            let d = ((x as f64 - cx).powi(2) + (y as f64 - cy).powi(2)).sqrt();
            if d < r {
                for c in 0..3 {
                    p.0[c] = p.0[c].saturating_add(60);
                }
            }
        }
        img
    }

    #[test]
    fn a_bare_gel_passes_and_a_press_is_refused() {
        let (w, h) = (320, 240);
        assert_eq!(contact_reason(&bare(w, h), None), None);
        assert!(steep_share(&bare(w, h)) < GRADIENT_SHARE / 10.0);
        let why = contact_reason(&pressed(w, h, 25.0), None).expect("a press is contact");
        assert!(why.contains("steep brightness edge"), "{why}");
        // Against the last stored background, a broad soft press (no sharp rim) is caught too.
        let mut soft = bare(w, h);
        for (x, y, p) in soft.enumerate_pixels_mut() {
            let d2 = (x as f64 - 160.0).powi(2) + (y as f64 - 120.0).powi(2);
            let k = (40.0 * (-d2 / (2.0 * 40.0f64.powi(2))).exp()) as u8;
            p.0[1] = p.0[1].saturating_add(k);
        }
        assert_eq!(contact_reason(&soft, None), None, "smooth: no edge to see");
        let why = contact_reason(&soft, Some(&bare(w, h))).expect("differs from the stored one");
        assert!(why.contains("last stored background"), "{why}");
        // A stored background of another size is not compared with.
        assert_eq!(contact_reason(&soft, Some(&bare(160, 120))), None);
    }

    #[test]
    fn backgrounds_are_stored_per_serial() {
        let dir = std::env::temp_dir().join(format!("tacfilm-digit-bg-{}", std::process::id()));
        let p = dir.join("D20001.png");
        let img = bare(32, 24);
        store(&img, &p).unwrap();
        assert_eq!(load(&p).unwrap(), img);
        assert!(!p.with_extension("png.part").exists());
        assert!(stored_path("../etc/passwd").is_none());
        assert!(stored_path("").is_none());
        assert_eq!(
            BackgroundChoice::parse(Some("at-open")),
            BackgroundChoice::AtOpen
        );
        assert!(check_applies("mujoco", &BackgroundChoice::AtOpen).is_err());
        assert!(check_applies("digit:D20001", &BackgroundChoice::AtOpen).is_ok());
        assert!(check_applies("mujoco", &BackgroundChoice::Default).is_ok());
        let r = resolve("digit:X", &BackgroundChoice::File(p.clone())).unwrap();
        assert_eq!(r.background.unwrap(), img);
        assert!(r.source.starts_with("file:") && r.warning.is_none());
        let r = resolve("digit:NOSUCHSERIAL0", &BackgroundChoice::Default).unwrap();
        assert!(r.background.is_none() && r.warning.is_some());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
