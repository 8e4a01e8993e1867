//! LeRobot datasets (`codebase_version` v3.0, the layout of the `lerobot` 0.4 releases): the
//! parquet tables and JSON metadata, written by `tacfilm export` and read back by `tacfilm
//! import` and `tacfilm train --data DS`.
//!
//! # Layout
//!
//! ```text
//! DS/meta/info.json                          features (dtype, shape, names), fps, totals, paths
//! DS/meta/stats.json                         per feature: min, max, mean, std, count, q01..q99
//! DS/meta/tasks.parquet                      task string (pandas index) -> task_index
//! DS/meta/episodes/chunk-000/file-000.parquet one row per episode
//! DS/data/chunk-000/file-000.parquet         one row per frame (a new file past 100 MB)
//! ```
//!
//! Images are `image` features: the Hugging Face `datasets` Image struct `{bytes, path}` with
//! the bytes as logged (PNG, or the JPEG a camera delivered: nothing is re-encoded, so every
//! decoder sees what the log holds). A feature of shape `[1]` is a plain column, `[n]` a
//! fixed-size list.
//!
//! # What tacfilm adds
//!
//! Frames: `observation.images.<camera>` (the newest frame of each camera at the step),
//! `observation.images.tactile` / `observation.images.tactile_prev` (the pair the policy was
//! given, as logged on `/tactile/pair`), `observation.state` (the 8-d proprio vector of
//! `RobotState::proprio`: EE position, axis-angle, the two finger positions; a policy
//! with `proprio_dim` d takes its first d values, zero-padded), `action`, and, so that `import`
//! gives back the logs exactly: `tacfilm.step`, `tacfilm.log_time_ns`, `tacfilm.robot_state`
//! (q, dq, O_T_EE, wrench, gripper width, gripper closed: float64), `tacfilm.tactile_seq` and
//! `tacfilm.tactile_t_ns` (the pair's sensor sequence numbers and timestamps, -1 when unknown).
//! Their names do not start with `observation`, so LeRobot policies leave them alone.
//!
//! Episodes: `outcome` (`success`, `direct`, `fail`, or null when unlabelled), `outcome/success`,
//! `outcome/direct`, `outcome/note`, `tacfilm/meta` (the log's episode metadata as JSON),
//! `tacfilm/source` (the log's file name) and `tacfilm/tactile_background` (PNG bytes of the
//! tactile background, null without one).

use anyhow::{ensure, Result};
use arrow_array::builder::{BinaryBuilder, BooleanBuilder, ListBuilder, StringBuilder};
use arrow_array::{ArrayRef, Int64Array};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// The format version written, and the only major version read.
pub const CODEBASE_VERSION: &str = "v3.0";
pub const INFO_PATH: &str = "meta/info.json";
pub const STATS_PATH: &str = "meta/stats.json";
pub const TASKS_PATH: &str = "meta/tasks.parquet";
pub const EPISODES_DIR: &str = "meta/episodes";
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const CHUNKS_SIZE: usize = 1000;
pub const DATA_FILES_SIZE_IN_MB: usize = 100;
pub const VIDEO_FILES_SIZE_IN_MB: usize = 200;

pub const TACTILE: &str = "observation.images.tactile";
pub const TACTILE_PREV: &str = "observation.images.tactile_prev";
pub const STATE: &str = "observation.state";
pub const ACTION: &str = "action";
pub const IMAGE_PREFIX: &str = "observation.images.";
pub const STEP: &str = "tacfilm.step";
pub const LOG_TIME: &str = "tacfilm.log_time_ns";
pub const ROBOT_STATE: &str = "tacfilm.robot_state";
pub const TACTILE_SEQ: &str = "tacfilm.tactile_seq";
pub const TACTILE_T: &str = "tacfilm.tactile_t_ns";

/// The names of `tacfilm.robot_state`'s 38 values.
pub fn robot_state_names() -> Vec<String> {
    let mut v = Vec::new();
    v.extend((1..=7).map(|i| format!("q{i}")));
    v.extend((1..=7).map(|i| format!("dq{i}")));
    v.extend((0..16).map(|i| format!("O_T_EE{i}")));
    v.extend(["fx", "fy", "fz", "tx", "ty", "tz"].map(String::from));
    v.push("gripper_width".into());
    v.push("gripper_closed".into());
    v
}

/// The names of `observation.state`'s 8 values.
pub const STATE_NAMES: [&str; 8] = [
    "ee_x",
    "ee_y",
    "ee_z",
    "ee_axis_angle_x",
    "ee_axis_angle_y",
    "ee_axis_angle_z",
    "finger_left",
    "finger_right",
];

/// One feature of `meta/info.json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Feature {
    pub dtype: String,
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: Value,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<Value>,
}

impl Feature {
    pub fn image(h: u32, w: u32) -> Feature {
        Feature {
            dtype: "image".into(),
            shape: vec![h as usize, w as usize, 3],
            names: json!(["height", "width", "channels"]),
            info: None,
        }
    }
    pub fn vector(dtype: &str, names: &[String]) -> Feature {
        Feature {
            dtype: dtype.into(),
            shape: vec![names.len()],
            names: json!(names),
            info: None,
        }
    }
    pub fn scalar(dtype: &str) -> Feature {
        Feature {
            dtype: dtype.into(),
            shape: vec![1],
            names: Value::Null,
            info: None,
        }
    }
    pub fn is_image(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }
    /// Values per frame of a numeric feature.
    pub fn width(&self) -> usize {
        self.shape.iter().product()
    }
}

/// `meta/info.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    pub total_frames: usize,
    #[serde(default)]
    pub total_tasks: usize,
    #[serde(default = "chunks_size")]
    pub chunks_size: usize,
    #[serde(default)]
    pub data_files_size_in_mb: usize,
    #[serde(default)]
    pub video_files_size_in_mb: usize,
    pub fps: u32,
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: BTreeMap<String, Feature>,
}

fn chunks_size() -> usize {
    CHUNKS_SIZE
}

/// A path template of `meta/info.json` must stay inside the dataset: relative, without `..`.
fn check_template(info: &Path, key: &str, template: &str) -> Result<()> {
    use std::path::Component;
    let p = Path::new(template);
    let inside = !template.is_empty()
        && p.components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    ensure!(
        inside,
        "{}: {key} {template:?} leaves the dataset's folder (an absolute path or `..`): refused",
        info.display()
    );
    Ok(())
}

/// `{chunk_index:03d}` / `{file_index:03d}` of a path template.
pub fn format_path(template: &str, chunk: usize, file: usize) -> String {
    template
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"))
}

// ---- episodes metadata ----------------------------------------------------------------------

/// One row of `meta/episodes`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeRow {
    pub episode_index: usize,
    pub tasks: Vec<String>,
    pub length: usize,
    pub data_chunk: usize,
    pub data_file: usize,
    pub from_index: usize,
    pub to_index: usize,
    /// `outcome`: success / direct / fail; `None` unlabelled.
    pub outcome: Option<String>,
    pub success: Option<bool>,
    pub direct: Option<bool>,
    pub note: Option<String>,
    /// `tacfilm/meta`: the log's `EpisodeMeta` as JSON.
    pub meta: Option<String>,
    pub source: Option<String>,
    /// `tacfilm/tactile_background`: PNG bytes.
    pub background: Option<Vec<u8>>,
}

/// The columns of `meta/episodes` for these rows (statistics appended by the caller).
pub fn episode_columns(rows: &[EpisodeRow]) -> Vec<(String, ArrayRef)> {
    let i64col = |f: &dyn Fn(&EpisodeRow) -> usize| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values(
            rows.iter().map(|r| f(r) as i64),
        ))
    };
    let strcol = |f: &dyn Fn(&EpisodeRow) -> Option<String>| -> ArrayRef {
        let mut b = StringBuilder::new();
        for r in rows {
            b.append_option(f(r));
        }
        Arc::new(b.finish())
    };
    let boolcol = |f: &dyn Fn(&EpisodeRow) -> Option<bool>| -> ArrayRef {
        let mut b = BooleanBuilder::new();
        for r in rows {
            b.append_option(f(r));
        }
        Arc::new(b.finish())
    };
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for r in rows {
        for t in &r.tasks {
            tasks.values().append_value(t);
        }
        tasks.append(true);
    }
    let mut bg = BinaryBuilder::new();
    for r in rows {
        bg.append_option(r.background.as_deref());
    }
    vec![
        ("episode_index".into(), i64col(&|r| r.episode_index)),
        ("tasks".into(), Arc::new(tasks.finish()) as ArrayRef),
        ("length".into(), i64col(&|r| r.length)),
        ("data/chunk_index".into(), i64col(&|r| r.data_chunk)),
        ("data/file_index".into(), i64col(&|r| r.data_file)),
        ("dataset_from_index".into(), i64col(&|r| r.from_index)),
        ("dataset_to_index".into(), i64col(&|r| r.to_index)),
        ("outcome".into(), strcol(&|r| r.outcome.clone())),
        ("outcome/success".into(), boolcol(&|r| r.success)),
        ("outcome/direct".into(), boolcol(&|r| r.direct)),
        ("outcome/note".into(), strcol(&|r| r.note.clone())),
        ("tacfilm/meta".into(), strcol(&|r| r.meta.clone())),
        ("tacfilm/source".into(), strcol(&|r| r.source.clone())),
        ("tacfilm/tactile_background".into(), Arc::new(bg.finish())),
        ("meta/episodes/chunk_index".into(), i64col(&|_| 0)),
        ("meta/episodes/file_index".into(), i64col(&|_| 0)),
    ]
}

// ---- training -------------------------------------------------------------------------------

/// Decodes an image feature's bytes, checking its size against `meta/info.json`.
pub fn decode_image(bytes: &[u8], f: &Feature, what: &str) -> Result<image::RgbImage> {
    let img = crate::log::decode_logged_image(bytes, what)?;
    ensure!(
        img.height() as usize == f.shape[0] && img.width() as usize == f.shape[1],
        "{what}: image is {}x{}; meta/info.json says {}x{} (height x width)",
        img.height(),
        img.width(),
        f.shape[0],
        f.shape[1]
    );
    Ok(img)
}

/// The episode's outcome is a failure.
pub fn is_failure(row: &EpisodeRow) -> bool {
    match (row.success, row.direct, row.outcome.as_deref()) {
        (Some(s), d, _) => !s && !d.unwrap_or(false),
        (None, _, Some(o)) => o == "fail" || o == "failure",
        _ => false,
    }
}

/// Whether `path` is a LeRobot dataset's root (it has `meta/info.json`).
pub fn is_dataset(path: &Path) -> bool {
    path.join(INFO_PATH).is_file()
}

/// `observation.state` of one logged observation: the 8-d proprio vector.
pub fn state_of(o: &crate::log::ObservationRecord) -> Vec<f32> {
    crate::io::RobotState::from_observation(o).proprio(STATE_NAMES.len())
}

/// `tacfilm.robot_state` of one logged observation.
pub fn robot_state_of(o: &crate::log::ObservationRecord) -> Vec<f64> {
    let mut v = Vec::with_capacity(38);
    v.extend(o.q);
    v.extend(o.dq);
    v.extend(o.ee_pose);
    v.extend(o.wrench);
    v.push(o.gripper_width);
    v.push(o.gripper_closed as u8 as f64);
    v
}

/// The observation a `tacfilm.robot_state` row holds (the inverse of [`robot_state_of`]).
pub fn observation_of(step: u64, v: &[f64]) -> crate::log::ObservationRecord {
    crate::log::ObservationRecord {
        step,
        q: v[0..7].try_into().unwrap(),
        dq: v[7..14].try_into().unwrap(),
        ee_pose: v[14..30].try_into().unwrap(),
        wrench: v[30..36].try_into().unwrap(),
        gripper_width: v[36],
        gripper_closed: v[37] != 0.0,
    }
}

/// An observation from an `observation.state` row alone (a dataset without
/// `tacfilm.robot_state`): the pose from position and axis-angle, the gripper width from the
/// fingers; joints, velocities and the wrench unknown (zero).
pub fn observation_from_state(step: u64, s: &[f32]) -> crate::log::ObservationRecord {
    let g = |i: usize| s.get(i).copied().unwrap_or(0.0) as f64;
    let (ax, ay, az) = (g(3), g(4), g(5));
    let ang = (ax * ax + ay * ay + az * az).sqrt();
    let (kx, ky, kz) = if ang > 1e-12 {
        (ax / ang, ay / ang, az / ang)
    } else {
        (0.0, 0.0, 1.0)
    };
    let (c, sn, t) = (ang.cos(), ang.sin(), 1.0 - ang.cos());
    // Rodrigues' rotation, column-major like O_T_EE.
    let r = [
        [
            t * kx * kx + c,
            t * kx * ky - sn * kz,
            t * kx * kz + sn * ky,
        ],
        [
            t * kx * ky + sn * kz,
            t * ky * ky + c,
            t * ky * kz - sn * kx,
        ],
        [
            t * kx * kz - sn * ky,
            t * ky * kz + sn * kx,
            t * kz * kz + c,
        ],
    ];
    let mut pose = [0.0; 16];
    for col in 0..3 {
        for row in 0..3 {
            pose[col * 4 + row] = r[row][col];
        }
    }
    pose[12] = g(0);
    pose[13] = g(1);
    pose[14] = g(2);
    pose[15] = 1.0;
    crate::log::ObservationRecord {
        step,
        q: [0.0; 7],
        dq: [0.0; 7],
        ee_pose: pose,
        wrench: [0.0; 6],
        gripper_width: g(6) - g(7),
        gripper_closed: false,
    }
}

mod export;
mod frames;
mod import;
mod read;
mod stats;
mod write;

pub use export::{export, ExportSummary};
pub use frames::*;
pub use import::{import, ImportSummary};
pub use read::*;
pub use stats::*;
pub use write::*;
