//! The policy's hyperparameters: the towers, the tactile encoder, the language model, the
//! fusion and the chunk (candle keeps a model's `Config` beside it). Read from a checkpoint's
//! `config.json`, `tacfilm.json` and `dataset_statistics.json` by `crate::checkpoint::config`,
//! which also holds the limits they are checked against and the presets; this module imports
//! nothing from it.

use crate::ops::Act;

/// Tactile input channels: the runtime feeds the (current, previous) RGB frame pair.
pub(crate) const TACTILE_CHANS: usize = 6;

/// Which bounds of `dataset_statistics.json` normalise actions and proprio.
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

pub(crate) const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub(crate) const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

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
