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
//! - **supervised**: a Linear on the mean-pooled embedding `z` (the very vector FiLM, concat's
//!   pooled token and cross-attention's queries read) regresses what touch is for: the wrench
//!   the log recorded at the frame's time (`O_F_ext_hat_K`, which a real Franka estimates too,
//!   so this is not privileged) and, where the episode's metadata has it (the simulator's
//!   `inhand_*` keys), the peg's pose in the hand; every target standardised over the frames;
//!   half of each batch drawn from frames in contact (|F| > 1 N), so the few contact frames
//!   are not drowned by free motion.
//!
//! **Input normalisation.** A DIGIT frame less its background is grey (0.5) but for a few
//! 1/255 where something presses: the raw input's deviations are tiny next to the patch
//! embedding's initial scale, and the pooled embedding barely moves with contact. Each of the
//! input's channels is standardised by its mean and deviation over the pretraining frames (as
//! T3 standardises its input per dataset and channel), and the affine map is folded into the
//! patch embedding when the encoder is written (`W/σ`, `b − W·μ/σ`: exactly the same function
//! of the raw input), so `model.md`'s input and the `tacfilm.json` block stay as they are.
//!
//! **Gates.** After training, the written encoder is loaded back as the policy loads it and
//! run on the raw inputs of held-out episodes; linear probes (ridge regression, fitted on the
//! other episodes) from `z` must recover the in-hand offset (R² ≥ 0.9) and the wrench
//! (standardised RMSE ≤ 0.3), and `z` must move by ≥ 10 % of its norm across the episodes'
//! in-hand poses ([`Gates`]). An encoder that misses one is written with its verdict in the
//! file's metadata; `pretrain-tactile` exits non-zero and `init --tactile-encoder` refuses it
//! without `--force`.
//!
//! Only the encoder is written (`tactile_encoder.safetensors` in Sparsh's names, its
//! `tacfilm.json` block and the gates in the file's metadata); the decoder or head is dropped.

use super::init::{encoder_meta, sparsh_name, write_f32_safetensors_meta, FileTensors};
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

/// What the encoder is pretrained to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    Mae,
    Contact,
    Supervised,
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
    /// Standardise the input per channel over the frames (folded into the written patch
    /// embedding).
    pub normalize: bool,
    /// Weight MAE's loss per dropped patch by its deviation from no-contact grey.
    pub mae_contact_weight: bool,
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
            normalize: true,
            mae_contact_weight: true,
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
    /// The per-channel mean and deviation the input was standardised by (folded into the
    /// written patch embedding); empty without normalisation.
    pub input_mean: Vec<f64>,
    pub input_std: Vec<f64>,
    pub gates: Gates,
}

/// What a frame's labels are: the wrench at its time and, in the simulator, the in-hand pose.
#[derive(Clone, Debug)]
pub struct Sample {
    pub input: Vec<f32>,
    /// `O_F_ext_hat_K` at the frame's time, interpolated between the observations around it
    /// (N, N·m).
    pub wrench: [f64; 6],
    /// The peg's pose in the hand: offset along the fingers' plane and the approach axis (mm)
    /// and rotation about the pads' normal (degrees); `None` where the log does not say.
    pub inhand: Option<[f64; 3]>,
    /// Which log it came from (probes hold out whole episodes).
    pub episode: usize,
}

impl Sample {
    pub fn in_contact(&self) -> bool {
        let f = &self.wrench;
        (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt() > 1.0
    }
}

/// The encoder's checks before any policy is fine-tuned on it (module docs).
#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
pub struct Gates {
    /// Held-out R² of a linear probe from `z` to the in-hand offset (mean over the offset's
    /// two axes; the rotation's is `rot_r2`); `None` without in-hand labels.
    pub offset_r2: Option<f64>,
    pub rot_r2: Option<f64>,
    /// Held-out standardised RMSE of a linear probe from `z` to the wrench (mean over the
    /// six components, each RMSE over its standard deviation: 1 is the mean predictor's).
    pub wrench_err: Option<f64>,
    /// The same per component (Fx, Fy, Fz, Tx, Ty, Tz).
    pub wrench_err_each: Vec<f64>,
    /// How far the episodes' mean `z` of their free frames spread, over its mean norm (the
    /// largest distance between two episodes' means); `None` without in-hand labels.
    pub z_motion: Option<f64>,
    /// How much a press moves `z`: the mean distance between contact frames' `z` and their
    /// episode's free mean, over the mean norm.
    pub z_contact_motion: Option<f64>,
    pub train_episodes: usize,
    pub heldout_episodes: usize,
    pub heldout_frames: usize,
    /// Every gate that applies is met.
    pub passed: bool,
    /// What missed, in words.
    pub failures: Vec<String>,
}

/// The gates' thresholds (issue-level contract: the benchmark's encoder must meet them).
pub const GATE_OFFSET_R2: f64 = 0.9;
pub const GATE_WRENCH_ERR: f64 = 0.3;
pub const GATE_Z_MOTION: f64 = 0.1;

/// The encoder inputs `[C, S²]` of every full-rate `/tactile` frame that has one
/// `stride` frames before it, evenly thinned to `max` frames.
pub fn load_frames(
    logs: &[PathBuf],
    cfg: &VitConfig,
    stride: usize,
    max: usize,
) -> Result<Vec<Vec<f32>>> {
    Ok(load_samples(logs, cfg, stride, max)?
        .into_iter()
        .map(|s| s.input)
        .collect())
}

/// The in-hand pose an episode's metadata records (the simulator's `inhand_x_mm`,
/// `inhand_z_mm`, `inhand_rot_deg`).
fn inhand_of(ep: &crate::log::Episode) -> Option<[f64; 3]> {
    let m = &ep.meta.as_ref()?.extra;
    let g = |k: &str| m.get(k)?.parse::<f64>().ok().filter(|v| v.is_finite());
    Some([g("inhand_x_mm")?, g("inhand_z_mm")?, g("inhand_rot_deg")?])
}

/// [`load_frames`] with each frame's labels (the wrench interpolated at the frame's time, the
/// episode's in-hand pose).
pub fn load_samples(
    logs: &[PathBuf],
    cfg: &VitConfig,
    stride: usize,
    max: usize,
) -> Result<Vec<Sample>> {
    let mut index: Vec<(usize, usize)> = Vec::new();
    let mut streams = Vec::new();
    let mut labels = Vec::new();
    for (li, path) in logs.iter().enumerate() {
        let ep = crate::log::read_episode(path)
            .with_context(|| format!("reading {}", path.display()))?;
        let log = crate::io::replay::TactileLog::open(path, &ep.tactile_pairs)
            .with_context(|| format!("{}: /tactile", path.display()))?;
        for i in stride..log.frames.len() {
            index.push((li, i));
        }
        let mut obs: Vec<(u64, [f64; 6])> = ep
            .observations
            .iter()
            .map(|(t, o)| (*t, o.wrench))
            .collect();
        obs.sort_by_key(|o| o.0);
        labels.push((obs, inhand_of(&ep)));
        streams.push(log);
    }
    // The wrench at time t, interpolated linearly between the observations around it (a
    // 60 fps frame falls between two 10 Hz control steps; in contact the force changes within
    // one); before the first or after the last, that one's.
    let wrench_at = |li: usize, t: u64| -> [f64; 6] {
        let obs = &labels[li].0;
        let finite = |w: &[f64; 6]| w.iter().all(|v| v.is_finite());
        if obs.is_empty() {
            return [0.0; 6];
        }
        let k = obs.partition_point(|o| o.0 < t);
        let w = if k == 0 || k == obs.len() {
            obs[k.min(obs.len() - 1)].1
        } else {
            let ((t0, a), (t1, b)) = (obs[k - 1], obs[k]);
            if !(finite(&a) && finite(&b)) || t1 <= t0 {
                if finite(&a) {
                    a
                } else {
                    b
                }
            } else {
                let u = (t - t0) as f64 / (t1 - t0) as f64;
                std::array::from_fn(|i| a[i] + u * (b[i] - a[i]))
            }
        };
        if finite(&w) {
            w
        } else {
            [0.0; 6]
        }
    };
    ensure!(
        !index.is_empty(),
        "the logs hold no /tactile frames with one {stride} frames before them"
    );
    let n = index.len().min(max.max(1));
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let (li, i) = index[k * index.len() / n];
        let log = &streams[li];
        out.push(Sample {
            input: crate::preprocess::tactile_encoder_input(
                cfg,
                &log.frames[i].rgb,
                &log.frames[i - stride].rgb,
                log.background.as_ref(),
            )?,
            wrench: wrench_at(li, log.frames[i].t_ns),
            inhand: labels[li].1,
            episode: li,
        });
    }
    Ok(out)
}

/// Per-channel mean and standard deviation of the inputs `[C, S²]` (a floor on the
/// deviation, so a constant channel is left as it is rather than blown up).
pub fn channel_stats(frames: &[&[f32]], channels: usize) -> (Vec<f64>, Vec<f64>) {
    let mut sum = vec![0.0f64; channels];
    let mut sq = vec![0.0f64; channels];
    let mut n = 0usize;
    for f in frames {
        let hw = f.len() / channels;
        n += hw;
        for c in 0..channels {
            for &v in &f[c * hw..(c + 1) * hw] {
                sum[c] += v as f64;
                sq[c] += (v as f64) * (v as f64);
            }
        }
    }
    let n = n.max(1) as f64;
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let std = sq
        .iter()
        .zip(&mean)
        .map(|(q, m)| (q / n - m * m).max(0.0).sqrt().max(1e-3))
        .collect();
    (mean, std)
}

/// The patch embedding that computes on raw input what `(w, b)` computes on input
/// standardised by `(mean, std)` per channel: `W/σ`, `b − Σ W·μ/σ`. `w` is `[D, C·p·p]` in
/// the patch's (channel, row, column) order.
pub fn fold_normalisation(w: &mut [f32], b: &mut [f32], mean: &[f64], std: &[f64]) -> Result<()> {
    let d = b.len();
    let c = mean.len();
    ensure!(
        d > 0 && c > 0 && w.len() % (d * c) == 0,
        "patch embedding of {} values for {d} outputs and {c} channels",
        w.len()
    );
    let pp = w.len() / (d * c);
    for o in 0..d {
        let mut shift = 0.0f64;
        for ch in 0..c {
            for k in 0..pp {
                let v = &mut w[o * c * pp + ch * pp + k];
                let scaled = *v as f64 / std[ch];
                shift += scaled * mean[ch];
                *v = scaled as f32;
            }
        }
        b[o] = (b[o] as f64 - shift) as f32;
    }
    Ok(())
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
    /// The supervised head on the pooled `z`: `[D] → [T]` standardised targets.
    supervised: Linear<Tape<'b, B>>,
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
    fn new(
        b: &'b B,
        store: &WeightStore,
        cfg: &VitConfig,
        o: &PretrainOptions,
        targets: usize,
    ) -> Result<Self> {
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
                l.linear("supervised.head", d, targets.max(1), true)?,
            );
            (enc, keys, rest)
        };
        let (
            mut dec_embed,
            mut mask_token,
            mut dec_block,
            mut dec_norm,
            mut dec_pred,
            mut contact,
            mut supervised,
        ) = rest;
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
            Objective::Supervised => {
                train_fully(&tape, store, p, Slot::Linear(&mut supervised), &mut keys)?;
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
            supervised,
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

    /// One sample's forward and backward (gradients scaled by `scale`); its loss. `input` is
    /// what the encoder sees (standardised when normalising), `raw` the frame as model.md
    /// builds it (the contact intensity and MAE's weights are read from it), `target` the
    /// supervised objective's standardised targets.
    fn sample(
        &self,
        raw: &[f32],
        input: &[f32],
        target: Option<&[f32]>,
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
        // Pixels of patch `i` of `input` in the patch embedding's order (channel, row, column).
        let pixels_of = |input: &[f32], i: usize| -> Vec<f32> {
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
        let patch_pixels = |i: usize| pixels_of(input, i);
        // How far patch `i` of the raw frame's current channels is from no-contact grey.
        let contact_of = |i: usize| -> f64 {
            let v = pixels_of(raw, i);
            let k = ch.min(3) * p * p;
            v[..k].iter().map(|x| (*x as f64 - 0.5).abs()).sum::<f64>() / k as f64
        };
        // Per output row, the weight of its squared error (1 but for MAE's contact weighting).
        let mut weights: Vec<f64> = Vec::new();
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
                if o.mae_contact_weight {
                    // Where the gel is pressed the patch says something; a grey patch is
                    // sensor noise. Each dropped patch's error is weighted by its deviation
                    // from grey (one grey level of floor, so no patch counts for nothing),
                    // the weights averaging 1.
                    let w: Vec<f64> = masked
                        .iter()
                        .map(|&i| contact_of(i) + 1.0 / 255.0)
                        .collect();
                    let mean = w.iter().sum::<f64>() / w.len() as f64;
                    weights = w.iter().map(|v| v / mean).collect();
                }
                (out, target)
            }
            Objective::Supervised => {
                let enc = self.encode(&img, None)?;
                let z = t.mean_tokens(&enc)?;
                let out = self.supervised.fwd(t, &z, Act::None)?;
                let y = target.context("the supervised objective needs targets")?;
                (out, vec![y.to_vec()])
            }
            Objective::Contact => {
                let enc = self.encode(&img, None)?;
                let out = self.contact.fwd(t, &enc, Act::None)?;
                let target = (0..n)
                    .map(|i| vec![(10.0 * contact_of(i)) as f32])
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
        let (r, cols) = t.shape(&out);
        let w = |j: usize| weights.get(j / cols.max(1)).copied().unwrap_or(1.0);
        let loss = pred
            .iter()
            .zip(&flat)
            .enumerate()
            .map(|(j, (a, b))| w(j) * (*a as f64 - *b as f64).powi(2))
            .sum::<f64>()
            / m;
        ensure!(loss.is_finite(), "the loss is not finite (diverged?)");
        let d: Vec<f32> = pred
            .iter()
            .zip(&flat)
            .enumerate()
            .map(|(j, (a, b))| (2.0 * w(j) * (*a as f64 - *b as f64) / m * scale) as f32)
            .collect();
        t.backward(&out, b.upload(&d, r, cols)?)?;
        t.clear();
        Ok(loss)
    }

    fn adamw(&self, step: u64, lr: f64) -> Result<()> {
        let hp = AdamW {
            lr,
            ..AdamW::default()
        };
        self.tape.adamw_step(step, &hp, None).map(|_| ())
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

/// The metadata key of the gates' verdict in a written encoder file.
pub const GATES_KEY: &str = "tacfilm.pretrain_gates";

/// The supervised objective's targets of each sample, standardised over the samples: the
/// wrench's six components and, where every sample has one, the in-hand pose's three.
fn supervised_targets(samples: &[Sample]) -> Vec<Vec<f32>> {
    let with_inhand = samples.iter().all(|s| s.inhand.is_some());
    let raw: Vec<Vec<f64>> = samples
        .iter()
        .map(|s| {
            let mut v = s.wrench.to_vec();
            if with_inhand {
                v.extend_from_slice(&s.inhand.unwrap());
            }
            v
        })
        .collect();
    let t = raw[0].len();
    let n = raw.len() as f64;
    let mean: Vec<f64> = (0..t)
        .map(|k| raw.iter().map(|r| r[k]).sum::<f64>() / n)
        .collect();
    let std: Vec<f64> = (0..t)
        .map(|k| {
            let v = raw.iter().map(|r| (r[k] - mean[k]).powi(2)).sum::<f64>() / n;
            // A target that never varies is left at zero, not divided by nothing.
            if v.sqrt() > 1e-9 {
                v.sqrt()
            } else {
                1.0
            }
        })
        .collect();
    raw.iter()
        .map(|r| {
            r.iter()
                .enumerate()
                .map(|(k, v)| ((v - mean[k]) / std[k]) as f32)
                .collect()
        })
        .collect()
}

/// Pretrain an encoder of shape `cfg` (Sparsh layout) on `samples`, on backend `b`; write it
/// to `o.out` (a file, or `tactile_encoder.safetensors` in a folder), check its [`Gates`] and
/// write their verdict into the file. `progress(step, loss)`.
pub fn pretrain<B: Backward>(
    b: &B,
    cfg: &VitConfig,
    stride: usize,
    samples: &[Sample],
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
    ensure!(!samples.is_empty(), "no tactile frames to train on");
    if cfg.class_token || cfg.pos != crate::checkpoint::config::PosEmbed::Sinusoidal {
        bail!("pretraining writes the Sparsh layout (registers, sinusoidal positions)");
    }
    let t0 = std::time::Instant::now();
    // The input the encoder trains on: standardised per channel (folded back below).
    let ch = cfg.in_chans;
    let (mean, std) = if o.normalize {
        let refs: Vec<&[f32]> = samples.iter().map(|s| s.input.as_slice()).collect();
        channel_stats(&refs, ch)
    } else {
        (vec![0.0; ch], vec![1.0; ch])
    };
    let inputs: Vec<Vec<f32>> = samples
        .iter()
        .map(|s| {
            let hw = s.input.len() / ch;
            s.input
                .iter()
                .enumerate()
                .map(|(k, v)| ((*v as f64 - mean[k / hw]) / std[k / hw]) as f32)
                .collect()
        })
        .collect();
    let targets = (o.objective == Objective::Supervised).then(|| supervised_targets(samples));
    let n_targets = targets.as_ref().map_or(1, |t| t[0].len());
    // Balanced contact batches (supervised): every other draw from the frames in contact.
    let contact: Vec<usize> = (0..samples.len())
        .filter(|&i| samples[i].in_contact())
        .collect();
    let store = WeightStore::random(o.seed, DType::F32);
    let model = Model::new(b, &store, cfg, o, n_targets)?;
    let mut rng = SplitMix64::new(o.seed ^ 0x7AC7);
    let mut losses = Vec::with_capacity(o.steps as usize);
    for s in 0..o.steps {
        model.tape.zero_grads();
        let mut loss = 0.0;
        for k in 0..o.batch {
            let i = if targets.is_some() && k % 2 == 1 && !contact.is_empty() {
                contact[rng.below(contact.len() as u64) as usize]
            } else {
                rng.below(samples.len() as u64) as usize
            };
            let tgt = targets.as_ref().map(|t| t[i].as_slice());
            loss += model.sample(
                &samples[i].input,
                &inputs[i],
                tgt,
                &mut rng,
                o,
                1.0 / o.batch as f64,
            )? / o.batch as f64;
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
    let mut tensors = model.encoder_tensors()?;
    drop(model);
    if o.normalize {
        let (wk, bk) = ("patch_embed.proj.weight", "patch_embed.proj.bias");
        let mut bias = tensors
            .remove(bk)
            .with_context(|| format!("the encoder has no {bk}"))?;
        let w = tensors
            .get_mut(wk)
            .with_context(|| format!("the encoder has no {wk}"))?;
        fold_normalisation(&mut w.1, &mut bias.1, &mean, &std)?;
        tensors.insert(bk.to_string(), bias);
    }
    let meta = encoder_meta(cfg, stride)?;
    write_f32_safetensors_meta(&out, &tensors, Some(meta.clone()))?;
    // The gates, on the file as written and loaded as a policy loads it, from the raw input.
    let gates = check_gates(b, &out, cfg, samples)?;
    let mut meta = meta;
    meta.insert(GATES_KEY.to_string(), serde_json::to_string(&gates)?);
    write_f32_safetensors_meta(&out, &tensors, Some(meta))?;
    let tenth = (losses.len() / 10).max(1);
    let avg = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    Ok(PretrainSummary {
        out: out.display().to_string(),
        backend: b.describe(),
        objective: o.objective,
        logs,
        frames: samples.len(),
        steps: o.steps,
        first_loss: losses[0],
        final_loss: *losses.last().unwrap(),
        first_tenth_loss: avg(&losses[..tenth]),
        last_tenth_loss: avg(&losses[losses.len() - tenth..]),
        encoder_params: tensors
            .values()
            .map(|(s, _)| s.iter().product::<usize>())
            .sum(),
        seconds: t0.elapsed().as_secs_f64(),
        block: super::init::tactile_block(cfg, stride)?,
        input_mean: if o.normalize { mean } else { Vec::new() },
        input_std: if o.normalize { std } else { Vec::new() },
        gates,
    })
}

/// Where a run's loss log goes beside its encoder file.
pub fn log_path(encoder: &Path) -> PathBuf {
    encoder.with_extension("log.csv")
}

mod gates;

pub use gates::*;

#[cfg(test)]
mod tests;
