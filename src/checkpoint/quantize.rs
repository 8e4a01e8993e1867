//! `tacfilm quantize` on files: which tensors are quantized, how a quantized weight is stored
//! in safetensors and joined back at load, and the whole-checkpoint conversion. The block
//! codec itself is [`crate::quant`].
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
use crate::quant::{blocks, data_bytes, quantize, row_bytes};
use anyhow::{anyhow, bail, ensure, Context, Result};
use std::path::{Path, PathBuf};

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
    super::write::write_safetensors(dst, views, Some(meta))?;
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
