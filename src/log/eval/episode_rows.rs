//! `tacfilm eval --csv`: one row per episode.

use super::Episode;
use super::*;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One episode as a row of `tacfilm eval --csv` (columns in field order, header from the
/// field names). Empty optional fields are empty cells.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct EpisodeRow {
    /// The log file as given (or found under a given directory).
    pub path: String,
    /// From the episode metadata; `"?"` without it, as in [`evaluate`].
    pub task: String,
    pub method: String,
    /// `success` (recovered), `direct` (first attempt), `fail` or `unlabelled`.
    pub label: String,
    /// Observations logged: one per control step.
    pub steps: u64,
    /// Log time from the first to the last runtime record of any kind (observations,
    /// actions, chunks, FiLM norms, timings, safety events; not the label, which can be written
    /// later); empty when there are none.
    pub duration_s: Option<f64>,
    /// [`max_force`]: the peak ‖force‖ in N; empty without observations.
    pub max_force_n: Option<f64>,
    /// [`completion_time_s`]: first to last observation, the time [`evaluate`] averages over
    /// labelled episodes; empty without observations.
    pub completion_s: Option<f64>,
    /// Why the runtime ended the episode: the reason of the last `stop` safety event (its
    /// `episode end: ` prefix dropped); empty when the log has none (e.g. a killed run).
    pub stop_reason: String,
    /// The log ends with its footer and nothing in it was damaged.
    pub complete: bool,
    /// `extra["inhand_tip_mm"]`: |the peg tip's in-hand offset| in mm (simulated runs); empty
    /// when missing.
    pub inhand_tip_mm: Option<f64>,
    /// `extra["sim_seed"]` (simulated runs); empty when missing.
    pub sim_seed: Option<u64>,
    /// `extra["touch"]`: `own`, `none` or `shuffled` (closed-loop touch ablation); empty when
    /// missing. `method` stays the metadata's; [`evaluate`]'s rows append `+touch=…`.
    pub touch: String,
}

impl EpisodeRow {
    pub fn new(path: &Path, ep: &Episode) -> EpisodeRow {
        let (task, method) = match &ep.meta {
            Some(m) => (m.task.clone(), m.method.clone()),
            None => ("?".to_string(), "?".to_string()),
        };
        let label = match &ep.label {
            None => "unlabelled",
            Some(l) if l.direct => "direct",
            Some(l) if l.is_success() => "success",
            Some(_) => "fail",
        };
        let times = ep
            .observations
            .iter()
            .map(|r| r.0)
            .chain(ep.actions.iter().map(|r| r.0))
            .chain(ep.chunks.iter().map(|r| r.0))
            .chain(ep.films.iter().map(|r| r.0))
            .chain(ep.timings.iter().map(|r| r.0))
            .chain(ep.safety.iter().map(|r| r.0));
        let span = times.fold(None, |acc: Option<(u64, u64)>, t| {
            Some(acc.map_or((t, t), |(lo, hi)| (lo.min(t), hi.max(t))))
        });
        let stop_reason = ep
            .safety
            .iter()
            .rev()
            .find(|(_, e)| e.kind == "stop")
            .map(|(_, e)| {
                e.reason
                    .strip_prefix("episode end: ")
                    .unwrap_or(&e.reason)
                    .to_string()
            })
            .unwrap_or_default();
        EpisodeRow {
            path: path.display().to_string(),
            task,
            method,
            label: label.to_string(),
            steps: ep.observations.len() as u64,
            duration_s: span.map(|(lo, hi)| (hi - lo) as f64 / 1e9),
            max_force_n: max_force(ep),
            completion_s: completion_time_s(ep),
            stop_reason,
            complete: ep.complete,
            inhand_tip_mm: extra_f64(ep, "inhand_tip_mm"),
            sim_seed: sim_seed(ep),
            touch: extra(ep, "touch").unwrap_or_default().to_string(),
        }
    }
}

/// Writes `rows` as CSV (RFC 4180: comma-separated, a header row, fields with commas, quotes
/// or line breaks quoted with `"` and inner quotes doubled).
pub fn write_csv<W: std::io::Write>(rows: &[EpisodeRow], w: W) -> Result<()> {
    let mut out = csv::WriterBuilder::new()
        .terminator(csv::Terminator::CRLF)
        .from_writer(w);
    if rows.is_empty() {
        // `serialize` writes the header with the first row; say the columns anyway.
        out.write_record(CSV_COLUMNS)?;
    }
    for r in rows {
        out.serialize(r)?;
    }
    out.flush()?;
    Ok(())
}

/// The CSV header of [`write_csv`].
pub const CSV_COLUMNS: [&str; 13] = [
    "path",
    "task",
    "method",
    "label",
    "steps",
    "duration_s",
    "max_force_n",
    "completion_s",
    "stop_reason",
    "complete",
    "inhand_tip_mm",
    "sim_seed",
    "touch",
];
