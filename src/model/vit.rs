//! One ViT implementation for DINOv2, SigLIP, Sparsh and T3: they differ only in configuration
//! (prefix tokens, LayerScale, position embedding, activation, which blocks run, where the
//! tensors sit and T3's trunk eps).

use super::layers::{Linear, Loader, Norm, Part, Slot, Stored, Visit};
use super::names::Optional;
use crate::checkpoint::config::{PosEmbed, SparshVariant, TactileKind, VitConfig};
use crate::checkpoint::random::Init;
use crate::ops::{Act, AttnParams, Ops};
use anyhow::{ensure, Result};

pub struct VitBlock<O: Ops> {
    pub norm1: Norm<O>,
    pub qkv: Linear<O>,
    pub proj: Linear<O>,
    pub ls1: Option<Stored<O>>,
    pub norm2: Norm<O>,
    pub fc1: Linear<O>,
    pub fc2: Linear<O>,
    pub ls2: Option<Stored<O>>,
}

/// FiLM parameters for one block, `[1, D]` each.
pub enum BlockFilm<'a, T> {
    /// `LN1(x)·(1 + γ) + β` before attention (TacFiLM).
    PreAttn(&'a T, &'a T),
    /// `x·(1 + γ) + β` after the attention residual (OpenVLA-OFT's FiLM).
    PostAttn(&'a T, &'a T),
}

pub struct Vit<O: Ops> {
    pub cfg: VitConfig,
    pub patch: Linear<O>,
    /// The class token `[1, D]`, then the register tokens `[R, D]`, without position.
    pub prefix: Vec<Stored<O>>,
    pub pos: Stored<O>,
    pub blocks: Vec<VitBlock<O>>,
    pub final_norm: Option<Norm<O>>,
}

/// Sparsh's `SinusoidalEmbed` on the integer patch grid (`ij` order): with `nb = ceil(D/4)` and
/// `f_k = 10000^(−k/nb)`, patch `(r, c)` gets `[sin(r·f), cos(r·f), sin(c·f), cos(c·f)]` cut to D.
pub fn sinusoidal_positions(grid: usize, d: usize) -> Vec<f32> {
    let nb = d.div_ceil(4);
    let freqs: Vec<f64> = (0..nb)
        .map(|k| 10000f64.powf(-(k as f64) / nb as f64))
        .collect();
    let mut out = Vec::with_capacity(grid * grid * d);
    for r in 0..grid {
        for c in 0..grid {
            let mut row = Vec::with_capacity(4 * nb);
            row.extend(freqs.iter().map(|f| (r as f64 * f).sin() as f32));
            row.extend(freqs.iter().map(|f| (r as f64 * f).cos() as f32));
            row.extend(freqs.iter().map(|f| (c as f64 * f).sin() as f32));
            row.extend(freqs.iter().map(|f| (c as f64 * f).cos() as f32));
            out.extend_from_slice(&row[..d]);
        }
    }
    out
}

/// Where one ViT's tensors sit in the store: its stem (`patch_embed`, class and register
/// tokens, `pos_embed`), each block and the final norm. Towers and a converted Sparsh keep them
/// all under one prefix; a Sparsh file kept in its released layout nests them under its
/// variant's prefix; T3 keeps the stem and first blocks under `encoder.` and the rest under
/// `trunk.` (`model.md` §3). The loader and training's LoRA targets both read this.
pub struct VitLayout {
    pub stem: String,
    /// `blocks[i]` is block `i`'s prefix, without the trailing dot.
    pub blocks: Vec<String>,
    pub norm: String,
}

impl VitLayout {
    /// `has(key)` asks the store whether a tensor exists (a random store: the canonical name).
    pub fn of(prefix: &str, cfg: &VitConfig, has: &dyn Fn(&str, bool) -> bool) -> Self {
        match (cfg.tactile, cfg.trunk) {
            (Some(TactileKind::T3), Some(t)) | (None, Some(t)) => {
                let enc = format!("{prefix}encoder.");
                let trunk = format!("{prefix}trunk.");
                VitLayout {
                    blocks: (0..cfg.depth)
                        .map(|i| {
                            if i < t.from {
                                format!("{enc}blocks.{i}")
                            } else {
                                format!("{trunk}blocks.{}", i - t.from)
                            }
                        })
                        .collect(),
                    stem: enc,
                    norm: format!("{trunk}norm"),
                }
            }
            (Some(TactileKind::Sparsh(v)), None) => {
                // The converted layout (bare keys) first, then the variant's own prefix, then
                // every released prefix (I-JEPA's target before the context `encoder.`).
                let mut cands = vec![String::new()];
                if let Some(v) = v {
                    cands.push(v.prefix().to_string());
                }
                cands.extend(
                    [
                        SparshVariant::Ijepa,
                        SparshVariant::Dino,
                        SparshVariant::Mae,
                    ]
                    .map(|v| v.prefix().to_string()),
                );
                let stem = cands
                    .iter()
                    .enumerate()
                    .find(|(i, c)| has(&format!("{prefix}{c}patch_embed.proj.weight"), *i == 0))
                    .map_or_else(|| prefix.to_string(), |(_, c)| format!("{prefix}{c}"));
                Self::flat(&stem, cfg.depth)
            }
            _ => Self::flat(prefix, cfg.depth),
        }
    }

    fn flat(prefix: &str, depth: usize) -> Self {
        VitLayout {
            stem: prefix.to_string(),
            blocks: (0..depth).map(|i| format!("{prefix}blocks.{i}")).collect(),
            norm: format!("{prefix}norm"),
        }
    }
}

impl<O: Ops> Vit<O> {
    /// Load from keys under `prefix` (`…patch_embed.proj`, `…blocks.i.*`). `run_blocks` is how
    /// many blocks the forward uses (the towers stop one before the last); `final_norm` loads
    /// `norm.*` (Sparsh and T3 apply it).
    pub fn load(
        l: &Loader<'_, O>,
        prefix: &str,
        cfg: &VitConfig,
        run_blocks: usize,
        final_norm: bool,
    ) -> Result<Self> {
        let d = cfg.embed_dim;
        let n = cfg.num_patches();
        let layout = VitLayout::of(prefix, cfg, &|k, generated| {
            l.has(&Optional::alias(k, if generated { 0 } else { 1 }))
        });
        let stem = &layout.stem;
        let patch = l.patch_conv(
            &format!("{stem}patch_embed.proj"),
            d,
            cfg.in_chans,
            cfg.patch_size,
        )?;
        let mut prefix_t = Vec::new();
        if cfg.class_token {
            let name = format!("{stem}cls_token");
            prefix_t.push(l.stored(&name, &[1, 1, d], 1, d, Init::Small)?);
        }
        if cfg.reg_tokens > 0 {
            let name =
                l.first_of(&[format!("{stem}reg_token"), format!("{stem}register_tokens")])?;
            let r = cfg.reg_tokens;
            prefix_t.push(l.stored(&name, &[1, r, d], r, d, Init::Small)?);
        }
        let pos = match cfg.pos {
            PosEmbed::Learned => {
                l.stored(&format!("{stem}pos_embed"), &[1, n, d], n, d, Init::Small)?
            }
            PosEmbed::LearnedWithPrefix => {
                let rows = n + cfg.num_prefix();
                l.stored(
                    &format!("{stem}pos_embed"),
                    &[1, rows, d],
                    rows,
                    d,
                    Init::Small,
                )?
            }
            PosEmbed::Sinusoidal => {
                let grid = cfg.img_size / cfg.patch_size;
                Stored::computed(l.ops.upload(&sinusoidal_positions(grid, d), n, d)?)
            }
        };
        let mut blocks = Vec::with_capacity(run_blocks);
        for (i, p) in layout.blocks.iter().take(run_blocks).enumerate() {
            // OFT+ wraps every block for its language FiLM: the block's own tensors sit under
            // `blocks.i.block.*`.
            let p = if l.has(&Optional::wrapped_block(p)) {
                format!("{p}.block")
            } else {
                p.clone()
            };
            // T3's trunk blocks normalise with their own eps.
            let eps = match cfg.trunk {
                Some(t) if i >= t.from => t.ln_eps,
                _ => cfg.ln_eps,
            };
            let ls = |which: &str| -> Result<Option<Stored<O>>> {
                if !cfg.layerscale {
                    return Ok(None);
                }
                let name = l.first_of(&[
                    format!("{p}.{which}.scale_factor"),
                    format!("{p}.{which}.gamma"),
                ])?;
                Ok(Some(l.stored(&name, &[d], 1, d, Init::LayerScale)?))
            };
            blocks.push(VitBlock {
                norm1: l.layernorm(&format!("{p}.norm1"), d, eps)?,
                qkv: l.linear(&format!("{p}.attn.qkv"), d, 3 * d, true)?,
                proj: l.linear(&format!("{p}.attn.proj"), d, d, true)?,
                ls1: ls("ls1")?,
                norm2: l.layernorm(&format!("{p}.norm2"), d, eps)?,
                fc1: l.linear(&format!("{p}.mlp.fc1"), d, cfg.mlp_hidden, true)?,
                fc2: l.linear(&format!("{p}.mlp.fc2"), cfg.mlp_hidden, d, true)?,
                ls2: ls("ls2")?,
            });
        }
        ensure!(
            blocks.len() == run_blocks,
            "{prefix}: {run_blocks} blocks to run but the layout has {}",
            blocks.len()
        );
        let final_norm = if final_norm {
            let eps = cfg.trunk.map_or(cfg.ln_eps, |t| t.ln_eps);
            Some(l.layernorm(&layout.norm, d, eps)?)
        } else {
            None
        };
        Ok(Vit {
            cfg: cfg.clone(),
            patch,
            prefix: prefix_t,
            pos,
            blocks,
            final_norm,
        })
    }

    /// The patch embedding, the class and register tokens, the position embedding (when
    /// stored), every loaded block's Linears, norms and LayerScale, and the final norm.
    pub fn visit(&mut self, part: Part, f: &mut Visit<'_, O>) -> Result<()> {
        f(part, Slot::Linear(&mut self.patch))?;
        for p in &mut self.prefix {
            f(part, Slot::Tensor(p))?;
        }
        if self.pos.key.is_some() {
            f(part, Slot::Tensor(&mut self.pos))?;
        }
        for b in &mut self.blocks {
            f(part, Slot::Norm(&mut b.norm1))?;
            f(part, Slot::Linear(&mut b.qkv))?;
            f(part, Slot::Linear(&mut b.proj))?;
            if let Some(ls) = &mut b.ls1 {
                f(part, Slot::Tensor(ls))?;
            }
            f(part, Slot::Norm(&mut b.norm2))?;
            f(part, Slot::Linear(&mut b.fc1))?;
            f(part, Slot::Linear(&mut b.fc2))?;
            if let Some(ls) = &mut b.ls2 {
                f(part, Slot::Tensor(ls))?;
            }
        }
        if let Some(n) = &mut self.final_norm {
            f(part, Slot::Norm(n))?;
        }
        Ok(())
    }

    /// The class and register tokens in front of `x`.
    fn with_prefix(&self, ops: &O, x: O::Tensor) -> Result<O::Tensor> {
        if self.prefix.is_empty() {
            return Ok(x);
        }
        let mut parts: Vec<&O::Tensor> = self.prefix.iter().map(|p| &p.t).collect();
        parts.push(&x);
        ops.concat_tokens(&parts)
    }

    /// `img [C, H·W]` (normalised planes) → patch tokens `[N, D]` after the loaded blocks (and
    /// the final norm if loaded), prefix tokens dropped. `film(i)` gives block `i`'s FiLM.
    pub fn forward<'f>(
        &self,
        ops: &O,
        img: &O::Tensor,
        film: &dyn Fn(usize) -> Option<BlockFilm<'f, O::Tensor>>,
    ) -> Result<O::Tensor>
    where
        O::Tensor: 'f,
    {
        let c = &self.cfg;
        let x = ops.patch_embed(
            img,
            c.img_size,
            c.img_size,
            c.patch_size,
            &self.patch.w,
            self.patch.b.as_ref().unwrap(),
        )?;
        let mut x = if c.pos == PosEmbed::LearnedWithPrefix {
            // T3: the class token is put in front first and carries a position too.
            let x = self.with_prefix(ops, x)?;
            ops.residual(&x, &self.pos.t, None)?
        } else {
            // Position on the patches only; prefix tokens carry none (timm's no_embed_class).
            let x = ops.residual(&x, &self.pos.t, None)?;
            self.with_prefix(ops, x)?
        };
        let attn = AttnParams::fused_qkv(c.num_heads, c.head_dim());
        for (i, b) in self.blocks.iter().enumerate() {
            ops.mark("vit_block", &x);
            let f = film(i);
            let pre = match &f {
                Some(BlockFilm::PreAttn(g, be)) => Some((*g, *be)),
                _ => None,
            };
            let h = b.norm1.ln(ops, &x, pre)?;
            let qkv = b.qkv.fwd(ops, &h, Act::None)?;
            let a = ops.attention(&qkv, &qkv, &qkv, &attn)?;
            x = b
                .proj
                .fwd_residual(ops, &a, &x, b.ls1.as_ref().map(|s| &s.t))?;
            if let Some(BlockFilm::PostAttn(g, be)) = &f {
                x = ops.film(&x, g, be)?;
            }
            let h = b.norm2.ln(ops, &x, None)?;
            let m = b.fc1.fwd(ops, &h, c.act)?;
            x = b
                .fc2
                .fwd_residual(ops, &m, &x, b.ls2.as_ref().map(|s| &s.t))?;
        }
        ops.mark("vit_end", &x);
        if let Some(n) = &self.final_norm {
            x = n.ln(ops, &x, None)?;
        }
        let np = c.num_prefix();
        if np > 0 {
            let (rows, _) = ops.shape(&x);
            x = ops.slice_tokens(&x, np, rows - np)?;
        }
        Ok(x)
    }
}
