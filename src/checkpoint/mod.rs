//! Checkpoint loading: the published OpenVLA-OFT directory layout plus the TacFiLM files.

pub mod config;
pub mod hub;
pub mod pt;
pub mod quantize;
pub mod random;
pub mod store;
pub mod tactile;
pub mod write;

pub use config::PolicyConfig;
pub use store::WeightStore;

use anyhow::{anyhow, bail, Context, Result};
use std::path::{Path, PathBuf};

/// The files of a checkpoint directory, found by the names OFT and TacFiLM publish.
#[derive(Clone, Debug)]
pub struct CheckpointFiles {
    pub dir: PathBuf,
    pub model_shards: Vec<PathBuf>,
    pub action_head: PathBuf,
    pub proprio_projector: Option<PathBuf>,
    pub tactile_encoder: Option<PathBuf>,
    pub fusion: Option<PathBuf>,
    /// OFT+ only: the whole FiLM-wrapped vision backbone (language FiLM, unmerged LoRA).
    pub vision_backbone: Option<PathBuf>,
    /// LoRA adapters in peft's layout (`adapter_model.safetensors`), as `tacfilm train` writes
    /// them: applied unmerged at load, or folded in with `--merge-lora`.
    pub adapters: Option<PathBuf>,
    pub tokenizer: PathBuf,
}

/// peft's key for a LoRA factor (`base_model.model.<module>.lora_A.weight`) → the name the
/// model loads it under (`<module>.lora_A.default.weight`, the tactile encoder's modules under
/// `tactile.`).
pub fn adapter_key_to_store(key: &str) -> Result<String> {
    let rest = key
        .strip_prefix("base_model.model.")
        .ok_or_else(|| anyhow!("adapter key `{key}` does not start with base_model.model."))?;
    let (module, factor) = rest
        .strip_suffix(".lora_A.weight")
        .map(|m| (m, "lora_A"))
        .or_else(|| rest.strip_suffix(".lora_B.weight").map(|m| (m, "lora_B")))
        .ok_or_else(|| anyhow!("adapter key `{key}` is not a lora_A/lora_B weight"))?;
    let module = match module.strip_prefix("tactile_encoder.") {
        Some(m) => format!("tactile.{m}"),
        None => module.to_string(),
    };
    Ok(format!("{module}.{factor}.default.weight"))
}

/// The inverse of [`adapter_key_to_store`] for a module path as the model names it.
pub fn store_module_to_adapter(module: &str, factor: &str) -> String {
    let module = match module.strip_prefix("tactile.") {
        Some(m) => format!("tactile_encoder.{m}"),
        None => module.to_string(),
    };
    format!("base_model.model.{module}.{factor}.weight")
}

/// Largest safetensors file accepted. They are memory-mapped, not read, so this only stops
/// absurd sizes (a 7B checkpoint in f32 is 30 GB).
pub const MAX_SAFETENSORS_BYTES: u64 = 1 << 40;
/// Largest `.pt` file accepted. Mapped too, but its tensors are copied out of it.
pub const MAX_PT_BYTES: u64 = 64 << 30;
/// Largest JSON file accepted (the shard index, the tokenizer).
pub const MAX_JSON_BYTES: u64 = 256 << 20;

/// `path` (symlinks followed) must be a regular file of at most `max` bytes. Checked before
/// opening: opening a FIFO blocks forever, and a device such as `/dev/zero` reads until memory
/// runs out. Returns the size.
pub fn check_regular_file(path: &Path, max: u64) -> Result<u64> {
    let m = std::fs::metadata(path).with_context(|| format!("cannot open {}", path.display()))?;
    if !m.is_file() {
        use std::os::unix::fs::FileTypeExt;
        let t = m.file_type();
        let kind = if t.is_dir() {
            "a directory"
        } else if t.is_fifo() {
            "a FIFO"
        } else if t.is_char_device() || t.is_block_device() {
            "a device"
        } else if t.is_socket() {
            "a socket"
        } else {
            "something else"
        };
        bail!("{} is not a regular file (it is {kind})", path.display());
    }
    if m.len() > max {
        bail!(
            "{} is {} bytes, more than the {max} accepted for a checkpoint file",
            path.display(),
            m.len()
        );
    }
    Ok(m.len())
}

/// The directories a checkpoint's files may live in, canonicalised: the checkpoint directory,
/// and for a Hugging Face hub snapshot (`<repo>/snapshots/<rev>`, whose files are links to
/// `<repo>/blobs/<sha>`) that repo's `blobs` directory.
struct Roots(Vec<PathBuf>);

impl Roots {
    fn of(dir: &Path) -> Result<Self> {
        let canon = dir
            .canonicalize()
            .with_context(|| format!("cannot resolve {}", dir.display()))?;
        let mut roots = vec![canon.clone()];
        let snapshot = |p: &Path| {
            p.parent()
                .filter(|s| s.file_name().is_some_and(|n| n == "snapshots"))
                .and_then(Path::parent)
                .map(|repo| repo.join("blobs"))
        };
        // Both the path as given and the resolved one: the snapshot directory may be a link.
        for blobs in [snapshot(dir), snapshot(&canon)].into_iter().flatten() {
            if let Ok(b) = blobs.canonicalize() {
                roots.push(b);
            }
        }
        Ok(Roots(roots))
    }

    /// `path` resolved must lie inside one of the roots (no `..` or symlink escapes) and be a
    /// regular file of at most `max` bytes. `what` says where the name came from, for errors.
    fn check(&self, path: &Path, max: u64, what: &str) -> Result<()> {
        let canon = path.canonicalize().with_context(|| {
            format!(
                "{what}: {} does not exist or cannot be resolved",
                path.display()
            )
        })?;
        if !self.0.iter().any(|r| canon.starts_with(r)) {
            bail!(
                "{what}: {} resolves to {}, outside the checkpoint directory {}",
                path.display(),
                canon.display(),
                self.0[0].display()
            );
        }
        check_regular_file(path, max).with_context(|| what.to_string())?;
        Ok(())
    }
}

fn max_bytes_for(path: &Path) -> u64 {
    match path.extension().and_then(|e| e.to_str()) {
        Some("safetensors") => MAX_SAFETENSORS_BYTES,
        Some("json") => MAX_JSON_BYTES,
        _ => MAX_PT_BYTES,
    }
}

/// `<stem>--<step>_checkpoint.pt` (or `.safetensors`): the newest step wins.
fn find_component(dir: &Path, stem: &str) -> Result<Option<PathBuf>> {
    let mut found: Vec<(u64, PathBuf)> = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let p = e
            .with_context(|| format!("listing {}", dir.display()))?
            .path();
        let name = p
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("")
            .to_string();
        if let Some(rest) = name.strip_prefix(&format!("{stem}--")) {
            let step = rest
                .split('_')
                .next()
                .and_then(|s| s.parse().ok())
                .unwrap_or(0);
            if name.ends_with(".pt") || name.ends_with(".safetensors") {
                found.push((step, p));
            }
        }
    }
    found.sort();
    Ok(found.pop().map(|(_, p)| p))
}

impl CheckpointFiles {
    /// Every file found is checked to be a regular file inside `dir` (symlinks resolved; see
    /// [`Roots`]) and of a sane size, before anything opens it.
    pub fn find(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            bail!("{} is not a checkpoint directory", dir.display());
        }
        let roots = Roots::of(dir)?;
        let component = |p: PathBuf| -> Result<PathBuf> {
            roots.check(&p, max_bytes_for(&p), &dir.display().to_string())?;
            Ok(p)
        };
        let index = dir.join("model.safetensors.index.json");
        // symlink_metadata: a dangling link or a FIFO under the index's name still "exists".
        let model_shards = if std::fs::symlink_metadata(&index).is_ok() {
            let what = index.display().to_string();
            roots.check(&index, MAX_JSON_BYTES, &what)?;
            let text =
                std::fs::read_to_string(&index).with_context(|| format!("cannot read {what}"))?;
            let v: serde_json::Value =
                serde_json::from_str(&text).with_context(|| format!("{what} is not valid JSON"))?;
            let map = v
                .get("weight_map")
                .and_then(|m| m.as_object())
                .ok_or_else(|| anyhow!("{what}: no weight_map"))?;
            let mut shards: Vec<String> = Vec::new();
            for (key, s) in map {
                let s = s.as_str().ok_or_else(|| {
                    anyhow!("{what}: weight_map entry `{key}` is not a file name")
                })?;
                shards.push(s.to_string());
            }
            shards.sort();
            shards.dedup();
            let mut paths = Vec::with_capacity(shards.len());
            for s in shards {
                let p = dir.join(&s);
                if std::fs::symlink_metadata(&p).is_err() {
                    bail!("{what}: shard {s} listed in the index is missing");
                }
                roots.check(&p, MAX_SAFETENSORS_BYTES, &what)?;
                paths.push(p);
            }
            paths
        } else if std::fs::symlink_metadata(dir.join("model.safetensors")).is_ok() {
            vec![component(dir.join("model.safetensors"))?]
        } else {
            bail!("{}: no model.safetensors(.index.json)", dir.display());
        };
        let action_head = find_component(dir, "action_head")?
            .ok_or_else(|| anyhow!("{}: no action_head--<step>_checkpoint.pt", dir.display()))?;
        let action_head = component(action_head)?;
        let found = |p: Option<PathBuf>| p.map(component).transpose();
        let opt = |name: &str| {
            let p = dir.join(name);
            found(std::fs::symlink_metadata(&p).is_ok().then_some(p))
        };
        let tokenizer = dir.join("tokenizer.json");
        if std::fs::symlink_metadata(&tokenizer).is_err() {
            bail!("{}: no tokenizer.json", dir.display());
        }
        Ok(CheckpointFiles {
            dir: dir.to_path_buf(),
            model_shards,
            action_head,
            proprio_projector: found(find_component(dir, "proprio_projector")?)?,
            tactile_encoder: opt("tactile_encoder.safetensors")?,
            fusion: opt("fusion.safetensors")?,
            vision_backbone: found(find_component(dir, "vision_backbone")?)?,
            adapters: opt("adapter_model.safetensors")?,
            tokenizer: component(tokenizer)?,
        })
    }

    /// Every tensor of the checkpoint, under the names the model code uses: the backbone as
    /// published, `action_head.*`, `proprio_projector.*`, `tactile.*`, and the fusion keys.
    pub fn load_store(&self) -> Result<WeightStore> {
        let mut s = WeightStore::new();
        // Mapping takes milliseconds; the progress that matters (bytes read and uploaded) is
        // shown by the policy's load (`runtime::LoadBar`).
        for shard in &self.model_shards {
            s.add_safetensors(shard, "")?;
        }
        if let Some(p) = &self.vision_backbone {
            // Its tower tensors replace those of model.safetensors (inserted later, they win).
            // The state dict is the backbone module's, so names may lack the prefix.
            let rename = |n: &str| {
                if n.starts_with("vision_backbone.") {
                    n.to_string()
                } else {
                    format!("vision_backbone.{n}")
                }
            };
            if p.extension().is_some_and(|e| e == "safetensors") {
                s.add_safetensors(p, "")?;
            } else {
                s.add_pt_mapped(p, &rename)?;
            }
        }
        s.add_file(&self.action_head, "action_head.")?;
        if let Some(p) = &self.proprio_projector {
            s.add_file(p, "proprio_projector.")?;
        }
        if let Some(p) = &self.tactile_encoder {
            s.add_safetensors(p, "tactile.")?;
        }
        if let Some(p) = &self.fusion {
            s.add_safetensors(p, "")?;
        }
        if let Some(p) = &self.adapters {
            s.add_safetensors_mapped(p, &adapter_key_to_store)?;
        }
        Ok(s)
    }
}
