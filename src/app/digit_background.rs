//! `tacfilm digit-background`: a DIGIT's no-contact background, averaged on purpose and stored
//! per serial (see `tacfilm::io::digit_background`).

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use std::path::PathBuf;
use tacfilm::io::digit::{Digit, DigitOptions};
use tacfilm::io::digit_background as store;
use tacfilm::io::TactileSensor;

#[derive(Args, Debug)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm digit-background --tactile digit:D20001\n",
    "  tacfilm digit-background --tactile v4l2:/dev/video2 --out bg.png --frames 60\n",
))]
pub struct DigitBackgroundArgs {
    /// The sensor: digit:SERIAL (stored per serial) or v4l2:/dev/videoN (needs --out).
    #[arg(long)]
    pub tactile: String,
    /// Also write the background here (PNG).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Frames averaged (sensor noise averages out).
    #[arg(long, default_value_t = 30, value_parser = tacfilm::cli::int(1u32, 600))]
    pub frames: u32,
    /// Keep frames that look like contact (the checks are printed either way).
    #[arg(long)]
    pub force: bool,
    /// Print what was taken as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn digit_background(a: &DigitBackgroundArgs) -> Result<i32> {
    let serial = a.tactile.strip_prefix("digit:");
    ensure!(
        serial.is_some() || a.tactile.starts_with("v4l2:"),
        "--tactile {:?}: expected digit:SERIAL or v4l2:/dev/videoN",
        a.tactile
    );
    let stored = serial.and_then(store::stored_path);
    ensure!(
        stored.is_some() || a.out.is_some(),
        "--tactile {}: no per-serial store for it (no serial, or no $HOME); give --out FILE",
        a.tactile
    );
    let opts = DigitOptions {
        background_frames: a.frames as usize,
        start_timeout: std::time::Duration::from_secs_f64(5.0 + a.frames as f64 / 15.0),
        ..Default::default()
    };
    eprintln!(
        "taking {}'s background from {} frames: nothing may touch the gel",
        a.tactile, a.frames
    );
    let d = Digit::open(&a.tactile, &opts, tacfilm::io::clock::run_clock())?;
    let bg = d
        .background()
        .context("the DIGIT gave no background")?
        .clone();
    drop(d);
    let previous = stored
        .as_ref()
        .filter(|p| p.is_file())
        .map(|p| store::load(p))
        .transpose()?;
    let reason = store::contact_reason(&bg, previous.as_ref());
    if let Some(why) = &reason {
        if !a.force {
            bail!(
                "{}: the frames look like contact: {why}. Nothing was stored; take it again with \
                 the gel free, or --force",
                a.tactile
            );
        }
        eprintln!("--force: kept although {why}");
    }
    let mut written = Vec::new();
    for p in stored.iter().chain(a.out.iter()) {
        store::store(&bg, p)?;
        written.push(p.display().to_string());
    }
    use sha2::Digest;
    let sha = format!("{:x}", sha2::Sha256::digest(bg.as_raw()));
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "tactile": a.tactile,
                "frames": a.frames,
                "width": bg.width(),
                "height": bg.height(),
                "steep_share": store::steep_share(&bg),
                "contact": reason,
                "replaced_previous": previous.is_some(),
                "written": written,
                "sha256": sha,
            }))?
        );
    } else {
        println!(
            "{}×{} background of {} from {} frames written to {} (sha256 {sha})",
            bg.width(),
            bg.height(),
            a.tactile,
            a.frames,
            written.join(", ")
        );
    }
    Ok(0)
}
