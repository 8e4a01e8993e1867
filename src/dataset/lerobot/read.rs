//! Opening a dataset: `meta/` checked against the data files before any frame is read.

use super::*;
use anyhow::{anyhow, bail, ensure, Context, Result};
use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::{Array, ArrayRef, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A dataset opened for reading: its metadata, checked.
pub struct Dataset {
    pub root: PathBuf,
    pub info: Info,
    pub tasks: Vec<String>,
    pub episodes: Vec<EpisodeRow>,
}

pub(super) fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    // The parquet and Arrow readers can panic on a damaged footer (an embedded schema naming
    // a type that does not exist): that is one error naming the file, like any other damage.
    crate::guard::untrusted(&path.display(), || read_batches_unguarded(path))
}

pub(super) fn read_batches_unguarded(path: &Path) -> Result<Vec<RecordBatch>> {
    let f =
        std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let r = ParquetRecordBatchReaderBuilder::try_new(f)
        .with_context(|| format!("{}: not a readable parquet file", path.display()))?
        .with_batch_size(256)
        .build()
        .with_context(|| format!("{}: not a readable parquet file", path.display()))?;
    let mut out = Vec::new();
    for b in r {
        out.push(b.with_context(|| format!("{}: damaged parquet data", path.display()))?);
    }
    Ok(out)
}

pub(super) fn int_at(a: &dyn Array, i: usize) -> Option<i64> {
    if a.is_null(i) {
        return None;
    }
    if let Some(p) = a.as_primitive_opt::<Int64Type>() {
        return Some(p.value(i));
    }
    if let Some(p) = a.as_primitive_opt::<arrow_array::types::Int32Type>() {
        return Some(p.value(i) as i64);
    }
    None
}

pub(super) fn str_at(a: &dyn Array, i: usize) -> Option<String> {
    if a.is_null(i) {
        return None;
    }
    if let Some(s) = a.as_string_opt::<i32>() {
        return Some(s.value(i).to_string());
    }
    if let Some(s) = a.as_string_opt::<i64>() {
        return Some(s.value(i).to_string());
    }
    a.as_string_view_opt().map(|s| s.value(i).to_string())
}

pub(super) fn strings_at(a: &dyn Array, i: usize) -> Option<Vec<String>> {
    if a.is_null(i) {
        return None;
    }
    let v = if let Some(l) = a.as_list_opt::<i32>() {
        l.value(i)
    } else if let Some(l) = a.as_list_opt::<i64>() {
        l.value(i)
    } else {
        return None;
    };
    (0..v.len()).map(|j| str_at(v.as_ref(), j)).collect()
}

impl Dataset {
    /// Reads and checks `meta/`: every error is one line naming the file.
    pub fn open(root: &Path) -> Result<Dataset> {
        let info_path = root.join(INFO_PATH);
        let text = std::fs::read_to_string(&info_path).map_err(|e| {
            anyhow!(
                "{}: {} (not a LeRobot dataset, or its meta/ is incomplete)",
                info_path.display(),
                e
            )
        })?;
        let raw: Value = serde_json::from_str(&text)
            .with_context(|| format!("{}: not JSON", info_path.display()))?;
        let version = raw["codebase_version"].as_str().unwrap_or("");
        ensure!(
            version == CODEBASE_VERSION || version.starts_with("v3."),
            "{}: codebase_version {:?} is not read (this tacfilm reads LeRobot {CODEBASE_VERSION} \
             datasets; lerobot's convert_dataset_v21_to_v30 converts older ones)",
            info_path.display(),
            raw["codebase_version"]
        );
        let info: Info = serde_json::from_value(raw)
            .with_context(|| format!("{}: not a LeRobot info.json", info_path.display()))?;
        // The templates name files under the dataset's root and nowhere else. (Files may be
        // symlinks: the Hugging Face cache's snapshots link to its blobs.)
        check_template(&info_path, "data_path", &info.data_path)?;
        if let Some(v) = &info.video_path {
            check_template(&info_path, "video_path", v)?;
        }
        for (k, f) in &info.features {
            if f.is_image() {
                ensure!(
                    f.shape.len() == 3,
                    "{}: image feature {k} has shape {:?} (expected [height, width, channels])",
                    info_path.display(),
                    f.shape
                );
            } else if f.dtype != "string" && f.dtype != "video" {
                arrow_type(f).map_err(|e| anyhow!("{}: feature {k}: {e}", info_path.display()))?;
            }
        }
        let stats = root.join(STATS_PATH);
        ensure!(
            stats.is_file(),
            "{}: missing (every LeRobot dataset has its statistics)",
            stats.display()
        );
        serde_json::from_str::<Value>(
            &std::fs::read_to_string(&stats)
                .with_context(|| format!("{}: cannot read", stats.display()))?,
        )
        .with_context(|| format!("{}: not JSON", stats.display()))?;
        let tasks = read_tasks(&root.join(TASKS_PATH))?;
        let episodes = read_episode_rows(root)?;
        let ds = Dataset {
            root: root.to_path_buf(),
            info,
            tasks,
            episodes,
        };
        ensure!(
            ds.episodes.len() == ds.info.total_episodes,
            "{}: {} episodes in {EPISODES_DIR}, info.json says total_episodes {}",
            root.join(EPISODES_DIR).display(),
            ds.episodes.len(),
            ds.info.total_episodes
        );
        ds.check_data_files()?;
        Ok(ds)
    }

    /// Every data file `meta/episodes` names, checked before any frame is read (so a command
    /// that writes from the dataset fails before it writes): it is a file, its parquet footer
    /// reads (a cut file has none), it holds every column `meta/info.json` lists, and its row
    /// count is what `meta/episodes` puts in it. The rows of the episodes, together, are
    /// `info.json`'s `total_frames`.
    fn check_data_files(&self) -> Result<()> {
        let mut per_file: BTreeMap<(usize, usize), usize> = BTreeMap::new();
        for e in &self.episodes {
            ensure!(
                e.to_index >= e.from_index && e.to_index - e.from_index == e.length,
                "{}: episode {}: dataset_from_index {} to dataset_to_index {} is not its length {}",
                self.root.join(EPISODES_DIR).display(),
                e.episode_index,
                e.from_index,
                e.to_index,
                e.length
            );
            *per_file.entry((e.data_chunk, e.data_file)).or_default() += e.length;
        }
        let total: usize = per_file.values().sum();
        ensure!(
            total == self.info.total_frames,
            "{}: total_frames {}, but meta/episodes' lengths add up to {total}",
            self.root.join(INFO_PATH).display(),
            self.info.total_frames
        );
        let columns: Vec<&String> = self
            .info
            .features
            .iter()
            .filter(|(_, f)| f.dtype != "video")
            .map(|(k, _)| k)
            .collect();
        for ((chunk, file), rows) in per_file {
            let path = self
                .root
                .join(format_path(&self.info.data_path, chunk, file));
            ensure!(
                path.is_file(),
                "{}: missing (meta/episodes puts {rows} frames in it)",
                path.display()
            );
            let f = std::fs::File::open(&path)
                .with_context(|| format!("{}: cannot open", path.display()))?;
            let b = crate::guard::untrusted(&path.display(), || {
                ParquetRecordBatchReaderBuilder::try_new(f).with_context(|| {
                    format!(
                        "{}: not a readable parquet file (cut short or damaged)",
                        path.display()
                    )
                })
            })?;
            let have = b.metadata().file_metadata().num_rows();
            if have != rows as i64 {
                let eps: Vec<String> = self
                    .episodes
                    .iter()
                    .filter(|e| (e.data_chunk, e.data_file) == (chunk, file))
                    .map(|e| format!("episode {}: {}", e.episode_index, e.length))
                    .collect();
                bail!(
                    "{}: {have} rows, meta/episodes puts {rows} frames in it ({}): an episode \
                     truncated or a file replaced",
                    path.display(),
                    eps.join(", ")
                );
            }
            let schema = b.schema();
            for k in &columns {
                ensure!(
                    schema.column_with_name(k).is_some(),
                    "{}: no column {k} (meta/info.json lists the feature)",
                    path.display()
                );
            }
        }
        Ok(())
    }

    /// The image features (video features, stored in mp4 files, are not read).
    pub fn image_keys(&self) -> Vec<String> {
        self.info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "image")
            .map(|(k, _)| k.clone())
            .collect()
    }

    pub fn video_keys(&self) -> Vec<String> {
        self.info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "video")
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// The camera features (images that are not the tactile pair), `third_person` first and
    /// `wrist` second when present, the rest in name order.
    pub fn camera_keys(&self) -> Vec<String> {
        let mut cams: Vec<String> = self
            .image_keys()
            .into_iter()
            .filter(|k| !k.starts_with(TACTILE))
            .collect();
        let rank = |k: &String| match k.strip_prefix(IMAGE_PREFIX) {
            Some("third_person") => 0,
            Some("wrist") => 1,
            _ => 2,
        };
        cams.sort_by_key(|k| (rank(k), k.clone()));
        cams
    }

    pub fn has_touch(&self) -> bool {
        [TACTILE, TACTILE_PREV].iter().all(|k| {
            self.info
                .features
                .get(*k)
                .is_some_and(|f| f.dtype == "image")
        })
    }

    /// Every episode's frames, in episode order, one at a time: reads each data file once,
    /// checks each frame's columns against `meta/info.json` and each episode against its
    /// `meta/episodes` row. `keys`: the features to read (all when `None`).
    pub fn for_each_episode(
        &self,
        keys: Option<&[String]>,
        mut f: impl FnMut(&EpisodeRow, Frames) -> Result<()>,
    ) -> Result<()> {
        let mut wanted: BTreeMap<String, Feature> = self
            .info
            .features
            .iter()
            .filter(|(k, ft)| {
                ft.dtype != "string" && ft.dtype != "video" && keys.is_none_or(|ks| ks.contains(k))
            })
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        for k in ["episode_index", "index", "frame_index"] {
            if let Some(ft) = self.info.features.get(k) {
                wanted.insert(k.into(), ft.clone());
            }
        }
        let mut files: Vec<(usize, usize)> = self
            .episodes
            .iter()
            .map(|e| (e.data_chunk, e.data_file))
            .collect();
        files.dedup();
        let by_index: BTreeMap<usize, &EpisodeRow> =
            self.episodes.iter().map(|e| (e.episode_index, e)).collect();
        let mut done = std::collections::BTreeSet::new();
        for (chunk, file) in files {
            let path = self
                .root
                .join(format_path(&self.info.data_path, chunk, file));
            ensure!(
                path.is_file(),
                "{}: missing (meta/episodes puts frames in it)",
                path.display()
            );
            let batches = read_batches(&path)?;
            let mut cur: Option<(usize, Frames)> = None;
            let mut finish = |cur: Option<(usize, Frames)>,
                              done: &mut std::collections::BTreeSet<usize>|
             -> Result<()> {
                if let Some((ep, frames)) = cur {
                    let row = by_index.get(&ep).ok_or_else(|| {
                        anyhow!(
                            "{}: frames of episode {ep}, which meta/episodes does not list",
                            path.display()
                        )
                    })?;
                    check_episode(&path, row, &frames)?;
                    ensure!(
                        done.insert(ep),
                        "{}: episode {ep}'s frames are not contiguous",
                        path.display()
                    );
                    f(row, frames)?;
                }
                Ok(())
            };
            for b in &batches {
                let mut cols = BTreeMap::new();
                for (k, ft) in &wanted {
                    let a = b.column_by_name(k).ok_or_else(|| {
                        anyhow!(
                            "{}: no column {k} (meta/info.json lists the feature)",
                            path.display()
                        )
                    })?;
                    let c = from_arrow(ft, a.as_ref())
                        .with_context(|| format!("{}: feature {k}", path.display()))?;
                    cols.insert(k.clone(), c);
                }
                let Some(Col::I64(eps)) = cols.get("episode_index").cloned() else {
                    bail!("{}: episode_index is not int64", path.display());
                };
                // Split the batch where the episode changes.
                let mut start = 0;
                while start < eps.len() {
                    let ep = eps[start] as usize;
                    let end = eps[start..]
                        .iter()
                        .position(|&e| e as usize != ep)
                        .map_or(eps.len(), |p| start + p);
                    let part = slice_cols(&cols, &wanted, start, end);
                    match &mut cur {
                        Some((e, frames)) if *e == ep => {
                            for (k, c) in part {
                                frames.cols.get_mut(&k).unwrap().append(c);
                            }
                            frames.rows += end - start;
                        }
                        _ => {
                            finish(cur.take(), &mut done)?;
                            cur = Some((
                                ep,
                                Frames {
                                    cols: part,
                                    rows: end - start,
                                },
                            ));
                        }
                    }
                    start = end;
                }
            }
            finish(cur.take(), &mut done)?;
        }
        for e in &self.episodes {
            ensure!(
                done.contains(&e.episode_index),
                "{}: episode {} has no frames (the dataset is truncated)",
                self.root
                    .join(format_path(&self.info.data_path, e.data_chunk, e.data_file))
                    .display(),
                e.episode_index
            );
        }
        Ok(())
    }
}

pub(super) fn slice_cols(
    cols: &BTreeMap<String, Col>,
    features: &BTreeMap<String, Feature>,
    a: usize,
    b: usize,
) -> BTreeMap<String, Col> {
    cols.iter()
        .map(|(k, c)| {
            let w = features[k].width().max(1);
            let c = match c {
                Col::Image(v) => Col::Image(v[a..b].to_vec()),
                Col::F32(v) => Col::F32(v[a * w..b * w].to_vec()),
                Col::F64(v) => Col::F64(v[a * w..b * w].to_vec()),
                Col::I64(v) => Col::I64(v[a * w..b * w].to_vec()),
                Col::Bool(v) => Col::Bool(v[a * w..b * w].to_vec()),
            };
            (k.clone(), c)
        })
        .collect()
}

pub(super) fn check_episode(path: &Path, row: &EpisodeRow, frames: &Frames) -> Result<()> {
    ensure!(
        frames.rows == row.length,
        "{}: episode {} has {} frames; meta/episodes says length {} (the episode is truncated)",
        path.display(),
        row.episode_index,
        frames.rows,
        row.length
    );
    if let Some(idx) = frames.i64s("index") {
        let expect = row.from_index as i64..row.to_index as i64;
        ensure!(
            idx.iter().copied().eq(expect.clone()),
            "{}: episode {}'s frames have index {}..{}; meta/episodes says {}..{}",
            path.display(),
            row.episode_index,
            idx.first().copied().unwrap_or(0),
            idx.last().map_or(0, |l| l + 1),
            expect.start,
            expect.end
        );
    }
    if let Some(fi) = frames.i64s("frame_index") {
        ensure!(
            fi.iter().copied().eq(0..fi.len() as i64),
            "{}: episode {}'s frame_index is not 0..{}",
            path.display(),
            row.episode_index,
            fi.len()
        );
    }
    Ok(())
}

pub(super) fn read_tasks(path: &Path) -> Result<Vec<String>> {
    ensure!(path.is_file(), "{}: missing", path.display());
    let batches = read_batches(path)?;
    let mut out: Vec<(i64, String)> = Vec::new();
    for b in &batches {
        let idx = b
            .column_by_name("task_index")
            .ok_or_else(|| anyhow!("{}: no task_index column", path.display()))?;
        let names = b
            .column_by_name("__index_level_0__")
            .or_else(|| b.column_by_name("task"))
            .ok_or_else(|| anyhow!("{}: no task column", path.display()))?;
        for i in 0..b.num_rows() {
            out.push((
                int_at(idx.as_ref(), i)
                    .ok_or_else(|| anyhow!("{}: task_index is not an integer", path.display()))?,
                str_at(names.as_ref(), i)
                    .ok_or_else(|| anyhow!("{}: a task is not a string", path.display()))?,
            ));
        }
    }
    out.sort();
    for (i, (t, _)) in out.iter().enumerate() {
        ensure!(
            *t == i as i64,
            "{}: task indices are not 0..{}",
            path.display(),
            out.len()
        );
    }
    Ok(out.into_iter().map(|(_, s)| s).collect())
}

pub(super) fn read_episode_rows(root: &Path) -> Result<Vec<EpisodeRow>> {
    let dir = root.join(EPISODES_DIR);
    let mut paths = Vec::new();
    if let Ok(chunks) = std::fs::read_dir(&dir) {
        for c in chunks.flatten() {
            if let Ok(files) = std::fs::read_dir(c.path()) {
                for f in files.flatten() {
                    if f.path().extension().is_some_and(|e| e == "parquet") {
                        paths.push(f.path());
                    }
                }
            }
        }
    }
    paths.sort();
    ensure!(
        !paths.is_empty(),
        "{}: missing (no chunk-*/file-*.parquet of episodes)",
        dir.join("chunk-000/file-000.parquet").display()
    );
    let mut rows = Vec::new();
    for p in &paths {
        for b in read_batches(p)? {
            let col = |k: &str| b.column_by_name(k).cloned();
            let need = |k: &str| col(k).ok_or_else(|| anyhow!("{}: no column {k}", p.display()));
            let (ei, len, from, to) = (
                need("episode_index")?,
                need("length")?,
                need("dataset_from_index")?,
                need("dataset_to_index")?,
            );
            let (ch, fi, tasks) = (
                need("data/chunk_index")?,
                need("data/file_index")?,
                need("tasks")?,
            );
            for i in 0..b.num_rows() {
                let int = |a: &ArrayRef, k: &str| -> Result<usize> {
                    int_at(a.as_ref(), i)
                        .and_then(|v| usize::try_from(v).ok())
                        .ok_or_else(|| {
                            anyhow!(
                                "{}: row {i}: {k} is not a non-negative integer",
                                p.display()
                            )
                        })
                };
                let opt_bool = |k: &str| {
                    col(k).and_then(|a| {
                        a.as_boolean_opt()
                            .and_then(|b| (!b.is_null(i)).then(|| b.value(i)))
                    })
                };
                let opt_str = |k: &str| col(k).and_then(|a| str_at(a.as_ref(), i));
                rows.push(EpisodeRow {
                    episode_index: int(&ei, "episode_index")?,
                    tasks: strings_at(tasks.as_ref(), i).ok_or_else(|| {
                        anyhow!("{}: row {i}: tasks is not a list of strings", p.display())
                    })?,
                    length: int(&len, "length")?,
                    data_chunk: int(&ch, "data/chunk_index")?,
                    data_file: int(&fi, "data/file_index")?,
                    from_index: int(&from, "dataset_from_index")?,
                    to_index: int(&to, "dataset_to_index")?,
                    outcome: opt_str("outcome"),
                    success: opt_bool("outcome/success"),
                    direct: opt_bool("outcome/direct"),
                    note: opt_str("outcome/note"),
                    meta: opt_str("tacfilm/meta"),
                    source: opt_str("tacfilm/source"),
                    background: col("tacfilm/tactile_background").and_then(|a| {
                        a.as_binary_opt::<i32>()
                            .and_then(|b| (!b.is_null(i)).then(|| b.value(i).to_vec()))
                    }),
                });
            }
        }
    }
    rows.sort_by_key(|r| r.episode_index);
    Ok(rows)
}
