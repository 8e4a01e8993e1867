//! The paper's evaluation metrics, per (task, method).
//!
//! # Definitions
//!
//! - **Success (%)**: labelled episodes whose label says success *or* direct (a first-attempt
//!   insertion/opening is a success too), over labelled episodes.
//! - **Direct (%)**: labelled episodes labelled direct, over labelled episodes.
//! - **Avg. max force (N)**: per episode, the maximum over its observations of
//!   ‖`O_F_ext_hat_K[0..3]`‖ (force only, torque ignored); then mean ± std over episodes.
//! - **Avg. time (s)**: per episode, the last observation's log time minus the first's; then
//!   mean ± std over episodes.
//!
//! Force and time are averaged over **all labelled rollouts, failures included**, not over
//! successes only. The TacFiLM paper (`tacfilm-paper.tex`, "Evaluation Metrics") defines its
//! table columns as "average maximum force exerted (N) and average time to task completion across
//! all rollouts (s)" and "We report mean values across trials"; the results table's caption gives
//! the rollout counts (30 per method in distribution, 15 out of distribution) without restricting
//! to successes. The numbers confirm it: on HDMI plugging, OpenVLA-OFT succeeds in 6.67 % of 15
//! rollouts, i.e. once, yet reports 10.71 ± 8.93 N and 166.88 ± 38.29 s; an average over one
//! successful rollout would have no spread, so failures are in it. Only the
//! force/time *figure* is restricted ("across successfully recovered insertions"); that is not
//! what this table reproduces. A failed episode's time is therefore how long it ran (until the
//! time limit or the operator stopped it).
//!
//! The paper does not say which standard deviation it reports. We use the **population** standard
//! deviation (ddof = 0, NumPy's `np.std` default): √(Σ(xᵢ − x̄)² / n). With n = 30 the sample std
//! (ddof = 1) would be √(30/29) ≈ 1.7 % larger.
//!
//! Episodes without a label are counted in `unlabelled` and left out of every other number: an
//! episode nobody judged is an aborted run or one still to be labelled, not a trial. Labelled
//! episodes without observations count for success/direct but not for force/time. A statistic
//! with no episodes to average is NaN (`null` in JSON, `–` in the table).

use super::Episode;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// One row of the results table.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct MethodStats {
    pub task: String,
    pub method: String,
    /// All episodes of this (task, method), labelled or not.
    pub episodes: usize,
    pub unlabelled: usize,
    pub success_pct: f64,
    pub direct_pct: f64,
    pub max_force_mean: f64,
    pub max_force_std: f64,
    pub time_mean_s: f64,
    pub time_std_s: f64,
}

/// Peak ‖force‖ over the episode in N; `None` without observations. NaN samples are skipped.
pub fn max_force(ep: &Episode) -> Option<f64> {
    ep.observations
        .iter()
        .map(|(_, o)| o.force_magnitude())
        .filter(|f| !f.is_nan())
        .fold(None, |m: Option<f64>, f| Some(m.map_or(f, |m| m.max(f))))
}

/// Seconds from the first observation to the last; `None` without observations.
pub fn completion_time_s(ep: &Episode) -> Option<f64> {
    let first = ep.observations.iter().map(|(t, _)| *t).min()?;
    let last = ep.observations.iter().map(|(t, _)| *t).max()?;
    Some((last - first) as f64 / 1e9)
}

/// Groups episodes by the task and method in their metadata (`"?"` when it is missing) and
/// computes each group's row, sorted by task then method.
pub fn evaluate(episodes: &[Episode]) -> Vec<MethodStats> {
    let mut groups: BTreeMap<(String, String), Vec<&Episode>> = BTreeMap::new();
    for ep in episodes {
        let (task, method) = match &ep.meta {
            Some(m) => (m.task.clone(), m.method.clone()),
            None => ("?".to_string(), "?".to_string()),
        };
        groups.entry((task, method)).or_default().push(ep);
    }
    groups
        .into_iter()
        .map(|((task, method), eps)| {
            let labelled: Vec<&Episode> =
                eps.iter().copied().filter(|e| e.label.is_some()).collect();
            let n = labelled.len();
            let count = |f: &dyn Fn(&Episode) -> bool| labelled.iter().filter(|e| f(e)).count();
            let pct = |k: usize| {
                if n == 0 {
                    f64::NAN
                } else {
                    100.0 * k as f64 / n as f64
                }
            };
            let successes = count(&|e| e.label.as_ref().is_some_and(|l| l.is_success()));
            let directs = count(&|e| e.label.as_ref().is_some_and(|l| l.direct));
            let forces: Vec<f64> = labelled.iter().filter_map(|e| max_force(e)).collect();
            let times: Vec<f64> = labelled
                .iter()
                .filter_map(|e| completion_time_s(e))
                .collect();
            let (max_force_mean, max_force_std) = mean_std(&forces);
            let (time_mean_s, time_std_s) = mean_std(&times);
            MethodStats {
                task,
                method,
                episodes: eps.len(),
                unlabelled: eps.len() - n,
                success_pct: pct(successes),
                direct_pct: pct(directs),
                max_force_mean,
                max_force_std,
                time_mean_s,
                time_std_s,
            }
        })
        .collect()
}

/// Mean and population standard deviation (ddof = 0); NaN for no values.
fn mean_std(x: &[f64]) -> (f64, f64) {
    if x.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// The results table in the paper's column order, two decimals, `mean ± std`.
pub fn markdown_table(stats: &[MethodStats]) -> String {
    fn num(x: f64) -> String {
        if x.is_finite() {
            format!("{x:.2}")
        } else {
            "–".to_string()
        }
    }
    fn pm(m: f64, s: f64) -> String {
        if m.is_finite() {
            format!("{} ± {}", num(m), num(s))
        } else {
            "–".to_string()
        }
    }
    let mut out = String::from(
        "| Task | Method | Episodes | Unlabelled | Success (%) | Direct (%) | Avg. Max Force (N) | Avg. Time (s) |\n\
         |---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for s in stats {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            s.task.replace('|', "\\|"),
            s.method.replace('|', "\\|"),
            s.episodes,
            s.unlabelled,
            num(s.success_pct),
            num(s.direct_pct),
            pm(s.max_force_mean, s.max_force_std),
            pm(s.time_mean_s, s.time_std_s),
        ));
    }
    out
}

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
pub const CSV_COLUMNS: [&str; 10] = [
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
];

#[cfg(test)]
mod tests {
    use super::super::{EpisodeMeta, Label, ObservationRecord};
    use super::*;

    fn ep(method: &str, label: Option<Label>, forces: &[[f64; 3]], dt_ns: u64) -> Episode {
        let observations = forces
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let o = ObservationRecord {
                    step: i as u64,
                    q: [0.0; 7],
                    dq: [0.0; 7],
                    ee_pose: [0.0; 16],
                    wrench: [f[0], f[1], f[2], 100.0, 100.0, 100.0],
                    gripper_width: 0.0,
                    gripper_closed: true,
                };
                (5 + i as u64 * dt_ns, o)
            })
            .collect();
        Episode {
            meta: Some(EpisodeMeta {
                task: "t".into(),
                method: method.into(),
                ..Default::default()
            }),
            label,
            observations,
            ..Default::default()
        }
    }

    #[test]
    fn edge_cases() {
        assert!(evaluate(&[]).is_empty());
        let none = ep("a", None, &[[1.0, 0.0, 0.0]], 1);
        let empty = ep(
            "a",
            Some(Label {
                success: true,
                ..Default::default()
            }),
            &[],
            1,
        );
        let s = &evaluate(&[none, empty])[0];
        assert_eq!(
            (s.episodes, s.unlabelled, s.success_pct, s.direct_pct),
            (2, 1, 100.0, 0.0)
        );
        assert!(s.max_force_mean.is_nan() && s.time_std_s.is_nan());
        let t = markdown_table(&evaluate(&[ep("a|b", None, &[], 1)]));
        assert!(
            t.ends_with("| t | a\\|b | 1 | 1 | – | – | – | – |\n"),
            "{t}"
        );
        // Torque is not force, and NaN samples do not poison the peak.
        let e = ep("a", None, &[[f64::NAN, 0.0, 0.0], [0.0, -2.0, 0.0]], 1);
        assert_eq!(max_force(&e), Some(2.0));
        assert_eq!(completion_time_s(&e), Some(1e-9));
        let mut anon = ep("a", None, &[], 1);
        anon.meta = None;
        assert_eq!(evaluate(&[anon])[0].method, "?");
    }

    #[test]
    fn episode_rows() {
        use super::super::SafetyEvent;
        let lab = |success, direct| {
            Some(Label {
                success,
                direct,
                ..Default::default()
            })
        };
        let mut e = ep(
            "a",
            lab(false, true),
            &[[3.0, 4.0, 0.0], [1.0, 0.0, 0.0]],
            500_000_000,
        );
        e.safety = vec![
            (
                100,
                SafetyEvent {
                    step: 0,
                    kind: "stop".into(),
                    reason: "force limit".into(),
                },
            ),
            (
                2_000_000_005,
                SafetyEvent {
                    step: 2,
                    kind: "stop".into(),
                    reason: "episode end: time limit of 2 s reached".into(),
                },
            ),
            (
                2_000_000_006,
                SafetyEvent {
                    step: 2,
                    kind: "hold".into(),
                    reason: "x".into(),
                },
            ),
        ];
        let r = EpisodeRow::new(Path::new("d/e.mcap"), &e);
        assert_eq!(
            r,
            EpisodeRow {
                path: "d/e.mcap".into(),
                task: "t".into(),
                method: "a".into(),
                label: "direct".into(),
                steps: 2,
                duration_s: Some((2_000_000_006 - 5) as f64 / 1e9),
                max_force_n: Some(5.0),
                completion_s: Some(0.5),
                stop_reason: "time limit of 2 s reached".into(),
                complete: false,
            }
        );
        let labels: Vec<String> = [lab(true, false), lab(false, false), None]
            .into_iter()
            .map(|l| EpisodeRow::new(Path::new("x"), &ep("a", l, &[], 1)).label)
            .collect();
        assert_eq!(labels, ["success", "fail", "unlabelled"]);
        let bare = EpisodeRow::new(Path::new("x"), &Episode::default());
        assert_eq!(
            (bare.task.as_str(), bare.duration_s, bare.max_force_n),
            ("?", None, None)
        );
        let mut out = Vec::new();
        write_csv(&[], &mut out).unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            CSV_COLUMNS.join(",") + "\r\n"
        );
    }
}
