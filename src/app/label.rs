//! `tacfilm label`: an episode's outcome, set after the fact.

use crate::LabelArgs;
use anyhow::Result;

pub fn label(args: LabelArgs) -> Result<i32> {
    let LabelArgs {
        log,
        success,
        direct,
        fail,
        note,
    } = args;
    let kind = match (success, direct, fail) {
        (true, _, _) => tacfilm::log::LabelKind::Success,
        (_, true, _) => tacfilm::log::LabelKind::Direct,
        (_, _, true) => tacfilm::log::LabelKind::Fail,
        _ => anyhow::bail!("give one of --success, --direct, --fail"),
    };
    tacfilm::log::label_cli(&log, kind, note.as_deref())
}
