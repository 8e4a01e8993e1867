//! Policies from scratch: a base checkpoint directory of freshly drawn weights (`tacfilm init`)
//! that `tacfilm train --full` then trains whole, and a fusion module added to a trained base
//! (`tacfilm init --from BASE --fusion …`) for fine-tuning with touch.
//!
//! Every tensor a policy of the config reads is written, under the names and in the files the
//! loader reads (`model.md` §1): the set comes from the trainer itself (every parameter
//! `--full --train-tactile full` makes trainable), so a base holds exactly what training and
//! the runtime read. Tensors never read (the towers' last block and final norm, `lm_head`) are
//! not written. Weights are drawn as `crate::checkpoint::random` draws them (PyTorch's
//! `nn.Linear` bound for matrices, norms near one, LayerScale near 0.1, small position and
//! prefix tokens), except the last Linear of each FiLM generator, which starts at zero so that
//! γ = β = 0 and a fresh FiLM policy starts as its base (`training.md` §1).

use super::data::Stats;
use super::{TactileTraining, TrainOptions, Trainer};
use crate::checkpoint::config::{ConcatTokens, FilmPlacement, Fusion, PolicyConfig, PosEmbed};
use crate::checkpoint::WeightStore;
use crate::dtype::DType;
use crate::load::Checkpoint;
use crate::ops::Act;
use anyhow::{anyhow, bail, ensure, Context, Result};
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;

/// One output file's tensors: key → (shape, f32 values).
pub type FileTensors = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// Statistics that leave values in [−1, 1] as they are.
fn unit_stats(d: usize) -> Stats {
    Stats {
        mean: vec![0.0; d],
        std: vec![1.0; d],
        max: vec![1.0; d],
        min: vec![-1.0; d],
        q01: vec![-1.0; d],
        q99: vec![1.0; d],
        mask: vec![true; d],
    }
}

/// Every tensor a policy of `cfg` reads, freshly drawn from `seed`, grouped by the file it is
/// saved in (`model`, `tactile_encoder`, `fusion`, `action_head`, `proprio_projector`), keyed
/// as in that file.
pub fn fresh_tensors(cfg: &PolicyConfig, seed: u64) -> Result<BTreeMap<String, FileTensors>> {
    let mut ck = Checkpoint {
        cfg: cfg.clone(),
        store: WeightStore::random(seed, DType::F32),
        tokenizer: None,
        files: None,
        merge_lora: false,
        preset: Some(("init".to_string(), seed)),
    };
    let opts = TrainOptions {
        full: true,
        train_tactile: Some(TactileTraining::Full),
        ..TrainOptions::default()
    };
    let cpu = crate::cpu::CpuOps::new();
    let proprio = (cfg.proprio_dim > 0).then(|| unit_stats(cfg.proprio_dim));
    let tr = Trainer::with_stats(&cpu, &mut ck, &opts, unit_stats(cfg.action_dim), proprio)?;
    let mut files: BTreeMap<String, FileTensors> = BTreeMap::new();
    for (full, shape, mut v) in tr.named_values(false)? {
        let (stem, key) = full
            .split_once('/')
            .ok_or_else(|| anyhow!("{full}: no file stem"))?;
        if stem == "fusion" && film_output_layer(key, cfg) {
            v.iter_mut().for_each(|x| *x = 0.0);
        }
        let key = if stem == "tactile_encoder" {
            sparsh_name(key)
        } else {
            key.to_string()
        };
        files
            .entry(stem.to_string())
            .or_default()
            .insert(key, (shape, v));
    }
    Ok(files)
}

/// A tactile encoder key under Sparsh's own names (`register_tokens`, `ls1.gamma`), which
/// the loader reads as well as the random store's canonical ones and which
/// `crate::checkpoint::tactile` recognises.
pub fn sparsh_name(key: &str) -> String {
    if key == "reg_token" {
        return "register_tokens".into();
    }
    match key.strip_suffix(".scale_factor") {
        Some(p) if p.ends_with(".ls1") || p.ends_with(".ls2") => format!("{p}.gamma"),
        _ => key.to_string(),
    }
}

/// The last Linear of a FiLM generator (`proj`, or `fc2` with a hidden layer).
fn film_output_layer(key: &str, cfg: &PolicyConfig) -> bool {
    let Fusion::Film { hidden_dim, .. } = &cfg.fusion else {
        return false;
    };
    let last = if *hidden_dim == 0 { ".proj." } else { ".fc2." };
    key.starts_with("film.") && key.contains(last)
}

fn act_name(a: Act) -> &'static str {
    match a {
        Act::GeluTanh => "gelu_tanh",
        _ => "gelu",
    }
}

/// `tacfilm.json` describing `cfg` (towers in `vision_towers`, so no timm ids are needed).
pub fn tacfilm_json(cfg: &PolicyConfig) -> Result<Value> {
    let towers: Vec<Value> = cfg
        .towers
        .iter()
        .map(|t| {
            json!({
                "embed_dim": t.embed_dim, "depth": t.depth, "num_heads": t.num_heads,
                "mlp_hidden": t.mlp_hidden, "patch_size": t.patch_size, "img_size": t.img_size,
                "class_token": t.class_token, "reg_tokens": t.reg_tokens,
                "layerscale": t.layerscale, "act": act_name(t.act),
                "mean": t.mean, "std": t.std,
            })
        })
        .collect();
    let mut v = json!({
        "fusion": "none",
        "num_actions_chunk": cfg.chunk,
        "action_dim": cfg.action_dim,
        "proprio_dim": cfg.proprio_dim,
        "num_images": cfg.num_images,
        "normalization": match cfg.normalization {
            crate::checkpoint::config::Normalization::BoundsQ99 => "bounds_q99",
            crate::checkpoint::config::Normalization::Bounds => "bounds",
        },
        "unnorm_key": cfg.unnorm_key,
        "vision_towers": towers,
    });
    if cfg.fusion == Fusion::None {
        return Ok(v);
    }
    let t = cfg
        .tactile
        .as_ref()
        .ok_or_else(|| anyhow!("fusion {} needs a tactile encoder", cfg.fusion.name()))?;
    v["tactile_encoder"] = tactile_block(t, cfg.frame_stride)?;
    match &cfg.fusion {
        Fusion::None => {}
        Fusion::Film {
            placement,
            hidden_dim,
            blocks,
        } => {
            v["fusion"] = "film".into();
            v["film"] = json!({
                "placement": if *placement == FilmPlacement::PreAttn { "pre_attn" } else { "post_attn" },
                "hidden_dim": hidden_dim,
                "blocks": {"featurizer": blocks[0], "fused_featurizer": blocks[1]},
            });
        }
        Fusion::Concat { tokens, hidden_dim } => {
            v["fusion"] = "concat".into();
            v["concat"] = json!({
                "tokens": if *tokens == ConcatTokens::Pooled { "pooled" } else { "patches" },
                "hidden_dim": hidden_dim,
            });
        }
        Fusion::CrossAttn {
            num_blocks,
            num_heads,
            mlp_ratio,
        } => {
            v["fusion"] = "cross_attn".into();
            v["cross_attn"] = json!({
                "num_blocks": num_blocks, "num_heads": num_heads, "mlp_ratio": mlp_ratio,
            });
        }
    }
    Ok(v)
}

/// The `tacfilm.json` `tactile_encoder` block of a Sparsh-layout encoder.
pub fn tactile_block(t: &crate::checkpoint::config::VitConfig, stride: usize) -> Result<Value> {
    ensure!(
        t.pos == PosEmbed::Sinusoidal && !t.class_token && t.trunk.is_none(),
        "only Sparsh-layout tactile encoders are written here (sinusoidal positions, registers)"
    );
    let ratio = t.mlp_hidden as f64 / t.embed_dim as f64;
    ensure!(
        (t.embed_dim as f64 * ratio) as usize == t.mlp_hidden,
        "the tactile MLP width {} is no ratio of the embedding width {}",
        t.mlp_hidden,
        t.embed_dim
    );
    Ok(json!({
        "kind": "sparsh", "embed_dim": t.embed_dim, "depth": t.depth, "num_heads": t.num_heads,
        "patch_size": t.patch_size, "img_size": t.img_size, "in_chans": t.in_chans,
        "mlp_ratio": ratio, "num_register_tokens": t.reg_tokens, "layerscale": t.layerscale,
        "frame_stride": stride,
    }))
}

/// `config.json` for `cfg`: OpenVLA's fields with the Llama shape in `text_config`.
pub fn config_json(cfg: &PolicyConfig) -> Value {
    let l = &cfg.llm;
    json!({
        "architectures": ["OpenVLAForActionPrediction"],
        "model_type": "openvla",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "use_fused_vision_backbone": true,
        "image_sizes": [cfg.towers[0].img_size, cfg.towers[1].img_size],
        "llm_max_length": 2048,
        "n_action_bins": 256,
        "pad_to_multiple_of": 0,
        "text_config": {
            "model_type": "llama",
            "hidden_size": l.hidden,
            "num_hidden_layers": l.layers,
            "num_attention_heads": l.heads,
            "num_key_value_heads": l.kv_heads,
            "intermediate_size": l.intermediate,
            "rms_norm_eps": l.rms_eps,
            "rope_theta": l.rope_theta,
            "vocab_size": l.vocab,
            "max_position_embeddings": 4096,
        },
        "torch_dtype": "float32",
    })
}

/// The vocabulary of [`tokenizer_json`]: Llama's three specials, the 256 byte-fallback pieces,
/// `▁`, and the printable ASCII characters.
fn vocab() -> Vec<String> {
    let mut v: Vec<String> = ["<unk>", "<s>", "</s>"].map(String::from).to_vec();
    v.extend((0..256).map(|b| format!("<0x{b:02X}>")));
    v.push("▁".into());
    v.extend((0x21u8..0x7f).map(|c| (c as char).to_string()));
    v
}

/// A Llama-style tokenizer (SentencePiece BPE with byte fallback, BOS prepended) without
/// merges: one token per character, bytes for the rest. A policy trained from scratch needs no
/// Llama-2 vocabulary, only ids that mean the same at training and at inference.
pub fn tokenizer_json() -> Value {
    let vocab: serde_json::Map<String, Value> = vocab()
        .into_iter()
        .enumerate()
        .map(|(i, t)| (t, json!(i)))
        .collect();
    let special = |id: usize, content: &str| {
        json!({"id": id, "content": content, "single_word": false, "lstrip": false,
               "rstrip": false, "normalized": false, "special": true})
    };
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [special(0, "<unk>"), special(1, "<s>"), special(2, "</s>")],
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "Prepend", "prepend": "▁"},
            {"type": "Replace", "pattern": {"String": " "}, "content": "▁"}]},
        "pre_tokenizer": null,
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<s>", "type_id": 0}},
                       {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "<s>", "type_id": 0}},
                     {"Sequence": {"id": "A", "type_id": 0}},
                     {"SpecialToken": {"id": "<s>", "type_id": 1}},
                     {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<s>": {"id": "<s>", "ids": [1], "tokens": ["<s>"]}}},
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": "▁"}, "content": " "},
            {"type": "ByteFallback"}, {"type": "Fuse"},
            {"type": "Strip", "content": " ", "start": 1, "stop": 0}]},
        "model": {
            "type": "BPE", "dropout": null, "unk_token": "<unk>",
            "continuing_subword_prefix": null, "end_of_word_suffix": null,
            "fuse_unk": true, "byte_fallback": true, "ignore_merges": false,
            "vocab": vocab, "merges": [],
        },
    })
}

fn tokenizer_config_json() -> Value {
    json!({
        "add_bos_token": true, "add_eos_token": false, "bos_token": "<s>",
        "eos_token": "</s>", "unk_token": "<unk>", "legacy": false,
        "model_max_length": 2048, "padding_side": "right",
        "tokenizer_class": "LlamaTokenizer", "clean_up_tokenization_spaces": false,
    })
}

/// `dataset_statistics.json` of a base nothing has been trained on yet: the config's bounds
/// (training replaces them with its episodes' statistics).
fn statistics_json(cfg: &PolicyConfig) -> Value {
    let side = |b: &crate::checkpoint::config::Bounds| {
        let n = b.lo.len();
        json!({"q01": b.lo, "q99": b.hi, "min": b.lo, "max": b.hi,
               "mean": vec![0.0; n], "std": vec![1.0; n], "mask": b.mask})
    };
    let mut e = json!({"action": side(&cfg.action_bounds), "num_transitions": 0,
                       "num_trajectories": 0});
    if let Some(p) = &cfg.proprio_bounds {
        e["proprio"] = side(p);
    }
    json!({ cfg.unnorm_key.clone(): e })
}

/// The metadata of a written tactile encoder file: its `tacfilm.json` block.
pub fn encoder_meta(
    t: &crate::checkpoint::config::VitConfig,
    stride: usize,
) -> Result<std::collections::HashMap<String, String>> {
    Ok(std::collections::HashMap::from([(
        ENCODER_BLOCK_KEY.to_string(),
        serde_json::to_string(&tactile_block(t, stride)?)?,
    )]))
}

/// Write `tensors` as f32 safetensors, atomically.
pub fn write_f32_safetensors(path: &Path, tensors: &FileTensors) -> Result<()> {
    write_f32_safetensors_meta(path, tensors, None)
}

/// [`write_f32_safetensors`] with `__metadata__`.
pub fn write_f32_safetensors_meta(
    path: &Path,
    tensors: &FileTensors,
    meta: Option<std::collections::HashMap<String, String>>,
) -> Result<()> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, (s, v))| (k.clone(), s.clone(), bytemuck::cast_slice(v).to_vec()))
        .collect();
    let views: Vec<(String, TensorView<'_>)> = bytes
        .iter()
        .map(|(k, s, b)| {
            TensorView::new(Dtype::F32, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|e| anyhow!("{k}: {e}"))
        })
        .collect::<Result<_>>()?;
    crate::checkpoint::write::write_safetensors(path, views, meta)
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    crate::files::write_atomic(path, (serde_json::to_string_pretty(v)? + "\n").as_bytes())
}

/// The safetensors metadata key holding a tactile encoder file's `tacfilm.json` block.
pub const ENCODER_BLOCK_KEY: &str = "tacfilm.tactile_encoder";

/// The shape and frame stride of the Sparsh-layout encoder in `path`, from the
/// `tacfilm.json` block in its metadata (what `pretrain-tactile` writes).
pub fn encoder_config(path: &Path) -> Result<(crate::checkpoint::config::VitConfig, usize)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let block = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(ENCODER_BLOCK_KEY))
        .ok_or_else(|| {
            anyhow!(
                "{}: no `{ENCODER_BLOCK_KEY}` in its metadata (a file from tacfilm                  pretrain-tactile has it)",
                path.display()
            )
        })?;
    let b: Value = serde_json::from_str(block)
        .with_context(|| format!("{}: {ENCODER_BLOCK_KEY}", path.display()))?;
    let u = |k: &str| -> Result<usize> {
        b[k].as_u64()
            .map(|v| v as usize)
            .ok_or_else(|| anyhow!("{}: {ENCODER_BLOCK_KEY}.{k} is missing", path.display()))
    };
    ensure!(
        b["kind"] == "sparsh",
        "{}: only Sparsh-layout encoders are read here",
        path.display()
    );
    let d = u("embed_dim")?;
    let ratio = b["mlp_ratio"].as_f64().unwrap_or(4.0);
    let cfg = crate::checkpoint::config::VitConfig {
        embed_dim: d,
        depth: u("depth")?,
        num_heads: u("num_heads")?,
        mlp_hidden: (d as f64 * ratio) as usize,
        patch_size: u("patch_size")?,
        img_size: u("img_size")?,
        in_chans: u("in_chans")?,
        reg_tokens: u("num_register_tokens")?,
        layerscale: b["layerscale"].as_bool().unwrap_or(true),
        ..crate::checkpoint::config::sparsh_base()
    };
    Ok((cfg, u("frame_stride")?))
}

/// A fresh fusion module as `training.md` §1 starts it: LayerNorms at (1, 0) (the rest as
/// drawn: Linears at PyTorch's bound, FiLM output layers at zero).
pub fn fresh_fusion(mut t: FileTensors) -> FileTensors {
    for (k, (_, v)) in t.iter_mut() {
        let norm = k.split('.').any(|p| p.starts_with("norm"));
        if norm {
            let fill = if k.ends_with(".weight") { 1.0 } else { 0.0 };
            v.iter_mut().for_each(|x| *x = fill);
        }
    }
    t
}

/// What [`write_base`] wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BaseSummary {
    pub out: String,
    pub fusion: String,
    pub tensors: usize,
    pub parameters: usize,
    pub files: Vec<String>,
}

/// A new checkpoint directory `out` (absent or empty) holding a policy of `cfg` with weights
/// drawn from `seed`.
pub fn write_base(cfg: &PolicyConfig, seed: u64, out: &Path) -> Result<BaseSummary> {
    cfg.validate()?;
    if out.exists() {
        ensure!(
            out.is_dir() && std::fs::read_dir(out)?.next().is_none(),
            "{} exists and is not an empty directory",
            out.display()
        );
    }
    let files = fresh_tensors(cfg, seed)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = Vec::new();
    let (mut tensors, mut parameters) = (0, 0);
    for (stem, t) in &files {
        let name = match stem.as_str() {
            "model" | "tactile_encoder" | "fusion" => format!("{stem}.safetensors"),
            "action_head" | "proprio_projector" => format!("{stem}--0_checkpoint.safetensors"),
            other => bail!("no file for tensors of {other:?}"),
        };
        let t = if stem == "fusion" {
            fresh_fusion(t.clone())
        } else {
            t.clone()
        };
        let meta = match (stem.as_str(), &cfg.tactile) {
            ("tactile_encoder", Some(tc)) => Some(encoder_meta(tc, cfg.frame_stride)?),
            _ => None,
        };
        write_f32_safetensors_meta(&out.join(&name), &t, meta)?;
        tensors += t.len();
        parameters += t
            .values()
            .map(|(s, _)| s.iter().product::<usize>())
            .sum::<usize>();
        written.push(name);
    }
    for (name, v) in [
        ("config.json", config_json(cfg)),
        ("tacfilm.json", tacfilm_json(cfg)?),
        ("tokenizer.json", tokenizer_json()),
        ("tokenizer_config.json", tokenizer_config_json()),
        ("dataset_statistics.json", statistics_json(cfg)),
    ] {
        write_json(&out.join(name), &v)?;
        written.push(name.to_string());
    }
    written.sort();
    Ok(BaseSummary {
        out: out.display().to_string(),
        fusion: cfg.fusion.name(),
        tensors,
        parameters,
        files: written,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::config::{t3_medium, LlamaConfig, TactileKind, VitConfig};
    use crate::cpu::CpuOps;
    use crate::model::StepInputs;
    use crate::ops::Ops;
    use std::rc::Rc;

    /// A few-patch TacFiLM with every kind of parameter: DINOv2-like (class, registers,
    /// LayerScale, learned positions) and SigLIP-like towers, FiLM on every block, a Sparsh
    /// (registers, LayerScale) or T3 (class token with position, trunk) tactile encoder.
    fn tiny(t3: bool, fusion: &str) -> PolicyConfig {
        let mut c = PolicyConfig::tiny_tacfilm();
        for (t, d) in c.towers.iter_mut().zip([16, 12]) {
            t.embed_dim = d;
            t.num_heads = 2;
            t.mlp_hidden = 2 * d;
            t.depth = 3;
            t.img_size = 28;
        }
        c.llm = LlamaConfig {
            hidden: 32,
            layers: 2,
            heads: 4,
            kv_heads: 2,
            intermediate: 48,
            vocab: 400,
            ..c.llm
        };
        c.chunk = 2;
        c.action_dim = 3;
        c.proprio_dim = 4;
        c.action_bounds.lo.truncate(3);
        c.action_bounds.hi.truncate(3);
        c.action_bounds.mask.truncate(3);
        c.action_bounds.constant.truncate(3);
        c.proprio_bounds = Some(crate::checkpoint::config::Bounds {
            lo: vec![-1.0; 4],
            hi: vec![1.0; 4],
            mask: vec![true; 4],
            constant: vec![],
        });
        let tac = if t3 {
            VitConfig {
                embed_dim: 16,
                depth: 3,
                num_heads: 2,
                mlp_hidden: 32,
                patch_size: 8,
                img_size: 16,
                trunk: Some(crate::checkpoint::config::Trunk {
                    from: 1,
                    ln_eps: 1e-5,
                }),
                ..t3_medium()
            }
        } else {
            VitConfig {
                embed_dim: 16,
                depth: 2,
                num_heads: 2,
                mlp_hidden: 32,
                patch_size: 8,
                img_size: 16,
                ..c.tactile.clone().unwrap()
            }
        };
        assert!(t3 == (tac.tactile == Some(TactileKind::T3)));
        c.tactile = Some(tac);
        let blocks = vec![vec![0, 1], vec![1]];
        c.fusion = match fusion {
            "film" => Fusion::Film {
                placement: FilmPlacement::PreAttn,
                hidden_dim: 0,
                blocks,
            },
            "concat" => Fusion::Concat {
                tokens: ConcatTokens::Patches,
                hidden_dim: 24,
            },
            "cross_attn" => Fusion::CrossAttn {
                num_blocks: 1,
                num_heads: 2,
                mlp_ratio: 2.0,
            },
            _ => Fusion::None,
        };
        c.validate().unwrap();
        c
    }

    fn inputs(cfg: &PolicyConfig, seed: u64) -> (StepInputs, Vec<f32>) {
        let mut rng = crate::rng::SplitMix64::new(seed);
        let s = cfg.towers[0].img_size;
        let images = (0..cfg.num_images)
            .map(|_| (0..s * s * 3).map(|_| rng.below(256) as u8).collect())
            .collect();
        let tactile = cfg.tactile.as_ref().map(|t| {
            (0..t.in_chans * t.img_size * t.img_size)
                .map(|_| (rng.uniform() + 1.0) / 2.0)
                .collect()
        });
        let mut prompt_ids = vec![1u32];
        prompt_ids.extend((0..6).map(|_| 3 + rng.below(390) as u32));
        let proprio = (0..cfg.proprio_dim).map(|_| rng.uniform()).collect();
        (
            StepInputs {
                images,
                tactile,
                proprio: None,
                prompt_ids,
            },
            proprio,
        )
    }

    /// The gradient of `L = Σ r ⊙ chunk` (a fixed random `r`: smooth, unlike L1) of every
    /// parameter `--full` trains, against central differences of `L` along each tensor's
    /// gradient direction, and element-wise at each tensor's largest-gradient element. Returns
    /// the worst relative errors by parameter name.
    fn check(cfg: &PolicyConfig) -> Vec<(String, f64, f64)> {
        let cpu = CpuOps::new();
        let mut ck = Checkpoint::random_config(cfg, 11);
        ck.store = WeightStore::random(11, DType::F32);
        // FiLM generators of a trained policy's size (γ, β ≲ 0.1), not of a random matrix's.
        if let Fusion::Film { blocks, .. } = &cfg.fusion {
            let z = cfg.tactile.as_ref().unwrap().embed_dim;
            let mut rng = crate::rng::SplitMix64::new(4);
            for (t, tower) in blocks.iter().enumerate() {
                let d = cfg.towers[t].embed_dim;
                for n in tower {
                    let p = format!(
                        "film.{}.blocks.{n}.proj",
                        crate::model::names::TOWER_NAMES[t]
                    );
                    for (k, shape) in [("weight", vec![2 * d, z]), ("bias", vec![2 * d])] {
                        let v = rng.vec(shape.iter().product(), 0.02);
                        let bytes = bytemuck::cast_slice(&v).to_vec();
                        ck.store
                            .insert(&format!("{p}.{k}"), DType::F32, shape, bytes);
                    }
                }
            }
        }
        let opts = TrainOptions {
            full: true,
            ..TrainOptions::default()
        };
        let tr = Trainer::with_stats(
            &cpu,
            &mut ck,
            &opts,
            unit_stats(cfg.action_dim),
            Some(unit_stats(cfg.proprio_dim)),
        )
        .unwrap();
        let (inp, prop) = inputs(cfg, 5);
        let n = cfg.chunk * cfg.action_dim;
        let mut rng = crate::rng::SplitMix64::new(9);
        let r: Vec<f32> = (0..n).map(|_| rng.uniform()).collect();
        let loss = || -> f64 {
            tr.tape.set_recording(false);
            let out = tr
                .policy
                .forward_chunk(&tr.tape, &inp, Some(&prop))
                .unwrap();
            tr.tape.set_recording(true);
            let v = tr.tape.download(&out).unwrap();
            v.iter().zip(&r).map(|(a, b)| *a as f64 * *b as f64).sum()
        };
        tr.tape.zero_grads();
        let out = tr
            .policy
            .forward_chunk(&tr.tape, &inp, Some(&prop))
            .unwrap();
        let dout = cpu.upload(&r, cfg.chunk, cfg.action_dim).unwrap();
        tr.tape.backward(&out, dout).unwrap();
        tr.tape.clear();
        let count = tr.tape.params().len();
        let mut res = Vec::new();
        for i in 0..count {
            let (name, value, grad) = {
                let ps = tr.tape.params();
                let p = &ps[i];
                let g = match &p.grad {
                    Some(g) => cpu.download(g).unwrap(),
                    None => vec![0.0; p.rows * p.cols],
                };
                (p.name.clone(), cpu.download(&p.value).unwrap(), g)
            };
            let set = |v: &[f32]| {
                let mut ps = tr.tape.params_mut();
                let p = &mut ps[i];
                p.value = Rc::new(cpu.upload(v, p.rows, p.cols).unwrap());
                drop(ps);
                tr.tape.refresh_weights().unwrap();
            };
            let norm = grad.iter().map(|g| (*g as f64).powi(2)).sum::<f64>().sqrt();
            assert!(norm > 0.0, "{name}: no gradient");
            if norm < 1e-5 {
                // Zero in exact arithmetic (a cross-attention key bias: softmax is
                // shift-invariant); what is left is rounding.
                continue;
            }
            // Along the gradient: dL/dh at h = 0 of L(p + h·g/|g|) is |g|. Central
            // differences at h and h/2, extrapolated (Richardson) past the O(h²) term.
            let along = |h: f64| -> f64 {
                let moved = |s: f64| -> Vec<f32> {
                    value
                        .iter()
                        .zip(&grad)
                        .map(|(v, g)| (*v as f64 + s * h * *g as f64 / norm) as f32)
                        .collect()
                };
                set(&moved(1.0));
                let lp = loss();
                set(&moved(-1.0));
                let lm = loss();
                (lp - lm) / (2.0 * h)
            };
            // Central differences at several steps, the best kept: rounding in the f32
            // forward dominates small steps, the action head's ReLU kinks and curvature large
            // ones; a wrong gradient is off at every step.
            // Each step is sized by its first-order change of L (|g|·h), so that a sensitive
            // direction takes small steps and crosses few kinks.
            let steps = [1e-2, 3e-3, 1e-3, 3e-4];
            let fds: Vec<f64> = steps.iter().map(|&c| along((c / norm).min(0.3))).collect();
            if std::env::var("TACFILM_FD_DEBUG").is_ok_and(|d| name.contains(&d)) {
                eprintln!("{name}: |g| {norm:.6e}, differences {fds:?}");
            }
            let dir = fds
                .iter()
                .map(|d| (d - norm).abs() / norm)
                .fold(f64::INFINITY, f64::min);
            // The largest element.
            let (j, gj) = grad
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
                .unwrap();
            let at = |e: f32| -> f64 {
                let mut v = value.clone();
                v[j] = value[j] + e;
                set(&v);
                let lp = loss();
                v[j] = value[j] - e;
                set(&v);
                let lm = loss();
                (lp - lm) / ((value[j] + e) as f64 - (value[j] - e) as f64)
            };
            let elem_err = |fd: f64| (fd - *gj as f64).abs() / (gj.abs() as f64).max(1e-3);
            let best = steps
                .iter()
                .map(|&c| elem_err(at((c / gj.abs() as f64).min(0.1) as f32)))
                .fold(f64::INFINITY, f64::min);
            set(&value);
            let elem = best;
            res.push((name, dir, elem));
        }
        res
    }

    /// `unchecked`: a prefix of parameters whose effect on the chunk is too small in this
    /// policy for f32 differences to resolve (the tactile encoder under FiLM with γ ≈ 0.02;
    /// another case checks it).
    fn assert_checked(cfg: &PolicyConfig, must: &[&str], unchecked: Option<&str>) {
        let res = check(cfg);
        let names: Vec<&str> = res.iter().map(|r| r.0.as_str()).collect();
        for m in must {
            assert!(
                names.iter().any(|n| n.ends_with(m)),
                "{m} is not trained by --full: {names:?}"
            );
        }
        let res: Vec<_> = res
            .into_iter()
            .filter(|r| unchecked.is_none_or(|p| !r.0.starts_with(p)))
            .collect();
        let worst_dir = res.iter().max_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
        let worst_el = res.iter().max_by(|a, b| a.2.total_cmp(&b.2)).unwrap();
        eprintln!(
            "{} tensors: worst along the gradient {:.2e} ({}), worst element {:.2e} ({})",
            res.len(),
            worst_dir.1,
            worst_dir.0,
            worst_el.2,
            worst_el.0
        );
        for (n, d, e) in &res {
            assert!(*d < 5e-2, "{n}: directional derivative off by {d:e}");
            assert!(*e < 5e-2, "{n}: element derivative off by {e:e}");
        }
    }

    /// The towers' class, register and position tokens and LayerScale, the patch embeddings,
    /// the token embeddings, FiLM over trainable norms.
    #[test]
    fn full_training_gradients_match_finite_differences_film() {
        assert_checked(
            &tiny(false, "film"),
            &[
                "featurizer.patch_embed.proj.weight",
                "featurizer.cls_token",
                "featurizer.reg_token",
                "featurizer.pos_embed",
                "fused_featurizer.pos_embed",
                "featurizer.blocks.0.norm1.weight",
                "blocks.0.ls1.scale_factor",
                "blocks.1.ls2.scale_factor",
                "embed_tokens.weight",
                "model.norm.weight",
                "film.featurizer.blocks.0.proj.weight",
                "action_head.model.fc2.weight",
                "proprio_projector.fc1.weight",
            ],
            Some("tactile."),
        );
    }

    /// Sparsh's register tokens, LayerScale and final norm, its tokens straight into the LLM.
    #[test]
    fn full_training_gradients_match_finite_differences_sparsh_concat() {
        assert_checked(
            &tiny(false, "concat"),
            &[
                "tactile.reg_token",
                "tactile.blocks.0.ls1.scale_factor",
                "tactile.blocks.1.ls2.scale_factor",
                "tactile.patch_embed.proj.weight",
                "tactile.norm.weight",
                "tactile_projector.fc1.weight",
            ],
            None,
        );
    }

    /// T3's class token with its position, encoder and trunk blocks, through cross-attention.
    #[test]
    fn full_training_gradients_match_finite_differences_t3_cross_attn() {
        assert_checked(
            &tiny(true, "cross_attn"),
            &[
                "tactile.encoder.cls_token",
                "tactile.encoder.pos_embed",
                "tactile.encoder.patch_embed.proj.weight",
                "tactile.trunk.blocks.0.attn.qkv.weight",
                "tactile.trunk.norm.weight",
                "cross_attn.blocks.0.norm_kv.weight",
            ],
            None,
        );
    }

    #[test]
    fn a_written_base_loads_and_steps() {
        let dir = std::env::temp_dir().join(format!("tacfilm-init-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cfg = tiny(false, "film");
        let s = write_base(&cfg, 3, &dir).unwrap();
        assert!(s.files.contains(&"fusion.safetensors".to_string()), "{s:?}");
        let ck = Checkpoint::open(&dir, &Default::default()).unwrap();
        assert_eq!(ck.cfg.fusion, cfg.fusion);
        let ops = CpuOps::new();
        let policy = crate::model::Policy::load(&ops, &ck.store, &ck.cfg).unwrap();
        let (mut inp, prop) = inputs(&ck.cfg, 1);
        inp.prompt_ids = ck.prompt_ids("insert the peg").unwrap();
        inp.proprio = Some(prop);
        let chunk = policy.step(&ops, &inp).unwrap();
        assert_eq!(chunk.actions.len(), cfg.chunk);
        // A fresh FiLM generator gives γ = β = 0: the same chunk as without touch.
        let (_, norms) = policy.step_with_film(&ops, &inp, true).unwrap();
        for tower in norms.unwrap() {
            for b in tower {
                assert_eq!((b.gamma_l2, b.beta_l2), (0.0, 0.0));
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
