//! `tacfilm eval`: the paper's metrics per task and method from episode logs.

use anyhow::Result;
use std::path::PathBuf;

pub fn eval(a: &EvalArgs) -> Result<i32> {
    tacfilm::log::eval_cli(&a.logs, a.json, a.plot.as_deref(), a.csv.as_deref())
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm eval runs/ --plot cmp.png --csv -\n",
    "  tacfilm eval runs/peg-1mm/ episode.mcap --json\n",
))]
pub struct EvalArgs {
    /// Episode logs (.mcap) or directories, searched recursively for *.mcap.
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// Print the table per task and method as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Write force-over-time and completion-time plots to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write one row per episode as CSV to this file (`-`: stdout, the table to stderr).
    #[arg(long)]
    pub csv: Option<PathBuf>,
}
