//! Where each part of the policy lives in a checkpoint: the key prefixes of `model.md` §5, in
//! one table that the loader and `tacfilm inspect` both read.

use crate::checkpoint::WeightStore;

/// The two vision towers: DINOv2 (`featurizer`) then SigLIP (`fused_featurizer`).
pub const TOWER_PREFIX: [&str; 2] = [
    "vision_backbone.featurizer.",
    "vision_backbone.fused_featurizer.",
];

/// Every component a checkpoint may hold, as `(name, key prefix)`.
pub const COMPONENTS: [(&str, &str); 10] = [
    ("featurizer", TOWER_PREFIX[0]),
    ("fused_featurizer", TOWER_PREFIX[1]),
    ("projector", "projector."),
    ("language_model", "language_model."),
    ("action_head", "action_head."),
    ("proprio_projector", "proprio_projector."),
    ("tactile_encoder", "tactile."),
    ("fusion.film", "film."),
    ("fusion.tactile_projector", "tactile_projector."),
    ("fusion.cross_attn", "cross_attn."),
];

/// OFT+ checkpoints carry a language-conditioned FiLM in the vision backbone file: a
/// `scale`/`shift` pair in every tower block.
pub fn has_language_film(store: &WeightStore) -> bool {
    !store.is_random() && store.contains(&format!("{}blocks.0.scale.weight", TOWER_PREFIX[0]))
}
