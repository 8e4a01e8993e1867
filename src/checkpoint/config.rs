//! The policy's shape, from `config.json`, `tacfilm.json` and `dataset_statistics.json`.

use crate::ops::Act;
use anyhow::{anyhow, bail, ensure, Context, Result};
use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::Deserialize;
use serde_json::Value;
use std::marker::PhantomData;
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub enum PosEmbed {
    /// A learned `pos_embed [1, N, D]` added to the patch tokens only (timm's `no_embed_class`
    /// for DINOv2; SigLIP has no prefix tokens so it is the same).
    Learned,
    /// Sparsh's fixed 2-D sinusoidal positions.
    Sinusoidal,
    /// A learned `pos_embed [1, prefix + N, D]` added after the class token is put in front,
    /// so the class token carries a position too (T3, timm's default `no_embed_class=False`).
    LearnedWithPrefix,
}

/// Which published tactile encoder a `tactile_encoder` is (`model.md` §3).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TactileKind {
    /// Sparsh: a 6-channel frame pair, background-subtracted, no normalisation.
    Sparsh(Option<SparshVariant>),
    /// T3: one RGB frame, T3's evaluation transform and per-channel mean/std.
    T3,
}

/// The three released Sparsh checkpoints, by the prefix their encoder is kept under.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SparshVariant {
    Mae,
    Ijepa,
    Dino,
}

impl SparshVariant {
    pub const ALL: [SparshVariant; 3] = [
        SparshVariant::Mae,
        SparshVariant::Ijepa,
        SparshVariant::Dino,
    ];

    pub fn name(self) -> &'static str {
        match self {
            SparshVariant::Mae => "mae",
            SparshVariant::Ijepa => "ijepa",
            SparshVariant::Dino => "dino",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|v| v.name() == s)
    }

    /// Where the released file (`torch.load(f)["model"]`) keeps the encoder to load: MAE's
    /// encoder, I-JEPA's target encoder, DINO's teacher backbone.
    pub fn prefix(self) -> &'static str {
        match self {
            SparshVariant::Mae => "encoder.",
            SparshVariant::Ijepa => "target_encoder.",
            SparshVariant::Dino => "teacher_encoder.backbone.",
        }
    }
}

impl TactileKind {
    pub fn name(self) -> &'static str {
        match self {
            TactileKind::Sparsh(_) => "sparsh",
            TactileKind::T3 => "t3",
        }
    }

    /// Channels the encoder takes: Sparsh a frame pair, T3 one frame.
    pub fn in_chans(self) -> usize {
        match self {
            TactileKind::Sparsh(_) => TACTILE_CHANS,
            TactileKind::T3 => 3,
        }
    }
}

/// T3's shared trunk: blocks `from..depth` and the final norm come from the trunk file (LN
/// eps `ln_eps`), the blocks before `from` from the sensor encoder.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Trunk {
    pub from: usize,
    pub ln_eps: f32,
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
    /// Per-channel input normalisation (towers and T3; Sparsh's input is used as is).
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// The tactile encoder's kind (`None` for the vision towers).
    pub tactile: Option<TactileKind>,
    /// T3's trunk (`None` for every other ViT).
    pub trunk: Option<Trunk>,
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
        tactile: None,
        trunk: None,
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
        tactile: None,
        trunk: None,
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
        tactile: Some(TactileKind::Sparsh(None)),
        trunk: None,
    }
}

/// T3-medium (`t3_medium`, alanzjl/t3 `configs/network/pretrain2.yaml`): a 3-block sensor
/// encoder and a 9-block shared trunk, ViT-B/16 widths, one RGB frame.
pub fn t3_medium() -> VitConfig {
    VitConfig {
        embed_dim: 768,
        depth: 12,
        num_heads: 12,
        mlp_hidden: 3072,
        patch_size: 16,
        img_size: 224,
        in_chans: 3,
        class_token: true,
        reg_tokens: 0,
        layerscale: false,
        act: Act::Gelu,
        pos: PosEmbed::LearnedWithPrefix,
        ln_eps: 1e-6,
        mean: IMAGENET_MEAN,
        std: IMAGENET_STD,
        tactile: Some(TactileKind::T3),
        trunk: Some(Trunk {
            from: 3,
            ln_eps: 1e-5,
        }),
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
    /// Per dim, its value where the statistics say it never varied (`min == max`); empty when
    /// the statistics have no `min`/`max`. Training (training.md) makes such a dim's target 0,
    /// so the network's output there carries nothing: an unmasked one (the gripper of demos
    /// that hold the object throughout) is un-normalised to this constant rather than to the
    /// raw 0, which a gripper reads as half open.
    pub constant: Vec<Option<f32>>,
}

impl Bounds {
    /// One side of a statistics entry; `at` is `file: key.action`. Every array that is present
    /// (`mean`, `std`, `min`, `max`, `q01`, `q99`) is checked, not only the two bounds used, so
    /// that a corrupt file is refused whichever normalisation reads it.
    fn from_json(v: &Value, norm: Normalization, at: &str) -> Result<Self> {
        let o = v
            .as_object()
            .ok_or_else(|| anyhow!("{at} = {} is not an object", show(v)))?;
        let (lo_k, hi_k) = norm.keys();
        let path = path_of(at);
        let mut arrays: Vec<(&str, Vec<f64>)> = Vec::new();
        for k in STAT_KEYS {
            let Some(a) = o.get(k) else { continue };
            let a = a
                .as_array()
                .ok_or_else(|| anyhow!("{at}.{k} = {} is not an array", show(a)))?;
            let vals = a
                .iter()
                .enumerate()
                .map(|(i, x)| {
                    x.as_f64()
                        .filter(|x| x.is_finite() && x.abs() <= MAX_STAT)
                        .ok_or_else(|| {
                            anyhow!(
                                "{at}.{k}[{i}] = {} is not a finite value within ±{MAX_STAT:e}",
                                show(x)
                            )
                        })
                })
                .collect::<Result<Vec<f64>>>()?;
            arrays.push((k, vals));
        }
        let get = |k: &str| arrays.iter().find(|(n, _)| *n == k).map(|(_, v)| v);
        let lo = get(lo_k).ok_or_else(|| anyhow!("{at} has no `{lo_k}`"))?;
        let hi = get(hi_k).ok_or_else(|| anyhow!("{at} has no `{hi_k}`"))?;
        let n = lo.len();
        ensure!(n > 0, "{at}.{lo_k} is empty");
        for (k, a) in &arrays {
            ensure!(
                a.len() == n,
                "{at}.{k} has {} values but {lo_k} has {n}",
                a.len()
            );
        }
        // Orderings the data implies. The bounds used must satisfy lo ≤ hi exactly (an
        // inverted pair flips the sign of the unnormalised action and can make hi − lo + 1e-8
        // zero); the others get a little slack for values rounded when the file was written.
        let slack = |a: f64, b: f64| 1e-6 * (1.0 + a.abs().max(b.abs()));
        for i in 0..n {
            ensure!(
                lo[i] <= hi[i],
                "{at}.{lo_k}[{i}] = {} is above {path}.{hi_k}[{i}] = {}",
                lo[i],
                hi[i]
            );
            let chain = ["min", "q01", "q99", "max"];
            for (j, a) in chain.iter().enumerate() {
                for b in &chain[j + 1..] {
                    if let (Some(x), Some(y)) = (get(a), get(b)) {
                        ensure!(
                            x[i] <= y[i] + slack(x[i], y[i]),
                            "{at}.{a}[{i}] = {} is above {path}.{b}[{i}] = {}",
                            x[i],
                            y[i]
                        );
                    }
                }
            }
            if let (Some(m), Some(mn), Some(mx)) = (get("mean"), get("min"), get("max")) {
                ensure!(
                    m[i] >= mn[i] - slack(m[i], mn[i]) && m[i] <= mx[i] + slack(m[i], mx[i]),
                    "{at}.mean[{i}] = {} is outside {path}.min[{i}] = {} .. max[{i}] = {}",
                    m[i],
                    mn[i],
                    mx[i]
                );
            }
            if let Some(s) = get("std") {
                // No supported normalisation divides by std (both use bounds), so std = 0 is
                // valid for a dim that never moves; it must not be negative, and it cannot be
                // 0 while the samples span a range.
                ensure!(s[i] >= 0.0, "{at}.std[{i}] = {} is negative", s[i]);
                if let (Some(mn), Some(mx)) = (get("min"), get("max")) {
                    ensure!(
                        s[i] > 0.0 || mx[i] - mn[i] <= slack(mn[i], mx[i]),
                        "{at}.std[{i}] = 0 but {path}.min[{i}] = {} < max[{i}] = {}: the \
                         statistics contradict each other",
                        mn[i],
                        mx[i]
                    );
                }
            }
        }
        let mask = match o.get("mask") {
            None => vec![true; n],
            Some(m) => {
                let m = m
                    .as_array()
                    .ok_or_else(|| anyhow!("{at}.mask = {} is not an array", show(m)))?;
                ensure!(
                    m.len() == n,
                    "{at}.mask has {} entries for {n} dims",
                    m.len()
                );
                m.iter()
                    .enumerate()
                    .map(|(i, b)| {
                        b.as_bool().ok_or_else(|| {
                            anyhow!("{at}.mask[{i}] = {} is not true or false", show(b))
                        })
                    })
                    .collect::<Result<_>>()?
            }
        };
        let constant = match (get("min"), get("max")) {
            (Some(mn), Some(mx)) => mn
                .iter()
                .zip(mx)
                .map(|(&a, &b)| (a == b).then_some(a as f32))
                .collect(),
            _ => Vec::new(),
        };
        let b = Bounds {
            lo: lo.iter().map(|&x| x as f32).collect(),
            hi: hi.iter().map(|&x| x as f32).collect(),
            mask,
            constant,
        };
        b.validate(at, norm)?;
        Ok(b)
    }

    /// The stored bounds: one value per dim in each, finite, within ±1e6, lo ≤ hi. A dim with
    /// lo == hi is accepted: OFT's `+ 1e-8` keeps the division finite, `unnormalize` gives the
    /// constant back and `normalize` saturates at ±1, as in training.
    pub fn validate(&self, at: &str, norm: Normalization) -> Result<()> {
        let (lo_k, hi_k) = norm.keys();
        let path = path_of(at);
        let n = self.lo.len();
        ensure!(n > 0, "{at}.{lo_k} is empty");
        ensure!(
            self.hi.len() == n && self.mask.len() == n,
            "{at}: {lo_k} has {n} values, {hi_k} {} and mask {}",
            self.hi.len(),
            self.mask.len()
        );
        for i in 0..n {
            for (k, x) in [(lo_k, self.lo[i]), (hi_k, self.hi[i])] {
                ensure!(
                    x.is_finite() && x.abs() as f64 <= MAX_STAT,
                    "{at}.{k}[{i}] = {x} is not a finite value within ±{MAX_STAT:e}"
                );
            }
            ensure!(
                self.lo[i] <= self.hi[i],
                "{at}.{lo_k}[{i}] = {} is above {path}.{hi_k}[{i}] = {}",
                self.lo[i],
                self.hi[i]
            );
        }
        Ok(())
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

    /// `0.5·(x + 1)·(hi − lo + 1e-8) + lo` where masked, else `x`; an unmasked dim that never
    /// varied in the statistics gives its constant (see [`Bounds::constant`]).
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                if self.mask[i] {
                    0.5 * (v + 1.0) * (self.hi[i] - self.lo[i] + 1e-8) + self.lo[i]
                } else if let Some(Some(c)) = self.constant.get(i) {
                    *c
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
    /// Trained with OFT's random-crop augmentation (`tacfilm.json` `"image_aug": true`, as
    /// `tacfilm train` writes it): the camera images then get the 0.9-area centre crop.
    pub image_aug: bool,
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

// ---- limits ----
//
// Upper bounds on every size and float a config may give. Each sits well above every
// published model (OpenVLA-OFT 7B: Llama-2 with hidden 4096, 32 layers, 32 heads and a vocab
// of 32064; chunks of K = 8..25 actions of up to 14 values; DINOv2-L and SigLIP-so400m at
// 224 px; the largest open LLMs: hidden 16384, 126 layers, vocab 256000), so that no real
// checkpoint is refused, and low enough that products of them cannot overflow and that no
// config alone sizes an allocation no device could hold.

/// Channels of the LLM and of a ViT (Llama-3 405B: 16384).
const MAX_HIDDEN: usize = 65536;
/// Transformer blocks (Llama-3 405B: 126).
const MAX_LAYERS: usize = 1024;
/// MLP hidden width (Llama-3 405B: 53248).
const MAX_MLP_HIDDEN: usize = 4 * MAX_HIDDEN;
/// Vocabulary (Gemma: 256000).
const MAX_VOCAB: usize = 1 << 24;
/// `max_position_embeddings` (the longest published context: 10M tokens).
const MAX_POSITIONS: usize = 1 << 24;
/// Image side in pixels (the towers run at 224; 4096 is a 4K frame).
const MAX_IMG: usize = 4096;
/// Tokens of one ViT, and of the LLM sequence before the prompt text. OFT on ALOHA (three
/// 224-px images of 256 patches and 25 × 14 action tokens) needs about 1100.
const MAX_TOKENS: usize = 8192;
/// Register tokens (DINOv2: 4, Sparsh: 1).
const MAX_REG_TOKENS: usize = 64;
/// Actions per chunk (OFT: 8 on LIBERO, 25 on ALOHA).
const MAX_CHUNK: usize = 1024;
/// Values per action (ALOHA: 14, two 7-dof arms).
const MAX_ACTION_DIM: usize = 64;
/// Proprio values (ALOHA: 14).
const MAX_PROPRIO_DIM: usize = 1024;
/// Camera images per step (ALOHA: 3).
const MAX_IMAGES: usize = 8;
/// Elements of one activation, rows × channels: 1 GiB in f32, a fraction of any card the
/// policy runs on and about 40 times the 7B model's largest (≈ 600 tokens × 11008).
const MAX_ACTIVATION: usize = 1 << 28;
/// Parameters: 2^36 ≈ 6.9e10 is 128 GiB in bf16, more than one card holds; OFT 7B with a
/// Sparsh-base TacFiLM has ≈ 7.7e9.
const MAX_PARAMS: u64 = 1 << 36;
/// |value| of a dataset statistic. Actions and proprio are metres, radians, gripper widths or
/// joint positions (|x| ≲ 10); even millimetres or encoder ticks stay far below 1e6, and at
/// that size hi − lo and 0.5·(x + 1)·(hi − lo) + lo stay finite in f32 with a step (0.06 at
/// 1e6) still fine against the range. 1e39 is past f32 altogether.
const MAX_STAT: f64 = 1e6;
/// LayerNorm / RMSNorm eps. Published values run from 1e-12 (BERT) to 1e-5; 1e-20 is still a
/// normal f32, so `mean(x²) + eps` of an all-zero row stays positive. Above 0.1 the eps would
/// swamp the variance of unit-scale activations.
const MIN_EPS: f32 = 1e-20;
const MAX_EPS: f32 = 0.1;
/// RoPE base (published: 1e4 to a few 1e9). It must exceed 1 for the frequencies
/// θ^(−2i/d) to fall with the channel index.
const MIN_ROPE_THETA: f32 = 1.0;
const MAX_ROPE_THETA: f32 = 1e12;
/// `mlp_ratio` of the tactile encoder and the cross-attention blocks (published: 4).
const MAX_MLP_RATIO: f64 = 64.0;
/// A tower's per-channel pixel mean and std, applied to x/255 ∈ [0, 1] (ImageNet
/// 0.485 / 0.229, SigLIP 0.5 / 0.5). The image is divided by the std.
const MAX_PIXEL_MEAN: f32 = 1e3;
const MIN_PIXEL_STD: f32 = 1e-3;
const MAX_PIXEL_STD: f32 = 1e3;
/// Tactile input channels: the runtime feeds the (current, previous) RGB frame pair.
const TACTILE_CHANS: usize = 6;
/// Sensor frames a tactile pair may span (`frame_stride`): about a second at 60 fps. The
/// sensor's frame ring (`io::digit::RING_LEN`) is sized from it.
pub const MAX_FRAME_STRIDE: usize = 63;

const STAT_KEYS: [&str; 6] = ["mean", "std", "min", "max", "q01", "q99"];
const TOWER_NAMES: [&str; 2] = ["featurizer", "fused_featurizer"];

impl Normalization {
    /// The statistics this normalisation reads as (lo, hi).
    fn keys(self) -> (&'static str, &'static str) {
        match self {
            Normalization::BoundsQ99 => ("q01", "q99"),
            Normalization::Bounds => ("min", "max"),
        }
    }
}

// ---- reading JSON ----

fn read_json(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))
}

/// A JSON value for an error line: compact, cut at 40 characters.
fn show(v: &Value) -> String {
    let s = match v.as_f64() {
        // `1e39`, not serde's `1e+39`.
        Some(x) if v.is_f64() => num(x),
        _ => v.to_string(),
    };
    if s.chars().count() > 40 {
        format!("{}…", s.chars().take(40).collect::<String>())
    } else {
        s
    }
}

/// The field path of a `file: path` location.
fn path_of(at: &str) -> &str {
    at.split_once(": ").map_or(at, |(_, p)| p)
}

fn as_usize(v: &Value, at: &str) -> Result<usize> {
    v.as_u64()
        .and_then(|x| usize::try_from(x).ok())
        .ok_or_else(|| anyhow!("{at} = {} is not a non-negative integer", show(v)))
}

fn as_f64(v: &Value, at: &str) -> Result<f64> {
    v.as_f64()
        .ok_or_else(|| anyhow!("{at} = {} is not a number", show(v)))
}

/// A JSON object of `config.json` being read: OpenVLA-OFT's file, so keys this runtime does not
/// use are passed over. A missing field takes its documented default; a field that is present
/// must have the right type (`null` included), never silently falling back.
struct Obj<'a> {
    map: &'a serde_json::Map<String, Value>,
    file: String,
    path: String,
}

impl<'a> Obj<'a> {
    fn root(file: &str, path: &str, v: &'a Value) -> Result<Self> {
        let map = v.as_object().ok_or_else(|| {
            if path.is_empty() {
                anyhow!("{file} is not a JSON object")
            } else {
                anyhow!("{file}: {path} = {} is not an object", show(v))
            }
        })?;
        Ok(Obj {
            map,
            file: file.to_string(),
            path: path.to_string(),
        })
    }

    fn name(&self, k: &str) -> String {
        if self.path.is_empty() {
            k.to_string()
        } else {
            format!("{}.{k}", self.path)
        }
    }

    /// `file: path.k`, the location of field `k` in error lines.
    fn at(&self, k: &str) -> String {
        format!("{}: {}", self.file, self.name(k))
    }

    /// `file: path`, this object's location.
    fn here(&self) -> String {
        format!("{}: {}", self.file, self.path)
    }

    fn get(&self, k: &str) -> Option<&'a Value> {
        self.map.get(k)
    }

    fn child(&self, k: &str) -> Result<Option<Obj<'a>>> {
        self.get(k)
            .map(|v| Obj::root(&self.file, &self.name(k), v))
            .transpose()
    }

    fn usize_opt(&self, k: &str) -> Result<Option<usize>> {
        self.get(k).map(|v| as_usize(v, &self.at(k))).transpose()
    }

    fn usize_or(&self, k: &str, def: usize) -> Result<usize> {
        Ok(self.usize_opt(k)?.unwrap_or(def))
    }

    fn f64_or(&self, k: &str, def: f64) -> Result<f64> {
        Ok(self
            .get(k)
            .map(|v| as_f64(v, &self.at(k)))
            .transpose()?
            .unwrap_or(def))
    }

    fn array(&self, k: &str) -> Result<Option<&'a Vec<Value>>> {
        self.get(k)
            .map(|v| {
                v.as_array()
                    .ok_or_else(|| anyhow!("{} = {} is not an array", self.at(k), show(v)))
            })
            .transpose()
    }
}

// ---- tacfilm.json ----
//
// The one file of the checkpoint this project defines, so it is read strictly: every key must
// be one of the schema's (a typo such as `placment` is an error naming the key, where it is
// and the keys allowed there, never a silently defaulted field), every value present must have
// its type (`null` included), and only an absent key takes its documented default. The values
// are range-checked afterwards, with the other files. `config.json` and
// `dataset_statistics.json` belong to OpenVLA-OFT and are read leniently above.

/// `tacfilm.json` as written (the schema of `reference/model.md` §1).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TacfilmJson {
    #[serde(default, deserialize_with = "text")]
    fusion: Option<String>,
    #[serde(deserialize_with = "req_uint")]
    num_actions_chunk: usize,
    #[serde(deserialize_with = "req_uint")]
    action_dim: usize,
    #[serde(default, deserialize_with = "uint")]
    proprio_dim: Option<usize>,
    #[serde(default, deserialize_with = "uint")]
    num_images: Option<usize>,
    #[serde(default, deserialize_with = "text")]
    normalization: Option<String>,
    #[serde(default, deserialize_with = "text")]
    unnorm_key: Option<String>,
    #[serde(default, deserialize_with = "object")]
    tactile_encoder: Option<TactileJson>,
    #[serde(default, deserialize_with = "objects")]
    vision_towers: Option<Vec<TowerJson>>,
    #[serde(default, deserialize_with = "object")]
    film: Option<FilmJson>,
    #[serde(default, deserialize_with = "object")]
    concat: Option<ConcatJson>,
    #[serde(default, deserialize_with = "object")]
    cross_attn: Option<CrossAttnJson>,
    /// Written by `tacfilm train`: the policy was trained with image augmentation.
    #[serde(default)]
    image_aug: Option<bool>,
}

/// One entry of `vision_towers` (featurizer first, then fused_featurizer).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TowerJson {
    #[serde(deserialize_with = "req_uint")]
    embed_dim: usize,
    #[serde(deserialize_with = "req_uint")]
    depth: usize,
    #[serde(deserialize_with = "req_uint")]
    num_heads: usize,
    #[serde(deserialize_with = "req_uint")]
    mlp_hidden: usize,
    #[serde(deserialize_with = "req_uint")]
    patch_size: usize,
    #[serde(deserialize_with = "req_uint")]
    img_size: usize,
    #[serde(default, deserialize_with = "flag")]
    class_token: Option<bool>,
    #[serde(default, deserialize_with = "uint")]
    reg_tokens: Option<usize>,
    #[serde(default, deserialize_with = "flag")]
    layerscale: Option<bool>,
    #[serde(default, deserialize_with = "text")]
    act: Option<String>,
    #[serde(default, deserialize_with = "nums")]
    mean: Option<Vec<f64>>,
    #[serde(default, deserialize_with = "nums")]
    std: Option<Vec<f64>>,
}

/// `tactile_encoder`. `img_mean` / `img_std` are T3's input statistics.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TactileJson {
    #[serde(default, deserialize_with = "text")]
    kind: Option<String>,
    #[serde(deserialize_with = "req_uint")]
    embed_dim: usize,
    #[serde(deserialize_with = "req_uint")]
    depth: usize,
    #[serde(deserialize_with = "req_uint")]
    num_heads: usize,
    #[serde(deserialize_with = "req_uint")]
    patch_size: usize,
    #[serde(deserialize_with = "req_uint")]
    img_size: usize,
    #[serde(default, deserialize_with = "uint")]
    in_chans: Option<usize>,
    #[serde(default, deserialize_with = "number")]
    mlp_ratio: Option<f64>,
    #[serde(default, deserialize_with = "uint")]
    num_register_tokens: Option<usize>,
    #[serde(default, deserialize_with = "flag")]
    layerscale: Option<bool>,
    #[serde(default, deserialize_with = "uint")]
    frame_stride: Option<usize>,
    #[serde(default, deserialize_with = "nums")]
    img_mean: Option<Vec<f64>>,
    #[serde(default, deserialize_with = "nums")]
    img_std: Option<Vec<f64>>,
    /// Sparsh only: which released checkpoint (`mae`, `ijepa`, `dino`); informational.
    #[serde(default, deserialize_with = "text")]
    variant: Option<String>,
    /// T3 only: blocks of the shared trunk after the `depth` sensor-encoder blocks.
    #[serde(default, deserialize_with = "uint")]
    trunk_depth: Option<usize>,
}

/// `film`. `blocks` is a preset name, one list for both towers, or a list per tower; it is
/// read as JSON and checked against the towers' depths.
#[derive(Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FilmJson {
    #[serde(default, deserialize_with = "text")]
    placement: Option<String>,
    #[serde(default, deserialize_with = "json")]
    blocks: Option<Value>,
    #[serde(default, deserialize_with = "uint")]
    hidden_dim: Option<usize>,
}

#[derive(Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ConcatJson {
    #[serde(default, deserialize_with = "text")]
    tokens: Option<String>,
    #[serde(default, deserialize_with = "uint")]
    hidden_dim: Option<usize>,
}

#[derive(Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct CrossAttnJson {
    #[serde(default, deserialize_with = "uint")]
    num_blocks: Option<usize>,
    #[serde(default, deserialize_with = "uint")]
    num_heads: Option<usize>,
    #[serde(default, deserialize_with = "number")]
    mlp_ratio: Option<f64>,
}

/// Reads and type-checks `tacfilm.json`; one line naming the file and the field on the first
/// unknown key, missing key or mistyped value.
fn read_tacfilm(path: &Path) -> Result<TacfilmJson> {
    let v = read_json(path)?;
    ensure!(v.is_object(), "tacfilm.json is not a JSON object");
    serde_path_to_error::deserialize(v).map_err(|e| schema_error("tacfilm.json", &e))
}

/// `file: …` for a failed typed read, from the field path and serde's message: an unknown
/// key with the keys allowed where it is, a missing key, or `path = value is not …`.
fn schema_error(file: &str, e: &serde_path_to_error::Error<serde_json::Error>) -> anyhow::Error {
    let path = e.path().to_string();
    // `.` is serde_path_to_error's name for the top level.
    let path = (path != ".").then_some(path);
    let msg = e.inner().to_string();
    if let Some((field, allowed)) = msg
        .strip_prefix("unknown field `")
        .and_then(|r| r.split_once("`, "))
    {
        // The path may end in the unknown key itself; the place is the section holding it.
        let section = path.as_deref().filter(|p| *p != field).map(|p| {
            p.strip_suffix(field)
                .and_then(|s| s.strip_suffix('.'))
                .unwrap_or(p)
        });
        let place = section.map_or("at the top level".to_string(), |p| format!("at {p}"));
        let allowed = allowed.replace('`', "");
        return anyhow!("{file}: unknown field {field:?} {place} ({allowed})");
    }
    if let Some(field) = msg
        .strip_prefix("missing field `")
        .and_then(|r| r.strip_suffix('`'))
    {
        let name = path.map_or(field.to_string(), |p| format!("{p}.{field}"));
        return anyhow!("{file}: `{name}` is missing");
    }
    match path {
        // The field deserializers below write `= value is not …`.
        Some(p) if msg.starts_with("= ") => anyhow!("{file}: {p} {msg}"),
        Some(p) => anyhow!("{file}: {p}: {msg}"),
        None => anyhow!("{file}: {msg}"),
    }
}

/// The error of a value of the wrong type, `= value is not what`; the path goes in front.
fn not_a<E: de::Error>(what: &str, v: &Value) -> E {
    E::custom(format_args!("= {} is not {what}", show(v)))
}

/// A scalar field: read as JSON, then converted, or refused naming what it should have been.
fn leaf<'de, D, T>(d: D, what: &str, f: impl FnOnce(&Value) -> Option<T>) -> Result<T, D::Error>
where
    D: Deserializer<'de>,
{
    let v = Value::deserialize(d)?;
    f(&v).ok_or_else(|| not_a(what, &v))
}

fn req_uint<'de, D: Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
    leaf(d, "a non-negative integer", |v| {
        v.as_u64().and_then(|x| usize::try_from(x).ok())
    })
}

// The optional fields: `#[serde(default)]` gives `None` where the key is absent; a key that is
// present must hold its type, so `null` is refused rather than taken as absent.

fn uint<'de, D: Deserializer<'de>>(d: D) -> Result<Option<usize>, D::Error> {
    req_uint(d).map(Some)
}

fn number<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    Num::deserialize(d).map(|n| Some(n.0))
}

fn flag<'de, D: Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
    leaf(d, "true or false", Value::as_bool).map(Some)
}

fn text<'de, D: Deserializer<'de>>(d: D) -> Result<Option<String>, D::Error> {
    leaf(d, "a string", |v| v.as_str().map(String::from)).map(Some)
}

fn json<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Value>, D::Error> {
    Value::deserialize(d).map(Some)
}

fn nums<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<f64>>, D::Error> {
    let v: Vec<Num> = d.deserialize_any(ListOf(PhantomData))?;
    Ok(Some(v.into_iter().map(|n| n.0).collect()))
}

fn object<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    d.deserialize_any(ObjectOf(PhantomData)).map(Some)
}

fn objects<'de, D, T>(d: D) -> Result<Option<Vec<T>>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    let v: Vec<Section<T>> = d.deserialize_any(ListOf(PhantomData))?;
    Ok(Some(v.into_iter().map(|o| o.0).collect()))
}

/// A number, as an element of a list.
struct Num(f64);

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        leaf(d, "a number", Value::as_f64).map(Num)
    }
}

/// A section, as an element of a list.
struct Section<T>(T);

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Section<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(ObjectOf(PhantomData)).map(Section)
    }
}

/// Refuses every JSON scalar for a field that must be `$what` (an object or an array).
macro_rules! refuse_scalars {
    ($what:expr) => {
        fn visit_bool<E: de::Error>(self, x: bool) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_i64<E: de::Error>(self, x: i64) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_u64<E: de::Error>(self, x: u64) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_f64<E: de::Error>(self, x: f64) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_str<E: de::Error>(self, x: &str) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::Null))
        }
        fn visit_none<E: de::Error>(self) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::Null))
        }
    };
}

/// A JSON object read as the section `T` (never an array read field by field, which serde's
/// derive would otherwise accept).
struct ObjectOf<T>(PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for ObjectOf<T> {
    type Value = T;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an object")
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<T, A::Error> {
        T::deserialize(de::value::MapAccessDeserializer::new(map))
    }

    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<T, A::Error> {
        let v = Value::deserialize(de::value::SeqAccessDeserializer::new(seq))?;
        Err(not_a("an object", &v))
    }

    refuse_scalars!("an object");
}

/// A JSON array of `T`, each element's position in the path of its errors.
struct ListOf<T>(PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for ListOf<T> {
    type Value = Vec<T>;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an array")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
        let mut out = Vec::new();
        while let Some(x) = seq.next_element()? {
            out.push(x);
        }
        Ok(out)
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Vec<T>, A::Error> {
        let v = Value::deserialize(de::value::MapAccessDeserializer::new(map))?;
        Err(not_a("an array", &v))
    }

    refuse_scalars!("an array");
}

// ---- checks ----

fn check_size(at: &str, x: usize, lo: usize, hi: usize) -> Result<()> {
    ensure!(x >= lo, "{at} = {x} must be at least {lo}");
    ensure!(x <= hi, "{at} = {x} is above the limit of {hi}");
    Ok(())
}

/// `x` for an error line: plain, or in exponent form when very small or large.
fn num<T: Copy + Into<f64> + std::fmt::Display + std::fmt::LowerExp>(x: T) -> String {
    let a = x.into().abs();
    if a == 0.0 || !a.is_finite() || (1e-3..1e5).contains(&a) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// Finite and within `lo ..= hi` (`lo` itself excluded unless `lo_inclusive`), compared in
/// the field's own precision.
fn check_float<T>(at: &str, x: T, lo: T, hi: T, lo_inclusive: bool) -> Result<()>
where
    T: Copy + PartialOrd + Into<f64> + std::fmt::Display + std::fmt::LowerExp,
{
    let above_lo = if lo_inclusive { x >= lo } else { x > lo };
    ensure!(
        x.into().is_finite() && above_lo && x <= hi,
        "{at} = {} must be finite and in {}{}, {}]",
        num(x),
        if lo_inclusive { "[" } else { "(" },
        num(lo),
        num(hi)
    );
    Ok(())
}

fn check_eps(at: &str, x: f32) -> Result<()> {
    check_float(at, x, MIN_EPS, MAX_EPS, true)
}

/// A sum of products that turns into "overflowed" instead of wrapping.
#[derive(Clone, Copy)]
struct Count(Option<u64>);

impl Count {
    fn zero() -> Self {
        Count(Some(0))
    }

    fn add(self, factors: &[usize]) -> Self {
        let p = factors
            .iter()
            .try_fold(1u64, |p, &x| p.checked_mul(x as u64));
        Count(self.0.zip(p).and_then(|(a, p)| a.checked_add(p)))
    }

    fn times(self, x: usize) -> Self {
        Count(self.0.and_then(|a| a.checked_mul(x as u64)))
    }

    fn plus(self, o: Count) -> Self {
        Count(self.0.zip(o.0).and_then(|(a, b)| a.checked_add(b)))
    }

    /// The count, or an error line: `what` describes it with the count filled in, and
    /// the limit is appended.
    fn at_most(self, max: u64, what: impl FnOnce(String) -> String) -> Result<u64> {
        match self.0 {
            Some(n) if n <= max => Ok(n),
            Some(n) => bail!("{}, above the limit of {max}", what(n.to_string())),
            None => bail!(
                "{}, above the limit of {max}",
                what("more than 2^64".into())
            ),
        }
    }
}

/// The `tacfilm.json` names of a ViT's fields and what its role requires.
struct VitKeys {
    reg: &'static str,
    /// Towers stop one block before the last, so they need two.
    min_depth: usize,
    in_chans: usize,
}

const TOWER_KEYS: VitKeys = VitKeys {
    reg: "reg_tokens",
    min_depth: 2,
    in_chans: 3,
};

const TACTILE_KEYS: VitKeys = VitKeys {
    reg: "num_register_tokens",
    min_depth: 1,
    in_chans: TACTILE_CHANS,
};

impl VitConfig {
    /// Tokens one image gives: the patch grid plus class and register tokens.
    fn tokens(&self) -> Count {
        let grid = self.img_size / self.patch_size.max(1);
        Count::zero().add(&[grid, grid]).add(&[self.num_prefix()])
    }

    fn params(&self) -> Count {
        let (d, m) = (self.embed_dim, self.mlp_hidden);
        Count::zero()
            .add(&[self.in_chans, self.patch_size, self.patch_size, d])
            .add(&[d])
            .plus(self.tokens().times(d))
            .add(&[self.depth, 4, d, d])
            .add(&[self.depth, 2, d, m])
            .add(&[self.depth, 10, d])
            .add(&[self.depth, m])
    }

    /// `at` is `file: path` of the ViT's section; the messages use its field names.
    fn validate(&self, at: &str, keys: &VitKeys) -> Result<()> {
        let f = |k: &str| format!("{at}.{k}");
        check_size(&f("embed_dim"), self.embed_dim, 1, MAX_HIDDEN)?;
        check_size(&f("depth"), self.depth, keys.min_depth, MAX_LAYERS)?;
        check_size(&f("num_heads"), self.num_heads, 1, self.embed_dim)?;
        ensure!(
            self.embed_dim % self.num_heads == 0,
            "{} = {} does not divide embed_dim = {}",
            f("num_heads"),
            self.num_heads,
            self.embed_dim
        );
        check_size(&f("mlp_hidden"), self.mlp_hidden, 1, MAX_MLP_HIDDEN)?;
        check_size(&f("img_size"), self.img_size, 1, MAX_IMG)?;
        check_size(&f("patch_size"), self.patch_size, 1, self.img_size)?;
        ensure!(
            self.img_size % self.patch_size == 0,
            "{} = {} is not a multiple of patch_size = {}",
            f("img_size"),
            self.img_size,
            self.patch_size
        );
        let chans = self.tactile.map_or(keys.in_chans, TactileKind::in_chans);
        ensure!(
            self.in_chans == chans,
            "{} = {} but the runtime feeds {} channels",
            f("in_chans"),
            self.in_chans,
            chans
        );
        check_size(&f(keys.reg), self.reg_tokens, 0, MAX_REG_TOKENS)?;
        let tokens = self.tokens().at_most(MAX_TOKENS as u64, |n| {
            format!(
                "{at}: img_size {} in patches of {} gives {n} tokens",
                self.img_size, self.patch_size
            )
        })? as usize;
        let widest = self.embed_dim.max(self.mlp_hidden).max(3 * self.embed_dim);
        Count::zero()
            .add(&[tokens, widest])
            .at_most(MAX_ACTIVATION as u64, |n| {
                format!("{at}: {tokens} tokens × {widest} channels is an activation of {n} values")
            })?;
        check_eps(&f("ln_eps"), self.ln_eps)?;
        for c in 0..3 {
            check_float(
                &format!("{}[{c}]", f("mean")),
                self.mean[c],
                -MAX_PIXEL_MEAN,
                MAX_PIXEL_MEAN,
                true,
            )?;
            check_float(
                &format!("{}[{c}]", f("std")),
                self.std[c],
                MIN_PIXEL_STD,
                MAX_PIXEL_STD,
                true,
            )?;
        }
        Ok(())
    }
}

fn act_of(s: &str, at: &str) -> Result<Act> {
    Ok(match s {
        "gelu" => Act::Gelu,
        "gelu_tanh" | "gelu_pytorch_tanh" => Act::GeluTanh,
        other => bail!("{at} = {other:?} is not an activation (gelu, gelu_tanh)"),
    })
}

fn tower_from(t: &TowerJson, i: usize) -> Result<VitConfig> {
    let at = format!("tacfilm.json: vision_towers[{i}]");
    let defaults = if i == 0 {
        dinov2_large()
    } else {
        siglip_so400m()
    };
    let triple = |k: &str, a: &Option<Vec<f64>>, def: [f32; 3]| -> Result<[f32; 3]> {
        match a {
            None => Ok(def),
            Some(a) if a.len() == 3 => Ok([a[0] as f32, a[1] as f32, a[2] as f32]),
            Some(a) => bail!("{at}.{k} needs 3 values, has {}", a.len()),
        }
    };
    let c = VitConfig {
        embed_dim: t.embed_dim,
        depth: t.depth,
        num_heads: t.num_heads,
        mlp_hidden: t.mlp_hidden,
        patch_size: t.patch_size,
        img_size: t.img_size,
        in_chans: 3,
        class_token: t.class_token.unwrap_or(defaults.class_token),
        reg_tokens: t.reg_tokens.unwrap_or(defaults.reg_tokens),
        layerscale: t.layerscale.unwrap_or(defaults.layerscale),
        act: act_of(t.act.as_deref().unwrap_or("gelu"), &format!("{at}.act"))?,
        pos: PosEmbed::Learned,
        ln_eps: 1e-6,
        mean: triple("mean", &t.mean, defaults.mean)?,
        std: triple("std", &t.std, defaults.std)?,
        tactile: None,
        trunk: None,
    };
    c.validate(&at, &TOWER_KEYS)?;
    Ok(c)
}

fn towers_from_timm_ids(ids: &[Value]) -> Result<Vec<VitConfig>> {
    ids.iter()
        .enumerate()
        .map(|(i, v)| {
            let at = format!("config.json: timm_model_ids[{i}]");
            let id = v
                .as_str()
                .ok_or_else(|| anyhow!("{at} = {} is not a string", show(v)))?;
            if id.starts_with("vit_large_patch14_reg4_dinov2") {
                Ok(dinov2_large())
            } else if id.starts_with("vit_so400m_patch14_siglip_224") {
                Ok(siglip_so400m())
            } else {
                bail!("{at}: vision tower {id:?} is not known; describe it in tacfilm.json `vision_towers`")
            }
        })
        .collect()
}

fn tactile_from(t: &TactileJson, dir: Option<&Path>) -> Result<(VitConfig, usize)> {
    let at = |k: &str| format!("tacfilm.json: tactile_encoder.{k}");
    let variant = match t.variant.as_deref() {
        None => None,
        Some(v) => Some(SparshVariant::parse(v).ok_or_else(|| {
            anyhow!(
                "{} = {v:?} is not a Sparsh variant (mae, ijepa, dino)",
                at("variant")
            )
        })?),
    };
    let kind = match t.kind.as_deref().unwrap_or("sparsh") {
        "sparsh" => TactileKind::Sparsh(variant),
        "t3" => {
            ensure!(
                variant.is_none(),
                "{} names a Sparsh variant; kind \"t3\" has none",
                at("variant")
            );
            TactileKind::T3
        }
        other => bail!(
            "tacfilm.json: tactile_encoder: kind {other:?} is not supported (\"sparsh\" or \"t3\")"
        ),
    };
    let d = t.embed_dim;
    check_size(&at("embed_dim"), d, 1, MAX_HIDDEN)?;
    let ratio = t.mlp_ratio.unwrap_or(4.0);
    check_float(&at("mlp_ratio"), ratio, 0.0, MAX_MLP_RATIO, false)?;
    // timm: int(dim * mlp_ratio).
    let mlp_hidden = (d as f64 * ratio) as usize;
    ensure!(
        mlp_hidden >= 1,
        "{} = {ratio} leaves no MLP channel for embed_dim = {d}",
        at("mlp_ratio")
    );
    let triple = |k: &str, a: &Option<Vec<f64>>, def: [f32; 3]| -> Result<[f32; 3]> {
        match a {
            None => Ok(def),
            Some(a) if a.len() == 3 => Ok([a[0] as f32, a[1] as f32, a[2] as f32]),
            Some(a) => bail!("{} needs 3 values, has {}", at(k), a.len()),
        }
    };
    let cfg = match kind {
        TactileKind::Sparsh(_) => {
            for (k, v) in [("img_mean", &t.img_mean), ("img_std", &t.img_std)] {
                ensure!(
                    v.is_none(),
                    "{} is T3's input normalisation; kind \"sparsh\" feeds the frames as they are",
                    at(k)
                );
            }
            ensure!(
                t.trunk_depth.is_none(),
                "{} is T3's; kind \"sparsh\" has no trunk",
                at("trunk_depth")
            );
            // The register-token count is what the encoder file holds (Sparsh-DINO 1, MAE and
            // I-JEPA none) unless tacfilm.json says it.
            let reg = match t.num_register_tokens {
                Some(r) => r,
                None => dir
                    .map(|d| stored_register_tokens(&d.join("tactile_encoder.safetensors")))
                    .transpose()?
                    .flatten()
                    .unwrap_or(0),
            };
            VitConfig {
                embed_dim: d,
                depth: t.depth,
                num_heads: t.num_heads,
                mlp_hidden,
                patch_size: t.patch_size,
                img_size: t.img_size,
                in_chans: t.in_chans.unwrap_or(TACTILE_CHANS),
                reg_tokens: reg,
                layerscale: t.layerscale.unwrap_or(true),
                tactile: Some(kind),
                ..sparsh_base()
            }
        }
        TactileKind::T3 => {
            for (k, bad) in [
                (
                    "num_register_tokens",
                    t.num_register_tokens.is_some_and(|r| r != 0),
                ),
                ("layerscale", t.layerscale == Some(true)),
            ] {
                ensure!(!bad, "{}: T3 has no {k}", at(k));
            }
            let trunk = t.trunk_depth.ok_or_else(|| {
                anyhow!(
                    "{}: kind \"t3\" needs trunk_depth (t3_medium: depth 3, trunk_depth 9)",
                    at("trunk_depth")
                )
            })?;
            check_size(&at("trunk_depth"), trunk, 0, MAX_LAYERS)?;
            check_size(&at("depth"), t.depth, 0, MAX_LAYERS)?;
            VitConfig {
                embed_dim: d,
                depth: t.depth + trunk,
                num_heads: t.num_heads,
                mlp_hidden,
                patch_size: t.patch_size,
                img_size: t.img_size,
                in_chans: t.in_chans.unwrap_or(3),
                mean: triple("img_mean", &t.img_mean, IMAGENET_MEAN)?,
                std: triple("img_std", &t.img_std, IMAGENET_STD)?,
                trunk: Some(Trunk {
                    from: t.depth,
                    ln_eps: 1e-5,
                }),
                ..t3_medium()
            }
        }
    };
    cfg.validate("tacfilm.json: tactile_encoder", &TACTILE_KEYS)?;
    let stride = t.frame_stride.unwrap_or(5);
    check_size(&at("frame_stride"), stride, 1, MAX_FRAME_STRIDE)?;
    Ok((cfg, stride))
}

/// `register_tokens`' count in a `tactile_encoder.safetensors` (its shape `[1, R, D]`), read
/// from the header alone; `None` when the file has no such tensor or does not exist.
fn stored_register_tokens(path: &Path) -> Result<Option<usize>> {
    if !path.exists() {
        return Ok(None);
    }
    let header = crate::checkpoint::store::safetensors_header(path)?;
    Ok(header
        .get("register_tokens")
        .and_then(|shape| (shape.len() == 3).then(|| shape[1])))
}

/// Section `k` of `t`, or an empty one (every field at its default) where it is absent.
fn section<'a>(t: &Obj<'a>, k: &str, empty: &'a Value) -> Result<Obj<'a>> {
    Ok(match t.child(k)? {
        Some(o) => o,
        None => Obj::root(&t.file, k, empty)?,
    })
}

fn fusion_from(t: &TacfilmJson, towers: &[VitConfig]) -> Result<Fusion> {
    let tac = |k: &str| format!("tacfilm.json: {k}");
    Ok(match t.fusion.as_deref().unwrap_or("none") {
        "none" => Fusion::None,
        "film" => {
            let f = t
                .film
                .as_ref()
                .ok_or_else(|| anyhow!("tacfilm.json: fusion \"film\" needs a `film` section"))?;
            let placement = match f.placement.as_deref().unwrap_or("pre_attn") {
                "pre_attn" => FilmPlacement::PreAttn,
                "post_attn" => FilmPlacement::PostAttn,
                other => bail!(
                    "{} = {other:?} (pre_attn, post_attn)",
                    tac("film.placement")
                ),
            };
            let default_blocks = Value::String("all".into());
            let blocks_v = f.blocks.as_ref().unwrap_or(&default_blocks);
            if let Value::Object(m) = blocks_v {
                for k in m.keys() {
                    ensure!(
                        TOWER_NAMES.contains(&k.as_str()),
                        "{}: {k:?} is not a tower (featurizer, fused_featurizer)",
                        tac("film.blocks")
                    );
                }
            }
            let no_blocks = Value::Array(vec![]);
            let mut blocks = Vec::new();
            for (tower, name) in towers.iter().zip(TOWER_NAMES) {
                let (spec, at) = match blocks_v {
                    Value::Object(m) => (
                        m.get(name).unwrap_or(&no_blocks),
                        tac(&format!("film.blocks.{name}")),
                    ),
                    other => (other, tac("film.blocks")),
                };
                let list = match spec {
                    Value::String(p) => film_preset(p, tower.depth).with_context(|| at.clone())?,
                    Value::Array(a) => a
                        .iter()
                        .enumerate()
                        .map(|(j, x)| as_usize(x, &format!("{at}[{j}]")))
                        .collect::<Result<_>>()?,
                    other => bail!("{at} = {} must be a preset name or a list", show(other)),
                };
                blocks.push(list);
            }
            Fusion::Film {
                placement,
                hidden_dim: f.hidden_dim.unwrap_or(0),
                blocks,
            }
        }
        "concat" => {
            let c = t.concat.clone().unwrap_or_default();
            let tokens = match c.tokens.as_deref().unwrap_or("pooled") {
                "pooled" => ConcatTokens::Pooled,
                "patches" => ConcatTokens::Patches,
                other => bail!("{} = {other:?} (pooled, patches)", tac("concat.tokens")),
            };
            Fusion::Concat {
                tokens,
                hidden_dim: c.hidden_dim.unwrap_or(4096),
            }
        }
        "cross_attn" => {
            let c = t.cross_attn.clone().unwrap_or_default();
            let ratio = c.mlp_ratio.unwrap_or(4.0);
            check_float(
                &tac("cross_attn.mlp_ratio"),
                ratio,
                0.0,
                MAX_MLP_RATIO,
                false,
            )?;
            Fusion::CrossAttn {
                num_blocks: c.num_blocks.unwrap_or(6),
                num_heads: c.num_heads.unwrap_or(17),
                mlp_ratio: ratio as f32,
            }
        }
        other => bail!(
            "{} = {other:?} is not a fusion (none, film, concat, cross_attn)",
            tac("fusion")
        ),
    })
}

/// One entry of the statistics: `action`, optional `proprio`, and the counts.
fn stats_entry(entry: &Value, norm: Normalization, at: &str) -> Result<(Bounds, Option<Bounds>)> {
    let o = entry
        .as_object()
        .ok_or_else(|| anyhow!("{at} = {} is not an object", show(entry)))?;
    for k in ["num_transitions", "num_trajectories"] {
        if let Some(v) = o.get(k) {
            as_usize(v, &format!("{at}.{k}"))?;
        }
    }
    let action = o
        .get("action")
        .ok_or_else(|| anyhow!("{at} has no `action`"))?;
    let action = Bounds::from_json(action, norm, &format!("{at}.action"))?;
    let proprio = o
        .get("proprio")
        .map(|p| Bounds::from_json(p, norm, &format!("{at}.proprio")))
        .transpose()?;
    Ok((action, proprio))
}

/// Where a config's parts were read from, for the error lines of the checks.
struct Names {
    config: String,
    tacfilm: String,
    towers: String,
    /// `file: path` of the statistics entry in use.
    stats: String,
}

impl Names {
    fn files(unnorm_key: &str) -> Self {
        Names {
            config: "config.json".into(),
            tacfilm: "tacfilm.json".into(),
            towers: "tacfilm.json: vision_towers".into(),
            stats: format!("dataset_statistics.json: {unnorm_key}"),
        }
    }

    fn preset(name: &str) -> Self {
        let n = format!("built-in config {name:?}");
        Names {
            config: n.clone(),
            tacfilm: n.clone(),
            towers: format!("{n}: vision_towers"),
            stats: format!("{n}: statistics"),
        }
    }
}

/// Overrides for checkpoints without `tacfilm.json` (plain OpenVLA-OFT).
#[derive(Clone, Debug, Default)]
pub struct ConfigOverrides {
    pub platform: Option<String>,
    pub unnorm_key: Option<String>,
}

impl PolicyConfig {
    /// Reads the checkpoint's config and statistics and checks every value: one error line
    /// naming the file and field for the first that is missing, mistyped or out of range.
    pub fn load(dir: &Path, ov: &ConfigOverrides) -> Result<Self> {
        let config_v = read_json(&dir.join("config.json"))?;
        let config = Obj::root("config.json", "", &config_v)?;
        let tacfilm_path = dir.join("tacfilm.json");
        let t = if tacfilm_path.exists() {
            Some(read_tacfilm(&tacfilm_path)?)
        } else {
            None
        };
        let mut names = Names::files("");

        // Each part is checked as soon as it is read: later parts are sized by earlier ones.
        let empty = Value::Object(Default::default());
        let text_config = section(&config, "text_config", &empty)?;
        let llm = LlamaConfig::parse(&text_config)?;
        llm.validate(&text_config.here())?;
        // Not used by the runtime, but still numbers a sound checkpoint gets right.
        for (k, lo, hi) in [
            ("llm_max_length", 1, MAX_POSITIONS),
            ("n_action_bins", 1, 1 << 16),
            ("pad_to_multiple_of", 0, 1 << 16),
        ] {
            if let Some(n) = config.usize_opt(k)? {
                check_size(&config.at(k), n, lo, hi)?;
            }
        }

        let towers = match t.as_ref().and_then(|t| t.vision_towers.as_ref()) {
            Some(list) => list
                .iter()
                .enumerate()
                .map(|(i, v)| tower_from(v, i))
                .collect::<Result<Vec<_>>>()?,
            None => {
                names.towers = "config.json: timm_model_ids".into();
                let ids = config.array("timm_model_ids")?.ok_or_else(|| {
                    anyhow!(
                        "config.json: no `timm_model_ids` and tacfilm.json has no `vision_towers`"
                    )
                })?;
                towers_from_timm_ids(ids)?
            }
        };
        ensure!(
            towers.len() == 2,
            "{}: expected a fused backbone of two towers, found {}",
            names.towers,
            towers.len()
        );
        if let Some(sizes) = config.array("image_sizes")? {
            ensure!(
                sizes.len() == towers.len(),
                "config.json: image_sizes has {} entries for {} towers",
                sizes.len(),
                towers.len()
            );
            for (i, (v, tower)) in sizes.iter().zip(&towers).enumerate() {
                let at = format!("config.json: image_sizes[{i}]");
                let s = as_usize(v, &at)?;
                ensure!(
                    s == tower.img_size,
                    "{at} = {s} but {}[{i}].img_size = {}",
                    names.towers,
                    tower.img_size
                );
            }
        }

        let (chunk, action_dim, proprio_dim, normalization, num_images, unnorm_key);
        match &t {
            Some(t) => {
                chunk = t.num_actions_chunk;
                action_dim = t.action_dim;
                proprio_dim = t.proprio_dim.unwrap_or(0);
                normalization = match t.normalization.as_deref().unwrap_or("bounds_q99") {
                    "bounds_q99" => Normalization::BoundsQ99,
                    "bounds" => Normalization::Bounds,
                    other => bail!("tacfilm.json: normalization = {other:?} (bounds_q99, bounds)"),
                };
                num_images = t.num_images.unwrap_or(1);
                unnorm_key = ov.unnorm_key.clone().or_else(|| t.unnorm_key.clone());
            }
            None => {
                let p = ov.platform.as_deref().ok_or_else(|| {
                    anyhow!(
                        "{} has no tacfilm.json: give --platform libero|aloha|bridge",
                        dir.display()
                    )
                })?;
                names.tacfilm = format!("--platform {p}");
                (chunk, action_dim, proprio_dim, normalization) = platform(p)?;
                num_images = 1;
                unnorm_key = ov.unnorm_key.clone();
            }
        }
        let (tactile, frame_stride) = match t.as_ref().and_then(|t| t.tactile_encoder.as_ref()) {
            Some(o) => {
                let (c, s) = tactile_from(o, Some(dir))?;
                (Some(c), s)
            }
            None => (None, 5),
        };
        let fusion = match &t {
            Some(t) => fusion_from(t, &towers)?,
            None => Fusion::None,
        };
        let empty_bounds = Bounds {
            lo: vec![],
            hi: vec![],
            mask: vec![],
            constant: vec![],
        };
        let mut cfg = PolicyConfig {
            towers,
            llm,
            chunk,
            action_dim,
            proprio_dim,
            num_images,
            normalization,
            unnorm_key: String::new(),
            tactile,
            frame_stride,
            fusion,
            action_bounds: empty_bounds,
            proprio_bounds: None,
            image_aug: t.as_ref().and_then(|t| t.image_aug).unwrap_or(false),
        };
        cfg.validate_shape(&names)?;

        // dataset_statistics.json wins over config.json's norm_stats.
        let stats_path = dir.join("dataset_statistics.json");
        let own;
        let (stats, stats_file, stats_prefix) = if stats_path.exists() {
            own = read_json(&stats_path)?;
            (&own, "dataset_statistics.json", "")
        } else {
            let s = config.get("norm_stats").ok_or_else(|| {
                anyhow!(
                    "{}: no dataset_statistics.json and no norm_stats",
                    dir.display()
                )
            })?;
            (s, "config.json", "norm_stats.")
        };
        let obj = stats.as_object().ok_or_else(|| {
            if stats_prefix.is_empty() {
                anyhow!("{stats_file} is not a JSON object")
            } else {
                anyhow!("{stats_file}: norm_stats is not an object")
            }
        })?;
        let key = match unnorm_key {
            Some(k) => k,
            None if obj.len() == 1 => obj.keys().next().unwrap().clone(),
            None => bail!(
                "{stats_file}: {} entries ({}); choose one with --unnorm-key",
                obj.len(),
                obj.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        };
        let entry = obj
            .get(&key)
            .ok_or_else(|| anyhow!("{stats_file}: no entry {key:?}"))?;
        names.stats = format!("{stats_file}: {stats_prefix}{key}");
        let (action_bounds, proprio_bounds) = stats_entry(entry, normalization, &names.stats)?;
        // The copy in config.json is shadowed, but a corrupt one is still a corrupt checkpoint.
        if stats_prefix.is_empty() {
            if let Some(e) = config
                .get("norm_stats")
                .and_then(Value::as_object)
                .and_then(|m| m.get(&key))
            {
                stats_entry(e, normalization, &format!("config.json: norm_stats.{key}"))?;
            }
        }
        ensure!(
            action_bounds.lo.len() == action_dim,
            "{}.action has {} dims but {}: action_dim = {action_dim}",
            names.stats,
            action_bounds.lo.len(),
            names.tacfilm
        );
        let proprio_bounds = match proprio_bounds {
            Some(b) if proprio_dim > 0 => {
                ensure!(
                    b.lo.len() == proprio_dim,
                    "{}.proprio has {} dims but {}: proprio_dim = {proprio_dim}",
                    names.stats,
                    b.lo.len(),
                    names.tacfilm
                );
                Some(b)
            }
            _ => None,
        };
        cfg.unnorm_key = key;
        cfg.action_bounds = action_bounds;
        cfg.proprio_bounds = proprio_bounds;
        cfg.validate_as(&names)?;
        Ok(cfg)
    }

    /// Every size, ratio, eps and statistic in range, the shapes divisible as the model needs,
    /// and the products (tokens, activations, parameters) within what a device can hold. The
    /// one check for loaded checkpoints and the built-in configs alike.
    pub fn validate(&self) -> Result<()> {
        self.validate_as(&Names::files(&self.unnorm_key))
    }

    fn validate_as(&self, n: &Names) -> Result<()> {
        self.validate_shape(n)?;
        let at = format!("{}.action", n.stats);
        self.action_bounds.validate(&at, self.normalization)?;
        ensure!(
            self.action_bounds.lo.len() == self.action_dim,
            "{at} has {} dims but {}: action_dim = {}",
            self.action_bounds.lo.len(),
            n.tacfilm,
            self.action_dim
        );
        if let Some(b) = &self.proprio_bounds {
            let at = format!("{}.proprio", n.stats);
            b.validate(&at, self.normalization)?;
            ensure!(
                b.lo.len() == self.proprio_dim,
                "{at} has {} dims but {}: proprio_dim = {}",
                b.lo.len(),
                n.tacfilm,
                self.proprio_dim
            );
        }
        Ok(())
    }

    /// Everything but the statistics.
    fn validate_shape(&self, n: &Names) -> Result<()> {
        let tac = |k: &str| format!("{}: {k}", n.tacfilm);
        ensure!(
            self.towers.len() == 2,
            "{}: expected a fused backbone of two towers, found {}",
            n.towers,
            self.towers.len()
        );
        for (i, t) in self.towers.iter().enumerate() {
            t.validate(&format!("{}[{i}]", n.towers), &TOWER_KEYS)?;
        }
        let (a, b) = (&self.towers[0], &self.towers[1]);
        ensure!(
            a.img_size == b.img_size && a.patch_size == b.patch_size,
            "{}: the two towers must share img_size and patch_size so their patch grids line \
             up ({} / {} against {} / {})",
            n.towers,
            a.img_size,
            a.patch_size,
            b.img_size,
            b.patch_size
        );
        let llm_at = format!("{}: text_config", n.config);
        self.llm.validate(&llm_at)?;
        check_size(&tac("num_actions_chunk"), self.chunk, 1, MAX_CHUNK)?;
        check_size(&tac("action_dim"), self.action_dim, 1, MAX_ACTION_DIM)?;
        check_size(&tac("proprio_dim"), self.proprio_dim, 0, MAX_PROPRIO_DIM)?;
        check_size(&tac("num_images"), self.num_images, 1, MAX_IMAGES)?;
        if let Some(t) = &self.tactile {
            t.validate(&tac("tactile_encoder"), &TACTILE_KEYS)?;
        }
        check_size(
            &tac("tactile_encoder.frame_stride"),
            self.frame_stride,
            1,
            MAX_FRAME_STRIDE,
        )?;
        let z = self.tactile.as_ref().map_or(0, |t| t.embed_dim);
        let dv: usize = self.towers.iter().map(|t| t.embed_dim).sum();
        let d = self.llm.hidden;
        let mut fusion_params = Count::zero();
        match &self.fusion {
            Fusion::None => {}
            Fusion::Film {
                hidden_dim, blocks, ..
            } => {
                check_size(&tac("film.hidden_dim"), *hidden_dim, 0, MAX_HIDDEN)?;
                ensure!(
                    blocks.len() == self.towers.len(),
                    "{}: FiLM block lists for {} towers, the backbone has {}",
                    tac("film.blocks"),
                    blocks.len(),
                    self.towers.len()
                );
                for ((tower, list), name) in self.towers.iter().zip(blocks).zip(TOWER_NAMES) {
                    let at = tac(&format!("film.blocks.{name}"));
                    let mut seen = vec![false; tower.depth];
                    for &b in list {
                        ensure!(
                            b < tower.depth,
                            "{at}: FiLM block {b} is past the tower's depth {}",
                            tower.depth
                        );
                        ensure!(!seen[b], "{at}: block {b} is listed twice");
                        seen[b] = true;
                    }
                    fusion_params = if *hidden_dim == 0 {
                        fusion_params.add(&[list.len(), z + 1, 2, tower.embed_dim])
                    } else {
                        fusion_params.add(&[list.len(), z + 1, *hidden_dim]).add(&[
                            list.len(),
                            *hidden_dim + 1,
                            2,
                            tower.embed_dim,
                        ])
                    };
                }
            }
            Fusion::Concat { hidden_dim, .. } => {
                check_size(&tac("concat.hidden_dim"), *hidden_dim, 1, MAX_HIDDEN)?;
                fusion_params = fusion_params
                    .add(&[z + 1, *hidden_dim])
                    .add(&[*hidden_dim + 1, d]);
            }
            Fusion::CrossAttn {
                num_blocks,
                num_heads,
                mlp_ratio,
            } => {
                check_size(&tac("cross_attn.num_blocks"), *num_blocks, 1, MAX_LAYERS)?;
                check_size(&tac("cross_attn.num_heads"), *num_heads, 1, dv)?;
                ensure!(
                    dv % num_heads == 0,
                    "{} = {num_heads} does not divide the {dv} fused vision channels",
                    tac("cross_attn.num_heads")
                );
                check_float(
                    &tac("cross_attn.mlp_ratio"),
                    *mlp_ratio,
                    0.0,
                    MAX_MLP_RATIO as f32,
                    false,
                )?;
                // As the model sizes it.
                let hidden = (dv as f32 * mlp_ratio) as usize;
                ensure!(
                    (1..=MAX_MLP_HIDDEN).contains(&hidden),
                    "{} = {mlp_ratio} gives an MLP of {hidden} channels over {dv}, outside \
                     1..={MAX_MLP_HIDDEN}",
                    tac("cross_attn.mlp_ratio")
                );
                fusion_params = fusion_params.add(&[*num_blocks, 4, dv + 1, dv]).add(&[
                    *num_blocks,
                    2,
                    dv + 1,
                    hidden,
                ]);
            }
        }
        ensure!(
            self.fusion == Fusion::None || self.tactile.is_some(),
            "{}: fusion {} needs a `tactile_encoder`",
            n.tacfilm,
            self.fusion.name()
        );

        // The LLM sequence before the prompt: [BOS][patches][proprio][concat][K·A][</s>].
        let grid = |t: &VitConfig| t.img_size / t.patch_size;
        let concat = match (&self.fusion, &self.tactile) {
            (
                Fusion::Concat {
                    tokens: ConcatTokens::Patches,
                    ..
                },
                Some(t),
            ) => grid(t) * grid(t),
            (Fusion::Concat { .. }, _) => 1,
            _ => 0,
        };
        let seq = Count::zero()
            .add(&[self.num_images, grid(a), grid(a)])
            .add(&[self.chunk, self.action_dim])
            .add(&[2 + (self.proprio_dim > 0) as usize + concat])
            .at_most(MAX_TOKENS as u64, |c| {
                format!(
                    "{}: {} image(s) of {} patches and num_actions_chunk × action_dim = {} × {} \
                     action tokens give an LLM sequence of {c} tokens",
                    n.tacfilm,
                    self.num_images,
                    grid(a) * grid(a),
                    self.chunk,
                    self.action_dim
                )
            })? as usize;
        let llm = &self.llm;
        let qkv = (llm.heads + 2 * llm.kv_heads) * llm.head_dim();
        // Q, K and V side by side; the MLP's gate and up halves are as wide each.
        let (wide_k, wide) = [
            ("hidden_size", qkv.max(d)),
            ("intermediate_size", llm.intermediate),
        ]
        .into_iter()
        .max_by_key(|&(_, w)| w)
        .unwrap();
        Count::zero()
            .add(&[seq, wide])
            .at_most(MAX_ACTIVATION as u64, |c| {
                format!(
                    "{llm_at}: {wide_k} gives {wide} channels over a sequence of {seq} tokens \
                     (num_actions_chunk × action_dim = {} × {} of them), an activation of {c} values",
                    self.chunk, self.action_dim
                )
            })?;

        // Parameters, each part and the whole.
        let llm_params = Count::zero()
            .add(&[llm.vocab, d])
            .add(&[llm.layers, d, qkv])
            .add(&[llm.layers, d, d])
            .add(&[llm.layers, 3, d, llm.intermediate])
            .add(&[llm.layers, 2, d])
            .add(&[d]);
        llm_params.at_most(MAX_PARAMS, |c| format!("{llm_at} describes {c} parameters"))?;
        let mut total = llm_params.plus(fusion_params);
        for (i, t) in self.towers.iter().chain(&self.tactile).enumerate() {
            let p = t.params();
            let at = if i < self.towers.len() {
                format!("{}[{i}]", n.towers)
            } else {
                tac("tactile_encoder")
            };
            p.at_most(MAX_PARAMS, |c| format!("{at} describes {c} parameters"))?;
            total = total.plus(p);
        }
        // Projector (fused GELU MLP v → 4v → d → d), action head, proprio projector.
        total = total
            .add(&[dv + 1, 4, dv])
            .add(&[4, dv + 1, d])
            .add(&[d + 1, d])
            .add(&[self.action_dim, d, d])
            .add(&[3, d + 1, d])
            .add(&[d + 1, self.action_dim])
            .add(&[self.proprio_dim + d + 2, d]);
        total.at_most(MAX_PARAMS, |c| {
            format!("{} and {} describe {c} parameters", n.config, n.tacfilm)
        })?;
        Ok(())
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
                constant: vec![],
            },
            proprio_bounds: Some(Bounds {
                lo: vec![-1.0; 8],
                hi: vec![1.0; 8],
                mask: vec![true; 8],
                constant: vec![],
            }),
            image_aug: false,
        }
    }

    /// A config for benches between the demo model and the 7B one: ViT-B-sized towers, a 1B-ish
    /// decoder, Sparsh-small.
    pub fn small() -> Self {
        let mut c = Self::tiny_tacfilm();
        let dino = VitConfig {
            embed_dim: 384,
            depth: 12,
            num_heads: 6,
            mlp_hidden: 1536,
            img_size: 224,
            ..c.towers[0].clone()
        };
        let siglip = VitConfig {
            embed_dim: 384,
            depth: 12,
            num_heads: 6,
            mlp_hidden: 1536,
            img_size: 224,
            ..c.towers[1].clone()
        };
        c.towers = vec![dino, siglip];
        c.llm = LlamaConfig {
            hidden: 1024,
            layers: 8,
            heads: 16,
            kv_heads: 16,
            intermediate: 2816,
            vocab: 32064,
            ..c.llm
        };
        c.tactile = Some(VitConfig {
            embed_dim: 384,
            depth: 12,
            num_heads: 6,
            mlp_hidden: 1536,
            img_size: 224,
            ..c.tactile.clone().unwrap()
        });
        c.num_images = 2;
        c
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
                constant: vec![],
            },
            proprio_bounds: Some(Bounds {
                lo: vec![-1.0; 8],
                hi: vec![1.0; 8],
                mask: vec![true; 8],
                constant: vec![],
            }),
            image_aug: false,
        }
    }

    /// Named random-weight configurations, checked as a loaded config is.
    pub fn named(name: &str) -> Result<Self> {
        let c = match name {
            "openvla-7b-sparsh" => Self::openvla_7b_sparsh(),
            "tiny-tacfilm" => Self::tiny_tacfilm(),
            "small-tacfilm" => Self::small(),
            old @ ("tiny" | "small") => {
                bail!("model config {old:?} is now called \"{old}-tacfilm\"")
            }
            other => bail!(
                "unknown model config {other:?} (tiny-tacfilm, small-tacfilm, openvla-7b-sparsh)"
            ),
        };
        c.validate_as(&Names::preset(name))?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dim_that_never_varied_unnormalises_to_its_constant() {
        // Demos that hold the peg throughout: the gripper is 1 at every step, unmasked.
        let v = serde_json::json!({
            "q01": [-0.5, 1.0], "q99": [0.5, 1.0], "min": [-0.6, 1.0], "max": [0.7, 1.0],
            "mask": [true, false]
        });
        let b = Bounds::from_json(&v, Normalization::BoundsQ99, "t: k.action").unwrap();
        assert_eq!(b.constant, vec![None, Some(1.0)]);
        // Training made the gripper's target 0 (training.md): whatever the network says there,
        // the loop gets the demos' constant, not the raw output a gripper reads as half open.
        for x in [0.0, 0.03, -0.2] {
            let a = b.unnormalize(&[x, x]);
            assert!((a[0] - (0.5 * (x + 1.0) * (1.0 + 1e-8) - 0.5)).abs() < 1e-6);
            assert_eq!(a[1], 1.0);
        }
        // A varying unmasked dim, or statistics without min/max, pass the raw value through.
        let v = serde_json::json!({"q01": [-1.0], "q99": [1.0], "mask": [false]});
        let b = Bounds::from_json(&v, Normalization::BoundsQ99, "t: k.action").unwrap();
        assert!(b.constant.is_empty());
        assert_eq!(b.unnormalize(&[0.25]), vec![0.25]);
    }

    #[test]
    fn the_built_in_configs_pass_validation() {
        for name in ["tiny-tacfilm", "openvla-7b-sparsh"] {
            PolicyConfig::named(name).unwrap().validate().unwrap();
        }
        let small = PolicyConfig::small();
        small.validate().unwrap();
        for (mode, c) in crate::bench::modes(&small).unwrap() {
            c.validate().unwrap_or_else(|e| panic!("{mode}: {e:#}"));
        }
    }

    #[test]
    fn validate_refuses_what_would_divide_by_zero_or_overflow() {
        let base = PolicyConfig::tiny_tacfilm();
        let cases: Vec<(PolicyConfig, &str)> = vec![
            (
                PolicyConfig {
                    llm: LlamaConfig {
                        heads: 0,
                        ..base.llm.clone()
                    },
                    ..base.clone()
                },
                "text_config.num_attention_heads = 0",
            ),
            (
                PolicyConfig {
                    chunk: 0,
                    ..base.clone()
                },
                "num_actions_chunk = 0",
            ),
            (
                PolicyConfig {
                    chunk: usize::MAX,
                    ..base.clone()
                },
                "num_actions_chunk",
            ),
            (
                PolicyConfig {
                    frame_stride: 0,
                    ..base.clone()
                },
                "frame_stride = 0",
            ),
            (
                PolicyConfig {
                    tactile: base
                        .tactile
                        .clone()
                        .map(|t| VitConfig { patch_size: 0, ..t }),
                    ..base.clone()
                },
                "tactile_encoder.patch_size = 0",
            ),
            (
                PolicyConfig {
                    llm: LlamaConfig {
                        rope_theta: 0.0,
                        ..base.llm.clone()
                    },
                    ..base.clone()
                },
                "rope_theta = 0",
            ),
            (
                PolicyConfig {
                    llm: LlamaConfig {
                        rms_eps: f32::NAN,
                        ..base.llm.clone()
                    },
                    ..base.clone()
                },
                "rms_norm_eps = NaN",
            ),
            (
                PolicyConfig {
                    action_bounds: Bounds {
                        lo: base.action_bounds.hi.clone(),
                        hi: base.action_bounds.lo.clone(),
                        mask: base.action_bounds.mask.clone(),
                        constant: vec![],
                    },
                    ..base.clone()
                },
                "action.q01[0]",
            ),
        ];
        for (c, want) in cases {
            let e = format!("{:#}", c.validate().unwrap_err());
            assert!(e.contains(want), "{want}: {e}");
        }
    }

    #[test]
    fn counts_overflow_into_an_error() {
        let c = Count::zero().add(&[usize::MAX, usize::MAX]);
        let e = c.at_most(10, |n| format!("x: {n} things")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "x: more than 2^64 things, above the limit of 10"
        );
        assert_eq!(Count::zero().add(&[3, 4]).add(&[5]).0, Some(17));
    }

    #[test]
    fn floats_print_as_written() {
        assert_eq!(show(&serde_json::json!(1e39)), "1e39");
        assert_eq!(show(&serde_json::json!(0.25)), "0.25");
        assert_eq!(show(&serde_json::json!("NaN")), "\"NaN\"");
        assert_eq!(show(&Value::Null), "null");
    }
}
