//! The TacFiLM / OpenVLA-OFT policy, written once over [`crate::ops::Ops`].

pub mod config;
pub mod fusion;
pub mod heads;
pub mod layers;
pub mod llama;
pub mod names;
pub mod vit;

use crate::checkpoint::config::{Fusion, PolicyConfig};
use crate::checkpoint::WeightStore;
use crate::ops::Ops;
use anyhow::{bail, ensure, Result};
use fusion::{block_film, FusionModule, LanguageFilm};
use heads::{ActionHead, Mlp2, Projector};
pub use layers::LoadObserver;
use layers::{Loader, Tally};
use llama::Llama;
use vit::Vit;

/// One step's inputs, already preprocessed (see `crate::preprocess`).
#[derive(Clone, Debug)]
pub struct StepInputs {
    /// Per image (third-person first, then wrist): RGB 8-bit, `img_size²`, row-major HWC.
    pub images: Vec<Vec<u8>>,
    /// The tactile encoder's input `[C, H·W]` in [0, 1] (current frame's channels first).
    pub tactile: Option<Vec<f32>>,
    /// Raw proprio (normalised inside the step with the dataset statistics).
    pub proprio: Option<Vec<f32>>,
    /// Prompt token ids `P` (BOS first, ending in the `▁` token).
    pub prompt_ids: Vec<u32>,
}

impl StepInputs {
    /// Seeded stand-in inputs of `cfg`'s shapes (random pixels and touch, zero proprio, a
    /// 20-token prompt): the worker's warm-up step and the bench run on them.
    pub fn stand_in(cfg: &PolicyConfig) -> Self {
        let size = cfg.towers[0].img_size;
        let mut rng = crate::rng::SplitMix64::new(3);
        let images = (0..cfg.num_images)
            .map(|_| (0..size * size * 3).map(|_| rng.below(256) as u8).collect())
            .collect();
        let tactile = cfg.tactile.as_ref().map(|t| {
            (0..t.in_chans * t.img_size * t.img_size)
                .map(|_| (rng.uniform() + 1.0) / 2.0)
                .collect()
        });
        // A typical OFT prompt is about 20 tokens.
        let mut prompt_ids = vec![1u32];
        prompt_ids.extend((0..18).map(|i| 3 + i * 7 % (cfg.llm.vocab as u32 - 3)));
        prompt_ids.push(29871 % cfg.llm.vocab as u32);
        Self {
            images,
            tactile,
            proprio: Some(vec![0.0; cfg.proprio_dim]),
            prompt_ids,
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct ActionChunk {
    /// `[K][A]` in [−1, 1], straight from the head.
    pub normalized: Vec<Vec<f32>>,
    /// `[K][A]` in robot units.
    pub actions: Vec<Vec<f32>>,
}

pub struct Policy<O: Ops> {
    pub cfg: PolicyConfig,
    towers: Vec<Vit<O>>,
    tactile: Option<Vit<O>>,
    fusion: FusionModule<O>,
    projector: Projector<O>,
    proprio: Option<Mlp2<O>>,
    llm: Llama<O>,
    head: ActionHead<O>,
    /// OFT+'s language FiLM, where the checkpoint has one (never beside TacFiLM).
    lang_film: Option<LanguageFilm<O>>,
    /// The `</s>` id that ends the sequence.
    pub eos_id: u32,
}

use names::{Optional, PROPRIO_PROJECTOR, TACTILE_ENCODER, TOWER_PREFIX};

impl<O: Ops> Policy<O> {
    pub fn load(ops: &O, store: &WeightStore, cfg: &PolicyConfig) -> Result<Self> {
        Self::load_with(ops, store, cfg, false)
    }

    /// `merge_lora`: fold unmerged LoRA factors into the base weights at load.
    pub fn load_with(
        ops: &O,
        store: &WeightStore,
        cfg: &PolicyConfig,
        merge_lora: bool,
    ) -> Result<Self> {
        Self::build(
            &Loader {
                merge_lora,
                ..Loader::new(ops, store)
            },
            cfg,
        )
    }

    /// [`Policy::load_with`], telling `observer` the bytes the load will read before the first
    /// tensor, then each tensor's bytes as it is uploaded. The total comes from the same load
    /// code run first over a backend that uploads nothing, reading no tensor's bytes (so a
    /// missing weight also fails there, before any upload).
    pub fn load_observed(
        ops: &O,
        store: &WeightStore,
        cfg: &PolicyConfig,
        merge_lora: bool,
        observer: &dyn LoadObserver,
    ) -> Result<Self> {
        let plan = Tally::planning();
        Policy::build(
            &Loader {
                merge_lora,
                ..Loader::counted(&crate::ops::count::CountOps::default(), store, &plan)
            },
            cfg,
        )?;
        // What the claimed shapes cost, before the first tensor is read: all of the weights
        // where the backend keeps them in host memory, one tensor at a time where it does not
        // (each is read, or generated, then handed to the device and dropped).
        let (need, what) = if ops.weights_in_host_memory() {
            (
                plan.done(),
                "its weights, kept in host memory by this backend",
            )
        } else {
            (
                plan.largest(),
                "its largest weight, read into host memory before it is uploaded",
            )
        };
        crate::memory::MemoryBudget::current()?
            .check(format_args!("loading this policy: {what},"), need)?;
        observer.begin(plan.done());
        let tally = Tally::observed(observer);
        let policy = Self::build(
            &Loader {
                merge_lora,
                ..Loader::counted(ops, store, &tally)
            },
            cfg,
        )?;
        debug_assert_eq!(tally.done(), plan.done(), "the load read what was planned");
        Ok(policy)
    }

    /// Build the policy through a loader set up by the caller (training loads unstacked).
    pub fn build_with(l: &Loader<'_, O>, cfg: &PolicyConfig) -> Result<Self> {
        Self::build(l, cfg)
    }

    fn build(l: &Loader<'_, O>, cfg: &PolicyConfig) -> Result<Self> {
        // The towers' output is that of their second-to-last block: the last is never run.
        let towers = cfg
            .towers
            .iter()
            .zip(TOWER_PREFIX)
            .map(|(t, p)| Vit::load(l, p, t, t.depth - 1, false))
            .collect::<Result<Vec<_>>>()?;
        let tactile = match &cfg.tactile {
            Some(t) if cfg.fusion != Fusion::None => {
                Some(Vit::load(l, TACTILE_ENCODER, t, t.depth, true)?)
            }
            _ => None,
        };
        let vision_dim: usize = cfg.towers.iter().map(|t| t.embed_dim).sum();
        let d = cfg.llm.hidden;
        let proprio = if cfg.proprio_dim > 0 && l.has(&Optional::proprio_projector()) {
            Some(Mlp2::load(l, PROPRIO_PROJECTOR, cfg.proprio_dim, d, d)?)
        } else {
            None
        };
        let lang_film = LanguageFilm::load(l, cfg)?;
        Ok(Policy {
            cfg: cfg.clone(),
            lang_film,
            towers,
            tactile,
            fusion: FusionModule::load(l, cfg)?,
            projector: Projector::load(l, vision_dim, d)?,
            proprio,
            llm: Llama::load(l, &cfg.llm)?,
            head: ActionHead::load(l, cfg.action_dim * d, d, cfg.action_dim)?,
            eos_id: 2,
        })
    }

    pub fn uses_proprio(&self) -> bool {
        self.proprio.is_some()
    }

    pub fn uses_tactile(&self) -> bool {
        self.tactile.is_some()
    }

    /// Tokens in front of the prompt text: image patches, the proprio token, concat tokens.
    pub fn num_patches(&self, num_images: usize) -> usize {
        tokens_before_prompt(&self.cfg, num_images, self.proprio.is_some())
    }

    /// The most prompt tokens (BOS and the final `▁` included) a step with `num_images` images
    /// can take.
    pub fn max_prompt_tokens(&self, num_images: usize) -> usize {
        max_prompt_tokens(&self.cfg, num_images, self.proprio.is_some())
    }

    /// One policy step: observation → action chunk. On the GPU everything up to the chunk is
    /// recorded into one command encoder and read back once.
    pub fn step(&self, ops: &O, inp: &StepInputs) -> Result<ActionChunk> {
        Ok(self.step_with_film(ops, inp, false)?.0)
    }

    /// [`Policy::step`], optionally also returning the L2 norms of every modulated block's γ
    /// and β (`[tower][(block, ‖γ‖, ‖β‖)]`): the per-step tactile bias the paper inspects. The
    /// norms cost one small readback per tower after the chunk.
    pub fn step_with_film(
        &self,
        ops: &O,
        inp: &StepInputs,
        film_norms: bool,
    ) -> Result<(ActionChunk, Option<FilmNorms>)> {
        self.step_staged(ops, inp, film_norms, &mut |_| Ok(()))
    }

    /// The step with `stage(name)` called as each stage's work has been issued (`tactile`,
    /// `film`, `towers`, `projector`, `llm`, `head`); the bench syncs and times there.
    pub fn step_staged(
        &self,
        ops: &O,
        inp: &StepInputs,
        film_norms: bool,
        stage: &mut dyn FnMut(&'static str) -> Result<()>,
    ) -> Result<(ActionChunk, Option<FilmNorms>)> {
        let cfg = &self.cfg;
        let (k, a) = (cfg.chunk, cfg.action_dim);
        let (out, film) = self.forward_staged(ops, inp, None, stage)?;
        let flat = ops.download(&out)?;
        stage("head")?;
        ensure!(
            flat.len() == k * a && k > 0 && a > 0,
            "the action head returned {} values for a chunk of {k} × {a}",
            flat.len()
        );
        // A NaN anywhere upstream must not become an action: stop here, on either backend.
        ensure_finite("the action chunk", &flat)?;
        let normalized: Vec<Vec<f32>> = flat.chunks(a).map(|c| c.to_vec()).collect();
        let actions: Vec<Vec<f32>> = normalized
            .iter()
            .map(|r| cfg.action_bounds.unnormalize(r))
            .collect();
        for r in &actions {
            ensure_finite("the unnormalised action chunk", r)?;
        }
        let norms = match (&film, film_norms) {
            (Some(params), true) => Some(film_norm_rows(ops, params)?),
            _ => None,
        };
        Ok((
            ActionChunk {
                normalized,
                actions,
            },
            norms,
        ))
    }

    /// The action head's output `[K, A]` (normalised actions), left on the backend: what a
    /// training step differentiates. `normalized_proprio` replaces the step's own
    /// normalisation of `inp.proprio` (training normalises with its dataset's statistics).
    pub fn forward_chunk(
        &self,
        ops: &O,
        inp: &StepInputs,
        normalized_proprio: Option<&[f32]>,
    ) -> Result<O::Tensor> {
        Ok(self
            .forward_staged(ops, inp, normalized_proprio, &mut |_| Ok(()))?
            .0)
    }

    /// Everything up to the head's output, and this step's FiLM parameters.
    #[allow(clippy::type_complexity)]
    fn forward_staged(
        &self,
        ops: &O,
        inp: &StepInputs,
        normalized_proprio: Option<&[f32]>,
        stage: &mut dyn FnMut(&'static str) -> Result<()>,
    ) -> Result<(O::Tensor, Option<fusion::FilmParams<O::Tensor>>)> {
        let cfg = &self.cfg;
        let (k, a, d) = (cfg.chunk, cfg.action_dim, cfg.llm.hidden);
        ensure!(!inp.images.is_empty(), "no camera image");
        ensure!(
            inp.images.len() == cfg.num_images,
            "the policy takes {} image(s) per step, got {}",
            cfg.num_images,
            inp.images.len()
        );

        // Touch: tokens and the pooled embedding z.
        let (tactile_tokens, z) = match &self.tactile {
            Some(enc) => {
                let t = inp
                    .tactile
                    .as_ref()
                    .ok_or_else(|| anyhow::anyhow!("this policy needs a tactile frame pair"))?;
                let c = &enc.cfg;
                ensure!(
                    t.len() == c.in_chans * c.img_size * c.img_size,
                    "tactile input has {} values",
                    t.len()
                );
                ensure_finite("the tactile input", t)?;
                let x = ops.upload(t, c.in_chans, c.img_size * c.img_size)?;
                let tokens = enc.forward(ops, &x, &|_| None)?;
                let z = ops.mean_tokens(&tokens)?;
                (Some(tokens), Some(z))
            }
            None => (None, None),
        };
        stage("tactile")?;
        let p = &inp.prompt_ids;
        ensure!(p.len() >= 2, "prompt has no tokens after BOS");
        let max_prompt = self.max_prompt_tokens(inp.images.len());
        ensure!(
            p.len() <= max_prompt,
            "the prompt is {} tokens; with the images, proprio and action slots the model's \
             context of {LLM_CONTEXT} tokens leaves {max_prompt}",
            p.len()
        );
        if let Some(&id) = p.iter().find(|&&id| id as usize >= cfg.llm.vocab) {
            bail!(
                "prompt token id {id} is outside the vocabulary of {}",
                cfg.llm.vocab
            );
        }
        let emb = self.llm.embed(ops, p)?;
        let eos = self.llm.embed(ops, &[self.eos_id])?;
        let (film, placement) = match &self.lang_film {
            Some(lf) => (
                Some(lf.params(ops, &emb, &eos)?),
                Some(LanguageFilm::<O>::PLACEMENT),
            ),
            None => (
                self.fusion.film_params(ops, z.as_ref())?,
                self.fusion.placement(),
            ),
        };
        stage("film")?;

        // Vision: both towers per image, fused along channels, images along tokens.
        let mut fused = Vec::with_capacity(inp.images.len());
        for img in &inp.images {
            let mut feats = Vec::with_capacity(2);
            for (t, tower) in self.towers.iter().enumerate() {
                let planes =
                    normalize_planes(img, tower.cfg.img_size, &tower.cfg.mean, &tower.cfg.std)?;
                let x = ops.upload(&planes, 3, tower.cfg.img_size * tower.cfg.img_size)?;
                feats
                    .push(tower.forward(ops, &x, &|i| block_film(film.as_ref(), placement, t, i))?);
            }
            let mut f = ops.concat_channels(&[&feats[0], &feats[1]])?;
            if let Some(tok) = &tactile_tokens {
                f = self.fusion.cross_attend(ops, f, tok)?;
            }
            fused.push(f);
        }
        let patches = if fused.len() == 1 {
            fused.pop().unwrap()
        } else {
            ops.concat_tokens(&fused.iter().collect::<Vec<_>>())?
        };
        stage("towers")?;
        let patches = self.projector.forward(ops, &patches)?;
        stage("projector")?;

        // The LLM sequence: [BOS][patches][proprio][concat][prompt][K·A zeros][</s>].
        let mut parts = vec![ops.slice_tokens(&emb, 0, 1)?, patches];
        if let (Some(proj), Some(n)) = (&self.proprio, normalized_proprio) {
            ensure!(
                n.len() == cfg.proprio_dim,
                "proprio has {} values, the policy expects {}",
                n.len(),
                cfg.proprio_dim
            );
            ensure_finite("the normalised proprio", n)?;
            parts.push(proj.forward(ops, &ops.upload(n, 1, cfg.proprio_dim)?)?);
        } else if let Some(proj) = &self.proprio {
            let raw = inp.proprio.as_ref().ok_or_else(|| {
                anyhow::anyhow!("this policy needs proprio ({} values)", cfg.proprio_dim)
            })?;
            ensure!(
                raw.len() == cfg.proprio_dim,
                "proprio has {} values, the policy expects {}",
                raw.len(),
                cfg.proprio_dim
            );
            let bounds = cfg
                .proprio_bounds
                .as_ref()
                .ok_or_else(|| anyhow::anyhow!("no proprio statistics"))?;
            ensure_finite("the proprio input", raw)?;
            let normalized = bounds.normalize(raw);
            ensure_finite("the normalised proprio", &normalized)?;
            let x = ops.upload(&normalized, 1, cfg.proprio_dim)?;
            parts.push(proj.forward(ops, &x)?);
        }
        if let (Some(z), Some(tok)) = (&z, &tactile_tokens) {
            if let Some(t) = self.fusion.concat_tokens(ops, z, tok)? {
                parts.push(t);
            }
        }
        parts.push(ops.slice_tokens(&emb, 1, p.len() - 1)?);
        parts.push(ops.upload(&vec![0.0; k * a * d], k * a, d)?);
        parts.push(eos);
        let seq = ops.concat_tokens(&parts.iter().collect::<Vec<_>>())?;
        drop(parts);

        let h = self.llm.forward(ops, seq)?;
        stage("llm")?;
        // Each action slot is read from the row just before it.
        let start = self.num_patches(inp.images.len()) + p.len() - 1;
        let rows = ops.slice_tokens(&h, start, k * a)?;
        let rows = ops.reshape(&rows, k, a * d)?;
        let out = self.head.forward(ops, &rows)?;
        Ok((out, film))
    }

    /// Every Linear and norm of the policy, with the part it belongs to (what training makes
    /// trainable, and how, is decided from the part).
    pub fn visit_params(&mut self, f: &mut layers::Visit<'_, O>) -> Result<()> {
        for t in &mut self.towers {
            t.visit(layers::Part::Towers, f)?;
        }
        if let Some(t) = &mut self.tactile {
            t.visit(layers::Part::Tactile, f)?;
        }
        self.fusion.visit(f)?;
        if let Some(lf) = &mut self.lang_film {
            lf.visit(f)?;
        }
        self.projector.visit(f)?;
        if let Some(p) = &mut self.proprio {
            p.visit(layers::Part::Proprio, f)?;
        }
        self.llm.visit(f)?;
        self.head.visit(f)
    }
}

/// Llama-2's context length (OpenVLA's language backbone): the longest sequence a step runs.
pub const LLM_CONTEXT: usize = 4096;

/// Tokens in front of the prompt text for `cfg`: image patches, the proprio token, concat tokens.
pub fn tokens_before_prompt(cfg: &PolicyConfig, num_images: usize, proprio: bool) -> usize {
    let per_image = cfg.towers[0].num_patches();
    let concat = match &cfg.fusion {
        Fusion::Concat {
            tokens: crate::checkpoint::config::ConcatTokens::Pooled,
            ..
        } => 1,
        Fusion::Concat { .. } => cfg.tactile.as_ref().map_or(0, |t| t.num_patches()),
        _ => 0,
    };
    num_images * per_image + proprio as usize + concat
}

/// The most prompt tokens (BOS and the final `▁` included) that fit: Llama-2's context less
/// every other token of the sequence (patches, proprio, concat, the K·A action slots, `</s>`).
pub fn max_prompt_tokens(cfg: &PolicyConfig, num_images: usize, proprio: bool) -> usize {
    LLM_CONTEXT.saturating_sub(
        tokens_before_prompt(cfg, num_images, proprio) + cfg.chunk * cfg.action_dim + 1,
    )
}

fn ensure_finite(what: &str, v: &[f32]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => bail!("{what} has a non-finite value ({} at index {i})", v[i]),
        None => Ok(()),
    }
}

/// The size of one modulated block's FiLM parameters in a step: the per-step tactile bias the
/// paper inspects.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct BlockFilmNorm {
    pub block: usize,
    /// ‖γ‖₂ and ‖β‖₂ over the block's channels.
    pub gamma_l2: f64,
    pub beta_l2: f64,
}

/// Per tower, the norms of every modulated block.
pub type FilmNorms = Vec<Vec<BlockFilmNorm>>;

fn film_norm_rows<O: Ops>(ops: &O, params: &fusion::FilmParams<O::Tensor>) -> Result<FilmNorms> {
    let l2 = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let mut out = Vec::new();
    for tower in params {
        let blocks: Vec<(usize, &O::Tensor, &O::Tensor)> = tower
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.as_ref().map(|(g, b)| (i, g, b)))
            .collect();
        if blocks.is_empty() {
            out.push(Vec::new());
            continue;
        }
        let g =
            ops.download(&ops.concat_tokens(&blocks.iter().map(|b| b.1).collect::<Vec<_>>())?)?;
        let b =
            ops.download(&ops.concat_tokens(&blocks.iter().map(|b| b.2).collect::<Vec<_>>())?)?;
        let d = g.len() / blocks.len();
        out.push(
            blocks
                .iter()
                .enumerate()
                .map(|(j, (i, _, _))| BlockFilmNorm {
                    block: *i,
                    gamma_l2: l2(&g[j * d..(j + 1) * d]),
                    beta_l2: l2(&b[j * d..(j + 1) * d]),
                })
                .collect(),
        );
    }
    Ok(out)
}

/// RGB 8-bit HWC → `(x/255 − mean)/std` channel planes `[3, H·W]`.
pub fn normalize_planes(
    rgb: &[u8],
    size: usize,
    mean: &[f32; 3],
    std: &[f32; 3],
) -> Result<Vec<f32>> {
    ensure!(
        rgb.len() == size * size * 3,
        "image has {} bytes, expected {size}×{size}×3",
        rgb.len()
    );
    let n = size * size;
    let mut out = vec![0.0f32; 3 * n];
    for i in 0..n {
        for c in 0..3 {
            out[c * n + i] = (rgb[i * 3 + c] as f32 / 255.0 - mean[c]) / std[c];
        }
    }
    Ok(out)
}
