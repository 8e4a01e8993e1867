//! A folder of episode logs as a dataset: which files it holds ([`files`]), what each episode
//! holds ([`episode_info`], `tacfilm dataset info`) and what in it would mislead a trainer
//! ([`check_episode`], `tacfilm dataset check`: each problem named with its file and time).

use crate::log::{read_episode, Episode};
use anyhow::{bail, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One episode's facts.
#[derive(Serialize, Debug)]
pub struct EpisodeInfo {
    pub path: PathBuf,
    pub task: String,
    pub prompt: String,
    pub label: String,
    pub steps: usize,
    pub executed_steps: usize,
    pub duration_s: f64,
    /// Image topic -> frames.
    pub images: BTreeMap<String, usize>,
    /// `/tactile` frames per second of the episode (the sensor's rate when the log holds its
    /// stream).
    pub tactile_hz: Option<f64>,
    pub exact_tactile_pairs: bool,
    pub complete: bool,
}

/// A problem, at a time in its episode (s from the first observation).
#[derive(Serialize, Debug)]
pub struct Problem {
    pub path: PathBuf,
    pub t_s: f64,
    pub what: String,
}

/// `step 4 is` / `steps 4..6 are`.
fn span(what: &str, a: u64, b: u64) -> String {
    if a == b {
        format!("{what} {a} is")
    } else {
        format!("{what}s {a}..{b} are")
    }
}

fn label_name(ep: &Episode) -> String {
    match &ep.label {
        Some(l) if l.direct => "direct".into(),
        Some(l) if l.is_success() => "success".into(),
        Some(_) => "fail".into(),
        None => "unlabelled".into(),
    }
}

/// The log files of `dirs` (searched recursively), a session's `discarded/` takes left out.
pub fn files(dirs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let (files, errors) = crate::log::collect_logs(dirs);
    if let Some(e) = errors.into_iter().next() {
        return Err(e);
    }
    // A session's discarded takes are not part of its dataset.
    let files: Vec<PathBuf> = files
        .into_iter()
        .filter(|f| !f.components().any(|c| c.as_os_str() == "discarded"))
        .collect();
    if files.is_empty() {
        bail!(
            "{}: no episode logs (.mcap)",
            dirs.iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(files)
}

/// One episode's facts, from its log (read again for its image index).
pub fn episode_info(path: &Path, ep: &Episode) -> Result<EpisodeInfo> {
    let t0 = ep.observations.first().map(|o| o.0).unwrap_or(0);
    let t1 = ep.observations.last().map(|o| o.0).unwrap_or(t0);
    let duration_s = (t1.saturating_sub(t0)) as f64 * 1e-9;
    let index = crate::io::replay::read_image_index(path)?;
    let images = index.iter().map(|(k, v)| (k.clone(), v.len())).collect();
    let tactile_hz = index.get("/tactile").and_then(|v| {
        let (a, b) = (v.first()?.0, v.last()?.0);
        (v.len() > 1 && b > a).then(|| (v.len() - 1) as f64 / ((b - a) as f64 * 1e-9))
    });
    Ok(EpisodeInfo {
        path: path.to_path_buf(),
        task: ep.meta.as_ref().map(|m| m.task.clone()).unwrap_or_default(),
        prompt: ep
            .meta
            .as_ref()
            .map(|m| m.prompt.clone())
            .unwrap_or_default(),
        label: label_name(ep),
        steps: ep.observations.len(),
        executed_steps: ep
            .actions
            .iter()
            .filter(|(_, a)| !a.held && !a.action.is_empty())
            .count(),
        duration_s,
        images,
        tactile_hz,
        exact_tactile_pairs: !ep.tactile_pairs.is_empty(),
        complete: ep.complete,
    })
}

/// What `check` finds in one episode.
pub fn check_episode(path: &Path, ep: &Episode) -> Result<Vec<Problem>> {
    let mut out = Vec::new();
    let t0 = ep.observations.first().map(|o| o.0).unwrap_or(0);
    let at = |t: u64| (t as i128 - t0 as i128) as f64 * 1e-9;
    let mut push = |t_s: f64, what: String| {
        out.push(Problem {
            path: path.to_path_buf(),
            t_s,
            what,
        })
    };
    if ep.report.damaged() {
        push(0.0, format!("damaged: {}", ep.report.describe()));
    } else if !ep.complete {
        push(
            at(ep.observations.last().map_or(t0, |o| o.0)),
            "truncated: no footer (the recording was cut short)".into(),
        );
    }
    if ep.observations.is_empty() {
        push(0.0, "no observations".into());
        return Ok(out);
    }
    let hz = ep.meta.as_ref().map_or(10.0, |m| m.hz);
    let period = if hz.is_finite() && hz > 0.0 {
        1.0 / hz
    } else {
        0.1
    };
    for w in ep.observations.windows(2) {
        let ((ta, a), (tb, b)) = (&w[0], &w[1]);
        if tb < ta {
            push(
                at(*tb),
                format!(
                    "clock jump: step {} is {:.3} s before step {}",
                    b.step,
                    (ta - tb) as f64 * 1e-9,
                    a.step
                ),
            );
            continue;
        }
        let dt = (tb - ta) as f64 * 1e-9;
        if dt > 10.0 * period {
            push(
                at(*ta),
                format!(
                    "clock jump: {dt:.3} s between steps {} and {} (period {period:.3} s)",
                    a.step, b.step
                ),
            );
        } else if dt > 1.5 * period {
            push(
                at(*ta),
                format!(
                    "gap: {:.0} ms between steps {} and {} (period {:.0} ms)",
                    dt * 1e3,
                    a.step,
                    b.step,
                    period * 1e3
                ),
            );
        }
        if b.step > a.step + 1 {
            push(
                at(*tb),
                format!("{} missing", span("step", a.step + 1, b.step - 1)),
            );
        }
    }
    let acted: std::collections::HashSet<u64> = ep.actions.iter().map(|(_, a)| a.step).collect();
    for (t, o) in &ep.observations {
        if !acted.contains(&o.step) {
            push(at(*t), format!("step {} has no action", o.step));
        }
    }
    for (t, a) in &ep.actions {
        if !a.held && a.action.iter().any(|v| !v.is_finite()) {
            push(at(*t), format!("step {} has a non-finite action", a.step));
        }
    }
    let index = crate::io::replay::read_image_index(path)?;
    let first_obs = ep.observations[0].0;
    for cam in ["/camera/third_person", "/camera/wrist"] {
        let Some(frames) = index.get(cam) else {
            if cam == "/camera/third_person" {
                push(0.0, format!("no {cam} images (a missing camera)"));
            }
            continue;
        };
        if frames.first().is_some_and(|f| f.0 > first_obs) {
            push(
                0.0,
                format!(
                    "{cam}: no frame before the first step (the first arrives {:.3} s later)",
                    at(frames[0].0)
                ),
            );
        }
        for w in frames.windows(2) {
            if w[1].0 < w[0].0 {
                push(at(w[1].0), format!("{cam}: clock jumps back"));
            } else if (w[1].0 - w[0].0) as f64 * 1e-9 > 5.0 * period {
                push(
                    at(w[0].0),
                    format!(
                        "{cam}: no frame for {:.3} s (missing frames)",
                        (w[1].0 - w[0].0) as f64 * 1e-9
                    ),
                );
            }
        }
    }
    if let Some(frames) = index.get("/tactile") {
        for w in frames.windows(2) {
            if w[1].0 < w[0].0 {
                push(at(w[1].0), "/tactile: clock jumps back".into());
            }
            if let (Some(a), Some(b)) = (w[0].1, w[1].1) {
                if b > a + 1 {
                    push(
                        at(w[1].0),
                        format!(
                            "/tactile: {} missing from the stream",
                            span("frame", a + 1, b - 1)
                        ),
                    );
                }
            }
        }
        let seqs: std::collections::HashSet<u64> = frames.iter().filter_map(|f| f.1).collect();
        for (t, p) in &ep.tactile_pairs {
            for s in [p.seq, p.prev_seq] {
                if !seqs.contains(&s) {
                    push(
                        at(*t),
                        format!("step {}: its tactile frame {s} is not in /tactile", p.step),
                    );
                }
            }
        }
    }
    Ok(out)
}

/// Every problem in the episodes of `files`; an unreadable log is one problem.
pub fn check(files: &[PathBuf]) -> Result<Vec<Problem>> {
    let mut problems = Vec::new();
    for f in files {
        match read_episode(f) {
            Ok(ep) => problems.extend(check_episode(f, &ep)?),
            Err(e) => problems.push(Problem {
                path: f.clone(),
                t_s: 0.0,
                what: format!("unreadable: {e:#}"),
            }),
        }
    }
    Ok(problems)
}
