//! How touch enters the policy: TacFiLM (FiLM on ViT blocks), the TactileConcat baseline
//! (extra LLM tokens) and the Cross-Attn baseline (vision patches attend to tactile tokens).
//! Beside TacFiLM, OFT+'s language FiLM: the same modulation of the tower blocks, from the
//! prompt instead of touch.

use super::layers::{Linear, Loader, Norm, Part, Slot, Visit};
use super::names::{Optional, CROSS_ATTN, FILM, TACTILE_PROJECTOR, TOWER_NAMES, TOWER_PREFIX};
use super::vit::BlockFilm;
use crate::checkpoint::config::{ConcatTokens, FilmPlacement, Fusion, PolicyConfig};
use crate::ops::{Act, AttnParams, Ops};
use anyhow::{ensure, Result};

/// `z → (γ, β)` for one block: `proj` (hidden 0) or `fc2(GELU(fc1(z)))`, its output rows split
/// into the γ half and the β half at load time.
pub struct FilmGen<O: Ops> {
    hidden: Option<Linear<O>>,
    gamma: Linear<O>,
    beta: Linear<O>,
}

impl<O: Ops> FilmGen<O> {
    fn forward(&self, ops: &O, z: &O::Tensor) -> Result<(O::Tensor, O::Tensor)> {
        let h;
        let input = match &self.hidden {
            Some(fc1) => {
                h = fc1.fwd(ops, z, Act::Gelu)?;
                &h
            }
            None => z,
        };
        Ok((
            self.gamma.fwd(ops, input, Act::None)?,
            self.beta.fwd(ops, input, Act::None)?,
        ))
    }
}

pub struct CrossBlock<O: Ops> {
    norm_q: Norm<O>,
    norm_kv: Norm<O>,
    q: Linear<O>,
    k: Linear<O>,
    v: Linear<O>,
    out: Linear<O>,
    norm_mlp: Norm<O>,
    fc1: Linear<O>,
    fc2: Linear<O>,
}

pub enum FusionModule<O: Ops> {
    None,
    Film {
        placement: FilmPlacement,
        /// Per tower, per block: the generator of the blocks FiLM modulates.
        gens: Vec<Vec<Option<FilmGen<O>>>>,
    },
    Concat {
        tokens: ConcatTokens,
        proj: super::heads::Mlp2<O>,
    },
    CrossAttn {
        tactile_proj: Linear<O>,
        blocks: Vec<CrossBlock<O>>,
        num_heads: usize,
    },
}

/// γ/β of every modulated block for one step: `[tower][block]`.
pub type FilmParams<T> = Vec<Vec<Option<(T, T)>>>;

impl<O: Ops> FusionModule<O> {
    pub fn load(l: &Loader<'_, O>, cfg: &PolicyConfig) -> Result<Self> {
        let z = cfg.tactile.as_ref().map_or(0, |t| t.embed_dim);
        Ok(match &cfg.fusion {
            Fusion::None => FusionModule::None,
            Fusion::Film {
                placement,
                hidden_dim,
                blocks,
            } => {
                let mut gens = Vec::new();
                for (t, tower) in cfg.towers.iter().enumerate() {
                    let d = tower.embed_dim;
                    let mut per_block: Vec<Option<FilmGen<O>>> =
                        (0..tower.depth).map(|_| None).collect();
                    for &n in &blocks[t] {
                        // The towers' last block never runs (the policy takes block depth−2's
                        // output, model.md §2), so its generator is neither read nor computed
                        // nor trained (training.md §1 freezes that block); the file keeps it, and
                        // a trainer's output copies it from the base unchanged.
                        if n + 1 == tower.depth {
                            continue;
                        }
                        let p = format!("{FILM}{}.blocks.{n}", TOWER_NAMES[t]);
                        let (hidden, last, in_dim) = if *hidden_dim == 0 {
                            (None, format!("{p}.proj"), z)
                        } else {
                            (
                                Some(l.linear(&format!("{p}.fc1"), z, *hidden_dim, true)?),
                                format!("{p}.fc2"),
                                *hidden_dim,
                            )
                        };
                        per_block[n] = Some(FilmGen {
                            hidden,
                            gamma: l.linear_rows(&last, in_dim, 2 * d, 0, d, true)?,
                            beta: l.linear_rows(&last, in_dim, 2 * d, d, d, true)?,
                        });
                    }
                    gens.push(per_block);
                }
                FusionModule::Film {
                    placement: *placement,
                    gens,
                }
            }
            Fusion::Concat { tokens, hidden_dim } => FusionModule::Concat {
                tokens: *tokens,
                proj: super::heads::Mlp2::load(
                    l,
                    TACTILE_PROJECTOR,
                    z,
                    *hidden_dim,
                    cfg.llm.hidden,
                )?,
            },
            Fusion::CrossAttn {
                num_blocks,
                num_heads,
                mlp_ratio,
            } => {
                let dv: usize = cfg.towers.iter().map(|t| t.embed_dim).sum();
                let hidden = (dv as f32 * mlp_ratio) as usize;
                let mut blocks = Vec::new();
                for i in 0..*num_blocks {
                    let p = format!("{CROSS_ATTN}blocks.{i}");
                    blocks.push(CrossBlock {
                        norm_q: l.layernorm(&format!("{p}.norm_q"), dv, 1e-5)?,
                        norm_kv: l.layernorm(&format!("{p}.norm_kv"), dv, 1e-5)?,
                        q: l.linear(&format!("{p}.attn.q_proj"), dv, dv, true)?,
                        k: l.linear(&format!("{p}.attn.k_proj"), dv, dv, true)?,
                        v: l.linear(&format!("{p}.attn.v_proj"), dv, dv, true)?,
                        out: l.linear(&format!("{p}.attn.out_proj"), dv, dv, true)?,
                        norm_mlp: l.layernorm(&format!("{p}.norm_mlp"), dv, 1e-5)?,
                        fc1: l.linear(&format!("{p}.mlp.fc1"), dv, hidden, true)?,
                        fc2: l.linear(&format!("{p}.mlp.fc2"), hidden, dv, true)?,
                    });
                }
                ensure!(
                    dv % num_heads == 0,
                    "cross_attn: {dv} channels over {num_heads} heads"
                );
                FusionModule::CrossAttn {
                    tactile_proj: l.linear(&format!("{CROSS_ATTN}tactile_proj"), z, dv, true)?,
                    blocks,
                    num_heads: *num_heads,
                }
            }
        })
    }

    /// Every fusion parameter: generators, the concat projector, the cross-attention blocks.
    pub fn visit(&mut self, f: &mut Visit<'_, O>) -> Result<()> {
        let p = Part::Fusion;
        match self {
            FusionModule::None => {}
            FusionModule::Film { gens, .. } => {
                for g in gens.iter_mut().flatten().flatten() {
                    if let Some(h) = &mut g.hidden {
                        f(p, Slot::Linear(h))?;
                    }
                    f(p, Slot::Linear(&mut g.gamma))?;
                    f(p, Slot::Linear(&mut g.beta))?;
                }
            }
            FusionModule::Concat { proj, .. } => proj.visit(p, f)?,
            FusionModule::CrossAttn {
                tactile_proj,
                blocks,
                ..
            } => {
                f(p, Slot::Linear(tactile_proj))?;
                for b in blocks {
                    f(p, Slot::Norm(&mut b.norm_q))?;
                    f(p, Slot::Norm(&mut b.norm_kv))?;
                    for l in [&mut b.q, &mut b.k, &mut b.v, &mut b.out] {
                        f(p, Slot::Linear(l))?;
                    }
                    f(p, Slot::Norm(&mut b.norm_mlp))?;
                    f(p, Slot::Linear(&mut b.fc1))?;
                    f(p, Slot::Linear(&mut b.fc2))?;
                }
            }
        }
        Ok(())
    }

    /// TacFiLM's per-step γ/β from the pooled tactile embedding `z [1, Z]`.
    pub fn film_params(
        &self,
        ops: &O,
        z: Option<&O::Tensor>,
    ) -> Result<Option<FilmParams<O::Tensor>>> {
        let (FusionModule::Film { gens, .. }, Some(z)) = (self, z) else {
            return Ok(None);
        };
        let mut out = Vec::new();
        for tower in gens {
            let mut v = Vec::new();
            for g in tower {
                v.push(match g {
                    Some(g) => Some(g.forward(ops, z)?),
                    None => None,
                });
            }
            out.push(v);
        }
        Ok(Some(out))
    }

    pub fn placement(&self) -> Option<FilmPlacement> {
        match self {
            FusionModule::Film { placement, .. } => Some(*placement),
            _ => None,
        }
    }

    /// Cross-Attn: one image's fused patches `[N, Dv]` attend to the projected tactile tokens.
    pub fn cross_attend(
        &self,
        ops: &O,
        x: O::Tensor,
        tactile_tokens: &O::Tensor,
    ) -> Result<O::Tensor> {
        let FusionModule::CrossAttn {
            tactile_proj,
            blocks,
            num_heads,
        } = self
        else {
            return Ok(x);
        };
        let t = tactile_proj.fwd(ops, tactile_tokens, Act::None)?;
        let dv = tactile_proj.out_dim;
        let p = AttnParams::new(*num_heads, dv / num_heads);
        let mut x = x;
        for b in blocks {
            let q = b.q.fwd(ops, &b.norm_q.ln(ops, &x, None)?, Act::None)?;
            let kv = b.norm_kv.ln(ops, &t, None)?;
            let k = b.k.fwd(ops, &kv, Act::None)?;
            let v = b.v.fwd(ops, &kv, Act::None)?;
            let a = ops.attention(&q, &k, &v, &p)?;
            x = b.out.fwd_residual(ops, &a, &x, None)?;
            let h = b.fc1.fwd(ops, &b.norm_mlp.ln(ops, &x, None)?, Act::Gelu)?;
            x = b.fc2.fwd_residual(ops, &h, &x, None)?;
        }
        Ok(x)
    }

    /// TactileConcat: the extra LLM tokens (1 pooled, or one per tactile patch).
    pub fn concat_tokens(
        &self,
        ops: &O,
        z: &O::Tensor,
        tokens: &O::Tensor,
    ) -> Result<Option<O::Tensor>> {
        match self {
            FusionModule::Concat {
                tokens: ConcatTokens::Pooled,
                proj,
            } => Ok(Some(proj.forward(ops, z)?)),
            FusionModule::Concat {
                tokens: ConcatTokens::Patches,
                proj,
            } => Ok(Some(proj.forward(ops, tokens)?)),
            _ => Ok(None),
        }
    }
}

/// OFT+'s language FiLM: per tower, per run block, `(scale, shift)` from the mean prompt
/// embedding to γ and β, applied after attention.
pub struct LanguageFilm<O: Ops> {
    gens: Vec<Vec<(Linear<O>, Linear<O>)>>,
}

impl<O: Ops> LanguageFilm<O> {
    /// Where it applies in a block.
    pub const PLACEMENT: FilmPlacement = FilmPlacement::PostAttn;

    /// `None` unless the checkpoint has one ([`Optional::language_film`]). The towers run all
    /// blocks but their last, so those are the blocks loaded.
    pub fn load(l: &Loader<'_, O>, cfg: &PolicyConfig) -> Result<Option<Self>> {
        if !l.has(&Optional::language_film()) {
            return Ok(None);
        }
        ensure!(
            !matches!(cfg.fusion, Fusion::Film { .. }),
            "this checkpoint has both tactile FiLM and OFT+'s language FiLM; a policy has one FiLM source"
        );
        let d = cfg.llm.hidden;
        let mut gens = Vec::new();
        for (t, p) in cfg.towers.iter().zip(TOWER_PREFIX) {
            let mut blocks = Vec::new();
            for n in 0..t.depth - 1 {
                let b = format!("{p}blocks.{n}");
                blocks.push((
                    l.linear(&format!("{b}.scale"), d, t.embed_dim, true)?,
                    l.linear(&format!("{b}.shift"), d, t.embed_dim, true)?,
                ));
            }
            gens.push(blocks);
        }
        Ok(Some(LanguageFilm { gens }))
    }

    pub fn visit(&mut self, f: &mut Visit<'_, O>) -> Result<()> {
        for (scale, shift) in self.gens.iter_mut().flatten() {
            f(Part::LanguageFilm, Slot::Linear(scale))?;
            f(Part::LanguageFilm, Slot::Linear(shift))?;
        }
        Ok(())
    }

    /// This step's γ/β of every loaded block, from the prompt's input embeddings `emb` (BOS,
    /// prompt, `▁`) and that of `</s>`: their mean over every non-action position, taken
    /// before the action slots are zeroed.
    pub fn params(
        &self,
        ops: &O,
        emb: &O::Tensor,
        eos: &O::Tensor,
    ) -> Result<FilmParams<O::Tensor>> {
        let a = ops.mean_tokens(&ops.concat_tokens(&[emb, eos])?)?;
        let mut params = Vec::new();
        for tower in &self.gens {
            let mut v = Vec::new();
            for (scale, shift) in tower {
                v.push(Some((
                    scale.fwd(ops, &a, Act::None)?,
                    shift.fwd(ops, &a, Act::None)?,
                )));
            }
            params.push(v);
        }
        Ok(params)
    }
}

/// Borrow block `i`'s FiLM from the per-step parameters.
pub fn block_film<T>(
    params: Option<&FilmParams<T>>,
    placement: Option<FilmPlacement>,
    tower: usize,
    i: usize,
) -> Option<BlockFilm<'_, T>> {
    let (g, b) = params?.get(tower)?.get(i)?.as_ref().map(|(g, b)| (g, b))?;
    Some(match placement? {
        FilmPlacement::PreAttn => BlockFilm::PreAttn(g, b),
        FilmPlacement::PostAttn => BlockFilm::PostAttn(g, b),
    })
}
