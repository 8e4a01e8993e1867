//! What `tacfilm infer` and `tacfilm inspect` share: a checkpoint (or random weights) opened,
//! its inputs prepared, a policy loaded on the chosen backend.

use crate::checkpoint::config::{ConfigOverrides, PolicyConfig};
use crate::checkpoint::{CheckpointFiles, WeightStore};
use crate::dtype::DType;
use crate::model::{ActionChunk, Policy, StepInputs};
use crate::ops::Ops;
use crate::preprocess::PromptTokenizer;
use anyhow::Result;
use std::path::Path;
use std::time::Instant;

pub struct Checkpoint {
    pub cfg: PolicyConfig,
    pub store: WeightStore,
    pub tokenizer: Option<PromptTokenizer>,
    pub files: Option<CheckpointFiles>,
    /// Fold unmerged LoRA into the base weights at load (`--merge-lora`).
    pub merge_lora: bool,
}

impl Checkpoint {
    pub fn open(dir: &Path, ov: &ConfigOverrides) -> Result<Self> {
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
        })
    }

    pub fn random(name: &str, seed: u64) -> Result<Self> {
        Ok(Checkpoint {
            cfg: PolicyConfig::named(name)?,
            store: WeightStore::random(seed, DType::BF16),
            tokenizer: None,
            files: None,
            merge_lora: false,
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

/// Load the policy on `ops`, run one step to warm up and one timed step.
pub fn load_and_step<O: Ops>(
    ops: &O,
    ck: &Checkpoint,
    inputs: &StepInputs,
) -> Result<(ActionChunk, InferTiming)> {
    let t0 = Instant::now();
    let policy = Policy::load_with(ops, &ck.store, &ck.cfg, ck.merge_lora)?;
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

/// A short hash of a checkpoint's config and weight index, to tie logs to the weights.
pub fn checkpoint_hash(ck: &Checkpoint) -> String {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    format!("{:?}", ck.cfg).hash(&mut h);
    if let Some(f) = &ck.files {
        for p in f.model_shards.iter().chain([&f.action_head]) {
            if let Ok(m) = std::fs::metadata(p) {
                (p.file_name(), m.len()).hash(&mut h);
            }
        }
    }
    format!("{:016x}", h.finish())
}
