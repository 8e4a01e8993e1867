//! `tacfilm export DIR --format lerobot --out DS` and `tacfilm import DS --out DIR`: episode
//! logs to a LeRobot v3.0 dataset and back (the conversion and the layout:
//! `tacfilm::dataset::lerobot`).

use anyhow::Result;
use std::path::{Path, PathBuf};
use tacfilm::dataset::lerobot as lr;

/// `tacfilm export DIR... --format lerobot --out DS`.
pub fn export(dirs: &[PathBuf], out: &Path, video: bool, stride: usize, json: bool) -> Result<i32> {
    let summary = lr::export(dirs, out, video, stride)?;
    let fps = summary.fps;
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} episode(s), {} frames at {} fps written to {} (LeRobot {}; features: {})",
            summary.episodes,
            summary.frames,
            fps,
            out.display(),
            lr::CODEBASE_VERSION,
            summary.features.join(", ")
        );
    }
    Ok(0)
}

/// `tacfilm import DS --out DIR`.
pub fn import(ds_root: &Path, out: &Path, json: bool) -> Result<i32> {
    let summary = lr::import(ds_root, out)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} episode log(s), {} steps written to {}",
            summary.episodes.len(),
            summary.frames,
            out.display()
        );
    }
    Ok(0)
}

/// `tacfilm export --format`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum ExportFormat {
    Lerobot,
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm export demos/peg --format lerobot --out datasets/peg\n",
    "  tacfilm export demos/ --format lerobot --out /tmp/ds --json\n",
))]
pub struct ExportArgs {
    /// Episode logs or folders of them (searched recursively; discarded/ is left out).
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// The dataset format (only lerobot).
    #[arg(long, value_enum)]
    pub format: ExportFormat,
    /// The dataset folder to create (new or empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Camera and tactile frames as video (needs an encoder, which this build lacks).
    #[arg(long)]
    pub video: bool,
    /// Sensor frames between the tactile pair, for steps whose log names no pair (older logs).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 1000), default_value_t = 5)]
    pub frame_stride: usize,
    /// Print a summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm import datasets/peg --out demos/peg-again\n",
    "  tacfilm import /tmp/ds --out /tmp/logs --json\n",
))]
pub struct ImportArgs {
    /// The dataset folder (its meta/info.json says codebase_version v3.0).
    pub ds: PathBuf,
    /// The folder to write episode_NNN.mcap logs into (new or empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Print the files written as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}
