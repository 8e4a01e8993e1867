//! Where each part of the policy lives in a checkpoint: the key prefixes of `model.md` §5, in
//! one table that the loader and `tacfilm inspect` both read, and the optional parts the model
//! looks for (with what a generated, random-weights checkpoint has of each).

use crate::checkpoint::WeightStore;

/// The two vision towers: DINOv2 (`featurizer`) then SigLIP (`fused_featurizer`).
pub const TOWER_PREFIX: [&str; 2] = [
    "vision_backbone.featurizer.",
    "vision_backbone.fused_featurizer.",
];
/// The towers' names inside the fusion keys (`film.<tower>.blocks.i`).
pub const TOWER_NAMES: [&str; 2] = ["featurizer", "fused_featurizer"];
pub const PROJECTOR: &str = "projector.";
pub const LANGUAGE_MODEL: &str = "language_model.";
/// The Llama decoder inside the language model (`lm_head` sits beside it and is never read).
pub const LLAMA: &str = "language_model.model.";
pub const ACTION_HEAD: &str = "action_head.";
/// The `MLPResNet` inside the action head.
pub const ACTION_HEAD_MODEL: &str = "action_head.model.";
pub const PROPRIO_PROJECTOR: &str = "proprio_projector.";
pub const TACTILE_ENCODER: &str = "tactile.";
pub const FILM: &str = "film.";
pub const TACTILE_PROJECTOR: &str = "tactile_projector.";
pub const CROSS_ATTN: &str = "cross_attn.";

/// Every component a checkpoint may hold, as `(name, key prefix)`.
pub const COMPONENTS: [(&str, &str); 10] = [
    ("featurizer", TOWER_PREFIX[0]),
    ("fused_featurizer", TOWER_PREFIX[1]),
    ("projector", PROJECTOR),
    ("language_model", LANGUAGE_MODEL),
    ("action_head", ACTION_HEAD),
    ("proprio_projector", PROPRIO_PROJECTOR),
    ("tactile_encoder", TACTILE_ENCODER),
    ("fusion.film", FILM),
    ("fusion.tactile_projector", TACTILE_PROJECTOR),
    ("fusion.cross_attn", CROSS_ATTN),
];

/// Residual blocks in OFT's action head: what a generated checkpoint has (a real one may have
/// any number; the loader takes as many as it holds).
pub const OFT_HEAD_BLOCKS: usize = 2;

/// An optional part of a checkpoint, as the model asks for it: the key whose presence switches
/// the part on, and whether a generated (random-weights) checkpoint has it. A generated
/// checkpoint has OFT's layout: the proprio projector and two head blocks, tensors under their
/// first (canonical) name, no OFT+ backbone (language FiLM, wrapped blocks, unmerged LoRA).
#[derive(Clone, Debug)]
pub struct Optional {
    pub key: String,
    pub generated: bool,
}

impl Optional {
    /// OFT's proprio projector.
    pub fn proprio_projector() -> Self {
        Optional {
            key: format!("{PROPRIO_PROJECTOR}fc1.weight"),
            generated: true,
        }
    }

    /// OFT+'s language-conditioned FiLM in the vision backbone file: a `scale`/`shift` pair in
    /// every tower block.
    pub fn language_film() -> Self {
        Optional {
            key: format!("{}blocks.0.scale.weight", TOWER_PREFIX[0]),
            generated: false,
        }
    }

    /// OFT+ wraps every tower block for its language FiLM: the block's own tensors sit under
    /// `<block>.block.*`.
    pub fn wrapped_block(block: &str) -> Self {
        Optional {
            key: format!("{block}.block.norm1.weight"),
            generated: false,
        }
    }

    /// A PEFT LoRA layer at `prefix` (its factors `<prefix>.lora_A.default.weight` and
    /// `.lora_B.default.weight`) instead of a plain `Linear`.
    pub fn lora(prefix: &str) -> Self {
        Optional {
            key: format!("{prefix}.lora_A.default.weight"),
            generated: false,
        }
    }

    /// A LoRA layer whose base sits at `<prefix>.base_layer.*` (OFT+'s wrapped backbone)
    /// rather than at `<prefix>.*` (adapters over a plain checkpoint).
    pub fn lora_base_layer(prefix: &str) -> Self {
        Optional {
            key: format!("{prefix}.base_layer.weight"),
            generated: false,
        }
    }

    /// Residual block `n` of the action head.
    pub fn head_block(n: usize) -> Self {
        Optional {
            key: format!("{ACTION_HEAD_MODEL}mlp_resnet_blocks.{n}.ffn.1.weight"),
            generated: n < OFT_HEAD_BLOCKS,
        }
    }

    /// Alternative `i` of a tensor's names (checkpoints name LayerScale `gamma` or
    /// `scale_factor`): a generated checkpoint uses the first.
    pub fn alias(key: &str, i: usize) -> Self {
        Optional {
            key: key.to_string(),
            generated: i == 0,
        }
    }

    /// The model's one question to the store.
    pub fn present_in(&self, store: &WeightStore) -> bool {
        store.has(&self.key, self.generated)
    }
}

/// OFT+ checkpoints carry a language-conditioned FiLM in the vision backbone file: a
/// `scale`/`shift` pair in every tower block.
pub fn has_language_film(store: &WeightStore) -> bool {
    Optional::language_film().present_in(store)
}
