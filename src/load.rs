//! What `tacfilm infer` and `tacfilm inspect` share: a checkpoint (or random weights) opened,
//! its inputs prepared, a policy loaded on the chosen backend.

use crate::checkpoint::config::{ConfigOverrides, PolicyConfig};
use crate::checkpoint::{CheckpointFiles, WeightStore};
use crate::dtype::DType;
use crate::model::{ActionChunk, Policy, StepInputs};
use crate::ops::Ops;
use crate::preprocess::PromptTokenizer;
use anyhow::{Context, Result};
use sha2::{Digest as _, Sha256};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::Instant;

pub struct Checkpoint {
    pub cfg: PolicyConfig,
    pub store: WeightStore,
    pub tokenizer: Option<PromptTokenizer>,
    pub files: Option<CheckpointFiles>,
    /// Fold unmerged LoRA into the base weights at load (`--merge-lora`).
    pub merge_lora: bool,
    /// Random weights: the preset and the seed they were drawn from.
    pub preset: Option<(String, u64)>,
}

impl Checkpoint {
    /// `dir` is a checkpoint directory, or a Hugging Face repo id (`org/name[@revision]`) found
    /// in the local hub cache; a path that exists wins over a repo id spelt the same.
    pub fn open(dir: &Path, ov: &ConfigOverrides) -> Result<Self> {
        let dir = &crate::checkpoint::hub::resolve(dir)?;
        let files = CheckpointFiles::find(dir)?;
        let cfg = PolicyConfig::load(dir, ov)?;
        let store = files.load_store()?;
        let tokenizer = Some(PromptTokenizer::load(&files.tokenizer)?);
        Ok(Checkpoint {
            cfg,
            store,
            tokenizer,
            files: Some(files),
            merge_lora: false,
            preset: None,
        })
    }

    /// Random weights of any config (the bench's per-mode policies).
    pub fn random_config(cfg: &PolicyConfig, seed: u64) -> Self {
        Checkpoint {
            cfg: cfg.clone(),
            store: WeightStore::random(seed, DType::BF16),
            tokenizer: None,
            files: None,
            merge_lora: false,
            preset: Some(("custom".to_string(), seed)),
        }
    }

    /// A named preset with random bf16 weights; `NAME:q8` or `NAME:q4` quantizes them as they
    /// are loaded, as `tacfilm quantize` would (see [`crate::quant`]).
    pub fn random(name: &str, seed: u64) -> Result<Self> {
        let (preset, quant) = crate::checkpoint::quantize::split_preset(name)?;
        let mut store = WeightStore::random(seed, DType::BF16);
        if let Some(d) = quant {
            store.quantize_on_load(d)?;
        }
        Ok(Checkpoint {
            cfg: PolicyConfig::named(preset)?,
            store,
            tokenizer: None,
            files: None,
            merge_lora: false,
            preset: Some((name.to_string(), seed)),
        })
    }

    /// Prompt ids: the checkpoint's tokenizer, or for random weights a stand-in id per byte of
    /// the prompt (BOS first, `▁` = 29871 last) so that the sequence has the real length.
    pub fn prompt_ids(&self, instruction: &str) -> Result<Vec<u32>> {
        let proprio = self.cfg.proprio_bounds.is_some();
        let budget = crate::model::max_prompt_tokens(&self.cfg, self.cfg.num_images, proprio);
        // Bytes first, before the tokenizer sees the text: no Llama token is longer than 16
        // bytes, so a prompt over 16 bytes per token of budget cannot fit, and tokenizing a
        // huge one only costs time.
        anyhow::ensure!(
            instruction.len() <= 16 * budget.max(1),
            "the prompt is {} bytes; the model's context leaves room for {budget} prompt tokens",
            instruction.len()
        );
        let ids = self.prompt_ids_unchecked(instruction)?;
        anyhow::ensure!(
            ids.len() <= budget,
            "the prompt is {} tokens; with the images, proprio and action slots the model's \
             context of {} tokens leaves {budget}",
            ids.len(),
            crate::model::LLM_CONTEXT
        );
        Ok(ids)
    }

    fn prompt_ids_unchecked(&self, instruction: &str) -> Result<Vec<u32>> {
        match &self.tokenizer {
            Some(t) => t.ids(instruction),
            None => {
                let text = PromptTokenizer::prompt(instruction);
                let vocab = self.cfg.llm.vocab as u32;
                let mut ids = vec![1u32];
                // Llama-2 averages roughly 4 characters per token on English prompts.
                ids.extend(
                    text.as_bytes()
                        .chunks(4)
                        .map(|c| 3 + c.iter().map(|&b| b as u32).sum::<u32>() % (vocab - 3)),
                );
                ids.push(29871 % vocab);
                Ok(ids)
            }
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct InferTiming {
    pub load_ms: f64,
    pub first_step_ms: f64,
    pub step_ms: f64,
}

/// A load's progress on stderr, in bytes of weights read and handed to the backend: a bar with
/// rate and ETA, drawn only when stderr is a terminal, then one summary line (`loaded 14.2
/// GiB in 38 s (380 MiB/s)`), also when it is not, for loads over [`LoadBar::SUMMARY_BYTES`]
/// (so that small test checkpoints stay quiet).
pub struct LoadBar {
    bar: indicatif::ProgressBar,
    start: Instant,
}

impl Default for LoadBar {
    fn default() -> Self {
        Self::new()
    }
}

impl LoadBar {
    pub const SUMMARY_BYTES: u64 = 64 << 20;

    pub fn new() -> Self {
        let bar = indicatif::ProgressBar::new(0);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "loading weights {bar:30} {bytes}/{total_bytes} {binary_bytes_per_sec} eta {eta}",
            )
            .expect("static template"),
        );
        if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
            bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        LoadBar {
            bar,
            start: Instant::now(),
        }
    }

    /// Clear the bar; after a load that succeeded, print the summary.
    pub fn finish(&self, loaded: bool) {
        self.bar.finish_and_clear();
        let bytes = self.bar.position();
        if loaded && bytes > Self::SUMMARY_BYTES {
            eprintln!(
                "{}",
                load_summary(bytes, self.start.elapsed().as_secs_f64())
            );
        }
    }
}

impl crate::model::LoadObserver for LoadBar {
    fn begin(&self, total_bytes: u64) {
        self.bar.set_length(total_bytes);
        self.bar.reset_elapsed();
    }

    fn uploaded(&self, _name: &str, bytes: u64) {
        self.bar.inc(bytes);
    }
}

/// `loaded 14.2 GiB in 38 s (380 MiB/s)`.
pub fn load_summary(bytes: u64, secs: f64) -> String {
    let time = if secs >= 10.0 {
        format!("{secs:.0} s")
    } else {
        format!("{secs:.1} s")
    };
    let rate = if secs > 0.0 {
        format!(" ({}/s)", binary_size(bytes as f64 / secs))
    } else {
        String::new()
    };
    format!("loaded {} in {time}{rate}", binary_size(bytes as f64))
}

/// Bytes in binary units: one decimal below 100 of a unit, none above.
fn binary_size(bytes: f64) -> String {
    match crate::memory::binary_scaled(bytes) {
        (v, unit) if unit == "B" || v >= 100.0 => format!("{v:.0} {unit}"),
        (v, unit) => format!("{v:.1} {unit}"),
    }
}

/// Load the policy on `ops`, run one step to warm up and one timed step.
pub fn load_and_step<O: Ops>(
    ops: &O,
    ck: &Checkpoint,
    inputs: &StepInputs,
) -> Result<(ActionChunk, InferTiming)> {
    let t0 = Instant::now();
    let bar = LoadBar::new();
    let policy = Policy::load_observed(ops, &ck.store, &ck.cfg, ck.merge_lora, &bar);
    bar.finish(policy.is_ok());
    let policy = policy?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let first = policy.step(ops, inputs)?;
    let first_step_ms = t1.elapsed().as_secs_f64() * 1e3;
    let t2 = Instant::now();
    let second = policy.step(ops, inputs)?;
    let step_ms = t2.elapsed().as_secs_f64() * 1e3;
    anyhow::ensure!(
        first.normalized == second.normalized,
        "two steps on the same inputs disagreed: the backend is not deterministic"
    );
    Ok((
        second,
        InferTiming {
            load_ms,
            first_step_ms,
            step_ms,
        },
    ))
}

/// The checkpoint's content hash, `sha256:<64 hex>`, that ties a log to the weights it ran:
/// the SHA-256 of [`checkpoint_manifest`]'s lines. Only SHA-256 and the manifest's fixed text
/// go into it, so it is the same on every platform and Rust release, and two checkpoints that
/// differ in any file the runtime reads whole (or in the layout or sampled bytes of a large
/// shard) hash differently. Should a file have gone since the checkpoint was opened, the
/// value says so instead of posing as a hash.
pub fn checkpoint_hash(ck: &Checkpoint) -> String {
    match checkpoint_manifest(ck) {
        Ok(lines) => {
            let mut h = Sha256::new();
            for l in &lines {
                h.update(l.as_bytes());
                h.update(b"\n");
            }
            format!("sha256:{}", hex(&h.finalize()))
        }
        Err(e) => format!("unhashed ({e:#})"),
    }
}

/// Files up to this size are hashed whole. Larger safetensors (the multi-GB shards) are
/// hashed by their header, which pins every tensor's name, dtype, shape and offset, and by
/// the first and last [`SAMPLE_BYTES`] of their payload; larger `.pt` files are still hashed
/// whole, as the runtime copies their tensors out anyway.
const WHOLE_BYTES: u64 = 64 << 20;
const SAMPLE_BYTES: u64 = 1 << 20;
/// The safetensors crate's own limit on a header.
const MAX_HEADER_BYTES: u64 = 100 << 20;

/// What the content hash covers, one line per file in a fixed order:
/// `<role> <file name> <bytes> <how>:<sha256 hex>`, `how` being `sha256` (the whole file) or
/// `header+samples` (a large safetensors file), which is followed by ` <key>=<value>` for each
/// hash the file's `__metadata__` stores. Names are the files' own, not their paths, so a
/// checkpoint copied elsewhere, or read from a hub cache, gives the same lines. Random weights
/// give their preset and seed.
pub fn checkpoint_manifest(ck: &Checkpoint) -> Result<Vec<String>> {
    let mut lines = vec!["tacfilm checkpoint manifest v1".to_string()];
    let Some(f) = &ck.files else {
        let (name, seed) = ck
            .preset
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("a checkpoint with neither files nor a preset"))?;
        lines.push(format!("random-weights {name:?} seed {seed}"));
        return Ok(lines);
    };
    let mut files: Vec<(&str, PathBuf)> = Vec::new();
    // The JSON files PolicyConfig::load reads, where present.
    for (role, name) in [
        ("config", "config.json"),
        ("tacfilm", "tacfilm.json"),
        ("statistics", "dataset_statistics.json"),
        ("index", "model.safetensors.index.json"),
    ] {
        let p = f.dir.join(name);
        if std::fs::symlink_metadata(&p).is_ok() {
            files.push((role, p));
        }
    }
    files.extend(f.model_shards.iter().map(|p| ("shard", p.clone())));
    files.push(("action_head", f.action_head.clone()));
    for (role, p) in [
        ("proprio_projector", &f.proprio_projector),
        ("vision_backbone", &f.vision_backbone),
        ("tactile_encoder", &f.tactile_encoder),
        ("fusion", &f.fusion),
    ] {
        files.extend(p.iter().map(|p| (role, p.clone())));
    }
    files.push(("tokenizer", f.tokenizer.clone()));
    for (role, p) in files {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let what = || format!("hashing {}", p.display());
        let (size, how, digest, meta) = file_digest(&p, WHOLE_BYTES).with_context(what)?;
        let mut line = format!("{role} {name} {size} {how}:{digest}");
        for (k, v) in meta {
            line.push_str(&format!(" {k}={v}"));
        }
        lines.push(line);
    }
    Ok(lines)
}

type Digest = (u64, &'static str, String, Vec<(String, String)>);

/// Size, method, SHA-256 and the stored hashes of one file (see [`checkpoint_manifest`]).
fn file_digest(path: &Path, whole_bytes: u64) -> Result<Digest> {
    let mut file = std::fs::File::open(path)?;
    let size = file.metadata()?.len();
    let is_safetensors = path.extension().is_some_and(|e| e == "safetensors");
    let mut h = Sha256::new();
    if size <= whole_bytes || !is_safetensors {
        std::io::copy(&mut file, &mut h)?;
        return Ok((size, "sha256", hex(&h.finalize()), Vec::new()));
    }
    let mut len = [0u8; 8];
    file.read_exact(&mut len)?;
    let n = u64::from_le_bytes(len);
    anyhow::ensure!(
        n <= MAX_HEADER_BYTES && 8 + n <= size,
        "a safetensors header of {n} bytes in a file of {size}"
    );
    let mut header = vec![0u8; n as usize];
    file.read_exact(&mut header)?;
    h.update(len);
    h.update(&header);
    // The payload's first and last bytes (they overlap for a short payload; that is fine).
    let payload = size - 8 - n;
    let take = payload.min(SAMPLE_BYTES);
    for start in [8 + n, size - take] {
        file.seek(SeekFrom::Start(start))?;
        std::io::copy(&mut (&mut file).take(take), &mut h)?;
    }
    Ok((
        size,
        "header+samples",
        hex(&h.finalize()),
        stored_hashes(&header),
    ))
}

/// The entries of a safetensors header's `__metadata__` that hold a hash of the file, by key
/// (`sha256`, `content_hash`, `checksum`, ...), sorted.
fn stored_hashes(header: &[u8]) -> Vec<(String, String)> {
    let Ok(v) = serde_json::from_slice::<serde_json::Value>(header) else {
        return Vec::new();
    };
    let Some(meta) = v.get("__metadata__").and_then(|m| m.as_object()) else {
        return Vec::new();
    };
    let mut out: Vec<(String, String)> = meta
        .iter()
        .filter(|(k, _)| {
            let k = k.to_ascii_lowercase();
            ["hash", "sha", "checksum", "digest"]
                .iter()
                .any(|w| k.contains(w))
        })
        .filter_map(|(k, v)| {
            let v = v.as_str()?;
            // Printable and without spaces, so the manifest stays one field per value.
            let ok = |s: &str| {
                !s.is_empty() && s.len() <= 256 && s.bytes().all(|b| b.is_ascii_graphic())
            };
            (ok(k) && ok(v)).then(|| (k.clone(), v.to_string()))
        })
        .collect();
    out.sort();
    out
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tacfilm-hash-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// A safetensors file: one u8 tensor of `payload` bytes, with `meta` as `__metadata__`.
    fn safetensors(path: &Path, payload: &[u8], meta: &str) {
        let header = format!(
            r#"{{"__metadata__":{meta},"t":{{"dtype":"U8","shape":[{}],"data_offsets":[0,{}]}}}}"#,
            payload.len(),
            payload.len()
        );
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(payload);
        std::fs::write(path, bytes).unwrap();
    }

    #[test]
    fn load_summary_reads_as_one_line() {
        let gib = 1u64 << 30;
        assert_eq!(
            load_summary(gib * 142 / 10, 38.25),
            "loaded 14.2 GiB in 38 s (380 MiB/s)"
        );
        assert_eq!(
            load_summary(100 << 20, 0.5),
            "loaded 100 MiB in 0.5 s (200 MiB/s)"
        );
        assert_eq!(load_summary(512, 0.0), "loaded 512 B in 0.0 s");
    }

    #[test]
    fn sha256_is_the_standard_one() {
        let d = temp("std");
        let p = d.join("abc.json");
        std::fs::write(&p, "abc").unwrap();
        let (size, how, digest, _) = file_digest(&p, WHOLE_BYTES).unwrap();
        assert_eq!((size, how), (3, "sha256"));
        assert_eq!(
            digest,
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn large_shards_are_hashed_by_header_samples_and_stored_hashes() {
        let d = temp("large");
        let p = d.join("model.safetensors");
        let mut payload: Vec<u8> = (0..3 * SAMPLE_BYTES).map(|i| (i % 251) as u8).collect();
        safetensors(&p, &payload, r#"{"format":"pt","sha256":"00ab"}"#);
        let small = 1024;
        let (_, how, a, meta) = file_digest(&p, small).unwrap();
        assert_eq!(how, "header+samples");
        assert_eq!(meta, vec![("sha256".to_string(), "00ab".to_string())]);
        // A byte inside the sampled head or tail changes it; one in the middle, which is not
        // read, does not (that is the price of not reading the shard whole).
        for (i, changes) in [
            (10, true),
            (payload.len() - 10, true),
            (payload.len() / 2, false),
        ] {
            payload[i] ^= 1;
            safetensors(&p, &payload, r#"{"format":"pt","sha256":"00ab"}"#);
            let (_, _, b, _) = file_digest(&p, small).unwrap();
            assert_eq!(a != b, changes, "byte {i}");
            payload[i] ^= 1;
        }
        // The header counts: another stored hash, another digest.
        safetensors(&p, &payload, r#"{"format":"pt","sha256":"00ac"}"#);
        assert_ne!(file_digest(&p, small).unwrap().2, a);
        // Whole below the limit.
        assert_eq!(file_digest(&p, u64::MAX).unwrap().1, "sha256");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn random_weights_hash_their_preset_and_seed() {
        let ck = |name: &str, seed| Checkpoint::random(name, seed).unwrap();
        let a = checkpoint_hash(&ck("tiny-tacfilm", 1));
        assert!(a.starts_with("sha256:") && a.len() == 7 + 64, "{a}");
        assert_eq!(a, checkpoint_hash(&ck("tiny-tacfilm", 1)));
        assert_ne!(a, checkpoint_hash(&ck("tiny-tacfilm", 2)));
        assert_ne!(a, checkpoint_hash(&ck("openvla-7b-sparsh", 1)));
    }
}
