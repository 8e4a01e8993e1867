//! `tacfilm label`: an episode's outcome, set after the fact.

use crate::{LabelArgs, Outcome};
use anyhow::Result;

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
