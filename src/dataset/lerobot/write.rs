//! Writing parquet data files, tables and the task list.

use super::*;
use anyhow::{anyhow, Context, Result};
use arrow_array::{Array, ArrayRef, Int64Array, RecordBatch, StringArray};
use arrow_schema::{Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub(super) fn writer_props(kv: Option<Vec<parquet::file::metadata::KeyValue>>) -> WriterProperties {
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
