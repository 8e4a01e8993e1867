//! The policy's shape, from `config.json`, `tacfilm.json` and `dataset_statistics.json`: the
//! lenient reader of Hugging Face's `config.json`, the strict `tacfilm.json` schema, the
//! limits, the presets, the dataset statistics and load/validate. The hyperparameter types
//! themselves are the model's (`crate::model::config`), re-exported here.

pub use crate::model::config::*;
use anyhow::{bail, ensure, Result};
use serde_json::Value;

impl LlamaConfig {
    /// `text_config` may be sparse: OFT builds it with `LlamaConfig(**text_config)`, so a
    /// missing field takes transformers' default; a field that is present must be valid.
    pub fn from_json(v: &Value) -> Result<Self> {
        let empty = Value::Object(Default::default());
        let v = if v.is_null() { &empty } else { v };
        let c = Self::parse(&Obj::root("config.json", "text_config", v)?)?;
        c.validate("config.json: text_config")?;
        Ok(c)
    }

    fn parse(o: &Obj<'_>) -> Result<Self> {
        let d = LlamaConfig {
            vocab: 32000,
            ..Self::llama2_7b()
        };
        let heads = o.usize_or("num_attention_heads", d.heads)?;
        if let Some(n) = o.get("max_position_embeddings") {
            // Not used (RoPE is computed for the positions a step has), but a config that
            // gets it wrong is not one to trust.
            let n = as_usize(n, &o.at("max_position_embeddings"))?;
            check_size(&o.at("max_position_embeddings"), n, 1, MAX_POSITIONS)?;
        }
        Ok(LlamaConfig {
            hidden: o.usize_or("hidden_size", d.hidden)?,
            layers: o.usize_or("num_hidden_layers", d.layers)?,
            heads,
            kv_heads: o.usize_or("num_key_value_heads", heads)?,
            intermediate: o.usize_or("intermediate_size", d.intermediate)?,
            rms_eps: o.f64_or("rms_norm_eps", d.rms_eps as f64)? as f32,
            rope_theta: o.f64_or("rope_theta", d.rope_theta as f64)? as f32,
            vocab: o.usize_or("vocab_size", d.vocab)?,
        })
    }

    /// Sizes, divisibility and float ranges; `at` is `file: text_config` for the messages,
    /// which use the field names of `config.json`.
    fn validate(&self, at: &str) -> Result<()> {
        let f = |k: &str| format!("{at}.{k}");
        check_size(&f("hidden_size"), self.hidden, 1, MAX_HIDDEN)?;
        check_size(&f("num_hidden_layers"), self.layers, 1, MAX_LAYERS)?;
        check_size(&f("num_attention_heads"), self.heads, 1, self.hidden)?;
        ensure!(
            self.hidden % self.heads == 0,
            "{} = {} is not a multiple of num_attention_heads = {}",
            f("hidden_size"),
            self.hidden,
            self.heads
        );
        check_size(&f("num_key_value_heads"), self.kv_heads, 1, self.heads)?;
        ensure!(
            self.heads % self.kv_heads == 0,
            "{} = {} does not divide num_attention_heads = {}",
            f("num_key_value_heads"),
            self.kv_heads,
            self.heads
        );
        ensure!(
            self.head_dim() % 2 == 0,
            "{}: the head dim hidden_size / num_attention_heads = {} / {} = {} must be even \
             (RoPE rotates channel pairs)",
            at,
            self.hidden,
            self.heads,
            self.head_dim()
        );
        check_size(
            &f("intermediate_size"),
            self.intermediate,
            1,
            MAX_MLP_HIDDEN,
        )?;
        // BOS = 1 and EOS = 2 are embedded by id; the stand-in prompt ids start at 3.
        check_size(&f("vocab_size"), self.vocab, 4, MAX_VOCAB)?;
        check_eps(&f("rms_norm_eps"), self.rms_eps)?;
        check_float(
            &f("rope_theta"),
            self.rope_theta,
            MIN_ROPE_THETA,
            MAX_ROPE_THETA,
            false,
        )?;
        Ok(())
    }
}

/// The blocks a FiLM preset names: all, or the first / second / last third of the tower's
/// blocks (DINOv2 0–7 / 8–15 / 16–23, SigLIP 0–8 / 9–17 / 18–26).
pub fn film_preset(name: &str, depth: usize) -> Result<Vec<usize>> {
    let third = depth / 3;
    Ok(match name {
        "all" => (0..depth).collect(),
        "early" => (0..third).collect(),
        "middle" => (third..2 * third).collect(),
        "late" => (2 * third..depth).collect(),
        other => bail!("unknown FiLM block preset {other:?} (all, early, middle, late, or a list)"),
    })
}

/// Chunk, action dim, proprio dim and normalisation of the OFT platforms, for checkpoints
/// without `tacfilm.json`.
pub fn platform(name: &str) -> Result<(usize, usize, usize, Normalization)> {
    Ok(match name {
        "libero" => (8, 7, 8, Normalization::BoundsQ99),
        "aloha" => (25, 14, 14, Normalization::Bounds),
        "bridge" => (5, 7, 7, Normalization::BoundsQ99),
        other => bail!("unknown platform {other:?} (libero, aloha, bridge)"),
    })
}

/// Overrides for checkpoints without `tacfilm.json` (plain OpenVLA-OFT).
#[derive(Clone, Debug, Default)]
pub struct ConfigOverrides {
    pub platform: Option<String>,
    pub unnorm_key: Option<String>,
}

mod checks;
mod json;
mod limits;
mod load;
mod parts;
mod presets;
mod stats;
#[cfg(test)]
mod tests;

use checks::*;
use json::*;
pub use limits::*;
use parts::*;
