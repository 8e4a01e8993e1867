//! `tacfilm label`: an episode's outcome, set after the fact.

use super::Outcome;
use anyhow::Result;
use std::path::PathBuf;

pub fn label(args: LabelArgs) -> Result<i32> {
    let LabelArgs {
        log,
        outcome,
        success,
        direct,
        fail,
        note,
        json,
    } = args;
    let outcome = match (outcome, success, direct, fail) {
        (Some(o), ..) => o,
        (None, true, _, _) => Outcome::Success,
        (None, _, true, _) => Outcome::Direct,
        (None, _, _, true) => Outcome::Fail,
        _ => anyhow::bail!("give the outcome: success, direct or fail"),
    };
    let kind = outcome.kind();
    let code = tacfilm::log::label_cli(&log, kind, note.as_deref())?;
    if json {
        let label = kind.to_label(note.as_deref().unwrap_or(""));
        let doc = serde_json::json!({
            "log": log,
            "outcome": outcome.name(),
            "success": label.success,
            "direct": label.direct,
            "note": label.note,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    }
    Ok(code)
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm label episode.mcap y\n",
    "  tacfilm label runs/ep-07.mcap fail --note \"slipped at the chamfer\" --json\n",
))]
pub struct LabelArgs {
    /// The episode log to label.
    pub log: PathBuf,
    /// The outcome (y, d and n are accepted too).
    #[arg(value_enum, required_unless_present_any = ["success", "direct", "fail"])]
    pub outcome: Option<Outcome>,
    /// Same as the outcome `success`.
    #[arg(long, hide = true, conflicts_with_all = ["outcome", "direct", "fail"])]
    pub success: bool,
    /// Same as the outcome `direct`.
    #[arg(long, hide = true, conflicts_with_all = ["outcome", "fail"])]
    pub direct: bool,
    /// Same as the outcome `fail`.
    #[arg(long, hide = true, conflicts_with = "outcome")]
    pub fail: bool,
    /// A free-text note stored with the label.
    #[arg(long)]
    pub note: Option<String>,
    /// Print what was written as JSON.
    #[arg(long)]
    pub json: bool,
}
