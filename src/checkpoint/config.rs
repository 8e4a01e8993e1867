//! The policy's shape, from `config.json`, `tacfilm.json` and `dataset_statistics.json`.

use crate::ops::Act;
use anyhow::{anyhow, bail, ensure, Context, Result};
use serde_json::Value;
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub enum PosEmbed {
    /// A learned `pos_embed [1, N, D]` added to the patch tokens only (timm's `no_embed_class`
    /// for DINOv2; SigLIP has no prefix tokens so it is the same).
    Learned,
    /// Sparsh's fixed 2-D sinusoidal positions.
    Sinusoidal,
}

/// One ViT: a vision tower or the Sparsh tactile encoder.
#[derive(Clone, Debug, PartialEq)]
pub struct VitConfig {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_hidden: usize,
    pub patch_size: usize,
    pub img_size: usize,
    pub in_chans: usize,
    pub class_token: bool,
    pub reg_tokens: usize,
    pub layerscale: bool,
    pub act: Act,
    pub pos: PosEmbed,
    pub ln_eps: f32,
    /// Per-channel input normalisation (towers only; the tactile input is used as is).
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl VitConfig {
    pub fn num_patches(&self) -> usize {
        (self.img_size / self.patch_size).pow(2)
    }
    pub fn num_prefix(&self) -> usize {
        self.class_token as usize + self.reg_tokens
    }
    pub fn head_dim(&self) -> usize {
        self.embed_dim / self.num_heads
    }
}

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// `vit_large_patch14_reg4_dinov2` as OFT builds it (img 224).
pub fn dinov2_large() -> VitConfig {
    VitConfig {
        embed_dim: 1024,
        depth: 24,
        num_heads: 16,
        mlp_hidden: 4096,
        patch_size: 14,
        img_size: 224,
        in_chans: 3,
        class_token: true,
        reg_tokens: 4,
        layerscale: true,
        act: Act::Gelu,
        pos: PosEmbed::Learned,
        ln_eps: 1e-6,
        mean: IMAGENET_MEAN,
        std: IMAGENET_STD,
    }
}

/// `vit_so400m_patch14_siglip_224` (timm: exact GELU, no class token, no LayerScale).
pub fn siglip_so400m() -> VitConfig {
    VitConfig {
        embed_dim: 1152,
        depth: 27,
        num_heads: 16,
        mlp_hidden: 4304,
        patch_size: 14,
        img_size: 224,
        in_chans: 3,
        class_token: false,
        reg_tokens: 0,
        layerscale: false,
        act: Act::Gelu,
        pos: PosEmbed::Learned,
        ln_eps: 1e-6,
        mean: [0.5; 3],
        std: [0.5; 3],
    }
}

/// Sparsh-base (ViT-B/16 on 6-channel tactile input).
pub fn sparsh_base() -> VitConfig {
    VitConfig {
        embed_dim: 768,
        depth: 12,
        num_heads: 12,
        mlp_hidden: 3072,
        patch_size: 16,
        img_size: 224,
        in_chans: 6,
        class_token: false,
        reg_tokens: 1,
        layerscale: true,
        act: Act::Gelu,
        pos: PosEmbed::Sinusoidal,
        ln_eps: 1e-6,
        mean: [0.0; 3],
        std: [1.0; 3],
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct LlamaConfig {
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub intermediate: usize,
    pub rms_eps: f32,
    pub rope_theta: f32,
    pub vocab: usize,
}

impl LlamaConfig {
    /// Llama-2 7B, transformers' defaults.
    pub fn llama2_7b() -> Self {
        LlamaConfig {
            hidden: 4096,
            layers: 32,
            heads: 32,
            kv_heads: 32,
            intermediate: 11008,
            rms_eps: 1e-6,
            rope_theta: 10000.0,
            vocab: 32064,
        }
    }

    /// `text_config` may be sparse: OFT builds it with `LlamaConfig(**text_config)`, so a
    /// missing field takes transformers' default.
    pub fn from_json(v: &Value) -> Result<Self> {
        let d = LlamaConfig {
            vocab: 32000,
            ..Self::llama2_7b()
        };
        let u = |k: &str, def: usize| v.get(k).and_then(Value::as_u64).map_or(def, |x| x as usize);
        let f = |k: &str, def: f32| v.get(k).and_then(Value::as_f64).map_or(def, |x| x as f32);
        let heads = u("num_attention_heads", d.heads);
        let c = LlamaConfig {
            hidden: u("hidden_size", d.hidden),
            layers: u("num_hidden_layers", d.layers),
            heads,
            kv_heads: u("num_key_value_heads", heads),
            intermediate: u("intermediate_size", d.intermediate),
            rms_eps: f("rms_norm_eps", d.rms_eps),
            rope_theta: f("rope_theta", d.rope_theta),
            vocab: u("vocab_size", d.vocab),
        };
        ensure!(
            c.hidden % c.heads == 0,
            "text_config: hidden_size {} is not a multiple of {} heads",
            c.hidden,
            c.heads
        );
        ensure!(
            c.heads % c.kv_heads == 0,
            "text_config: {} heads over {} kv heads",
            c.heads,
            c.kv_heads
        );
        Ok(c)
    }

    pub fn head_dim(&self) -> usize {
        self.hidden / self.heads
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FilmPlacement {
    PreAttn,
    PostAttn,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConcatTokens {
    Pooled,
    Patches,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Fusion {
    None,
    Film {
        placement: FilmPlacement,
        hidden_dim: usize,
        blocks: Vec<Vec<usize>>,
    },
    Concat {
        tokens: ConcatTokens,
        hidden_dim: usize,
    },
    CrossAttn {
        num_blocks: usize,
        num_heads: usize,
        mlp_ratio: f32,
    },
}

impl Fusion {
    pub fn name(&self) -> String {
        match self {
            Fusion::None => "none".into(),
            Fusion::Film { placement, .. } => {
                format!(
                    "film ({})",
                    if *placement == FilmPlacement::PreAttn {
                        "pre_attn"
                    } else {
                        "post_attn"
                    }
                )
            }
            Fusion::Concat {
                tokens: ConcatTokens::Pooled,
                ..
            } => "concat (pooled)".into(),
            Fusion::Concat {
                tokens: ConcatTokens::Patches,
                ..
            } => "concat (patches)".into(),
            Fusion::CrossAttn { .. } => "cross_attn".into(),
        }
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

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Normalization {
    BoundsQ99,
    Bounds,
}

/// One side (action or proprio) of `dataset_statistics.json`: the bounds used and the mask.
#[derive(Clone, Debug, PartialEq)]
pub struct Bounds {
    pub lo: Vec<f32>,
    pub hi: Vec<f32>,
    pub mask: Vec<bool>,
}

impl Bounds {
    fn from_json(v: &Value, norm: Normalization, what: &str) -> Result<Self> {
        let (lo_k, hi_k) = match norm {
            Normalization::BoundsQ99 => ("q01", "q99"),
            Normalization::Bounds => ("min", "max"),
        };
        let vec = |k: &str| -> Result<Vec<f32>> {
            v.get(k)
                .and_then(Value::as_array)
                .ok_or_else(|| anyhow!("dataset statistics: {what} has no `{k}`"))?
                .iter()
                .map(|x| {
                    x.as_f64()
                        .map(|x| x as f32)
                        .ok_or_else(|| anyhow!("dataset statistics: {what}.{k} is not numeric"))
                })
                .collect()
        };
        let lo = vec(lo_k)?;
        let hi = vec(hi_k)?;
        ensure!(
            lo.len() == hi.len(),
            "dataset statistics: {what}.{lo_k} and {hi_k} differ in length"
        );
        let mask = match v.get("mask").and_then(Value::as_array) {
            Some(m) => m.iter().map(|b| b.as_bool().unwrap_or(true)).collect(),
            None => vec![true; lo.len()],
        };
        ensure!(
            mask.len() == lo.len(),
            "dataset statistics: {what}.mask has {} entries for {} dims",
            mask.len(),
            lo.len()
        );
        Ok(Bounds { lo, hi, mask })
    }

    /// OFT's `normalize_proprio`: `clip(where(mask, 2·(p − lo)/(hi − lo + 1e-8) − 1, p), −1, 1)`.
    pub fn normalize(&self, p: &[f32]) -> Vec<f32> {
        p.iter()
            .enumerate()
            .map(|(i, &x)| {
                let y = if self.mask[i] {
                    2.0 * (x - self.lo[i]) / (self.hi[i] - self.lo[i] + 1e-8) - 1.0
                } else {
                    x
                };
                y.clamp(-1.0, 1.0)
            })
            .collect()
    }

    /// `0.5·(x + 1)·(hi − lo + 1e-8) + lo` where masked, else `x`.
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                if self.mask[i] {
                    0.5 * (v + 1.0) * (self.hi[i] - self.lo[i] + 1e-8) + self.lo[i]
                } else {
                    v
                }
            })
            .collect()
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct PolicyConfig {
    /// featurizer (DINOv2) first, then fused_featurizer (SigLIP).
    pub towers: Vec<VitConfig>,
    pub llm: LlamaConfig,
    pub chunk: usize,
    pub action_dim: usize,
    pub proprio_dim: usize,
    pub num_images: usize,
    pub normalization: Normalization,
    pub unnorm_key: String,
    pub tactile: Option<VitConfig>,
    pub frame_stride: usize,
    pub fusion: Fusion,
    pub action_bounds: Bounds,
    pub proprio_bounds: Option<Bounds>,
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

fn read_json(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))
}

fn usize_of(v: &Value, k: &str, what: &str) -> Result<usize> {
    v.get(k)
        .and_then(Value::as_u64)
        .map(|x| x as usize)
        .ok_or_else(|| anyhow!("{what}: `{k}` missing or not an integer"))
}

fn act_of(s: &str) -> Result<Act> {
    Ok(match s {
        "gelu" => Act::Gelu,
        "gelu_tanh" | "gelu_pytorch_tanh" => Act::GeluTanh,
        other => bail!("unknown activation {other:?} (gelu, gelu_tanh)"),
    })
}

fn tower_from_json(v: &Value, i: usize) -> Result<VitConfig> {
    let what = format!("tacfilm.json vision_towers[{i}]");
    let defaults = if i == 0 {
        dinov2_large()
    } else {
        siglip_so400m()
    };
    let triple = |k: &str, def: [f32; 3]| -> Result<[f32; 3]> {
        match v.get(k).and_then(Value::as_array) {
            None => Ok(def),
            Some(a) if a.len() == 3 => Ok([0, 1, 2].map(|j| a[j].as_f64().unwrap_or(0.0) as f32)),
            Some(_) => bail!("{what}: `{k}` needs 3 values"),
        }
    };
    Ok(VitConfig {
        embed_dim: usize_of(v, "embed_dim", &what)?,
        depth: usize_of(v, "depth", &what)?,
        num_heads: usize_of(v, "num_heads", &what)?,
        mlp_hidden: usize_of(v, "mlp_hidden", &what)?,
        patch_size: usize_of(v, "patch_size", &what)?,
        img_size: usize_of(v, "img_size", &what)?,
        in_chans: 3,
        class_token: v
            .get("class_token")
            .and_then(Value::as_bool)
            .unwrap_or(defaults.class_token),
        reg_tokens: v
            .get("reg_tokens")
            .and_then(Value::as_u64)
            .map_or(defaults.reg_tokens, |x| x as usize),
        layerscale: v
            .get("layerscale")
            .and_then(Value::as_bool)
            .unwrap_or(defaults.layerscale),
        act: act_of(v.get("act").and_then(Value::as_str).unwrap_or("gelu"))?,
        pos: PosEmbed::Learned,
        ln_eps: 1e-6,
        mean: triple("mean", defaults.mean)?,
        std: triple("std", defaults.std)?,
    })
}

fn towers_from_timm_ids(ids: &[Value]) -> Result<Vec<VitConfig>> {
    ids.iter()
        .map(|id| {
            let id = id.as_str().unwrap_or("");
            if id.starts_with("vit_large_patch14_reg4_dinov2") {
                Ok(dinov2_large())
            } else if id.starts_with("vit_so400m_patch14_siglip_224") {
                Ok(siglip_so400m())
            } else {
                bail!("config.json: vision tower {id:?} is not known; describe it in tacfilm.json `vision_towers`")
            }
        })
        .collect()
}

fn tactile_from_json(v: &Value) -> Result<(VitConfig, usize)> {
    let what = "tacfilm.json tactile_encoder";
    let kind = v.get("kind").and_then(Value::as_str).unwrap_or("sparsh");
    if kind != "sparsh" {
        bail!(
            "{what}: kind {kind:?} is not supported (only \"sparsh\"; T3 is not implemented yet)"
        );
    }
    let d = usize_of(v, "embed_dim", what)?;
    let ratio = v.get("mlp_ratio").and_then(Value::as_f64).unwrap_or(4.0);
    let cfg = VitConfig {
        embed_dim: d,
        depth: usize_of(v, "depth", what)?,
        num_heads: usize_of(v, "num_heads", what)?,
        mlp_hidden: (d as f64 * ratio) as usize,
        patch_size: usize_of(v, "patch_size", what)?,
        img_size: usize_of(v, "img_size", what)?,
        in_chans: v
            .get("in_chans")
            .and_then(Value::as_u64)
            .map_or(6, |x| x as usize),
        reg_tokens: v
            .get("num_register_tokens")
            .and_then(Value::as_u64)
            .map_or(1, |x| x as usize),
        layerscale: v.get("layerscale").and_then(Value::as_bool).unwrap_or(true),
        ..sparsh_base()
    };
    let stride = v
        .get("frame_stride")
        .and_then(Value::as_u64)
        .map_or(5, |x| x as usize);
    Ok((cfg, stride))
}

fn fusion_from_json(t: &Value, towers: &[VitConfig]) -> Result<Fusion> {
    let mode = t.get("fusion").and_then(Value::as_str).unwrap_or("none");
    Ok(match mode {
        "none" => Fusion::None,
        "film" => {
            let f = t
                .get("film")
                .ok_or_else(|| anyhow!("tacfilm.json: fusion \"film\" needs a `film` section"))?;
            let placement = match f
                .get("placement")
                .and_then(Value::as_str)
                .unwrap_or("pre_attn")
            {
                "pre_attn" => FilmPlacement::PreAttn,
                "post_attn" => FilmPlacement::PostAttn,
                other => bail!("tacfilm.json: film placement {other:?} (pre_attn, post_attn)"),
            };
            let blocks_v = f
                .get("blocks")
                .cloned()
                .unwrap_or(Value::String("all".into()));
            let mut blocks = Vec::new();
            for (i, (tower, name)) in towers
                .iter()
                .zip(["featurizer", "fused_featurizer"])
                .enumerate()
            {
                let spec = if blocks_v.is_object() {
                    blocks_v.get(name).cloned().unwrap_or(Value::Array(vec![]))
                } else {
                    blocks_v.clone()
                };
                let list = match &spec {
                    Value::String(p) => film_preset(p, tower.depth)?,
                    Value::Array(a) => a
                        .iter()
                        .map(|x| {
                            x.as_u64().map(|x| x as usize).ok_or_else(|| {
                                anyhow!("tacfilm.json: film.blocks.{name} has a non-integer")
                            })
                        })
                        .collect::<Result<_>>()?,
                    _ => bail!("tacfilm.json: film.blocks.{name} must be a preset name or a list"),
                };
                for &b in &list {
                    ensure!(
                        b < tower.depth,
                        "tacfilm.json: FiLM block {b} of tower {i} ({name}) is past its depth {}",
                        tower.depth
                    );
                }
                blocks.push(list);
            }
            Fusion::Film {
                placement,
                hidden_dim: f.get("hidden_dim").and_then(Value::as_u64).unwrap_or(0) as usize,
                blocks,
            }
        }
        "concat" => {
            let c = t.get("concat").cloned().unwrap_or(Value::Null);
            let tokens = match c.get("tokens").and_then(Value::as_str).unwrap_or("pooled") {
                "pooled" => ConcatTokens::Pooled,
                "patches" => ConcatTokens::Patches,
                other => bail!("tacfilm.json: concat tokens {other:?} (pooled, patches)"),
            };
            Fusion::Concat {
                tokens,
                hidden_dim: c.get("hidden_dim").and_then(Value::as_u64).unwrap_or(4096) as usize,
            }
        }
        "cross_attn" => {
            let c = t.get("cross_attn").cloned().unwrap_or(Value::Null);
            Fusion::CrossAttn {
                num_blocks: c.get("num_blocks").and_then(Value::as_u64).unwrap_or(6) as usize,
                num_heads: c.get("num_heads").and_then(Value::as_u64).unwrap_or(17) as usize,
                mlp_ratio: c.get("mlp_ratio").and_then(Value::as_f64).unwrap_or(4.0) as f32,
            }
        }
        other => bail!("tacfilm.json: unknown fusion {other:?} (none, film, concat, cross_attn)"),
    })
}

/// Overrides for checkpoints without `tacfilm.json` (plain OpenVLA-OFT).
#[derive(Clone, Debug, Default)]
pub struct ConfigOverrides {
    pub platform: Option<String>,
    pub unnorm_key: Option<String>,
}

impl PolicyConfig {
    pub fn load(dir: &Path, ov: &ConfigOverrides) -> Result<Self> {
        let config = read_json(&dir.join("config.json"))?;
        let tacfilm_path = dir.join("tacfilm.json");
        let t = if tacfilm_path.exists() {
            Some(read_json(&tacfilm_path)?)
        } else {
            None
        };
        let towers = match t
            .as_ref()
            .and_then(|t| t.get("vision_towers"))
            .and_then(Value::as_array)
        {
            Some(list) => list
                .iter()
                .enumerate()
                .map(|(i, v)| tower_from_json(v, i))
                .collect::<Result<Vec<_>>>()?,
            None => {
                let ids = config
                    .get("timm_model_ids")
                    .and_then(Value::as_array)
                    .ok_or_else(|| anyhow!("config.json: no `timm_model_ids` and tacfilm.json has no `vision_towers`"))?;
                towers_from_timm_ids(ids)?
            }
        };
        ensure!(
            towers.len() == 2,
            "expected a fused backbone of two towers, found {}",
            towers.len()
        );
        ensure!(
            towers[0].img_size == towers[1].img_size
                && towers[0].patch_size == towers[1].patch_size,
            "the two towers must share image and patch size so their patch grids line up"
        );
        let llm = LlamaConfig::from_json(config.get("text_config").unwrap_or(&Value::Null))?;
        let (chunk, action_dim, proprio_dim, normalization, num_images, unnorm_key);
        match &t {
            Some(t) => {
                chunk = usize_of(t, "num_actions_chunk", "tacfilm.json")?;
                action_dim = usize_of(t, "action_dim", "tacfilm.json")?;
                proprio_dim = t.get("proprio_dim").and_then(Value::as_u64).unwrap_or(0) as usize;
                normalization = match t
                    .get("normalization")
                    .and_then(Value::as_str)
                    .unwrap_or("bounds_q99")
                {
                    "bounds_q99" => Normalization::BoundsQ99,
                    "bounds" => Normalization::Bounds,
                    other => bail!("tacfilm.json: normalization {other:?} (bounds_q99, bounds)"),
                };
                num_images = t.get("num_images").and_then(Value::as_u64).unwrap_or(1) as usize;
                unnorm_key = ov.unnorm_key.clone().or_else(|| {
                    t.get("unnorm_key")
                        .and_then(Value::as_str)
                        .map(String::from)
                });
            }
            None => {
                let p = ov.platform.as_deref().ok_or_else(|| {
                    anyhow!(
                        "{} has no tacfilm.json: give --platform libero|aloha|bridge",
                        dir.display()
                    )
                })?;
                (chunk, action_dim, proprio_dim, normalization) = platform(p)?;
                num_images = 1;
                unnorm_key = ov.unnorm_key.clone();
            }
        }
        let (tactile, frame_stride) = match t.as_ref().and_then(|t| t.get("tactile_encoder")) {
            Some(v) => {
                let (c, s) = tactile_from_json(v)?;
                (Some(c), s)
            }
            None => (None, 5),
        };
        let fusion = match &t {
            Some(t) => fusion_from_json(t, &towers)?,
            None => Fusion::None,
        };
        ensure!(
            fusion == Fusion::None || tactile.is_some(),
            "tacfilm.json: fusion {} needs a `tactile_encoder`",
            fusion.name()
        );
        // dataset_statistics.json wins over config.json's norm_stats.
        let stats_path = dir.join("dataset_statistics.json");
        let stats = if stats_path.exists() {
            read_json(&stats_path)?
        } else {
            config.get("norm_stats").cloned().ok_or_else(|| {
                anyhow!(
                    "{}: no dataset_statistics.json and no norm_stats",
                    dir.display()
                )
            })?
        };
        let obj = stats
            .as_object()
            .ok_or_else(|| anyhow!("dataset statistics must be an object"))?;
        let key = match unnorm_key {
            Some(k) => k,
            None if obj.len() == 1 => obj.keys().next().unwrap().clone(),
            None => bail!(
                "dataset statistics has {} entries ({}); choose one with --unnorm-key",
                obj.len(),
                obj.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        };
        let entry = obj
            .get(&key)
            .ok_or_else(|| anyhow!("dataset statistics has no entry {key:?}"))?;
        let action_bounds = Bounds::from_json(
            entry
                .get("action")
                .ok_or_else(|| anyhow!("dataset statistics {key:?} has no `action`"))?,
            normalization,
            "action",
        )?;
        ensure!(
            action_bounds.lo.len() == action_dim,
            "dataset statistics {key:?}: action has {} dims but the policy outputs {action_dim}",
            action_bounds.lo.len()
        );
        let proprio_bounds = match entry.get("proprio") {
            Some(p) if proprio_dim > 0 => {
                let b = Bounds::from_json(p, normalization, "proprio")?;
                ensure!(
                    b.lo.len() == proprio_dim,
                    "dataset statistics {key:?}: proprio has {} dims, expected {proprio_dim}",
                    b.lo.len()
                );
                Some(b)
            }
            _ => None,
        };
        Ok(PolicyConfig {
            towers,
            llm,
            chunk,
            action_dim,
            proprio_dim,
            num_images,
            normalization,
            unnorm_key: key,
            tactile,
            frame_stride,
            fusion,
            action_bounds,
            proprio_bounds,
        })
    }
}

impl PolicyConfig {
    /// OpenVLA-OFT (DINOv2-L + SigLIP-so400m, Llama-2 7B) with a Sparsh-base TacFiLM on every
    /// block, two images and proprio: the real shapes, for `--random-weights openvla-7b-sparsh`.
    pub fn openvla_7b_sparsh() -> Self {
        let towers = vec![dinov2_large(), siglip_so400m()];
        let blocks = towers.iter().map(|t| (0..t.depth).collect()).collect();
        PolicyConfig {
            towers,
            llm: LlamaConfig::llama2_7b(),
            chunk: 8,
            action_dim: 7,
            proprio_dim: 8,
            num_images: 2,
            normalization: Normalization::BoundsQ99,
            unnorm_key: "random".into(),
            tactile: Some(sparsh_base()),
            frame_stride: 5,
            fusion: Fusion::Film {
                placement: FilmPlacement::PreAttn,
                hidden_dim: 0,
                blocks,
            },
            action_bounds: Bounds {
                lo: vec![-1.0; 7],
                hi: vec![1.0; 7],
                mask: vec![true; 7],
            },
            proprio_bounds: Some(Bounds {
                lo: vec![-1.0; 8],
                hi: vec![1.0; 8],
                mask: vec![true; 8],
            }),
        }
    }

    /// A small TacFiLM with the real structure (two towers with DINOv2's and SigLIP's
    /// features, Sparsh, FiLM on every block, chunk 8 × 7 end-effector deltas, proprio 8): the
    /// built-in model of `tacfilm demo`, fast enough for a 10 Hz loop on the software adapter.
    pub fn tiny_tacfilm() -> Self {
        let dino = VitConfig {
            embed_dim: 64,
            depth: 4,
            num_heads: 4,
            mlp_hidden: 128,
            img_size: 56,
            ..dinov2_large()
        };
        let siglip = VitConfig {
            embed_dim: 48,
            depth: 4,
            num_heads: 4,
            mlp_hidden: 96,
            img_size: 56,
            ..siglip_so400m()
        };
        let towers = vec![dino, siglip];
        let blocks = towers.iter().map(|t| (0..t.depth).collect()).collect();
        // ±5 mm and ±0.02 rad per step; the gripper (last) is passed through unnormalised.
        let hi = vec![0.005, 0.005, 0.005, 0.02, 0.02, 0.02, 1.0];
        let mut mask = vec![true; 7];
        mask[6] = false;
        PolicyConfig {
            towers,
            llm: LlamaConfig {
                hidden: 128,
                layers: 2,
                heads: 4,
                kv_heads: 4,
                intermediate: 256,
                rms_eps: 1e-6,
                rope_theta: 10000.0,
                vocab: 512,
            },
            chunk: 8,
            action_dim: 7,
            proprio_dim: 8,
            num_images: 1,
            normalization: Normalization::BoundsQ99,
            unnorm_key: "demo".into(),
            tactile: Some(VitConfig {
                embed_dim: 64,
                depth: 2,
                num_heads: 4,
                mlp_hidden: 256,
                img_size: 64,
                ..sparsh_base()
            }),
            frame_stride: 5,
            fusion: Fusion::Film {
                placement: FilmPlacement::PreAttn,
                hidden_dim: 0,
                blocks,
            },
            action_bounds: Bounds {
                lo: hi.iter().map(|v| -v).collect(),
                hi,
                mask,
            },
            proprio_bounds: Some(Bounds {
                lo: vec![-1.0; 8],
                hi: vec![1.0; 8],
                mask: vec![true; 8],
            }),
        }
    }

    /// Named random-weight configurations.
    pub fn named(name: &str) -> Result<Self> {
        match name {
            "openvla-7b-sparsh" => Ok(Self::openvla_7b_sparsh()),
            "tiny-tacfilm" => Ok(Self::tiny_tacfilm()),
            other => bail!("unknown model config {other:?} (openvla-7b-sparsh, tiny-tacfilm)"),
        }
    }
}
