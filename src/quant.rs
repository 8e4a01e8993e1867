//! 8-bit and 4-bit block-quantized weights (`q8_0`, `q4_0`): symmetric, one f16 scale per
//! block of 32 consecutive values along K (a `Linear`'s input dimension), the scheme of
//! llama.cpp's Q8_0 and Q4_0.
//!
//! # Values
//! - `q8_0`: `d = f16(max|x| / 127)`, `q = clamp(round(x / d), −127, 127)`, value `q·d`.
//! - `q4_0`: `m` = the block's value of largest magnitude (the first if tied),
//!   `d = f16(m / −8)`, `q = clamp(round(x / d) + 8, 0, 15)`, value `(q − 8)·d` (so `m` itself
//!   is `q = 0`, exact up to the f16 rounding of `d`).
//!
//! `d` is rounded to f16 before the `q` are chosen, so every `q` is the nearest for the scale
//! that is stored. An all-zero block has `d = 0` and every `q` zero. Dequantization is one f32
//! product of a small integer and an f16 value, which is exact: the CPU reference, every kernel
//! and any reader of the file get the same values bit for bit, so parity is checked against
//! the dequantized weights with the float tolerances.
//!
//! # Padding (K not a multiple of 32)
//! The last block of a row holds `K mod 32` values; its scale is taken over those alone and the
//! rest of the block is zeros (`q = 0` in q8, nibble 8 in q4). Kernels never read past K, so
//! the padding only fixes the layout.
//!
//! # In memory
//! A row of `nb = ⌈K/32⌉` blocks is, in bytes:
//! `[data][scales][pad]` with
//! - data: `32·nb` bytes of i8 (q8), or `16·nb` bytes of nibbles (q4: element `k` in byte `k/2`,
//!   the low nibble for even `k`),
//! - scales: `nb` little-endian f16 (block `j` covers elements `32j .. 32j+31`),
//! - pad: two zero bytes when `nb` is odd,
//!
//! so a row is a whole number of 32-bit words ([`row_bytes`]), a matrix can be sliced and
//! stacked by rows as any dtype's, and a kernel finds element `k` of row `n` in word
//! `n·row_words + k/4` (q8) or `k/8` (q4) and its scale in word `n·row_words + data_words + j/2`.
//! This is what [`crate::ops::HostWeight`] holds and what the GPU buffers hold.
//!
//! # On disk
//! `tacfilm quantize` writes safetensors files in which a quantized weight `X` (`[N, K]`) is two
//! tensors and one metadata entry:
//! - `X.q8`: I8 `[N, 32·nb]` (or `X.q4`: U8 `[N, 16·nb]`, two values per byte as above),
//! - `X.q8_scale` (`X.q4_scale`): F16 `[N, nb]`,
//! - `__metadata__["tacfilm.quant.X"] = "q8_0 N,K"` (the logical shape; `K` is not recoverable
//!   from the padded data),
//!
//! and `__metadata__["tacfilm.quant"] = "q8_0"` (or `"q4_0"`) marks the file. The weight store
//! joins each pair back into `X` of dtype `q8_0`/`q4_0` ([`join`]). What is quantized is
//! [`eligible`]: the 2-D `.weight` matrices of the towers, the projector, the language model and
//! the tactile encoder; norms, embeddings, heads, LoRA factors, the fusion and anything that is
//! not a matrix stay as they were.

use crate::dtype::DType;
use anyhow::{anyhow, bail, ensure, Context, Result};
use half::f16;
use std::path::{Path, PathBuf};

/// Values per block (one scale each).
pub const BLOCK: usize = 32;

/// Blocks in a row of `cols` values.
pub fn blocks(cols: usize) -> usize {
    cols.div_ceil(BLOCK)
}

/// Data bytes per block.
fn block_data_bytes(dtype: DType) -> usize {
    match dtype {
        DType::Q8_0 => BLOCK,
        DType::Q4_0 => BLOCK / 2,
        _ => panic!("{dtype} is not block-quantized"),
    }
}

/// Data bytes of one row (before the scales).
pub fn data_bytes(dtype: DType, cols: usize) -> usize {
    blocks(cols) * block_data_bytes(dtype)
}

/// Bytes of one row: data, scales, padding to a whole word.
pub fn row_bytes(dtype: DType, cols: usize) -> usize {
    let nb = blocks(cols);
    nb * block_data_bytes(dtype) + (2 * nb).next_multiple_of(4)
}

/// The scale and quantized values of one block (`x.len() <= 32`; the padding is the caller's).
fn quantize_block(dtype: DType, x: &[f32], q: &mut [i8; BLOCK]) -> f16 {
    *q = [0; BLOCK];
    match dtype {
        DType::Q8_0 => {
            let amax = x.iter().fold(0f32, |a, v| a.max(v.abs()));
            let d = f16::from_f32(amax / 127.0);
            let df = d.to_f32();
            if df != 0.0 {
                for (o, &v) in q.iter_mut().zip(x) {
                    *o = (v / df).round().clamp(-127.0, 127.0) as i8;
                }
            }
            d
        }
        DType::Q4_0 => {
            let m = x
                .iter()
                .fold(0f32, |a, &v| if v.abs() > a.abs() { v } else { a });
            let d = f16::from_f32(m / -8.0);
            let df = d.to_f32();
            if df != 0.0 {
                for (o, &v) in q.iter_mut().zip(x) {
                    *o = ((v / df).round() + 8.0).clamp(0.0, 15.0) as i8 - 8;
                }
            }
            d
        }
        _ => unreachable!(),
    }
}

/// One row of `cols` values quantized into `out` (`row_bytes` long).
fn quantize_row(dtype: DType, x: &[f32], out: &mut [u8]) {
    let cols = x.len();
    let nb = blocks(cols);
    let db = data_bytes(dtype, cols);
    out.fill(0);
    let mut q = [0i8; BLOCK];
    for j in 0..nb {
        let xs = &x[j * BLOCK..((j + 1) * BLOCK).min(cols)];
        let d = quantize_block(dtype, xs, &mut q);
        out[db + 2 * j..db + 2 * j + 2].copy_from_slice(&d.to_bits().to_le_bytes());
        match dtype {
            DType::Q8_0 => {
                for (o, &v) in out[j * BLOCK..(j + 1) * BLOCK].iter_mut().zip(&q) {
                    *o = v as u8;
                }
            }
            _ => {
                // Stored as q + 8 ∈ [0, 15]; the padding's zeros become nibble 8.
                let dst = &mut out[j * BLOCK / 2..(j + 1) * BLOCK / 2];
                for (i, o) in dst.iter_mut().enumerate() {
                    let lo = (q[2 * i] + 8) as u8;
                    let hi = (q[2 * i + 1] + 8) as u8;
                    *o = lo | (hi << 4);
                }
            }
        }
    }
}

/// A row-major `[values.len() / cols, cols]` matrix in `dtype`'s in-memory layout.
pub fn quantize(dtype: DType, values: &[f32], cols: usize) -> Vec<u8> {
    assert!(dtype.is_quantized() && cols > 0 && values.len() % cols == 0);
    let rows = values.len() / cols;
    let rb = row_bytes(dtype, cols);
    let mut out = vec![0u8; rows * rb];
    use rayon::prelude::*;
    out.par_chunks_mut(rb)
        .zip(values.par_chunks(cols))
        .for_each(|(o, x)| quantize_row(dtype, x, o));
    out
}

/// Rows of `cols` values in `dtype`'s in-memory layout dequantized into `out` (exact).
pub fn dequantize_into(dtype: DType, bytes: &[u8], cols: usize, out: &mut [f32]) {
    assert!(dtype.is_quantized() && cols > 0 && out.len() % cols == 0);
    let rb = row_bytes(dtype, cols);
    let db = data_bytes(dtype, cols);
    assert_eq!(
        bytes.len(),
        out.len() / cols * rb,
        "dequantize: byte length mismatch"
    );
    for (row, o) in bytes.chunks_exact(rb).zip(out.chunks_exact_mut(cols)) {
        for (j, ob) in o.chunks_mut(BLOCK).enumerate() {
            let d =
                f16::from_bits(u16::from_le_bytes([row[db + 2 * j], row[db + 2 * j + 1]])).to_f32();
            match dtype {
                DType::Q8_0 => {
                    for (v, &q) in ob.iter_mut().zip(&row[j * BLOCK..]) {
                        *v = (q as i8) as f32 * d;
                    }
                }
                _ => {
                    let data = &row[j * BLOCK / 2..(j + 1) * BLOCK / 2];
                    for (i, v) in ob.iter_mut().enumerate() {
                        let q = (data[i / 2] >> (4 * (i % 2))) & 0xf;
                        *v = (q as i32 - 8) as f32 * d;
                    }
                }
            }
        }
    }
}

/// Whether `tacfilm quantize` quantizes tensor `name` of `shape` (in a file of the towers, the
/// projector, the language model or the tactile encoder): a 2-D `.weight` that is none of a
/// norm, an embedding (token, patch, position), a head or a LoRA factor.
pub fn eligible(name: &str, shape: &[usize]) -> bool {
    if shape.len() != 2 || shape.iter().any(|&d| d == 0) || !name.ends_with(".weight") {
        return false;
    }
    const KEEP: [&str; 5] = ["norm", "embed", "lm_head", "lora_", "head"];
    !name
        .split('.')
        .any(|seg| KEEP.iter().any(|k| seg.contains(k)))
}

/// The components `tacfilm quantize` (and quantize-at-load) touches, by store key prefix: the
/// towers, the projector, the language model, the tactile encoder.
pub const COMPONENTS: [&str; 4] = [
    "vision_backbone.",
    "projector.",
    "language_model.",
    "tactile.",
];

/// Whether the tensor the store knows as `name` is quantized: in one of [`COMPONENTS`] and
/// [`eligible`].
pub fn quantizes(name: &str, shape: &[usize]) -> bool {
    COMPONENTS.iter().any(|c| name.starts_with(c)) && eligible(name, shape)
}

/// A random-weights preset name with an optional `:q8` / `:q4` suffix (quantize at load):
/// `("openvla-7b-sparsh", Some(Q8_0))` for `openvla-7b-sparsh:q8`.
pub fn split_preset(name: &str) -> Result<(&str, Option<DType>)> {
    match name.rsplit_once(':') {
        Some((p, q)) => {
            let d = DType::parse(q)
                .filter(|d| d.is_quantized())
                .ok_or_else(|| {
                    anyhow!("random weights {name:?}: the suffix after `:` is q8 or q4")
                })?;
            Ok((p, Some(d)))
        }
        None => Ok((name, None)),
    }
}

/// File-format names of a quantized tensor `name`: `(data, scale, metadata key)`.
pub fn file_names(dtype: DType, name: &str) -> (String, String, String) {
    let tag = match dtype {
        DType::Q8_0 => "q8",
        DType::Q4_0 => "q4",
        _ => panic!("{dtype} is not block-quantized"),
    };
    (
        format!("{name}.{tag}"),
        format!("{name}.{tag}_scale"),
        format!("tacfilm.quant.{name}"),
    )
}

/// The metadata value recording a quantized tensor's logical shape.
pub fn shape_meta(dtype: DType, rows: usize, cols: usize) -> String {
    format!("{} {rows},{cols}", dtype.name())
}

/// Parse [`shape_meta`]'s value.
pub fn parse_shape_meta(v: &str) -> Result<(DType, usize, usize)> {
    let bad = || anyhow!("quantized-tensor metadata {v:?} is not `q8_0|q4_0 ROWS,COLS`");
    let (d, s) = v.split_once(' ').ok_or_else(bad)?;
    let dtype = DType::parse(d)
        .filter(|d| d.is_quantized())
        .ok_or_else(bad)?;
    let (r, c) = s.split_once(',').ok_or_else(bad)?;
    let rows = r.trim().parse().map_err(|_| bad())?;
    let cols = c.trim().parse().map_err(|_| bad())?;
    Ok((dtype, rows, cols))
}

/// The quantized tensors a safetensors file's `__metadata__` declares:
/// `(name, dtype, rows, cols)` per `tacfilm.quant.<name>` entry, sorted by name.
pub fn file_entries(
    meta: Option<&std::collections::HashMap<String, String>>,
) -> Result<Vec<(String, DType, usize, usize)>> {
    let mut v = Vec::new();
    for (k, val) in meta.into_iter().flatten() {
        if let Some(name) = k.strip_prefix("tacfilm.quant.") {
            let (d, r, c) = parse_shape_meta(val).map_err(|e| anyhow!("{k}: {e}"))?;
            v.push((name.to_string(), d, r, c));
        }
    }
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// Split the in-memory layout of a `[rows, cols]` matrix into the file's data and scale
/// tensors' bytes.
pub fn split(dtype: DType, bytes: &[u8], rows: usize, cols: usize) -> (Vec<u8>, Vec<u8>) {
    let (rb, db, nb) = (
        row_bytes(dtype, cols),
        data_bytes(dtype, cols),
        blocks(cols),
    );
    assert_eq!(bytes.len(), rows * rb);
    let mut data = Vec::with_capacity(rows * db);
    let mut scales = Vec::with_capacity(rows * nb * 2);
    for row in bytes.chunks_exact(rb) {
        data.extend_from_slice(&row[..db]);
        scales.extend_from_slice(&row[db..db + 2 * nb]);
    }
    (data, scales)
}

/// Join a file's data and scale tensors (shapes as stored) into the in-memory layout of the
/// `[rows, cols]` matrix, checking the shapes against the logical one and every scale finite.
/// `what` names the tensor in errors.
pub fn join(
    dtype: DType,
    rows: usize,
    cols: usize,
    data: (&[usize], &[u8]),
    scales: (&[usize], &[u8]),
    what: &str,
) -> Result<Vec<u8>> {
    let (db, nb) = (data_bytes(dtype, cols), blocks(cols));
    ensure!(
        data.0 == [rows, db],
        "{what}: {dtype} data has shape {:?}, expected [{rows}, {db}] for [{rows}, {cols}]",
        data.0
    );
    ensure!(
        scales.0 == [rows, nb],
        "{what}: {dtype} scales have shape {:?}, expected [{rows}, {nb}]",
        scales.0
    );
    ensure!(
        data.1.len() == rows * db && scales.1.len() == rows * nb * 2,
        "{what}: byte lengths do not match the shapes"
    );
    if let Some(i) = DType::F16.first_non_finite(scales.1) {
        bail!(
            "{what}: scale {i} (row {}, block {}) is not finite: refusing a corrupt checkpoint",
            i / nb,
            i % nb
        );
    }
    let rb = row_bytes(dtype, cols);
    let mut out = vec![0u8; rows * rb];
    for ((o, d), s) in out
        .chunks_exact_mut(rb)
        .zip(data.1.chunks_exact(db))
        .zip(scales.1.chunks_exact(nb * 2))
    {
        o[..db].copy_from_slice(d);
        o[db..db + 2 * nb].copy_from_slice(s);
    }
    Ok(out)
}

/// What [`quantize_checkpoint`] did to one file.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FileReport {
    pub file: String,
    /// Tensors quantized / kept as they were.
    pub quantized: usize,
    pub kept: usize,
    pub bytes_in: u64,
    pub bytes_out: u64,
}

/// Bytes of a file's tensors (headers aside).
fn tensor_bytes(st: &safetensors::SafeTensors<'_>) -> u64 {
    st.tensors()
        .iter()
        .map(|(_, v)| v.data().len() as u64)
        .sum()
}

/// Write `src` (a safetensors file) to `dst` with every [`eligible`] float tensor quantized to
/// `dtype` in the file layout of the module docs; returns the names quantized and the report.
/// `prefix` is what the store puts before the file's keys (`tactile.` for the encoder), for
/// [`quantizes`].
pub fn quantize_file(
    src: &Path,
    dst: &Path,
    dtype: DType,
    prefix: &str,
) -> Result<(Vec<String>, FileReport)> {
    crate::checkpoint::check_regular_file(src, crate::checkpoint::MAX_SAFETENSORS_BYTES)?;
    let file = std::fs::File::open(src).with_context(|| format!("opening {}", src.display()))?;
    // SAFETY: read-only map of a file nobody rewrites while it is quantized.
    let map = unsafe { memmap2::Mmap::map(&file) }
        .with_context(|| format!("mapping {}", src.display()))?;
    let st = safetensors::SafeTensors::deserialize(&map)
        .map_err(|e| anyhow!("{}: not a valid safetensors file ({e})", src.display()))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&map)
        .map_err(|e| anyhow!("{}: {e}", src.display()))?;
    let mut meta = header.metadata().clone().unwrap_or_default();
    if meta.contains_key("tacfilm.quant") || meta.keys().any(|k| k.starts_with("tacfilm.quant.")) {
        bail!("{} is already quantized", src.display());
    }
    let mut names: Vec<String> = st.names().into_iter().map(str::to_string).collect();
    names.sort();
    let mut out: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut kept: Vec<(String, safetensors::tensor::TensorView<'_>)> = Vec::new();
    let mut quantized = Vec::new();
    for name in names {
        let view = st
            .tensor(&name)
            .map_err(|e| anyhow!("{}: {name}: {e}", src.display()))?;
        let float = match view.dtype() {
            safetensors::Dtype::F32 => Some(DType::F32),
            safetensors::Dtype::F16 => Some(DType::F16),
            safetensors::Dtype::BF16 => Some(DType::BF16),
            _ => None,
        };
        match float {
            Some(f) if quantizes(&format!("{prefix}{name}"), view.shape()) => {
                let (rows, cols) = (view.shape()[0], view.shape()[1]);
                let values = f.decode(view.data());
                if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                    bail!(
                        "{}: {name} holds a non-finite value at element {i}",
                        src.display()
                    );
                }
                let bytes = quantize(dtype, &values, cols);
                let (data, scales) = split(dtype, &bytes, rows, cols);
                let (dn, sn, mk) = file_names(dtype, &name);
                let ddt = if dtype == DType::Q8_0 {
                    safetensors::Dtype::I8
                } else {
                    safetensors::Dtype::U8
                };
                out.push((dn, ddt, vec![rows, data_bytes(dtype, cols)], data));
                out.push((
                    sn,
                    safetensors::Dtype::F16,
                    vec![rows, blocks(cols)],
                    scales,
                ));
                meta.insert(mk, shape_meta(dtype, rows, cols));
                quantized.push(name);
            }
            _ => kept.push((name, view)),
        }
    }
    meta.insert("tacfilm.quant".into(), dtype.name().into());
    let mut views: Vec<(String, safetensors::tensor::TensorView<'_>)> = kept;
    for (n, dt, shape, data) in &out {
        let v = safetensors::tensor::TensorView::new(*dt, shape.clone(), data)
            .map_err(|e| anyhow!("{n}: {e}"))?;
        views.push((n.clone(), v));
    }
    let bytes_in = tensor_bytes(&st);
    let bytes_out: u64 = views.iter().map(|(_, v)| v.data().len() as u64).sum();
    let kept_n = views.len() - out.len();
    let tmp = crate::files::temp_for(dst);
    if let Err(e) = safetensors::serialize_to_file(views, Some(meta), &tmp) {
        let _ = std::fs::remove_file(&tmp);
        bail!("writing {}: {e}", tmp.display());
    }
    crate::files::commit_temp(&tmp, dst)?;
    let report = FileReport {
        file: dst
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
        quantized: quantized.len(),
        kept: kept_n,
        bytes_in,
        bytes_out,
    };
    Ok((quantized, report))
}

/// `tacfilm quantize`: the checkpoint directory `src` rewritten into `dst` (which must not
/// exist yet, or be empty) with the language model's shards, the towers and projector in them,
/// and the tactile encoder quantized to `dtype`; the shard index is rewritten to name the
/// quantized tensors' pairs, and every other file (configs, tokenizer, action head, proprio
/// projector, fusion, adapters, an OFT+ backbone `.pt`) is copied as it is.
pub fn quantize_checkpoint(src: &Path, dst: &Path, dtype: DType) -> Result<Vec<FileReport>> {
    ensure!(
        dtype.is_quantized(),
        "quantize: {dtype} is not q8_0 or q4_0"
    );
    let src = &crate::checkpoint::hub::resolve(src)?;
    let files = crate::checkpoint::CheckpointFiles::find(src)?;
    if dst.exists() {
        ensure!(
            dst.is_dir() && std::fs::read_dir(dst)?.next().is_none(),
            "{} exists and is not an empty directory",
            dst.display()
        );
        ensure!(
            dst.canonicalize()? != src.canonicalize()?,
            "quantize: the output directory is the checkpoint itself"
        );
    }
    std::fs::create_dir_all(dst).with_context(|| format!("creating {}", dst.display()))?;
    let mut targets: Vec<PathBuf> = files.model_shards.clone();
    targets.extend(files.tactile_encoder.clone());
    let mut reports = Vec::new();
    // Which shard each quantized tensor went to, for the index.
    let mut moved: Vec<(String, String)> = Vec::new();
    let mut shard_bytes = 0u64;
    for entry in std::fs::read_dir(src).with_context(|| format!("listing {}", src.display()))? {
        let entry = entry?;
        let path = entry.path();
        let name = entry.file_name();
        let out = dst.join(&name);
        let real = path.canonicalize().unwrap_or_else(|_| path.clone());
        let is_target = targets
            .iter()
            .any(|t| t.canonicalize().map_or(*t == path, |c| c == real));
        if is_target {
            let tactile = files
                .tactile_encoder
                .as_ref()
                .is_some_and(|t| t.canonicalize().map_or(*t == path, |c| c == real));
            let prefix = if tactile { "tactile." } else { "" };
            let (names, report) = quantize_file(&path, &out, dtype, prefix)?;
            if !tactile {
                shard_bytes += report.bytes_out;
            }
            let shard = name.to_string_lossy().into_owned();
            moved.extend(names.into_iter().map(|n| (n, shard.clone())));
            reports.push(report);
        } else if name == "model.safetensors.index.json" {
            continue; // rewritten below, once the shards are done
        } else if path.is_dir() {
            copy_dir(&path, &out)?;
        } else {
            std::fs::copy(&path, &out)
                .with_context(|| format!("copying {} to {}", path.display(), out.display()))?;
        }
    }
    let index = src.join("model.safetensors.index.json");
    if index.exists() {
        let text = std::fs::read_to_string(&index)?;
        let mut v: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not valid JSON", index.display()))?;
        let map = v
            .get_mut("weight_map")
            .and_then(|m| m.as_object_mut())
            .ok_or_else(|| anyhow!("{}: no weight_map", index.display()))?;
        for (n, shard) in &moved {
            if map.remove(n).is_some() {
                let (dn, sn, _) = file_names(dtype, n);
                map.insert(dn, shard.clone().into());
                map.insert(sn, shard.clone().into());
            }
        }
        if let Some(m) = v.get_mut("metadata").and_then(|m| m.as_object_mut()) {
            m.insert("total_size".into(), shard_bytes.into());
        }
        crate::files::write_atomic(
            &dst.join("model.safetensors.index.json"),
            serde_json::to_string_pretty(&v)?.as_bytes(),
        )?;
    }
    Ok(reports)
}

fn copy_dir(src: &Path, dst: &Path) -> Result<()> {
    std::fs::create_dir_all(dst)?;
    for e in std::fs::read_dir(src)? {
        let e = e?;
        let (p, o) = (e.path(), dst.join(e.file_name()));
        if p.is_dir() {
            copy_dir(&p, &o)?;
        } else {
            std::fs::copy(&p, &o).with_context(|| format!("copying {}", p.display()))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn roundtrip(dtype: DType, x: &[f32], cols: usize) -> Vec<f32> {
        let b = quantize(dtype, x, cols);
        assert_eq!(b.len(), x.len() / cols * row_bytes(dtype, cols));
        assert_eq!(row_bytes(dtype, cols) % 4, 0);
        let mut out = vec![0.0; x.len()];
        dequantize_into(dtype, &b, cols, &mut out);
        out
    }

    #[test]
    fn sizes_are_whole_words() {
        assert_eq!(row_bytes(DType::Q8_0, 32), 36);
        assert_eq!(row_bytes(DType::Q8_0, 64), 68);
        assert_eq!(row_bytes(DType::Q8_0, 4096), 128 * 34);
        assert_eq!(row_bytes(DType::Q4_0, 4096), 128 * 18);
        assert_eq!(row_bytes(DType::Q4_0, 1), 20);
        assert_eq!(row_bytes(DType::Q4_0, 33), 2 * 16 + 4);
    }

    #[test]
    fn error_is_within_half_a_step_and_padding_is_zero() {
        for dtype in DType::QUANT {
            for cols in [1, 5, 31, 32, 33, 64, 100] {
                let x = SplitMix64::new(cols as u64).vec(3 * cols, 1.0);
                let y = roundtrip(dtype, &x, cols);
                for r in 0..3 {
                    for j in 0..blocks(cols) {
                        let lo = r * cols + j * BLOCK;
                        let hi = (r * cols + (j + 1) * BLOCK).min((r + 1) * cols);
                        let amax = x[lo..hi].iter().fold(0f32, |a, v| a.max(v.abs()));
                        // Half a step of the f16-rounded scale, plus the scale's rounding
                        // stretched over the largest level. q4_0 has 8 levels on the side of
                        // the block's extreme and 7 on the other: values beyond 7 steps there
                        // clip, by up to a whole step.
                        let (levels, steps) = if dtype == DType::Q8_0 {
                            (127.0, 0.5)
                        } else {
                            (8.0, 1.0)
                        };
                        let step = amax / levels * (1.0 + 1e-3);
                        for i in lo..hi {
                            assert!(
                                (x[i] - y[i]).abs() <= steps * step + amax * 1e-3,
                                "{dtype} cols {cols} at {i}: {} vs {}",
                                x[i],
                                y[i]
                            );
                        }
                    }
                }
                // The padding of the last block dequantizes to zeros.
                let b = quantize(dtype, &x, cols);
                let nbk = blocks(cols) * BLOCK;
                if cols % BLOCK != 0 {
                    let db = data_bytes(dtype, cols);
                    let rb = row_bytes(dtype, cols);
                    for r in 0..3 {
                        let row = &b[r * rb..r * rb + db];
                        for k in cols..nbk {
                            let q = match dtype {
                                DType::Q8_0 => row[k] as i8 as i32,
                                _ => ((row[k / 2] >> (4 * (k % 2))) & 0xf) as i32 - 8,
                            };
                            assert_eq!(q, 0, "{dtype} cols {cols}: padding at {k}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn extremes_and_zeros_are_exact() {
        // The block maximum is level ±127 (q8) or −8 (q4) of a scale rounded to f16; zeros
        // stay zeros.
        let mut x = vec![0.0f32; 64];
        x[3] = -0.75;
        x[10] = 0.5;
        x[40] = 2.0;
        for dtype in DType::QUANT {
            let y = roundtrip(dtype, &x, 64);
            if dtype == DType::Q4_0 {
                // d = m / −8 is exact in f16 here, and m is level 0.
                assert_eq!(y[3], -0.75);
                assert_eq!(y[40], 2.0);
            } else {
                // ±127·f16(amax / 127): off by the scale's rounding only.
                assert!((y[3] + 0.75).abs() <= 0.75 * 1e-3 && (y[40] - 2.0).abs() <= 2e-3);
            }
            assert!(y
                .iter()
                .enumerate()
                .all(|(i, &v)| v == 0.0 || [3, 10, 40].contains(&i)));
        }
        let z = roundtrip(DType::Q4_0, &[0.0; 40], 40);
        assert!(z.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn split_and_join_round_trip_and_check_scales() {
        for dtype in DType::QUANT {
            let (rows, cols) = (3, 45);
            let b = quantize(dtype, &SplitMix64::new(9).vec(rows * cols, 1.0), cols);
            let (d, s) = split(dtype, &b, rows, cols);
            let (db, nb) = (data_bytes(dtype, cols), blocks(cols));
            let j = join(dtype, rows, cols, (&[rows, db], &d), (&[rows, nb], &s), "w").unwrap();
            assert_eq!(j, b);
            assert!(join(
                dtype,
                rows,
                cols,
                (&[rows, db + 1], &d),
                (&[rows, nb], &s),
                "w"
            )
            .is_err());
            let mut bad = s.clone();
            bad[2..4].copy_from_slice(&0x7c00u16.to_le_bytes());
            let e = join(
                dtype,
                rows,
                cols,
                (&[rows, db], &d),
                (&[rows, nb], &bad),
                "w",
            );
            assert!(e.unwrap_err().to_string().contains("not finite"));
        }
    }

    #[test]
    fn what_is_quantized() {
        for n in [
            "language_model.model.layers.0.self_attn.q_proj.weight",
            "vision_backbone.featurizer.blocks.3.mlp.fc1.weight",
            "projector.fc2.weight",
            "tactile.blocks.0.attn.qkv.weight",
        ] {
            assert!(eligible(n, &[64, 64]), "{n}");
        }
        for (n, s) in [
            (
                "language_model.model.embed_tokens.weight",
                &[100usize, 64][..],
            ),
            ("language_model.lm_head.weight", &[100, 64]),
            ("language_model.model.norm.weight", &[64]),
            (
                "vision_backbone.featurizer.patch_embed.proj.weight",
                &[64, 3, 14, 14],
            ),
            ("x.lora_A.default.weight", &[8, 64]),
            ("action_head.model.fc1.weight", &[64, 64]),
            ("projector.fc1.bias", &[64, 64]),
            ("blocks.0.norm1.weight", &[64, 64]),
        ] {
            assert!(!eligible(n, s), "{n}");
        }
        assert_eq!(
            parse_shape_meta(&shape_meta(DType::Q4_0, 7, 33)).unwrap(),
            (DType::Q4_0, 7, 33)
        );
        assert!(parse_shape_meta("f16 7,33").is_err());
    }
}
