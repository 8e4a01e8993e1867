//! Episode logs to a LeRobot v3.0 dataset (`tacfilm export`).
//!
//! Export writes one frame per executed control step (the steps training takes: actions the
//! safety layer held are left out), so `train --data DS` and `train --data DIR` see the same
//! samples, and [`super::import()`] writes logs whose samples are those again.

use super::{self as lr, Col, EpisodeRow, Feature, FeatureStats, Frames};
use crate::io::replay::{decode_stream, TactileLog};
use crate::log::topics::{TACTILE, TACTILE_BACKGROUND};
use crate::log::{read_episode, read_log_images, ImageBytes};
use anyhow::{bail, ensure, Context, Result};
use image::RgbImage;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

fn hist_add(h: &mut [[u64; 256]; 3], img: &RgbImage) {
    for p in img.pixels() {
        h[0][p[0] as usize] += 1;
        h[1][p[1] as usize] += 1;
        h[2][p[2] as usize] += 1;
    }
}

/// A new, empty output folder.
pub(super) fn new_dir(out: &Path) -> Result<()> {
    if out.exists() {
        ensure!(
            crate::files::is_empty_output(out)?,
            "{}: exists and is not empty (give a new --out)",
            out.display()
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))
}

/// One exported episode, before it is written.
struct Built {
    frames: Frames,
    row: EpisodeRow,
    stats: BTreeMap<String, FeatureStats>,
    task: String,
    hz: f64,
    robot: String,
}

fn build(path: &Path, stride: usize) -> Result<Built> {
    let ep = read_episode(path)?;
    ensure!(
        !ep.report.damaged(),
        "the log is damaged ({}); `tacfilm label` rewrites what can be read, or leave it out",
        ep.report.describe()
    );
    ensure!(
        ep.complete,
        "the log is cut short (no footer: an interrupted recording); `tacfilm label` rewrites \
         it complete, or leave it out"
    );
    let meta = ep.meta.clone().unwrap_or_default();
    let obs: HashMap<u64, (u64, &crate::log::ObservationRecord)> = ep
        .observations
        .iter()
        .map(|(t, o)| (o.step, (*t, o)))
        .collect();
    let mut steps: Vec<(u64, &crate::log::ObservationRecord, &Vec<f64>)> = ep
        .actions
        .iter()
        .filter(|(_, a)| !a.held && !a.action.is_empty())
        .filter_map(|(_, a)| obs.get(&a.step).map(|(t, o)| (*t, *o, &a.action)))
        .collect();
    steps.sort_by_key(|(_, o, _)| o.step);
    steps.dedup_by_key(|(_, o, _)| o.step);
    ensure!(
        !steps.is_empty(),
        "no executed actions (an episode without actions)"
    );
    let adim = steps[0].2.len();
    for (_, o, a) in &steps {
        ensure!(
            a.len() == adim,
            "step {} has an action of {} values, step {} one of {adim}",
            o.step,
            a.len(),
            steps[0].1.step
        );
    }
    let n = steps.len();
    let mut cols: BTreeMap<String, Col> = BTreeMap::new();
    let mut stats = BTreeMap::new();
    // One bounded read of every image in the log; each topic decoded from the same bytes that
    // are exported.
    let images = read_log_images(path, None, ImageBytes::Keep)?;
    // Cameras: the newest frame at or before each step.
    for topic in ep.images.keys().filter(|t| t.starts_with("/camera/")) {
        let key = format!(
            "{}{}",
            lr::IMAGE_PREFIX,
            topic.trim_start_matches("/camera/")
        );
        let raw = images.on(topic);
        let frames: Vec<(u64, RgbImage)> = decode_stream(path, topic, raw)?
            .into_iter()
            .map(|f| (f.t_ns, f.rgb))
            .collect();
        if frames.is_empty() {
            continue;
        }
        let mut hist = [[0u64; 256]; 3];
        let mut v = Vec::with_capacity(n);
        for (t, _, _) in &steps {
            let i = frames.partition_point(|(ft, _)| ft <= t).saturating_sub(1);
            let img = &frames[i].1;
            ensure!(
                img.dimensions() == frames[0].1.dimensions(),
                "{topic}: frames of {}x{} and {}x{} px (a feature has one shape)",
                img.width(),
                img.height(),
                frames[0].1.width(),
                frames[0].1.height()
            );
            hist_add(&mut hist, img);
            // The bytes as logged: a JPEG camera frame stays the JPEG it arrived as.
            v.push(raw[i].bytes.clone());
        }
        stats.insert(key.clone(), FeatureStats::image(&hist, n));
        cols.insert(key, Col::Image(v));
    }
    // Touch: the pair of each step, as logged.
    let mut background = None;
    if ep.images.get("/tactile").copied().unwrap_or(0) > 0 {
        let raw = images.on(TACTILE);
        background = images
            .on(TACTILE_BACKGROUND)
            .first()
            .map(|r| r.bytes.clone());
        let log = TactileLog::from_images(path, &images, &ep.tactile_pairs)?;
        let (mut hc, mut hp) = ([[0u64; 256]; 3], [[0u64; 256]; 3]);
        let (mut cur, mut prev, mut seq, mut tt) = (vec![], vec![], vec![], vec![]);
        for (t, o, _) in &steps {
            let (c, p) = log.pair(o.step, *t, stride)?;
            let idx = |img: &RgbImage| {
                log.frames
                    .iter()
                    .position(|f| std::ptr::eq(&f.rgb, img))
                    .expect("the pair is two of the log's frames")
            };
            let (ci, pi) = (idx(c), idx(p));
            for (i, h, out) in [(ci, &mut hc, &mut cur), (pi, &mut hp, &mut prev)] {
                let f = &log.frames[i];
                ensure!(
                    f.rgb.dimensions() == log.frames[0].rgb.dimensions(),
                    "/tactile: frames of two sizes"
                );
                hist_add(h, &f.rgb);
                out.push(raw[i].bytes.clone());
            }
            let s = |i: usize| log.frames[i].seq.map_or(-1, |s| s as i64);
            seq.extend([s(ci), s(pi)]);
            tt.extend([log.frames[ci].t_ns as i64, log.frames[pi].t_ns as i64]);
        }
        stats.insert(lr::TACTILE.into(), FeatureStats::image(&hc, n));
        stats.insert(lr::TACTILE_PREV.into(), FeatureStats::image(&hp, n));
        cols.insert(lr::TACTILE.into(), Col::Image(cur));
        cols.insert(lr::TACTILE_PREV.into(), Col::Image(prev));
        cols.insert(lr::TACTILE_SEQ.into(), Col::I64(seq));
        cols.insert(lr::TACTILE_T.into(), Col::I64(tt));
    }
    let t0 = steps[0].0;
    cols.insert(
        lr::STATE.into(),
        Col::F32(steps.iter().flat_map(|(_, o, _)| lr::state_of(o)).collect()),
    );
    cols.insert(
        lr::ROBOT_STATE.into(),
        Col::F64(
            steps
                .iter()
                .flat_map(|(_, o, _)| lr::robot_state_of(o))
                .collect(),
        ),
    );
    cols.insert(
        lr::ACTION.into(),
        Col::F32(
            steps
                .iter()
                .flat_map(|(_, _, a)| a.iter().map(|&x| x as f32))
                .collect(),
        ),
    );
    cols.insert(
        "timestamp".into(),
        Col::F32(
            steps
                .iter()
                .map(|(t, _, _)| ((t - t0) as f64 / 1e9) as f32)
                .collect(),
        ),
    );
    cols.insert(
        lr::STEP.into(),
        Col::I64(steps.iter().map(|(_, o, _)| o.step as i64).collect()),
    );
    cols.insert(
        lr::LOG_TIME.into(),
        Col::I64(steps.iter().map(|(t, _, _)| *t as i64).collect()),
    );
    cols.insert("frame_index".into(), Col::I64((0..n as i64).collect()));
    let label = ep.label.clone();
    let task = if meta.prompt.is_empty() {
        meta.task.clone()
    } else {
        meta.prompt.clone()
    };
    Ok(Built {
        frames: Frames { cols, rows: n },
        row: EpisodeRow {
            tasks: vec![task.clone()],
            length: n,
            outcome: label.as_ref().map(|l| {
                if l.direct {
                    "direct"
                } else if l.is_success() {
                    "success"
                } else {
                    "fail"
                }
                .to_string()
            }),
            success: label.as_ref().map(|l| l.success),
            direct: label.as_ref().map(|l| l.direct),
            note: label.as_ref().map(|l| l.note.clone()),
            meta: ep.meta.as_ref().map(|m| serde_json::to_string(m).unwrap()),
            source: path.file_name().map(|f| f.to_string_lossy().into_owned()),
            background,
            ..Default::default()
        },
        stats,
        task,
        hz: meta.hz,
        robot: meta.robot,
    })
}

/// The features of an exported episode's columns.
fn features_of(b: &Built) -> Result<BTreeMap<String, Feature>> {
    let mut f = BTreeMap::new();
    for (k, c) in &b.frames.cols {
        let ft = match (k.as_str(), c) {
            (_, Col::Image(v)) => {
                let img = crate::log::decode_logged_image(&v[0], &format!("{k}: its first frame"))?;
                Feature::image(img.height(), img.width())
            }
            (lr::STATE, _) => Feature::vector("float32", &lr::STATE_NAMES.map(String::from)),
            (lr::ACTION, Col::F32(v)) => Feature::vector(
                "float32",
                &(0..v.len() / b.frames.rows)
                    .map(|i| format!("action_{i}"))
                    .collect::<Vec<_>>(),
            ),
            (lr::ROBOT_STATE, _) => Feature::vector("float64", &lr::robot_state_names()),
            (lr::TACTILE_SEQ, _) => {
                Feature::vector("int64", &["seq".to_string(), "prev_seq".to_string()])
            }
            (lr::TACTILE_T, _) => {
                Feature::vector("int64", &["t_ns".to_string(), "prev_t_ns".to_string()])
            }
            ("timestamp", _) => Feature::scalar("float32"),
            (_, Col::I64(_)) => Feature::scalar("int64"),
            (k, _) => bail!("no feature for column {k}"),
        };
        f.insert(k.clone(), ft);
    }
    for k in ["episode_index", "index", "task_index"] {
        f.insert(k.into(), Feature::scalar("int64"));
    }
    Ok(f)
}

/// What an export wrote.
#[derive(Serialize, Debug)]
pub struct ExportSummary {
    pub out: PathBuf,
    pub codebase_version: &'static str,
    pub episodes: usize,
    pub frames: usize,
    pub fps: u32,
    pub tasks: Vec<String>,
    pub features: Vec<String>,
}

/// Writes the episode logs of `dirs` (files, or folders searched as
/// [`crate::dataset::logs::files`] does) as a LeRobot dataset in the new (or empty) folder
/// `out` (`tacfilm export`). `stride`: sensor frames between the tactile pair, for steps whose
/// log names no pair (older logs).
pub fn export(dirs: &[PathBuf], out: &Path, video: bool, stride: usize) -> Result<ExportSummary> {
    ensure!(
        !video,
        "--video: this tacfilm has no video encoder; without --video every frame is stored \
         as an image feature with the bytes the log holds, which lerobot reads the same way"
    );
    let files = crate::dataset::logs::files(dirs)?;
    new_dir(out)?;
    let _lock = crate::files::OutputLock::acquire(out, "export")?;
    let mut features: Option<BTreeMap<String, Feature>> = None;
    let mut writer: Option<lr::DataWriter> = None;
    let mut rows: Vec<EpisodeRow> = Vec::new();
    let mut ep_stats = Vec::new();
    let mut tasks: Vec<String> = Vec::new();
    let mut numeric: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let (mut fps, mut robot) = (None, None);
    let mut total = 0usize;
    for (e, f) in files.iter().enumerate() {
        let what = f.display().to_string();
        let mut b = build(f, stride).with_context(|| what.clone())?;
        let ti = match tasks.iter().position(|t| *t == b.task) {
            Some(i) => i,
            None => {
                tasks.push(b.task.clone());
                tasks.len() - 1
            }
        };
        let n = b.frames.rows;
        b.frames
            .cols
            .insert("episode_index".into(), Col::I64(vec![e as i64; n]));
        b.frames.cols.insert(
            "index".into(),
            Col::I64((total as i64..(total + n) as i64).collect()),
        );
        b.frames
            .cols
            .insert("task_index".into(), Col::I64(vec![ti as i64; n]));
        let fts = features_of(&b).with_context(|| what.clone())?;
        let feats = features.get_or_insert_with(|| fts.clone());
        if *feats != fts {
            let first = &files[0];
            let diff = feats
                .keys()
                .chain(fts.keys())
                .find(|k| feats.get(*k) != fts.get(*k))
                .cloned()
                .unwrap_or_default();
            bail!(
                "{what}: feature {diff} is {} here and {} in {} (one dataset holds episodes of \
                 one layout: export them separately)",
                describe(fts.get(&diff)),
                describe(feats.get(&diff)),
                first.display()
            );
        }
        if fps.is_none() {
            fps = Some(if b.hz.is_finite() && b.hz > 0.0 {
                b.hz.round() as u32
            } else {
                10
            });
            robot = Some(b.robot.clone());
        }
        let w = match &mut writer {
            Some(w) => w,
            None => writer.insert(lr::DataWriter::new(out, feats)?),
        };
        // Statistics of every numeric feature, per episode and over the dataset.
        for (k, ft) in feats.iter() {
            let c = &b.frames.cols[k];
            if let Col::Image(_) = c {
                continue;
            }
            let v = c.as_f64();
            b.stats
                .insert(k.clone(), FeatureStats::numeric(&v, ft.width()));
            numeric.entry(k.clone()).or_default().extend(v);
        }
        let (chunk, file) = w.episode(&b.frames).with_context(|| what.clone())?;
        b.row.episode_index = e;
        b.row.data_chunk = chunk;
        b.row.data_file = file;
        b.row.from_index = total;
        b.row.to_index = total + n;
        total += n;
        rows.push(b.row);
        ep_stats.push(b.stats);
    }
    if let Some(w) = &mut writer {
        w.close()?;
    }
    let feats = features.unwrap();
    // stats.json: numeric features over every frame; images from the episodes' statistics,
    // weighted by their frame counts (quantiles as lerobot aggregates them, by weighted mean).
    let mut stats = serde_json::Map::new();
    for (k, ft) in &feats {
        let s = if ft.is_image() {
            aggregate(&ep_stats.iter().map(|e| &e[k]).collect::<Vec<_>>())
        } else {
            FeatureStats::numeric(&numeric[k], ft.width())
        };
        stats.insert(k.clone(), s.to_json());
    }
    let mut ep_cols = lr::episode_columns(&rows);
    ep_cols.extend(lr::stats_columns(&feats, &ep_stats));
    lr::write_table(
        &out.join(lr::format_path(lr::EPISODES_PATH, 0, 0)),
        ep_cols,
        None,
    )?;
    lr::write_tasks(out, &tasks)?;
    crate::files::write_atomic(
        &out.join(lr::STATS_PATH),
        serde_json::to_string_pretty(&serde_json::Value::Object(stats))?.as_bytes(),
    )?;
    let fps = fps.unwrap();
    let info = lr::Info {
        codebase_version: lr::CODEBASE_VERSION.into(),
        robot_type: robot.filter(|r| !r.is_empty()),
        total_episodes: rows.len(),
        total_frames: total,
        total_tasks: tasks.len(),
        chunks_size: lr::CHUNKS_SIZE,
        data_files_size_in_mb: lr::DATA_FILES_SIZE_IN_MB,
        video_files_size_in_mb: lr::VIDEO_FILES_SIZE_IN_MB,
        fps,
        splits: [("train".to_string(), format!("0:{}", rows.len()))].into(),
        data_path: lr::DATA_PATH.into(),
        video_path: None,
        features: feats.clone(),
    };
    // meta/info.json last: a dataset without it is visibly unfinished.
    crate::files::write_atomic(
        &out.join(lr::INFO_PATH),
        serde_json::to_string_pretty(&info)?.as_bytes(),
    )?;
    let summary = ExportSummary {
        out: out.to_path_buf(),
        codebase_version: lr::CODEBASE_VERSION,
        episodes: rows.len(),
        frames: total,
        fps,
        tasks,
        features: feats.keys().cloned().collect(),
    };
    Ok(summary)
}

fn describe(f: Option<&Feature>) -> String {
    match f {
        Some(f) => format!("{} {:?}", f.dtype, f.shape),
        None => "absent".into(),
    }
}

/// Dataset statistics of an image feature from its episodes': min of mins, max of maxes,
/// count-weighted means, the pooled variance, count-weighted quantiles.
fn aggregate(eps: &[&FeatureStats]) -> FeatureStats {
    let total: usize = eps.iter().map(|e| e.count).sum();
    let w = |e: &FeatureStats| e.count as f64 / total.max(1) as f64;
    let d = eps[0].mean.len();
    let mut s = FeatureStats {
        count: total,
        image: eps[0].image,
        q: vec![vec![0.0; d]; eps[0].q.len()],
        ..Default::default()
    };
    for i in 0..d {
        let mean: f64 = eps.iter().map(|e| w(e) * e.mean[i]).sum();
        let var: f64 = eps
            .iter()
            .map(|e| w(e) * (e.std[i].powi(2) + (e.mean[i] - mean).powi(2)))
            .sum();
        s.mean.push(mean);
        s.std.push(var.sqrt());
        s.min
            .push(eps.iter().map(|e| e.min[i]).fold(f64::INFINITY, f64::min));
        s.max.push(
            eps.iter()
                .map(|e| e.max[i])
                .fold(f64::NEG_INFINITY, f64::max),
        );
        for (q, row) in s.q.iter_mut().enumerate() {
            row[i] = eps.iter().map(|e| w(e) * e.q[q][i]).sum();
        }
    }
    s
}
