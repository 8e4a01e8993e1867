//! The built-in configs: the real OpenVLA-OFT shapes and the small ones for tests and the
//! demo.

use super::*;
use anyhow::{bail, Result};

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
