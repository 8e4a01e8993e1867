//! `tacfilm dataset info DIR` and `tacfilm dataset check DIR`: what a folder of episode logs
//! holds, and what in it would mislead a trainer (the library part: `tacfilm::dataset::logs`).

use anyhow::Result;
use std::collections::BTreeMap;
use std::path::PathBuf;
use tacfilm::dataset::logs::{self, episode_info, files};
use tacfilm::log::read_episode;

pub fn info(dirs: &[PathBuf], json: bool) -> Result<i32> {
    let mut eps = Vec::new();
    for f in files(dirs)? {
        let ep = read_episode(&f)?;
        eps.push(episode_info(&f, &ep)?);
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&eps)?);
        return Ok(0);
    }
    let mut labels: BTreeMap<&str, usize> = BTreeMap::new();
    let mut cams: BTreeMap<&str, usize> = BTreeMap::new();
    for e in &eps {
        *labels.entry(e.label.as_str()).or_default() += 1;
        for k in e.images.keys() {
            if k.starts_with("/camera/") {
                *cams.entry(k.as_str()).or_default() += 1;
            }
        }
    }
    let steps: usize = eps.iter().map(|e| e.steps).sum();
    let durs: Vec<f64> = eps.iter().map(|e| e.duration_s).collect();
    let total: f64 = durs.iter().sum();
    let (min, max) = durs
        .iter()
        .fold((f64::INFINITY, 0f64), |(a, b), &d| (a.min(d), b.max(d)));
    let mut tasks: Vec<&str> = eps.iter().map(|e| e.task.as_str()).collect();
    tasks.dedup();
    println!(
        "{} episodes, {} steps ({} executed), {:.1} s in all (per episode {:.1}–{:.1} s, mean {:.1} s)",
        eps.len(),
        steps,
        eps.iter().map(|e| e.executed_steps).sum::<usize>(),
        total,
        min,
        max,
        total / eps.len() as f64
    );
    println!("tasks: {}", tasks.join(", "));
    println!(
        "labels: {}",
        labels
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!(
        "cameras: {}",
        cams.iter()
            .map(|(k, v)| format!("{k} (in {v} episodes)"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let hz: Vec<f64> = eps.iter().filter_map(|e| e.tactile_hz).collect();
    if hz.is_empty() {
        println!("tactile: none");
    } else {
        let exact = eps.iter().filter(|e| e.exact_tactile_pairs).count();
        println!(
            "tactile: {:.1}–{:.1} frames/s, exact pairs logged in {exact} of {} episodes",
            hz.iter().cloned().fold(f64::INFINITY, f64::min),
            hz.iter().cloned().fold(0.0, f64::max),
            eps.len()
        );
    }
    for e in &eps {
        println!(
            "  {}: {} steps, {:.1} s, {}{}",
            e.path.display(),
            e.steps,
            e.duration_s,
            e.label,
            if e.complete { "" } else { ", incomplete" }
        );
    }
    Ok(0)
}

pub fn check(dirs: &[PathBuf], json: bool) -> Result<i32> {
    let files = files(dirs)?;
    let problems = logs::check(&files)?;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "episodes": files.len(),
                "problems": problems,
            }))?
        );
    } else {
        for p in &problems {
            println!("{}: t={:.3} s: {}", p.path.display(), p.t_s, p.what);
        }
        eprintln!(
            "{} episode(s) checked, {} problem(s)",
            files.len(),
            problems.len()
        );
    }
    Ok(if problems.is_empty() { 0 } else { 1 })
}

/// `tacfilm dataset ...`.
#[derive(clap::Subcommand)]
pub enum DatasetCommand {
    /// Episodes, steps, labels, durations, cameras and the tactile rate.
    Info {
        /// Episode logs or folders of them (searched recursively; discarded/ is left out).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Every episode's facts as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Gaps, clock jumps, missing frames, steps without actions, truncated files: each named
    /// with its file and time; exit status 1 if any.
    Check {
        /// Episode logs or folders of them (searched recursively; discarded/ is left out).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The problems as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

/// `tacfilm dataset info|check`.
pub fn dataset(what: &DatasetCommand) -> Result<i32> {
    match what {
        DatasetCommand::Info { dirs, json } => info(dirs, *json),
        DatasetCommand::Check { dirs, json } => check(dirs, *json),
    }
}
