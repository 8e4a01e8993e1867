//! `run --config FILE.toml` and `record --config FILE.toml`: a lab keeps one file per setup.
//!
//! The file's keys are the command's own flags in snake case (`max_seconds = 30` for
//! `--max-seconds 30`, `override_envelope = true` for `--override-envelope`). They are spliced
//! into the command line ahead of the flags typed there, which therefore win. A key that is not
//! one of the command's flags is an error naming the file and the key.

use anyhow::{bail, Context, Result};
use std::ffi::OsString;
use std::path::Path;

/// The command line with the flags of a `--config` file spliced in, or unchanged when there is
/// none. `cmd` is the whole program's clap command (for the subcommands' flag names).
pub fn expand(args: Vec<OsString>, cmd: &clap::Command) -> Result<Vec<OsString>> {
    // The subcommand is the first word that is not a global flag.
    let Some(sub_at) = args
        .iter()
        .skip(1)
        .position(|a| !a.to_string_lossy().starts_with('-'))
        .map(|i| i + 1)
    else {
        return Ok(args);
    };
    let sub_name = args[sub_at].to_string_lossy().to_string();
    if sub_name != "run" && sub_name != "record" {
        return Ok(args);
    }
    let Some(sub) = cmd.find_subcommand(&sub_name) else {
        return Ok(args);
    };
    let mut rest = Vec::new();
    let mut file = None;
    let mut it = args[sub_at + 1..].iter();
    while let Some(a) = it.next() {
        let s = a.to_string_lossy();
        if s == "--" {
            rest.push(a.clone());
            rest.extend(it.cloned());
            break;
        }
        if s == "--config" {
            file = Some(
                it.next()
                    .context("--config needs a file")?
                    .to_string_lossy()
                    .to_string(),
            );
        } else if let Some(f) = s.strip_prefix("--config=") {
            file = Some(f.to_string());
        } else {
            rest.push(a.clone());
        }
    }
    let Some(file) = file else {
        return Ok(args);
    };
    let mut out: Vec<OsString> = args[..=sub_at].to_vec();
    out.extend(flags_from_file(Path::new(&file), sub)?);
    out.extend(rest);
    Ok(out)
}

fn flags_from_file(path: &Path, sub: &clap::Command) -> Result<Vec<OsString>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let table: toml::Table = toml::from_str(&text)
        .with_context(|| format!("{}: not a valid TOML run configuration", path.display()))?;
    let mut out = Vec::new();
    for (key, value) in &table {
        let long = key.replace('_', "-");
        let arg = sub
            .get_arguments()
            .find(|a| a.get_long() == Some(long.as_str()) && !a.is_hide_set())
            .filter(|_| long != "config");
        let Some(arg) = arg else {
            let known: Vec<String> = sub
                .get_arguments()
                .filter(|a| !a.is_hide_set())
                .filter_map(|a| a.get_long())
                .filter(|l| *l != "config" && *l != "help")
                .map(|l| l.replace('-', "_"))
                .collect();
            bail!(
                "{}: unknown key `{key}` ({} takes: {})",
                path.display(),
                sub.get_name(),
                known.join(", ")
            );
        };
        let is_switch = matches!(
            arg.get_action(),
            clap::ArgAction::SetTrue | clap::ArgAction::SetFalse
        );
        let flag = OsString::from(format!("--{long}"));
        match value {
            toml::Value::Boolean(b) if is_switch => {
                if *b {
                    out.push(flag);
                }
            }
            _ if is_switch => bail!(
                "{}: `{key}` is a switch: give true or false",
                path.display()
            ),
            toml::Value::String(s) => out.extend([flag, s.into()]),
            toml::Value::Integer(i) => out.extend([flag, i.to_string().into()]),
            toml::Value::Float(f) => out.extend([flag, f.to_string().into()]),
            toml::Value::Boolean(b) => out.extend([flag, b.to_string().into()]),
            other => bail!(
                "{}: `{key}` = {other}: give a string, a number or a boolean",
                path.display()
            ),
        }
    }
    Ok(out)
}
