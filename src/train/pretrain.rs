//! Tactile encoder pretraining (`tacfilm pretrain-tactile`): the small Sparsh-layout encoder
//! learns a representation of the sensor's own frames before any policy uses it, as the
//! paper's encoders are pretrained.
//!
//! Inputs are what the policy's encoder sees (`model.md` §3): each full-rate `/tactile` frame
//! of the logs with the frame `frame_stride` sensor frames before it, background-subtracted.
//! Two objectives, both on the tape over any [`Backward`] backend, AdamW as in training:
//!
//! - **mae** (masked autoencoding, as MAE and Sparsh-MAE): a random `mask_ratio` of the patches
//!   is dropped; the encoder (position added before the drop, registers in front, final norm)
//!   sees only the visible ones; a light decoder (a Linear to its width, a learned mask token
//!   at every dropped position, fixed sinusoidal positions, one transformer block, a norm, a
//!   Linear to the patch's pixels) predicts every patch; the loss is the mean squared error
//!   over the dropped patches' pixels, each patch normalised by its own mean and variance
//!   (MAE's `norm_pix_loss`).
//! - **contact**: a Linear on every token regresses the patch's contact intensity (the mean
//!   absolute deviation of the background-subtracted current frame from no-contact grey,
//!   ×10), mean squared error, no masking.
//!
//! Only the encoder is written (`tactile_encoder.safetensors` in Sparsh's names, its
//! `tacfilm.json` block in the file's metadata); the decoder or head is dropped.

use super::full::{encoder_meta, sparsh_name, write_f32_safetensors_meta, FileTensors};
use super::tape::{Tape, TapeTensor};
use super::{train_fully, ParamKey};
use crate::checkpoint::config::VitConfig;
use crate::checkpoint::random::Init;
use crate::checkpoint::WeightStore;
use crate::dtype::DType;
use crate::model::layers::{Linear, Loader, Part, Slot, Stored};
use crate::model::names::TACTILE_ENCODER;
use crate::model::vit::{sinusoidal_positions, Vit, VitBlock};
use crate::ops::backward::{AdamW, Backward};
use crate::ops::{Act, AttnParams, Ops};
use crate::rng::SplitMix64;
use anyhow::{bail, ensure, Context, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::rc::Rc;

/// What the encoder is pretrained to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    Mae,
    Contact,
}

#[derive(Clone, Debug)]
pub struct PretrainOptions {
    pub out: PathBuf,
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub objective: Objective,
    /// The share of patches dropped (mae).
    pub mask_ratio: f64,
    /// The decoder's width (mae).
    pub decoder_dim: usize,
    pub seed: u64,
    /// At most this many frames are used, evenly spaced over the logs.
    pub max_frames: usize,
}

impl Default for PretrainOptions {
    fn default() -> Self {
        PretrainOptions {
            out: PathBuf::new(),
            steps: 500,
            batch: 16,
            lr: 1e-3,
            objective: Objective::Mae,
            mask_ratio: 0.75,
            decoder_dim: 32,
            seed: 7,
            max_frames: 4000,
        }
    }
}

/// What `pretrain-tactile` reports.
#[derive(Clone, Debug, Serialize)]
pub struct PretrainSummary {
    pub out: String,
    pub backend: String,
    pub objective: Objective,
    pub logs: usize,
    pub frames: usize,
    pub steps: u64,
    pub first_loss: f64,
    pub final_loss: f64,
    /// Mean loss over the first and the last tenth of the steps (single steps are noisy).
    pub first_tenth_loss: f64,
    pub last_tenth_loss: f64,
    pub encoder_params: usize,
    pub seconds: f64,
    pub block: serde_json::Value,
}

/// The encoder inputs `[C, S²]` of every full-rate `/tactile` frame that has one
/// `stride` frames before it, evenly thinned to `max` frames.
pub fn load_frames(
    logs: &[PathBuf],
    cfg: &VitConfig,
    stride: usize,
    max: usize,
) -> Result<Vec<Vec<f32>>> {
    let mut index: Vec<(usize, usize)> = Vec::new();
    let mut streams = Vec::new();
    for (li, path) in logs.iter().enumerate() {
        let ep = crate::log::read_episode(path)
            .with_context(|| format!("reading {}", path.display()))?;
        let log = crate::io::replay::TactileLog::open(path, &ep.tactile_pairs)
            .with_context(|| format!("{}: /tactile", path.display()))?;
        for i in stride..log.frames.len() {
            index.push((li, i));
        }
        streams.push(log);
    }
    ensure!(
        !index.is_empty(),
        "the logs hold no /tactile frames with one {stride} frames before them"
    );
    let n = index.len().min(max.max(1));
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let (li, i) = index[k * index.len() / n];
        let log = &streams[li];
        out.push(crate::preprocess::tactile_encoder_input(
            cfg,
            &log.frames[i].rgb,
            &log.frames[i - stride].rgb,
            log.background.as_ref(),
        )?);
    }
    Ok(out)
}

/// The encoder, the decoder or head, all trainable on the tape.
struct Model<'b, B: Backward>
where
    B::Tensor: Clone,
{
    tape: Tape<'b, B>,
    enc: Vit<Tape<'b, B>>,
    /// The encoder's parameters come first on the tape: these are their keys.
    enc_keys: Vec<ParamKey>,
    dec_embed: Linear<Tape<'b, B>>,
    mask_token: Stored<Tape<'b, B>>,
    dec_pos: TapeTensor<B>,
    dec_block: VitBlock<Tape<'b, B>>,
    dec_norm: crate::model::layers::Norm<Tape<'b, B>>,
    dec_pred: Linear<Tape<'b, B>>,
    contact: Linear<Tape<'b, B>>,
}

/// One pre-norm ViT block as the towers run it (`model.md` §2), without FiLM.
fn block<O: Ops>(
    ops: &O,
    b: &VitBlock<O>,
    x: &O::Tensor,
    heads: usize,
    act: Act,
) -> Result<O::Tensor> {
    let d = ops.shape(x).1;
    let h = b.norm1.ln(ops, x, None)?;
    let qkv = b.qkv.fwd(ops, &h, Act::None)?;
    let a = ops.attention(&qkv, &qkv, &qkv, &AttnParams::fused_qkv(heads, d / heads))?;
    let x = b
        .proj
        .fwd_residual(ops, &a, x, b.ls1.as_ref().map(|s| &s.t))?;
    let h = b.norm2.ln(ops, &x, None)?;
    let m = b.fc1.fwd(ops, &h, act)?;
    b.fc2
        .fwd_residual(ops, &m, &x, b.ls2.as_ref().map(|s| &s.t))
}

impl<'b, B: Backward> Model<'b, B>
where
    B::Tensor: Clone,
{
    fn new(b: &'b B, store: &WeightStore, cfg: &VitConfig, o: &PretrainOptions) -> Result<Self> {
        let tape = Tape::new(b);
        let (enc, enc_keys, rest) = {
            let l = Loader {
                no_stacking: true,
                ..Loader::new(&tape, store)
            };
            let mut enc = Vit::load(&l, TACTILE_ENCODER, cfg, cfg.depth, true)?;
            let mut keys = Vec::new();
            enc.visit(Part::Tactile, &mut |part, slot| {
                train_fully(&tape, store, part, slot, &mut keys)
            })?;
            let (d, dd) = (cfg.embed_dim, o.decoder_dim);
            let pix = cfg.in_chans * cfg.patch_size * cfg.patch_size;
            let dec_block = VitBlock {
                norm1: l.layernorm("decoder.blocks.0.norm1", dd, 1e-6)?,
                qkv: l.linear("decoder.blocks.0.attn.qkv", dd, 3 * dd, true)?,
                proj: l.linear("decoder.blocks.0.attn.proj", dd, dd, true)?,
                ls1: None,
                norm2: l.layernorm("decoder.blocks.0.norm2", dd, 1e-6)?,
                fc1: l.linear("decoder.blocks.0.mlp.fc1", dd, 4 * dd, true)?,
                fc2: l.linear("decoder.blocks.0.mlp.fc2", 4 * dd, dd, true)?,
                ls2: None,
            };
            let rest = (
                l.linear("decoder.embed", d, dd, true)?,
                l.stored("decoder.mask_token", &[1, 1, dd], 1, dd, Init::Small)?,
                dec_block,
                l.layernorm("decoder.norm", dd, 1e-6)?,
                l.linear("decoder.pred", dd, pix, true)?,
                l.linear("contact.head", d, 1, true)?,
            );
            (enc, keys, rest)
        };
        let (mut dec_embed, mut mask_token, mut dec_block, mut dec_norm, mut dec_pred, mut contact) =
            rest;
        let mut keys = Vec::new();
        let p = Part::Tactile;
        match o.objective {
            Objective::Mae => {
                train_fully(&tape, store, p, Slot::Linear(&mut dec_embed), &mut keys)?;
                train_fully(&tape, store, p, Slot::Tensor(&mut mask_token), &mut keys)?;
                let bl = &mut dec_block;
                train_fully(&tape, store, p, Slot::Norm(&mut bl.norm1), &mut keys)?;
                for lin in [&mut bl.qkv, &mut bl.proj, &mut bl.fc1, &mut bl.fc2] {
                    train_fully(&tape, store, p, Slot::Linear(lin), &mut keys)?;
                }
                train_fully(&tape, store, p, Slot::Norm(&mut bl.norm2), &mut keys)?;
                train_fully(&tape, store, p, Slot::Norm(&mut dec_norm), &mut keys)?;
                train_fully(&tape, store, p, Slot::Linear(&mut dec_pred), &mut keys)?;
            }
            Objective::Contact => {
                train_fully(&tape, store, p, Slot::Linear(&mut contact), &mut keys)?;
            }
        }
        let grid = cfg.img_size / cfg.patch_size;
        let dec_pos = tape.upload(
            &sinusoidal_positions(grid, o.decoder_dim),
            grid * grid,
            o.decoder_dim,
        )?;
        Ok(Model {
            tape,
            enc,
            enc_keys,
            dec_embed,
            mask_token,
            dec_pos,
            dec_block,
            dec_norm,
            dec_pred,
            contact,
        })
    }

    /// The encoder over the patches `keep` (all when `None`): tokens `[V, D]`, registers dropped.
    fn encode(&self, img: &TapeTensor<B>, keep: Option<&[usize]>) -> Result<TapeTensor<B>> {
        let t = &self.tape;
        let c = &self.enc.cfg;
        let x = t.patch_embed(
            img,
            c.img_size,
            c.img_size,
            c.patch_size,
            &self.enc.patch.w,
            self.enc.patch.b.as_ref().unwrap(),
        )?;
        let x = t.residual(&x, &self.enc.pos.t, None)?;
        let x = match keep {
            Some(k) => {
                let rows: Vec<TapeTensor<B>> = k
                    .iter()
                    .map(|&i| t.slice_tokens(&x, i, 1))
                    .collect::<Result<_>>()?;
                t.concat_tokens(&rows.iter().collect::<Vec<_>>())?
            }
            None => x,
        };
        let mut parts: Vec<&TapeTensor<B>> = self.enc.prefix.iter().map(|p| &p.t).collect();
        parts.push(&x);
        let mut x = if parts.len() > 1 {
            t.concat_tokens(&parts)?
        } else {
            x.clone()
        };
        for b in &self.enc.blocks {
            x = block(t, b, &x, c.num_heads, c.act)?;
        }
        if let Some(n) = &self.enc.final_norm {
            x = n.ln(t, &x, None)?;
        }
        let np = c.num_prefix();
        let rows = t.shape(&x).0;
        if np > 0 {
            x = t.slice_tokens(&x, np, rows - np)?;
        }
        Ok(x)
    }

    /// One sample's forward and backward (gradients scaled by `scale`); its loss.
    fn sample(
        &self,
        input: &[f32],
        rng: &mut SplitMix64,
        o: &PretrainOptions,
        scale: f64,
    ) -> Result<f64> {
        let t = &self.tape;
        let b = t.b;
        let c = &self.enc.cfg;
        let (s, p, ch) = (c.img_size, c.patch_size, c.in_chans);
        let grid = s / p;
        let n = grid * grid;
        let img = t.upload(input, ch, s * s)?;
        // Pixels of patch `i` in the patch embedding's order (channel, row, column).
        let patch_pixels = |i: usize| -> Vec<f32> {
            let (r, cc) = (i / grid, i % grid);
            let mut v = Vec::with_capacity(ch * p * p);
            for k in 0..ch {
                for y in 0..p {
                    let row = (r * p + y) * s + cc * p;
                    v.extend_from_slice(&input[k * s * s + row..k * s * s + row + p]);
                }
            }
            v
        };
        let (out, target): (TapeTensor<B>, Vec<Vec<f32>>) = match o.objective {
            Objective::Mae => {
                let mut order: Vec<usize> = (0..n).collect();
                for k in (1..n).rev() {
                    order.swap(k, rng.below(k as u64 + 1) as usize);
                }
                let masked_n = ((n as f64 * o.mask_ratio).round() as usize).clamp(1, n - 1);
                let mut keep: Vec<usize> = order[masked_n..].to_vec();
                keep.sort_unstable();
                let mut masked: Vec<usize> = order[..masked_n].to_vec();
                masked.sort_unstable();
                let enc = self.encode(&img, Some(&keep))?;
                let y = self.dec_embed.fwd(t, &enc, Act::None)?;
                let mut rows: Vec<TapeTensor<B>> = Vec::with_capacity(n);
                let mut j = 0;
                for i in 0..n {
                    if keep.get(j) == Some(&i) {
                        rows.push(t.slice_tokens(&y, j, 1)?);
                        j += 1;
                    } else {
                        rows.push(self.mask_token.t.clone());
                    }
                }
                let full = t.concat_tokens(&rows.iter().collect::<Vec<_>>())?;
                let full = t.residual(&full, &self.dec_pos, None)?;
                let dd = o.decoder_dim;
                let h = block(t, &self.dec_block, &full, decoder_heads(dd), Act::Gelu)?;
                let h = self.dec_norm.ln(t, &h, None)?;
                let pred = self.dec_pred.fwd(t, &h, Act::None)?;
                let outs: Vec<TapeTensor<B>> = masked
                    .iter()
                    .map(|&i| t.slice_tokens(&pred, i, 1))
                    .collect::<Result<_>>()?;
                let out = t.concat_tokens(&outs.iter().collect::<Vec<_>>())?;
                let target = masked
                    .iter()
                    .map(|&i| {
                        let v = patch_pixels(i);
                        let m = v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
                        let var = v.iter().map(|x| (*x as f64 - m).powi(2)).sum::<f64>()
                            / (v.len() - 1).max(1) as f64;
                        let sd = (var + 1e-6).sqrt();
                        v.iter().map(|x| ((*x as f64 - m) / sd) as f32).collect()
                    })
                    .collect();
                (out, target)
            }
            Objective::Contact => {
                let enc = self.encode(&img, None)?;
                let out = self.contact.fwd(t, &enc, Act::None)?;
                let cur = ch.min(3);
                let target = (0..n)
                    .map(|i| {
                        let v = patch_pixels(i);
                        let k = cur * p * p;
                        let dev =
                            v[..k].iter().map(|x| (*x as f64 - 0.5).abs()).sum::<f64>() / k as f64;
                        vec![(10.0 * dev) as f32]
                    })
                    .collect();
                (out, target)
            }
        };
        let pred = t.download(&out)?;
        let flat: Vec<f32> = target.concat();
        ensure!(
            pred.len() == flat.len(),
            "prediction and target differ in size"
        );
        let m = flat.len() as f64;
        let loss = pred
            .iter()
            .zip(&flat)
            .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
            .sum::<f64>()
            / m;
        ensure!(loss.is_finite(), "the loss is not finite (diverged?)");
        let d: Vec<f32> = pred
            .iter()
            .zip(&flat)
            .map(|(a, b)| (2.0 * (*a as f64 - *b as f64) / m * scale) as f32)
            .collect();
        let (r, cols) = t.shape(&out);
        t.backward(&out, b.upload(&d, r, cols)?)?;
        t.clear();
        Ok(loss)
    }

    fn adamw(&self, step: u64, lr: f64) -> Result<()> {
        let b = self.tape.b;
        let hp = AdamW {
            lr,
            ..AdamW::default()
        };
        let mut ps = self.tape.params_mut();
        for p in ps.iter_mut() {
            let Some(g) = &p.grad else { continue };
            if p.m.is_none() {
                p.m = Some(b.zeros(p.rows, p.cols)?);
                p.v = Some(b.zeros(p.rows, p.cols)?);
            }
            let (m, v) = (p.m.as_mut().unwrap(), p.v.as_mut().unwrap());
            b.adamw(Rc::make_mut(&mut p.value), g, m, v, step, &hp)?;
        }
        drop(ps);
        self.tape.refresh_weights()
    }

    /// The encoder's tensors under `tactile_encoder.safetensors`' keys (Sparsh's names).
    fn encoder_tensors(&self) -> Result<FileTensors> {
        let b = self.tape.b;
        let ps = self.tape.params();
        let mut out = FileTensors::new();
        for (p, k) in ps.iter().zip(&self.enc_keys) {
            let key = k
                .name
                .strip_prefix(TACTILE_ENCODER)
                .context("an encoder key outside the encoder")?;
            out.insert(sparsh_name(key), (k.shape.clone(), b.download(&p.value)?));
        }
        Ok(out)
    }
}

/// Heads of the decoder: 16-wide where the width allows.
fn decoder_heads(dd: usize) -> usize {
    (1..=dd.div_ceil(16))
        .rev()
        .find(|h| dd % h == 0)
        .unwrap_or(1)
}

/// Pretrain an encoder of shape `cfg` (Sparsh layout) on `frames`, on backend `b`; write it
/// to `o.out` (a file, or `tactile_encoder.safetensors` in a folder). `progress(step, loss)`.
pub fn pretrain<B: Backward>(
    b: &B,
    cfg: &VitConfig,
    stride: usize,
    frames: &[Vec<f32>],
    logs: usize,
    o: &PretrainOptions,
    progress: &mut dyn FnMut(u64, f64),
) -> Result<PretrainSummary>
where
    B::Tensor: Clone,
{
    ensure!(
        o.steps > 0 && o.batch > 0,
        "--steps and --batch must be at least 1"
    );
    ensure!(
        o.mask_ratio > 0.0 && o.mask_ratio < 1.0,
        "--mask-ratio must be between 0 and 1"
    );
    ensure!(o.decoder_dim >= 4, "--decoder-dim must be at least 4");
    ensure!(!frames.is_empty(), "no tactile frames to train on");
    if cfg.class_token || cfg.pos != crate::checkpoint::config::PosEmbed::Sinusoidal {
        bail!("pretraining writes the Sparsh layout (registers, sinusoidal positions)");
    }
    let t0 = std::time::Instant::now();
    let store = WeightStore::random(o.seed, DType::F32);
    let model = Model::new(b, &store, cfg, o)?;
    let mut rng = SplitMix64::new(o.seed ^ 0x7AC7);
    let mut losses = Vec::with_capacity(o.steps as usize);
    for s in 0..o.steps {
        model.tape.zero_grads();
        let mut loss = 0.0;
        for _ in 0..o.batch {
            let i = rng.below(frames.len() as u64) as usize;
            loss += model.sample(&frames[i], &mut rng, o, 1.0 / o.batch as f64)? / o.batch as f64;
        }
        model.adamw(s + 1, o.lr)?;
        losses.push(loss);
        progress(s + 1, loss);
    }
    let out = if o.out.is_dir() {
        o.out.join("tactile_encoder.safetensors")
    } else {
        o.out.clone()
    };
    let tensors = model.encoder_tensors()?;
    write_f32_safetensors_meta(&out, &tensors, Some(encoder_meta(cfg, stride)?))?;
    let tenth = (losses.len() / 10).max(1);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    Ok(PretrainSummary {
        out: out.display().to_string(),
        backend: b.describe(),
        objective: o.objective,
        logs,
        frames: frames.len(),
        steps: o.steps,
        first_loss: losses[0],
        final_loss: *losses.last().unwrap(),
        first_tenth_loss: mean(&losses[..tenth]),
        last_tenth_loss: mean(&losses[losses.len() - tenth..]),
        encoder_params: tensors
            .values()
            .map(|(s, _)| s.iter().product::<usize>())
            .sum(),
        seconds: t0.elapsed().as_secs_f64(),
        block: super::full::tactile_block(cfg, stride)?,
    })
}

/// Where a run's loss log goes beside its encoder file.
pub fn log_path(encoder: &Path) -> PathBuf {
    encoder.with_extension("log.csv")
}
