//! Tests of the command line as a whole: every flag of every command.

use crate::Cli;
use clap::builder::ValueRange;
use clap::error::ErrorKind;
use clap::CommandFactory;

/// Flags whose whole type is their range: any seed is a seed.
const FREE: &[&str] = &["seed"];

fn is_numeric(arg: &clap::Arg) -> Option<bool> {
    use std::any::TypeId;
    let id = arg.get_value_parser().type_id();
    let is = |t: TypeId| id == t;
    let ints = [
        TypeId::of::<u16>(),
        TypeId::of::<u32>(),
        TypeId::of::<u64>(),
        TypeId::of::<usize>(),
        TypeId::of::<i32>(),
        TypeId::of::<i64>(),
    ];
    let floats = [TypeId::of::<f32>(), TypeId::of::<f64>()];
    if ints.into_iter().any(is) {
        Some(false)
    } else if floats.into_iter().any(is) {
        Some(true)
    } else {
        None
    }
}

/// Every subcommand, with the path of names that reaches it.
fn commands(cmd: &clap::Command, path: Vec<String>, out: &mut Vec<(Vec<String>, clap::Command)>) {
    for sub in cmd.get_subcommands() {
        let mut p = path.clone();
        p.push(sub.get_name().to_string());
        out.push((p.clone(), sub.clone()));
        commands(sub, p, out);
    }
}

/// Parses `path --flag value` and returns the error, if the value itself was refused.
fn refusal(root: &clap::Command, path: &[String], flag: &str, value: &str) -> Option<String> {
    let mut argv = vec!["tacfilm".to_string()];
    argv.extend(path.iter().cloned());
    argv.push(format!("--{flag}={value}"));
    match root.clone().try_get_matches_from(&argv) {
        Err(e)
            if matches!(
                e.kind(),
                ErrorKind::ValueValidation | ErrorKind::InvalidValue
            ) =>
        {
            Some(e.to_string())
        }
        _ => None,
    }
}

/// Every numeric flag of every command refuses NaN, infinities and values just outside its
/// range (and so zero and negatives where they make no sense), with an error naming the
/// flag, the value and the range; accepts both ends; and states a range no wider than a
/// sensible bound unless it is a seed.
#[test]
fn every_numeric_flag_states_and_checks_its_range() {
    let root = Cli::command();
    let mut cmds = Vec::new();
    commands(&root, Vec::new(), &mut cmds);
    let mut checked = 0;
    let mut problems = Vec::new();
    for (path, cmd) in &cmds {
        for arg in cmd.get_arguments() {
            let Some(float) = is_numeric(arg) else {
                continue;
            };
            let Some(long) = arg.get_long() else { continue };
            if arg.get_num_args() == Some(ValueRange::EMPTY) {
                continue;
            }
            let name = format!("{} --{long}", path.join(" "));
            checked += 1;
            let Some(e) = refusal(&root, path, long, "NaN") else {
                problems.push(format!("{name}: NaN accepted"));
                continue;
            };
            let Some((lo, hi)) = tacfilm::cli::stated_range(&e) else {
                problems.push(format!("{name}: no range stated: {e}"));
                continue;
            };
            if !e.contains(&format!("--{long}")) || !e.contains("NaN") {
                problems.push(format!(
                    "{name}: the error does not name the flag and value: {e}"
                ));
            }
            for v in ["inf", "-inf", "1e999", "-1e999", ""] {
                if refusal(&root, path, long, v).is_none() {
                    problems.push(format!("{name}: {v:?} accepted"));
                }
            }
            for v in [&lo, &hi] {
                if let Some(e) = refusal(&root, path, long, v) {
                    problems.push(format!("{name}: the range's end {v} refused: {e}"));
                }
            }
            let (below, above) = if float {
                let (l, h): (f64, f64) = (lo.parse().unwrap(), hi.parse().unwrap());
                // Far enough out to show in f32 as well.
                let step = |x: f64| x.abs().max(1e-30) * 1e-5;
                ((l - step(l)).to_string(), (h + step(h)).to_string())
            } else {
                let (l, h): (i128, i128) = (lo.parse().unwrap(), hi.parse().unwrap());
                ((l - 1).to_string(), (h + 1).to_string())
            };
            for v in [&below, &above] {
                if refusal(&root, path, long, v).is_none() {
                    problems.push(format!("{name}: {v} (outside {lo} to {hi}) accepted"));
                }
            }
            let free = FREE.contains(&long);
            let hi_f: f64 = hi.parse().unwrap();
            if !free && hi_f > 1e12 {
                problems.push(format!(
                    "{name}: the range {lo} to {hi} admits absurd values"
                ));
            }
        }
    }
    eprintln!("{checked} numeric flags checked");
    assert!(checked > 40, "only {checked} numeric flags found");
    assert!(
        problems.is_empty(),
        "{} problem(s):\n{}",
        problems.len(),
        problems.join("\n")
    );
}
