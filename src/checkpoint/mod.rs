//! Checkpoint loading: the published OpenVLA-OFT directory layout plus the TacFiLM files.

pub mod config;
pub mod pt;
pub mod store;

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
    pub tokenizer: PathBuf,
}

/// `<stem>--<step>_checkpoint.pt` (or `.safetensors`): the newest step wins.
fn find_component(dir: &Path, stem: &str) -> Result<Option<PathBuf>> {
    let mut found: Vec<(u64, PathBuf)> = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let p = e?.path();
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
    pub fn find(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            bail!("{} is not a checkpoint directory", dir.display());
        }
        let index = dir.join("model.safetensors.index.json");
        let model_shards = if index.exists() {
            let text = std::fs::read_to_string(&index)?;
            let v: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not valid JSON", index.display()))?;
            let map = v
                .get("weight_map")
                .and_then(|m| m.as_object())
                .ok_or_else(|| anyhow!("{}: no weight_map", index.display()))?;
            let mut shards: Vec<String> = map
                .values()
                .filter_map(|s| s.as_str().map(String::from))
                .collect();
            shards.sort();
            shards.dedup();
            shards.into_iter().map(|s| dir.join(s)).collect()
        } else if dir.join("model.safetensors").exists() {
            vec![dir.join("model.safetensors")]
        } else {
            bail!("{}: no model.safetensors(.index.json)", dir.display());
        };
        for s in &model_shards {
            if !s.exists() {
                bail!(
                    "{}: shard {} listed in the index is missing",
                    dir.display(),
                    s.display()
                );
            }
        }
        let action_head = find_component(dir, "action_head")?
            .ok_or_else(|| anyhow!("{}: no action_head--<step>_checkpoint.pt", dir.display()))?;
        let opt = |name: &str| {
            let p = dir.join(name);
            p.exists().then_some(p)
        };
        let tokenizer = dir.join("tokenizer.json");
        if !tokenizer.exists() {
            bail!("{}: no tokenizer.json", dir.display());
        }
        Ok(CheckpointFiles {
            dir: dir.to_path_buf(),
            model_shards,
            action_head,
            proprio_projector: find_component(dir, "proprio_projector")?,
            tactile_encoder: opt("tactile_encoder.safetensors"),
            fusion: opt("fusion.safetensors"),
            vision_backbone: find_component(dir, "vision_backbone")?,
            tokenizer,
        })
    }

    /// Every tensor of the checkpoint, under the names the model code uses: the backbone as
    /// published, `action_head.*`, `proprio_projector.*`, `tactile.*`, and the fusion keys.
    pub fn load_store(&self) -> Result<WeightStore> {
        let mut s = WeightStore::new();
        let bar = indicatif::ProgressBar::new(self.model_shards.len() as u64 + 4);
        bar.set_style(
            indicatif::ProgressStyle::with_template("loading {bar:30} {pos}/{len} {msg}")
                .expect("static template"),
        );
        if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
            bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        for shard in &self.model_shards {
            bar.set_message(
                shard
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
            );
            s.add_safetensors(shard, "")?;
            bar.inc(1);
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
        bar.inc(1);
        if let Some(p) = &self.proprio_projector {
            s.add_file(p, "proprio_projector.")?;
        }
        bar.inc(1);
        if let Some(p) = &self.tactile_encoder {
            s.add_safetensors(p, "tactile.")?;
        }
        bar.inc(1);
        if let Some(p) = &self.fusion {
            s.add_safetensors(p, "")?;
        }
        bar.finish_and_clear();
        Ok(s)
    }
}
