//! Episode logs: one MCAP file per rollout, its reader, and the evaluation metrics.
//!
//! # File layout
//!
//! Every message is JSON (`message_encoding = "json"`) with a `jsonschema` schema, so Foxglove
//! and the `mcap` CLI read the files without our code. Chunks are zstd-compressed.
//!
//! | topic | schema | written by |
//! |---|---|---|
//! | `/episode` | `tacfilm.EpisodeMeta` | [`EpisodeLog::create`] (also an MCAP Metadata record named `episode`) |
//! | `/observation` | `tacfilm.Observation` | [`EpisodeLog::observation`] |
//! | `/joint_states` | `foxglove.JointStates` | [`EpisodeLog::observation`] (derived) |
//! | `/ee_pose` | `foxglove.PoseInFrame` | [`EpisodeLog::observation`] (derived, frame `base`) |
//! | `/wrench` | `tacfilm.Wrench` | [`EpisodeLog::observation`] (derived) |
//! | `/action` | `tacfilm.Action` | [`EpisodeLog::action`] |
//! | `/chunk` | `tacfilm.Chunk` | [`EpisodeLog::chunk`] |
//! | `/film` | `tacfilm.Film` | [`EpisodeLog::film`] |
//! | `/timing` | `tacfilm.Timing` | [`EpisodeLog::timing`] |
//! | `/safety` | `tacfilm.SafetyEvent` | [`EpisodeLog::safety`] |
//! | `/episode/label` | `tacfilm.Label` | [`EpisodeLog::label`], [`relabel`] |
//! | `/tactile/pair` | `tacfilm.TactilePair` | [`EpisodeLog::tactile_pair`]: the two sensor frames (by `sequence`) the policy was given at each step |
//! | any image topic | `foxglove.CompressedImage` | [`EpisodeLog::image`] |
//!
//! `/tactile` holds every frame the sensor delivered (its own stream, at its own rate), each
//! with the sensor's timestamp as log time and its `sequence` number as an extra field of the
//! image message; frames that arrived as JPEG are stored as received, others as PNG (lossless),
//! so the pair of a step decodes to exactly the pixels the policy saw. `/tactile/background`
//! holds the background. Older logs hold one JPEG tactile frame per control step and no
//! `/tactile/pair`.
//!
//! Log times are nanoseconds on whatever clock the caller uses for every call, including
//! [`EpisodeMeta::started_unix_ns`]; UNIX time is expected so that Foxglove shows wall-clock
//! times. Completion time is computed from log-time differences only, so any clock works for
//! the metrics.
//!
//! # Crash safety
//!
//! The writer closes the current chunk and flushes the file at least once per second of log time
//! (and of wall time), whenever 1 MiB of message data is pending, and right after a `stop`
//! safety event and a label. Chunks are assembled in memory and reach the file whole, so after a crash or
//! `kill -9` the file is a valid MCAP data section followed by, at worst, one partially written
//! record, and lacks only its summary and footer. At most about the last second of messages is
//! lost. (Flushing hands the bytes to the kernel; it does not `fsync`, so a power cut can lose
//! more. [`EpisodeLog::finish`] does `fsync`.)
//!
//! # Reading a log that lost its footer
//!
//! [`read_episode`] always scans the file linearly, stops quietly at a truncated tail, and sets
//! [`Episode::complete`] to `false` when there is no footer. A damaged file (a flipped byte, a
//! corrupt length, garbage) costs only the chunks the damage touched: every length is checked
//! against the file before anything is allocated, a chunk failing its CRC is skipped, and the
//! scan picks up again at the next intact record ([`Episode::report`] says what was lost). Only
//! regular files are read. To repair such a file for other tools, either:
//! - `mcap recover episode.mcap -o fixed.mcap` (the `mcap` CLI from foxglove/mcap), or
//! - `tacfilm label episode.mcap --success|--direct|--fail`: [`relabel`] rewrites every message
//!   it can read into a complete file, with the label added.
//!
//! Without either, Python's `mcap` package reads what was written if told not to look for the
//! summary: `NonSeekingReader(f).iter_messages(log_time_order=False)` (it raises `EndOfFile` at
//! the cut; `make_reader` picks the seeking reader, which fails on a missing footer).

pub mod eval;
mod images;
pub mod plot;
mod reader;
mod writer;

pub use eval::{
    completion_time_s, evaluate, markdown_table, max_force, write_csv, EpisodeRow, MethodStats,
    CSV_COLUMNS,
};
pub use images::{
    decode_logged_image, decoded_image_bytes, read_log_images, ImageBytes, LogImages, RawImage,
    IMAGE_SCHEMA, MAX_IMAGE_SIDE,
};
pub use plot::{
    legend, plot, plot_size, register_fonts, PLOT_HEADER_HEIGHT, PLOT_ROW_HEIGHT, PLOT_WIDTH,
};
pub use reader::{read_episode, relabel, Episode, ReadReport};
pub use writer::{check_new_log_path, quaternion_from_o_t_ee, EpisodeLog};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Topic names (see the module documentation for their schemas).
pub mod topics {
    pub const EPISODE: &str = "/episode";
    pub const OBSERVATION: &str = "/observation";
    pub const JOINT_STATES: &str = "/joint_states";
    pub const EE_POSE: &str = "/ee_pose";
    pub const WRENCH: &str = "/wrench";
    pub const ACTION: &str = "/action";
    pub const CHUNK: &str = "/chunk";
    pub const FILM: &str = "/film";
    pub const TIMING: &str = "/timing";
    pub const SAFETY: &str = "/safety";
    pub const LABEL: &str = "/episode/label";
    pub const TACTILE: &str = "/tactile";
    pub const TACTILE_PAIR: &str = "/tactile/pair";
    /// The tactile background frame, logged once at the start.
    pub const TACTILE_BACKGROUND: &str = "/tactile/background";
}

/// Name of the MCAP Metadata record that holds [`EpisodeMeta`].
pub const METADATA_NAME: &str = "episode";

/// What was run: written once at the start of the episode.
#[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
pub struct EpisodeMeta {
    pub task: String,
    pub method: String,
    pub prompt: String,
    pub checkpoint: String,
    pub checkpoint_hash: String,
    pub robot: String,
    /// Control rate the runtime aimed for.
    #[serde(deserialize_with = "nullable::f64")]
    pub hz: f64,
    pub started_unix_ns: u64,
    #[serde(default)]
    pub extra: BTreeMap<String, String>,
}

impl EpisodeMeta {
    /// The flat string map stored in the MCAP Metadata record (`extra` keys get an `extra.`
    /// prefix so they cannot shadow the fixed fields).
    pub fn to_metadata_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("task".into(), self.task.clone());
        m.insert("method".into(), self.method.clone());
        m.insert("prompt".into(), self.prompt.clone());
        m.insert("checkpoint".into(), self.checkpoint.clone());
        m.insert("checkpoint_hash".into(), self.checkpoint_hash.clone());
        m.insert("robot".into(), self.robot.clone());
        // f64's Display is the shortest string that parses back to the same value.
        m.insert("hz".into(), self.hz.to_string());
        m.insert("started_unix_ns".into(), self.started_unix_ns.to_string());
        for (k, v) in &self.extra {
            m.insert(format!("extra.{k}"), v.clone());
        }
        m
    }

    /// Inverse of [`Self::to_metadata_map`]; missing keys become empty or zero.
    pub fn from_metadata_map(m: &BTreeMap<String, String>) -> Self {
        let s = |k: &str| m.get(k).cloned().unwrap_or_default();
        EpisodeMeta {
            task: s("task"),
            method: s("method"),
            prompt: s("prompt"),
            checkpoint: s("checkpoint"),
            checkpoint_hash: s("checkpoint_hash"),
            robot: s("robot"),
            hz: m.get("hz").and_then(|v| v.parse().ok()).unwrap_or(f64::NAN),
            started_unix_ns: m
                .get("started_unix_ns")
                .and_then(|v| v.parse().ok())
                .unwrap_or(0),
            extra: m
                .iter()
                .filter_map(|(k, v)| k.strip_prefix("extra.").map(|k| (k.to_string(), v.clone())))
                .collect(),
        }
    }
}

/// Robot state at one control step (the fields of libfranka's `RobotState` the policy and the
/// metrics use).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ObservationRecord {
    pub step: u64,
    #[serde(deserialize_with = "nullable::arr")]
    pub q: [f64; 7],
    #[serde(deserialize_with = "nullable::arr")]
    pub dq: [f64; 7],
    /// `O_T_EE`, column-major 4×4 as libfranka gives it (translation in elements 12..15).
    #[serde(deserialize_with = "nullable::arr")]
    pub ee_pose: [f64; 16],
    /// `O_F_ext_hat_K`: estimated external force (N, 0..3) and torque (Nm, 3..6) in the base frame.
    #[serde(deserialize_with = "nullable::arr")]
    pub wrench: [f64; 6],
    #[serde(deserialize_with = "nullable::f64")]
    pub gripper_width: f64,
    pub gripper_closed: bool,
}

impl ObservationRecord {
    /// ‖`O_F_ext_hat_K[0..3]`‖ in N: the force the metrics use.
    pub fn force_magnitude(&self) -> f64 {
        let f = &self.wrench;
        (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt()
    }
}

/// The command sent at one control step.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ActionRecord {
    pub step: u64,
    pub chunk: u64,
    pub index_in_chunk: u32,
    /// The policy's action, unnormalized.
    #[serde(deserialize_with = "nullable::vec")]
    pub action: Vec<f64>,
    /// Cartesian target sent to the arm, column-major like `O_T_EE`.
    #[serde(deserialize_with = "nullable::arr")]
    pub target_pose: [f64; 16],
    #[serde(deserialize_with = "nullable::f64")]
    pub gripper: f64,
    /// The safety layer held the arm instead of sending this action.
    pub held: bool,
}

/// One policy call: the whole predicted chunk, before and after unnormalization.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ChunkRecord {
    pub chunk: u64,
    /// Control step at which the chunk starts.
    pub step: u64,
    #[serde(deserialize_with = "nullable::vec2")]
    pub normalized: Vec<Vec<f64>>,
    #[serde(deserialize_with = "nullable::vec2")]
    pub actions: Vec<Vec<f64>>,
    #[serde(deserialize_with = "nullable::f64")]
    pub inference_ms: f64,
}

/// Norms of one block's FiLM γ and β: how strongly touch modulated vision there.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct FilmNorm {
    pub block: u32,
    #[serde(deserialize_with = "nullable::f64")]
    pub gamma_l2: f64,
    #[serde(deserialize_with = "nullable::f64")]
    pub beta_l2: f64,
}

/// Per-chunk FiLM norms, one list per vision tower.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct FilmRecord {
    pub chunk: u64,
    pub towers: Vec<Vec<FilmNorm>>,
}

/// The tactile pair the policy was given at one control step: frame `seq` of `/tactile` and the
/// frame `frame_stride` before it in the sensor's stream (`prev_seq`), by their `sequence`.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct TactilePairRecord {
    pub step: u64,
    pub seq: u64,
    pub prev_seq: u64,
    /// The sensor's timestamps of the two frames (the log times of their `/tactile` messages).
    pub t_ns: u64,
    pub prev_t_ns: u64,
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct TimingRecord {
    pub step: u64,
    /// Time since the previous step started.
    #[serde(deserialize_with = "nullable::f64")]
    pub period_ms: f64,
    /// From the observation being read to the command being sent.
    #[serde(deserialize_with = "nullable::f64")]
    pub obs_to_cmd_ms: f64,
    /// Set on steps that ran the policy.
    #[serde(default)]
    pub inference_ms: Option<f64>,
    /// Control ticks skipped before this step because the loop was late (a missed deadline:
    /// the previous step overran its period). 0 in older logs.
    #[serde(default)]
    pub missed_ticks: u64,
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct SafetyEvent {
    pub step: u64,
    /// `"hold"`, `"stop"`, `"clamp"` or `"discard"` (an inferred chunk that was not used).
    pub kind: String,
    pub reason: String,
}

/// The operator's verdict at the end of the episode.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
pub struct Label {
    /// The object ended fully inserted / the drawer fully open (directly or after recovery).
    pub success: bool,
    /// Inserted/opened on the first attempt, without a recovery. Implies success.
    pub direct: bool,
    #[serde(default)]
    pub note: String,
}

impl Label {
    /// The operator's key at the end of an episode: `y` success, `d` direct (first-attempt)
    /// success, `n` failure. Any other key gives `None`.
    pub fn from_operator_key(key: char, note: &str) -> Option<Label> {
        let (success, direct) = match key.to_ascii_lowercase() {
            'y' => (true, false),
            'd' => (true, true),
            'n' => (false, false),
            _ => return None,
        };
        Some(Label {
            success,
            direct,
            note: note.to_string(),
        })
    }

    /// Success as the metrics count it: a direct episode is a success even if only `direct`
    /// was set.
    pub fn is_success(&self) -> bool {
        self.success || self.direct
    }
}

/// Which verdict `tacfilm label` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LabelKind {
    Success,
    Direct,
    Fail,
}

impl LabelKind {
    pub fn to_label(self, note: &str) -> Label {
        let (success, direct) = match self {
            LabelKind::Success => (true, false),
            LabelKind::Direct => (true, true),
            LabelKind::Fail => (false, false),
        };
        Label {
            success,
            direct,
            note: note.to_string(),
        }
    }
}

/// `tacfilm label LOG --success|--direct|--fail [--note TEXT]`: rewrites the log with the
/// label added (the latest label wins). Returns the process exit code. A damaged log is rewritten
/// with everything that could be read from it (see [`relabel`]); the original stays in place
/// until the new file is complete, checked and synced.
pub fn label_cli(path: &Path, kind: LabelKind, note: Option<&str>) -> Result<i32> {
    let label = kind.to_label(note.unwrap_or(""));
    let before = read_episode(path).with_context(|| format!("reading {}", path.display()))?;
    relabel(path, &label)?;
    let verdict = match kind {
        LabelKind::Success => "success",
        LabelKind::Direct => "direct success",
        LabelKind::Fail => "failure",
    };
    match &before.label {
        Some(old) => eprintln!(
            "{}: labelled {verdict} (was success={} direct={})",
            path.display(),
            old.success,
            old.direct
        ),
        None => eprintln!("{}: labelled {verdict}", path.display()),
    }
    let r = &before.report;
    if r.damaged() {
        eprintln!(
            "{}: the log was damaged ({}); it was rewritten complete with the {} message(s) that \
             could be read",
            path.display(),
            r.describe(),
            r.messages + r.orphan_messages
        );
    } else if !before.complete {
        eprintln!(
            "{}: the log had no footer (the run was interrupted); it was rewritten complete",
            path.display()
        );
    }
    Ok(0)
}

/// `tacfilm eval LOG... [--json] [--plot F.png] [--csv F.csv|-]`: prints the metrics table
/// and, where the logs allow, the paired comparisons, touch use slopes and FiLM variance
/// (markdown tables, or with `--json` one object `{rows, paired, touch_slopes, film_variance}`,
/// `rows` being the table's [`MethodStats`]) on stdout. Directories are searched recursively for
/// `*.mcap` (see [`collect_logs`]). Unreadable files are reported on stderr and make the exit
/// code 1; the table still covers the rest. `plot_path` gets the comparison figure ([`plot`]),
/// and `F-offset.png` beside it success against |in-hand offset| when episodes carry
/// `inhand_tip_mm`; `csv_path` gets one row per episode read ([`EpisodeRow`], [`write_csv`]); with `-` the CSV
/// goes to stdout and the table to stderr, so that stdout is the CSV alone.
pub fn eval_cli(
    paths: &[PathBuf],
    json: bool,
    plot_path: Option<&Path>,
    csv_path: Option<&Path>,
) -> Result<i32> {
    let (files, walk_errors) = collect_logs(paths);
    for e in &walk_errors {
        eprintln!("error: {e:#}");
    }
    if files.is_empty() {
        bail!("no .mcap files in {:?}", paths);
    }
    let mut episodes = Vec::with_capacity(files.len());
    let mut rows = Vec::with_capacity(files.len());
    let mut failed = walk_errors.len();
    for f in &files {
        // `read_episode` already turns a panic into an error; this also covers the code here.
        let read = std::panic::catch_unwind(|| read_episode(f))
            .unwrap_or_else(|_| Err(anyhow::anyhow!("{}: reading the log panicked", f.display())));
        match read {
            Ok(ep) => {
                if ep.report.damaged() {
                    eprintln!(
                        "warning: {}: damaged ({}); using what could be read",
                        f.display(),
                        ep.report.describe()
                    );
                } else if !ep.complete {
                    eprintln!(
                        "warning: {}: no footer (interrupted run); using what was written",
                        f.display()
                    );
                }
                if ep.meta.is_none() {
                    eprintln!(
                        "warning: {}: no episode metadata; grouped as task/method \"?\"",
                        f.display()
                    );
                }
                if csv_path.is_some() {
                    rows.push(EpisodeRow::new(f, &ep));
                }
                episodes.push(ep);
            }
            Err(e) => {
                eprintln!("error: {}: {e:#}", f.display());
                failed += 1;
            }
        }
    }
    // `--json`: one object, `{rows, paired, touch_slopes, film_variance}` ([`eval::EvalReport`]).
    let full = eval::eval_report(&episodes);
    let report = if json {
        format!("{}\n", serde_json::to_string_pretty(&full)?)
    } else {
        eval::report_markdown(&full)
    };
    match csv_path {
        Some(p) if p == Path::new("-") => {
            eprint!("{report}");
            let stdout = std::io::stdout();
            write_csv(&rows, stdout.lock()).context("writing the CSV to stdout")?;
        }
        Some(p) => {
            print!("{report}");
            let mut file = crate::files::AtomicFile::create(p)?;
            write_csv(&rows, &mut file).with_context(|| format!("writing {}", p.display()))?;
            file.commit()?;
            eprintln!("{} episode rows written to {}", rows.len(), p.display());
        }
        None => print!("{report}"),
    }
    if let Some(out) = plot_path {
        plot(&episodes, out)?;
        eprintln!("plot written to {} (colours by method:)", out.display());
        for (method, [r, g, b]) in legend(&episodes) {
            eprintln!("  #{r:02x}{g:02x}{b:02x}  {method}");
        }
        let offset = plot::offset_plot_path(out);
        if plot::plot_offset(&episodes, &offset)? {
            eprintln!(
                "success against |in-hand offset| written to {}",
                offset.display()
            );
        }
    }
    Ok(if failed > 0 { 1 } else { 0 })
}

/// Directory levels [`collect_logs`] descends at most.
pub const MAX_LOG_DIR_DEPTH: usize = 32;

/// The log files named by `paths`: files as given (whatever their extension), directories
/// searched recursively for `*.mcap`, in sorted order. Symlinks are followed, but each directory
/// is entered once (by device and inode), so symlink loops end, and each file is listed once
/// (by device and inode, i.e. its canonical identity), however many paths lead to it. Depth is
/// bounded by [`MAX_LOG_DIR_DEPTH`]. Also returns the directories that could not be listed and
/// the paths that could not be examined; a path that does not exist is listed as a file so that
/// reading it reports the error.
pub fn collect_logs(paths: &[PathBuf]) -> (Vec<PathBuf>, Vec<anyhow::Error>) {
    let mut w = LogWalk::default();
    for p in paths {
        w.visit(p, 0);
    }
    (w.files, w.errors)
}

#[derive(Default)]
struct LogWalk {
    files: Vec<PathBuf>,
    errors: Vec<anyhow::Error>,
    dirs_seen: std::collections::HashSet<(u64, u64)>,
    files_seen: std::collections::HashSet<(u64, u64)>,
    paths_seen: std::collections::HashSet<PathBuf>,
}

impl LogWalk {
    fn visit(&mut self, p: &Path, depth: usize) {
        // `metadata` follows symlinks and does not open the file: a FIFO does not block here.
        let md = match std::fs::metadata(p) {
            Ok(md) => md,
            Err(_) => {
                // Dangling link, missing file, no permission: reading it reports why.
                if self.paths_seen.insert(p.to_path_buf()) {
                    self.files.push(p.to_path_buf());
                }
                return;
            }
        };
        let id = file_id(&md);
        if md.is_dir() {
            if depth > MAX_LOG_DIR_DEPTH {
                self.errors.push(anyhow::anyhow!(
                    "{}: more than {MAX_LOG_DIR_DEPTH} directory levels deep; not searched",
                    p.display()
                ));
                return;
            }
            if let Some(id) = id {
                if !self.dirs_seen.insert(id) {
                    return; // a loop, or a second path to a directory already searched
                }
            }
            let mut entries: Vec<PathBuf> = match std::fs::read_dir(p) {
                Ok(rd) => rd.filter_map(|e| e.ok().map(|e| e.path())).collect(),
                Err(e) => {
                    self.errors
                        .push(anyhow::Error::new(e).context(format!("listing {}", p.display())));
                    return;
                }
            };
            entries.sort();
            for e in entries {
                let is_dir = std::fs::metadata(&e).is_ok_and(|m| m.is_dir());
                if is_dir || e.extension().is_some_and(|x| x == "mcap") {
                    self.visit(&e, depth + 1);
                }
            }
            return;
        }
        // Named files are taken whatever their extension: the user asked for them.
        let new = match id {
            Some(id) => self.files_seen.insert(id),
            None => self.paths_seen.insert(p.to_path_buf()),
        };
        if new {
            self.files.push(p.to_path_buf());
        }
    }
}

#[cfg(unix)]
fn file_id(md: &std::fs::Metadata) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    Some((md.dev(), md.ino()))
}

#[cfg(not(unix))]
fn file_id(_: &std::fs::Metadata) -> Option<(u64, u64)> {
    None
}

/// serde_json writes non-finite floats as `null`. A NaN in a log is exactly what one wants to
/// inspect after a bad rollout, so reading maps `null` back to NaN instead of failing.
mod nullable {
    use serde::de::Error;
    use serde::{Deserialize, Deserializer};

    fn v(x: Option<f64>) -> f64 {
        x.unwrap_or(f64::NAN)
    }

    pub fn f64<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(v(Option::<f64>::deserialize(d)?))
    }

    pub fn vec<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<Option<f64>>::deserialize(d)?
            .into_iter()
            .map(v)
            .collect())
    }

    pub fn vec2<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Vec<f64>>, D::Error> {
        Ok(Vec::<Vec<Option<f64>>>::deserialize(d)?
            .into_iter()
            .map(|row| row.into_iter().map(v).collect())
            .collect())
    }

    pub fn arr<'de, D: Deserializer<'de>, const N: usize>(d: D) -> Result<[f64; N], D::Error> {
        let x = vec(d)?;
        let n = x.len();
        x.try_into()
            .map_err(|_| D::Error::invalid_length(n, &format!("an array of {N} numbers").as_str()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metadata_map_round_trip() {
        let mut extra = BTreeMap::new();
        extra.insert("operator".to_string(), "ab".to_string());
        let m = EpisodeMeta {
            task: "circle-peg-3mm".into(),
            method: "tacfilm".into(),
            prompt: "insert the peg".into(),
            checkpoint: "/ckpt".into(),
            checkpoint_hash: "abc".into(),
            robot: "panda".into(),
            hz: 14.999999,
            started_unix_ns: 1_700_000_000_123_456_789,
            extra,
        };
        assert_eq!(EpisodeMeta::from_metadata_map(&m.to_metadata_map()), m);
    }

    #[test]
    fn nan_survives_json() {
        let o = ObservationRecord {
            step: 1,
            q: [f64::NAN; 7],
            dq: [0.0; 7],
            ee_pose: [0.0; 16],
            wrench: [1.0, f64::INFINITY, 0.0, 0.0, 0.0, 0.0],
            gripper_width: f64::NAN,
            gripper_closed: true,
        };
        let s = serde_json::to_string(&o).unwrap();
        let back: ObservationRecord = serde_json::from_str(&s).unwrap();
        assert!(back.q.iter().all(|x| x.is_nan()));
        assert!(back.wrench[1].is_nan() && back.wrench[0] == 1.0);
        assert!(back.gripper_width.is_nan());
        assert!(
            serde_json::from_str::<ObservationRecord>(&s.replace("\"q\":[null,", "\"q\":["))
                .is_err()
        );
    }

    #[test]
    fn operator_keys() {
        assert_eq!(
            Label::from_operator_key('y', ""),
            Some(Label {
                success: true,
                direct: false,
                note: "".into()
            })
        );
        assert_eq!(
            Label::from_operator_key('D', "x").map(|l| (l.success, l.direct)),
            Some((true, true))
        );
        assert_eq!(
            Label::from_operator_key('n', "").map(|l| l.is_success()),
            Some(false)
        );
        assert_eq!(Label::from_operator_key('q', ""), None);
        assert!(Label {
            success: false,
            direct: true,
            note: String::new()
        }
        .is_success());
    }
}
