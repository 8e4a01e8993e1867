//! `tacfilm label`: an episode's outcome, set after the fact.

use crate::{LabelArgs, Outcome};
use anyhow::Result;
use tacfilm::log::LabelKind;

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
    let kind = match outcome {
        Outcome::Success => LabelKind::Success,
        Outcome::Direct => LabelKind::Direct,
        Outcome::Fail => LabelKind::Fail,
    };
    let code = tacfilm::log::label_cli(&log, kind, note.as_deref())?;
    if json {
        let label = kind.to_label(note.as_deref().unwrap_or(""));
        let doc = serde_json::json!({
            "log": log,
            "outcome": clap::ValueEnum::to_possible_value(&outcome).map(|v| v.get_name().to_string()),
            "success": label.success,
            "direct": label.direct,
            "note": label.note,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    }
    Ok(code)
}
