//! Upper bounds on every size and float a config may give.

use super::*;

// ---- limits ----
//
// Upper bounds on every size and float a config may give. Each sits well above every
// published model (OpenVLA-OFT 7B: Llama-2 with hidden 4096, 32 layers, 32 heads and a vocab
// of 32064; chunks of K = 8..25 actions of up to 14 values; DINOv2-L and SigLIP-so400m at
// 224 px; the largest open LLMs: hidden 16384, 126 layers, vocab 256000), so that no real
// checkpoint is refused, and low enough that products of them cannot overflow and that no
// config alone sizes an allocation no device could hold.

/// Channels of the LLM and of a ViT (Llama-3 405B: 16384).
pub(super) const MAX_HIDDEN: usize = 65536;
/// Transformer blocks (Llama-3 405B: 126).
pub(super) const MAX_LAYERS: usize = 1024;
/// MLP hidden width (Llama-3 405B: 53248).
pub(super) const MAX_MLP_HIDDEN: usize = 4 * MAX_HIDDEN;
/// Vocabulary (Gemma: 256000).
pub(super) const MAX_VOCAB: usize = 1 << 24;
/// `max_position_embeddings` (the longest published context: 10M tokens).
pub(super) const MAX_POSITIONS: usize = 1 << 24;
/// Image side in pixels (the towers run at 224; 4096 is a 4K frame).
pub(super) const MAX_IMG: usize = 4096;
/// Tokens of one ViT, and of the LLM sequence before the prompt text. OFT on ALOHA (three
/// 224-px images of 256 patches and 25 × 14 action tokens) needs about 1100.
pub(super) const MAX_TOKENS: usize = 8192;
/// Register tokens (DINOv2: 4, Sparsh: 1).
pub(super) const MAX_REG_TOKENS: usize = 64;
/// Actions per chunk (OFT: 8 on LIBERO, 25 on ALOHA).
pub(super) const MAX_CHUNK: usize = 1024;
/// Values per action (ALOHA: 14, two 7-dof arms).
pub(super) const MAX_ACTION_DIM: usize = 64;
/// Proprio values (ALOHA: 14).
pub(super) const MAX_PROPRIO_DIM: usize = 1024;
/// Camera images per step (ALOHA: 3).
pub(super) const MAX_IMAGES: usize = 8;
/// Elements of one activation, rows × channels: 1 GiB in f32, a fraction of any card the
/// policy runs on and about 40 times the 7B model's largest (≈ 600 tokens × 11008).
pub(super) const MAX_ACTIVATION: usize = 1 << 28;
/// Parameters: 2^36 ≈ 6.9e10 is 128 GiB in bf16, more than one card holds; OFT 7B with a
/// Sparsh-base TacFiLM has ≈ 7.7e9.
pub(super) const MAX_PARAMS: u64 = 1 << 36;
/// |value| of a dataset statistic. Actions and proprio are metres, radians, gripper widths or
/// joint positions (|x| ≲ 10); even millimetres or encoder ticks stay far below 1e6, and at
/// that size hi − lo and 0.5·(x + 1)·(hi − lo) + lo stay finite in f32 with a step (0.06 at
/// 1e6) still fine against the range. 1e39 is past f32 altogether.
pub(super) const MAX_STAT: f64 = 1e6;
/// LayerNorm / RMSNorm eps. Published values run from 1e-12 (BERT) to 1e-5; 1e-20 is still a
/// normal f32, so `mean(x²) + eps` of an all-zero row stays positive. Above 0.1 the eps would
/// swamp the variance of unit-scale activations.
pub(super) const MIN_EPS: f32 = 1e-20;
pub(super) const MAX_EPS: f32 = 0.1;
/// RoPE base (published: 1e4 to a few 1e9). It must exceed 1 for the frequencies
/// θ^(−2i/d) to fall with the channel index.
pub(super) const MIN_ROPE_THETA: f32 = 1.0;
pub(super) const MAX_ROPE_THETA: f32 = 1e12;
/// `mlp_ratio` of the tactile encoder and the cross-attention blocks (published: 4).
pub(super) const MAX_MLP_RATIO: f64 = 64.0;
/// A tower's per-channel pixel mean and std, applied to x/255 ∈ [0, 1] (ImageNet
/// 0.485 / 0.229, SigLIP 0.5 / 0.5). The image is divided by the std.
pub(super) const MAX_PIXEL_MEAN: f32 = 1e3;
pub(super) const MIN_PIXEL_STD: f32 = 1e-3;
pub(super) const MAX_PIXEL_STD: f32 = 1e3;
/// Sensor frames a tactile pair may span (`frame_stride`): about a second at 60 fps. The
/// sensor's frame ring (`io::digit::RING_LEN`) is sized from it.
pub const MAX_FRAME_STRIDE: usize = 63;

pub(super) const STAT_KEYS: [&str; 6] = ["mean", "std", "min", "max", "q01", "q99"];
pub(super) const TOWER_NAMES: [&str; 2] = ["featurizer", "fused_featurizer"];

impl Normalization {
    /// The statistics this normalisation reads as (lo, hi).
    pub(super) fn keys(self) -> (&'static str, &'static str) {
        match self {
            Normalization::BoundsQ99 => ("q01", "q99"),
            Normalization::Bounds => ("min", "max"),
        }
    }
}
