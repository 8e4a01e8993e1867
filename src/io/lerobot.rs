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

use anyhow::{anyhow, bail, ensure, Context, Result};
use arrow_array::builder::{
    BinaryBuilder, BooleanBuilder, Float64Builder, Int64Builder, ListBuilder, StringBuilder,
};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
    Int64Array, RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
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

// ---- frame columns ------------------------------------------------------------------------

/// One feature's values over a run of frames.
#[derive(Clone, Debug, PartialEq)]
pub enum Col {
    /// Encoded image bytes (PNG or JPEG) per frame.
    Image(Vec<Vec<u8>>),
    /// `width` values per frame, row-major.
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl Col {
    pub fn empty(f: &Feature) -> Result<Col> {
        Ok(match f.dtype.as_str() {
            "image" => Col::Image(Vec::new()),
            "float32" => Col::F32(Vec::new()),
            "float64" => Col::F64(Vec::new()),
            "int64" => Col::I64(Vec::new()),
            "bool" => Col::Bool(Vec::new()),
            "video" => bail!("video features are not read (export without --video)"),
            d => bail!("dtype {d:?} is not supported"),
        })
    }

    fn append(&mut self, other: Col) {
        match (self, other) {
            (Col::Image(a), Col::Image(b)) => a.extend(b),
            (Col::F32(a), Col::F32(b)) => a.extend(b),
            (Col::F64(a), Col::F64(b)) => a.extend(b),
            (Col::I64(a), Col::I64(b)) => a.extend(b),
            (Col::Bool(a), Col::Bool(b)) => a.extend(b),
            _ => unreachable!("columns of one feature share a type"),
        }
    }

    /// The values as f64 (numeric columns).
    pub fn as_f64(&self) -> Vec<f64> {
        match self {
            Col::F32(v) => v.iter().map(|&x| x as f64).collect(),
            Col::F64(v) => v.clone(),
            Col::I64(v) => v.iter().map(|&x| x as f64).collect(),
            Col::Bool(v) => v.iter().map(|&x| x as u8 as f64).collect(),
            Col::Image(_) => Vec::new(),
        }
    }
}

/// A run of frames: every feature's column, each with the same number of rows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frames {
    pub cols: BTreeMap<String, Col>,
    pub rows: usize,
}

impl Frames {
    pub fn col(&self, key: &str) -> Option<&Col> {
        self.cols.get(key)
    }
    pub fn f32s(&self, key: &str) -> Option<&[f32]> {
        match self.cols.get(key)? {
            Col::F32(v) => Some(v),
            _ => None,
        }
    }
    pub fn f64s(&self, key: &str) -> Option<&[f64]> {
        match self.cols.get(key)? {
            Col::F64(v) => Some(v),
            _ => None,
        }
    }
    pub fn i64s(&self, key: &str) -> Option<&[i64]> {
        match self.cols.get(key)? {
            Col::I64(v) => Some(v),
            _ => None,
        }
    }
    pub fn images(&self, key: &str) -> Option<&[Vec<u8>]> {
        match self.cols.get(key)? {
            Col::Image(v) => Some(v),
            _ => None,
        }
    }
}

fn item_field(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("item", dt, true))
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn arrow_type(f: &Feature) -> Result<DataType> {
    let base = match f.dtype.as_str() {
        "image" => return Ok(DataType::Struct(image_fields())),
        "float32" => DataType::Float32,
        "float64" => DataType::Float64,
        "int64" => DataType::Int64,
        "bool" => DataType::Boolean,
        d => bail!("dtype {d:?} is not supported"),
    };
    ensure!(
        f.shape.len() == 1,
        "shape {:?}: only scalars and vectors are supported",
        f.shape
    );
    Ok(if f.shape == [1] {
        base
    } else {
        DataType::FixedSizeList(item_field(base), f.shape[0] as i32)
    })
}

/// The arrow schema of the frame table, in the features' (sorted) order.
pub fn frame_schema(features: &BTreeMap<String, Feature>) -> Result<Arc<Schema>> {
    let mut fields = Vec::new();
    for (k, f) in features {
        fields.push(Field::new(
            k,
            arrow_type(f).with_context(|| format!("feature {k}"))?,
            true,
        ));
    }
    Ok(Arc::new(Schema::new(fields)))
}

fn to_arrow(f: &Feature, c: &Col) -> Result<ArrayRef> {
    let list = |values: ArrayRef| -> Result<ArrayRef> {
        if f.shape == [1] {
            Ok(values)
        } else {
            let dt = values.data_type().clone();
            Ok(Arc::new(FixedSizeListArray::try_new(
                item_field(dt),
                f.shape[0] as i32,
                values,
                None,
            )?))
        }
    };
    Ok(match c {
        Col::Image(v) => {
            let bytes = BinaryArray::from_iter_values(v.iter());
            let paths = StringArray::new_null(v.len());
            Arc::new(StructArray::try_new(
                image_fields(),
                vec![Arc::new(bytes), Arc::new(paths)],
                None,
            )?)
        }
        Col::F32(v) => list(Arc::new(Float32Array::from(v.clone())))?,
        Col::F64(v) => list(Arc::new(Float64Array::from(v.clone())))?,
        Col::I64(v) => list(Arc::new(Int64Array::from(v.clone())))?,
        Col::Bool(v) => list(Arc::new(BooleanArray::from(v.clone())))?,
    })
}

/// The values of one arrow column as `f`'s column, checking type and shape.
fn from_arrow(f: &Feature, a: &dyn Array) -> Result<Col> {
    if f.is_image() {
        let s = a
            .as_struct_opt()
            .ok_or_else(|| anyhow!("is {}, not an image struct {{bytes, path}}", a.data_type()))?;
        let bytes = s
            .column_by_name("bytes")
            .ok_or_else(|| anyhow!("image struct without bytes"))?;
        let mut out = Vec::with_capacity(a.len());
        let get = |i: usize| -> Option<Vec<u8>> {
            if let Some(b) = bytes.as_binary_opt::<i32>() {
                (!b.is_null(i)).then(|| b.value(i).to_vec())
            } else if let Some(b) = bytes.as_binary_opt::<i64>() {
                (!b.is_null(i)).then(|| b.value(i).to_vec())
            } else {
                None
            }
        };
        for i in 0..a.len() {
            out.push(get(i).ok_or_else(|| {
                anyhow!("row {i} has no image bytes (images stored as paths are not read)")
            })?);
        }
        return Ok(Col::Image(out));
    }
    let width = f.width();
    // A plain column for shape [1]; a fixed-size or variable list of `width` otherwise.
    let values: ArrayRef = if f.shape == [1]
        && !matches!(
            a.data_type(),
            DataType::FixedSizeList(..) | DataType::List(_)
        ) {
        arrow_array::make_array(a.to_data())
    } else if let Some(l) = a.as_fixed_size_list_opt() {
        ensure!(
            l.value_length() as usize == width,
            "has {} values per frame; meta/info.json says shape {:?}",
            l.value_length(),
            f.shape
        );
        l.values().slice(l.offset() * width, l.len() * width)
    } else if let Some(l) = a.as_list_opt::<i32>() {
        for i in 0..l.len() {
            ensure!(
                l.value_length(i) as usize == width,
                "row {i} has {} values; meta/info.json says shape {:?}",
                l.value_length(i),
                f.shape
            );
        }
        let off = l.value_offsets()[0] as usize;
        l.values().slice(off, l.len() * width)
    } else {
        bail!(
            "is {}; meta/info.json says {} of shape {:?}",
            a.data_type(),
            f.dtype,
            f.shape
        )
    };
    ensure!(
        values.null_count() == 0,
        "holds null values (a {} feature of shape {:?} has none)",
        f.dtype,
        f.shape
    );
    let wrong = || {
        anyhow!(
            "holds {} values; meta/info.json says {}",
            values.data_type(),
            f.dtype
        )
    };
    Ok(match f.dtype.as_str() {
        "float32" => Col::F32(
            values
                .as_primitive_opt::<Float32Type>()
                .ok_or_else(wrong)?
                .values()
                .to_vec(),
        ),
        "float64" => Col::F64(
            values
                .as_primitive_opt::<Float64Type>()
                .ok_or_else(wrong)?
                .values()
                .to_vec(),
        ),
        "int64" => Col::I64(
            values
                .as_primitive_opt::<Int64Type>()
                .ok_or_else(wrong)?
                .values()
                .to_vec(),
        ),
        "bool" => Col::Bool(
            values
                .as_boolean_opt()
                .ok_or_else(wrong)?
                .iter()
                .map(|b| b.unwrap_or(false))
                .collect(),
        ),
        d => bail!("dtype {d:?} is not supported"),
    })
}

fn writer_props(kv: Option<Vec<parquet::file::metadata::KeyValue>>) -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_key_value_metadata(kv)
        .build()
}

/// Writes the frame tables, a new file once one passes `data_files_size_in_mb`.
pub struct DataWriter {
    root: PathBuf,
    features: BTreeMap<String, Feature>,
    schema: Arc<Schema>,
    w: Option<ArrowWriter<crate::files::AtomicFile>>,
    chunk: usize,
    file: usize,
    bytes_in_file: usize,
    limit: usize,
}

impl DataWriter {
    pub fn new(root: &Path, features: &BTreeMap<String, Feature>) -> Result<Self> {
        Ok(DataWriter {
            root: root.to_path_buf(),
            features: features.clone(),
            schema: frame_schema(features)?,
            w: None,
            chunk: 0,
            file: 0,
            bytes_in_file: 0,
            limit: DATA_FILES_SIZE_IN_MB << 20,
        })
    }

    /// Writes one episode's frames; returns its `(chunk_index, file_index)`.
    pub fn episode(&mut self, frames: &Frames) -> Result<(usize, usize)> {
        let size: usize = frames
            .cols
            .values()
            .map(|c| match c {
                Col::Image(v) => v.iter().map(|b| b.len()).sum(),
                Col::F32(v) => v.len() * 4,
                Col::F64(v) => v.len() * 8,
                Col::I64(v) => v.len() * 8,
                Col::Bool(v) => v.len(),
            })
            .sum();
        if self.w.is_some() && self.bytes_in_file + size > self.limit {
            self.close()?;
            self.file += 1;
            if self.file == CHUNKS_SIZE {
                self.file = 0;
                self.chunk += 1;
            }
        }
        if self.w.is_none() {
            let path = self
                .root
                .join(format_path(DATA_PATH, self.chunk, self.file));
            let f = crate::files::AtomicFile::create(&path)?;
            self.w = Some(ArrowWriter::try_new(
                f,
                self.schema.clone(),
                Some(writer_props(None)),
            )?);
            self.bytes_in_file = 0;
        }
        let mut arrays = Vec::new();
        for (k, f) in &self.features {
            let c = frames
                .cols
                .get(k)
                .ok_or_else(|| anyhow!("frames without feature {k}"))?;
            arrays.push(to_arrow(f, c).with_context(|| format!("feature {k}"))?);
        }
        let batch = RecordBatch::try_new(self.schema.clone(), arrays)?;
        let w = self.w.as_mut().unwrap();
        w.write(&batch)?;
        w.flush()?;
        self.bytes_in_file += size;
        Ok((self.chunk, self.file))
    }

    pub fn close(&mut self) -> Result<()> {
        if let Some(w) = self.w.take() {
            w.into_inner()?.commit()?;
        }
        Ok(())
    }
}

/// Writes a table of named columns to one parquet file (with optional key-value metadata).
pub fn write_table(
    path: &Path,
    cols: Vec<(String, ArrayRef)>,
    kv: Option<Vec<parquet::file::metadata::KeyValue>>,
) -> Result<()> {
    let fields: Vec<Field> = cols
        .iter()
        .map(|(k, a)| Field::new(k, a.data_type().clone(), true))
        .collect();
    // pyarrow takes a file's schema metadata from the embedded arrow schema: the pairs go
    // there too.
    let meta: std::collections::HashMap<String, String> = kv
        .iter()
        .flatten()
        .filter_map(|k| k.value.clone().map(|v| (k.key.clone(), v)))
        .collect();
    let schema = Arc::new(Schema::new_with_metadata(fields, meta));
    let batch = RecordBatch::try_new(schema.clone(), cols.into_iter().map(|(_, a)| a).collect())?;
    let f = crate::files::AtomicFile::create(path)?;
    let mut w = ArrowWriter::try_new(f, schema, Some(writer_props(kv)))?;
    w.write(&batch)?;
    w.into_inner()?.commit()
}

/// `meta/tasks.parquet` as pandas writes a frame indexed by the task strings (lerobot reads it
/// with `pandas.read_parquet` and looks tasks up by that index).
pub fn write_tasks(root: &Path, tasks: &[String]) -> Result<()> {
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "pyarrow", "version": "21.0.0"},
        "pandas_version": "2.2.3"
    });
    write_table(
        &root.join(TASKS_PATH),
        vec![
            (
                "task_index".into(),
                Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            ),
            (
                "__index_level_0__".into(),
                Arc::new(StringArray::from_iter_values(tasks.iter())),
            ),
        ],
        Some(vec![parquet::file::metadata::KeyValue::new(
            "pandas".into(),
            pandas.to_string(),
        )]),
    )
}

// ---- statistics -----------------------------------------------------------------------------

pub const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// One feature's statistics as lerobot stores them: per dimension (images: per channel, over
/// pixels scaled to [0, 1]).
#[derive(Clone, Debug, Default)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: usize,
    pub q: Vec<Vec<f64>>,
    pub image: bool,
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

impl FeatureStats {
    /// Over `rows` rows of `width` values.
    pub fn numeric(v: &[f64], width: usize) -> FeatureStats {
        let rows = if width == 0 { 0 } else { v.len() / width };
        let mut s = FeatureStats {
            count: rows,
            q: vec![Vec::new(); QUANTILES.len()],
            ..Default::default()
        };
        for d in 0..width {
            let mut col: Vec<f64> = (0..rows).map(|r| v[r * width + d]).collect();
            let n = col.len().max(1) as f64;
            let mean = col.iter().sum::<f64>() / n;
            let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
            col.sort_by(|a, b| a.total_cmp(b));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            s.min.push(col.first().copied().unwrap_or(0.0));
            s.max.push(col.last().copied().unwrap_or(0.0));
            for (i, (q, _)) in QUANTILES.iter().enumerate() {
                s.q[i].push(if col.is_empty() {
                    0.0
                } else {
                    quantile(&col, *q)
                });
            }
        }
        s
    }

    /// From per-channel histograms of 8-bit values, over `count` images.
    pub fn image(hist: &[[u64; 256]; 3], count: usize) -> FeatureStats {
        let mut s = FeatureStats {
            count,
            q: vec![Vec::new(); QUANTILES.len()],
            image: true,
            ..Default::default()
        };
        for h in hist {
            let n: u64 = h.iter().sum();
            let nf = n.max(1) as f64;
            let mean = h
                .iter()
                .enumerate()
                .map(|(v, &c)| v as f64 * c as f64)
                .sum::<f64>()
                / nf;
            let var = h
                .iter()
                .enumerate()
                .map(|(v, &c)| (v as f64 - mean).powi(2) * c as f64)
                .sum::<f64>()
                / nf;
            let min = h.iter().position(|&c| c > 0).unwrap_or(0) as f64;
            let max = h.iter().rposition(|&c| c > 0).unwrap_or(0) as f64;
            // The value at sorted position p (0-based), as numpy's linear quantile reads it.
            let at = |p: u64| -> f64 {
                let mut acc = 0;
                for (v, &c) in h.iter().enumerate() {
                    acc += c;
                    if acc > p {
                        return v as f64;
                    }
                }
                255.0
            };
            s.mean.push(mean / 255.0);
            s.std.push(var.sqrt() / 255.0);
            s.min.push(min / 255.0);
            s.max.push(max / 255.0);
            for (i, (q, _)) in QUANTILES.iter().enumerate() {
                let pos = q * (n.max(1) - 1) as f64;
                let lo = pos.floor() as u64;
                let (a, b) = (at(lo), at((lo + 1).min(n.max(1) - 1)));
                s.q[i].push((a + (b - a) * (pos - lo as f64)) / 255.0);
            }
        }
        s
    }

    fn shaped(&self, v: &[f64]) -> Value {
        if self.image {
            json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
        } else {
            json!(v)
        }
    }

    /// The `stats.json` entry.
    pub fn to_json(&self) -> Value {
        let mut m = serde_json::Map::new();
        m.insert("min".into(), self.shaped(&self.min));
        m.insert("max".into(), self.shaped(&self.max));
        m.insert("mean".into(), self.shaped(&self.mean));
        m.insert("std".into(), self.shaped(&self.std));
        m.insert("count".into(), json!([self.count]));
        for (i, (_, name)) in QUANTILES.iter().enumerate() {
            m.insert((*name).into(), self.shaped(&self.q[i]));
        }
        Value::Object(m)
    }

    /// The `(name, values)` of each statistic, `count` last.
    pub fn entries(&self) -> Vec<(&'static str, &[f64])> {
        let mut v: Vec<(&'static str, &[f64])> = vec![
            ("min", &self.min),
            ("max", &self.max),
            ("mean", &self.mean),
            ("std", &self.std),
        ];
        for (i, (_, name)) in QUANTILES.iter().enumerate() {
            v.push((name, &self.q[i]));
        }
        v
    }
}

/// Per-episode statistics columns (`stats/<feature>/<stat>`), one row per episode: images as
/// `[[[c0]], [[c1]], [[c2]]]`, others as lists, `count` as a one-element list.
pub fn stats_columns(
    features: &BTreeMap<String, Feature>,
    per_episode: &[BTreeMap<String, FeatureStats>],
) -> Vec<(String, ArrayRef)> {
    let mut out = Vec::new();
    for (k, f) in features {
        if !per_episode.iter().all(|e| e.contains_key(k)) {
            continue;
        }
        let first = &per_episode[0][k];
        for (i, (name, _)) in first.entries().into_iter().enumerate() {
            let col: ArrayRef = if f.is_image() {
                let mut b =
                    ListBuilder::new(ListBuilder::new(ListBuilder::new(Float64Builder::new())));
                for e in per_episode {
                    let vals = e[k].entries()[i].1;
                    for &x in vals {
                        b.values().values().values().append_value(x);
                        b.values().values().append(true);
                        b.values().append(true);
                    }
                    b.append(true);
                }
                Arc::new(b.finish())
            } else {
                let mut b = ListBuilder::new(Float64Builder::new());
                for e in per_episode {
                    b.values().append_slice(e[k].entries()[i].1);
                    b.append(true);
                }
                Arc::new(b.finish())
            };
            out.push((format!("stats/{k}/{name}"), col));
        }
        let mut b = ListBuilder::new(Int64Builder::new());
        for e in per_episode {
            b.values().append_value(e[k].count as i64);
            b.append(true);
        }
        out.push((format!("stats/{k}/count"), Arc::new(b.finish())));
    }
    out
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

// ---- reading --------------------------------------------------------------------------------

/// A dataset opened for reading: its metadata, checked.
pub struct Dataset {
    pub root: PathBuf,
    pub info: Info,
    pub tasks: Vec<String>,
    pub episodes: Vec<EpisodeRow>,
}

fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    // The parquet and Arrow readers can panic on a damaged footer (an embedded schema naming
    // a type that does not exist): that is one error naming the file, like any other damage.
    crate::guard::untrusted(&path.display(), || read_batches_unguarded(path))
}

fn read_batches_unguarded(path: &Path) -> Result<Vec<RecordBatch>> {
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

fn int_at(a: &dyn Array, i: usize) -> Option<i64> {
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

fn str_at(a: &dyn Array, i: usize) -> Option<String> {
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

fn strings_at(a: &dyn Array, i: usize) -> Option<Vec<String>> {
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

fn slice_cols(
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

fn check_episode(path: &Path, row: &EpisodeRow, frames: &Frames) -> Result<()> {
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

fn read_tasks(path: &Path) -> Result<Vec<String>> {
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

fn read_episode_rows(root: &Path) -> Result<Vec<EpisodeRow>> {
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

// ---- training -------------------------------------------------------------------------------

/// Decodes an image feature's bytes, checking its size against `meta/info.json`.
pub fn decode_image(bytes: &[u8], f: &Feature, what: &str) -> Result<image::RgbImage> {
    let img = image::load_from_memory(bytes)
        .with_context(|| format!("{what}: undecodable image"))?
        .to_rgb8();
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
