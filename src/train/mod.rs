//! Fine-tuning (`tacfilm train`): `training.md`'s recipe over the op interface.
//!
//! The policy is the runtime's own `Policy`, loaded over a [`tape::Tape`] on the chosen backend;
//! the trainer makes the recipe's parameters trainable (LoRA factors on the backbone's and the
//! tactile encoder's Linears, the fusion module, the action head and the proprio projector
//! fully), runs the L1 loss of each sample's chunk backwards, and steps AdamW. Everything it
//! writes is a checkpoint directory the runtime loads as it is.

pub mod count;
pub mod data;
pub mod init;
pub mod lerobot;
pub mod output;
pub mod pretrain;
pub mod tape;

use crate::checkpoint::config::PolicyConfig;
use crate::load::Checkpoint;
use crate::model::layers::{Part, Slot};
use crate::model::names::{LLAMA, PROJECTOR, TACTILE_ENCODER, TOWER_PREFIX};
use crate::model::{Policy, StepInputs};
use crate::ops::backward::{AdamW, Backward};
use crate::ops::Ops;
use crate::rng::SplitMix64;
use anyhow::{bail, ensure, Context, Result};
use data::{AugDraw, Stats, TrainingSet};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use tape::Tape;

/// How the tactile encoder is trained (`--train-tactile`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TactileTraining {
    Full,
    Lora,
    Frozen,
}

/// `tacfilm train`'s options (`training.md` §3–4), with its defaults.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub out: PathBuf,
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub lora_rank: usize,
    pub full: bool,
    /// `None`: full with `--full`, LoRA otherwise.
    pub train_tactile: Option<TactileTraining>,
    pub grad_accum: usize,
    pub warmup: u64,
    pub decay_after: u64,
    pub image_aug: bool,
    pub shuffle: bool,
    pub seed: u64,
    pub save_every: Option<u64>,
    pub resume: bool,
    pub merge: bool,
    pub clip_grad: Option<f32>,
    pub include_failures: bool,
    pub dump_batch: Option<PathBuf>,
    pub dump_grads: Option<PathBuf>,
    /// Activation checkpointing per transformer block (`--checkpointing`).
    pub checkpointing: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            out: PathBuf::new(),
            steps: 1000,
            batch: 8,
            lr: 5e-4,
            lora_rank: 32,
            full: false,
            train_tactile: None,
            grad_accum: 1,
            warmup: 0,
            decay_after: 100_000,
            image_aug: true,
            shuffle: true,
            seed: 7,
            save_every: None,
            resume: false,
            merge: false,
            clip_grad: None,
            include_failures: false,
            dump_batch: None,
            dump_grads: None,
            checkpointing: false,
        }
    }
}

impl TrainOptions {
    pub fn validate(&self) -> Result<()> {
        ensure!(self.steps > 0, "--steps must be at least 1");
        ensure!(self.batch > 0, "--batch must be at least 1");
        ensure!(self.grad_accum > 0, "--grad-accum must be at least 1");
        ensure!(self.lora_rank > 0, "--lora-rank must be at least 1");
        ensure!(
            self.lr.is_finite() && self.lr > 0.0,
            "--lr must be a positive number"
        );
        if let Some(c) = self.clip_grad {
            ensure!(
                c.is_finite() && c > 0.0,
                "--clip-grad must be a positive norm"
            );
        }
        ensure!(
            !(self.full && self.merge),
            "--merge folds LoRA adapters; --full training has none (it writes full shards anyway)"
        );
        Ok(())
    }

    fn tactile(&self) -> TactileTraining {
        self.train_tactile.unwrap_or(if self.full {
            TactileTraining::Full
        } else {
            TactileTraining::Lora
        })
    }

    /// `training.md` §3's schedule for optimiser step `s` (from 0): a linear warm-up from 10 %
    /// over `warmup` steps, ×0.1 from step `decay_after` on.
    pub fn lr_at(&self, s: u64) -> f64 {
        let warm = if self.warmup > 0 {
            0.1 + 0.9 * ((s + 1) as f64 / self.warmup as f64).min(1.0)
        } else {
            1.0
        };
        let decay = if s >= self.decay_after { 0.1 } else { 1.0 };
        self.lr * warm * decay
    }
}

/// How a part of the policy is trained under these options.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    Lora,
    Full,
    Frozen,
}

fn mode_of(part: Part, o: &TrainOptions) -> Mode {
    match part {
        Part::Tactile => match o.tactile() {
            TactileTraining::Full => Mode::Full,
            TactileTraining::Lora => Mode::Lora,
            TactileTraining::Frozen => Mode::Frozen,
        },
        Part::Towers | Part::Projector | Part::Llm if !o.full => Mode::Lora,
        _ => Mode::Full,
    }
}

/// Where one trainable parameter is saved: the stored tensor's name (as the model loads it),
/// its full stored shape, and for a generator half the rows it holds.
#[derive(Clone, Debug)]
pub struct ParamKey {
    pub name: String,
    pub shape: Vec<usize>,
    pub rows: Option<(usize, usize)>,
    pub part: Part,
}

/// Every Linear the recipe puts LoRA on, as `(module, out, in)`, that the checkpoint holds:
/// both towers' run blocks, the projector, every Llama layer, the tactile encoder's blocks.
pub fn lora_targets(
    cfg: &PolicyConfig,
    ck: &Checkpoint,
    tactile: bool,
) -> Vec<(String, usize, usize)> {
    let mut v = Vec::new();
    let vit = |v: &mut Vec<(String, usize, usize)>,
               p: &str,
               t: &crate::checkpoint::config::VitConfig,
               n: usize| {
        let (d, h) = (t.embed_dim, t.mlp_hidden);
        for i in 0..n {
            let b = format!("{p}blocks.{i}");
            v.push((format!("{b}.attn.qkv"), 3 * d, d));
            v.push((format!("{b}.attn.proj"), d, d));
            v.push((format!("{b}.mlp.fc1"), h, d));
            v.push((format!("{b}.mlp.fc2"), d, h));
        }
    };
    for (t, p) in cfg.towers.iter().zip(TOWER_PREFIX) {
        vit(&mut v, p, t, t.depth - 1);
    }
    if tactile && cfg.fusion != crate::checkpoint::config::Fusion::None {
        if let Some(t) = &cfg.tactile {
            // Under the names the loader reads them by: T3's encoder and trunk blocks, or a
            // Sparsh file's own prefix (crate::model::vit::VitLayout).
            let layout = crate::model::vit::VitLayout::of(TACTILE_ENCODER, t, &|k, generated| {
                ck.store.has(k, generated)
            });
            let (d, h) = (t.embed_dim, t.mlp_hidden);
            for b in &layout.blocks {
                v.push((format!("{b}.attn.qkv"), 3 * d, d));
                v.push((format!("{b}.attn.proj"), d, d));
                v.push((format!("{b}.mlp.fc1"), h, d));
                v.push((format!("{b}.mlp.fc2"), d, h));
            }
        }
    }
    let vd: usize = cfg.towers.iter().map(|t| t.embed_dim).sum();
    let d = cfg.llm.hidden;
    v.push((format!("{PROJECTOR}fc1"), 4 * vd, vd));
    v.push((format!("{PROJECTOR}fc2"), d, 4 * vd));
    v.push((format!("{PROJECTOR}fc3"), d, d));
    let kv = cfg.llm.kv_heads * cfg.llm.head_dim();
    let inter = cfg.llm.intermediate;
    for i in 0..cfg.llm.layers {
        let p = format!("{LLAMA}layers.{i}");
        for (n, o, inp) in [
            ("self_attn.q_proj", d, d),
            ("self_attn.k_proj", kv, d),
            ("self_attn.v_proj", kv, d),
            ("self_attn.o_proj", d, d),
            ("mlp.gate_proj", inter, d),
            ("mlp.up_proj", inter, d),
            ("mlp.down_proj", d, inter),
        ] {
            v.push((format!("{p}.{n}"), o, inp));
        }
    }
    // A random store (bench, counting) has every target; a checkpoint those it holds.
    v.retain(|(m, _, _)| ck.store.has(&format!("{m}.weight"), true));
    v
}

/// Make the parameters of one site trainable as stored (its value read from `store`), adding
/// their keys: a Linear's weight and bias (a generator half's rows), a norm's weight and bias,
/// a stored tensor (positions, class and register tokens, LayerScale), an embedding table.
pub fn train_fully<B: Backward>(
    tape: &Tape<'_, B>,
    store: &crate::checkpoint::WeightStore,
    part: Part,
    slot: Slot<'_, Tape<'_, B>>,
    keys: &mut Vec<ParamKey>,
) -> Result<()>
where
    B::Tensor: Clone,
{
    use crate::checkpoint::random::Init;
    match slot {
        Slot::Linear(lin) => {
            let o = lin.origin.clone();
            ensure!(
                !o.stacked,
                "{}: a stacked projection cannot be trained",
                o.name
            );
            ensure!(
                lin.lora.is_none(),
                "{}: holds LoRA adapters; train it with LoRA (without --full) or merge them first",
                o.name
            );
            let wname = format!("{}.weight", o.base);
            let all = store.f32s(&wname, &o.shape, Init::Matrix)?;
            let cols: usize = o.shape[1..].iter().product();
            let (r0, n) = o.rows.unwrap_or((0, o.shape[0]));
            let w = &all[r0 * cols..(r0 + n) * cols];
            lin.w = tape.param_weight(&wname, w, n, cols)?;
            keys.push(ParamKey {
                name: wname,
                shape: o.shape.clone(),
                rows: o.rows,
                part,
            });
            if lin.b.is_some() {
                let bname = format!("{}.bias", o.base);
                let all = store.f32s(&bname, &o.shape[..1], Init::Small)?;
                lin.b = Some(tape.param_tensor(&bname, &all[r0..r0 + n], 1, n)?);
                keys.push(ParamKey {
                    name: bname,
                    shape: o.shape[..1].to_vec(),
                    rows: o.rows,
                    part,
                });
            }
        }
        Slot::Tensor(st) => {
            if let Some((name, shape, init)) = &st.key {
                let (rows, cols) = tape.shape(&st.t);
                let v = store.f32s(name, shape, *init)?;
                st.t = tape.param_tensor(name, &v, rows, cols)?;
                keys.push(ParamKey {
                    name: name.clone(),
                    shape: shape.clone(),
                    rows: None,
                    part,
                });
            }
        }
        Slot::Table {
            w,
            name,
            rows,
            cols,
        } => {
            let v = store.f32s(&name, &[rows, cols], Init::Matrix)?;
            *w = tape.param_weight(&name, &v, rows, cols)?;
            keys.push(ParamKey {
                name,
                shape: vec![rows, cols],
                rows: None,
                part,
            });
        }
        Slot::Norm(n) => {
            let d = n.dim;
            let wname = format!("{}.weight", n.name);
            let v = store.f32s(&wname, &[d], Init::Norm)?;
            n.w = tape.param_tensor(&wname, &v, 1, d)?;
            keys.push(ParamKey {
                name: wname,
                shape: vec![d],
                rows: None,
                part,
            });
            if n.b.is_some() {
                let bname = format!("{}.bias", n.name);
                let v = store.f32s(&bname, &[d], Init::Small)?;
                n.b = Some(tape.param_tensor(&bname, &v, 1, d)?);
                keys.push(ParamKey {
                    name: bname,
                    shape: vec![d],
                    rows: None,
                    part,
                });
            }
        }
    }
    Ok(())
}

/// peft's `init_lora_weights="gaussian"`: `A ~ N(0, (1/r)²)`, `B = 0`. Factors already in the
/// checkpoint (a base that holds adapters) are kept: training continues from them.
fn insert_fresh_adapters(
    ck: &mut Checkpoint,
    targets: &[(String, usize, usize)],
    r: usize,
    seed: u64,
) -> usize {
    let mut rng = SplitMix64::new(seed ^ 0x10_4A);
    let mut added = 0;
    for (m, out, inp) in targets {
        let a_name = format!("{m}.lora_A.default.weight");
        if ck.store.has(&a_name, false) {
            continue;
        }
        let std = 1.0 / r as f64;
        let a: Vec<f32> = (0..r * inp)
            .map(|_| (normal(&mut rng) * std) as f32)
            .collect();
        let b = vec![0f32; out * r];
        ck.store.insert(
            &a_name,
            crate::DType::F32,
            vec![r, *inp],
            bytemuck::cast_slice(&a).to_vec(),
        );
        ck.store.insert(
            &format!("{m}.lora_B.default.weight"),
            crate::DType::F32,
            vec![*out, r],
            bytemuck::cast_slice(&b).to_vec(),
        );
        added += 1;
    }
    added
}

/// A standard normal draw (Box–Muller).
fn normal(rng: &mut SplitMix64) -> f64 {
    let u1 = ((rng.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    let u2 = ((rng.next_u64() >> 11) as f64) / (1u64 << 53) as f64;
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// One batch as `--dump-batch` writes it and the step consumes it.
pub struct Batch {
    /// `[B][N_img]` RGB HWC `S²·3`, after augmentation.
    pub images: Vec<Vec<Vec<u8>>>,
    pub tactile: Vec<Option<Vec<f32>>>,
    pub proprio_raw: Vec<Vec<f32>>,
    pub proprio: Vec<Vec<f32>>,
    /// `[B][K·A]`, normalised.
    pub targets: Vec<Vec<f32>>,
    pub prompt_ids: Vec<Vec<u32>>,
}

/// What `train` reports.
#[derive(Clone, Debug, Serialize)]
pub struct TrainSummary {
    pub out: String,
    pub backend: String,
    pub episodes: usize,
    pub skipped_episodes: usize,
    pub samples: usize,
    pub steps: u64,
    pub first_loss: f64,
    pub final_loss: f64,
    pub trainable_params: usize,
    pub lora_modules: usize,
    pub samples_per_s: f64,
    pub seconds: f64,
    pub tactile_pairing: Option<data::TactilePairing>,
    pub interrupted: bool,
    pub notes: Vec<String>,
}

/// One row of `train_log.csv`.
#[derive(Clone, Debug, Serialize)]
pub struct LogRow {
    pub step: u64,
    pub loss: f64,
    pub lr: f64,
    pub samples_per_s: f64,
}

/// Set by Ctrl-C: the loop saves a resumable state and stops.
pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// The trainer over backend `B`: the policy on the tape, the trainable parameters' keys, the
/// data and its statistics.
pub struct Trainer<'b, B: Backward>
where
    B::Tensor: Clone,
{
    pub tape: Tape<'b, B>,
    pub policy: Policy<Tape<'b, B>>,
    pub keys: Vec<ParamKey>,
    pub lora_modules: usize,
    pub action_stats: Stats,
    pub proprio_stats: Option<Stats>,
    pub opts: TrainOptions,
    /// The key the statistics are saved under: the base's, else the episodes' task.
    pub unnorm_key: String,
    pub num_samples: usize,
    pub num_episodes: usize,
    prompts: Vec<Vec<u32>>,
    order: Vec<(usize, usize)>,
}

impl<'b, B: Backward> Trainer<'b, B>
where
    B::Tensor: Clone,
{
    /// Prepare the adapters, load the policy on the tape, make the recipe's parameters
    /// trainable. `ds` has been read (and checked) already.
    pub fn new(
        b: &'b B,
        ck: &mut Checkpoint,
        ds: &TrainingSet,
        opts: &TrainOptions,
    ) -> Result<Self> {
        let (action_stats, proprio_stats) = data::statistics(ds, ck.cfg.proprio_dim)?;
        let prompts = ds
            .episodes
            .iter()
            .map(|e| ck.prompt_ids(&e.prompt))
            .collect::<Result<Vec<_>>>()?;
        let mut tr = Self::with_stats(b, ck, opts, action_stats, proprio_stats)?;
        tr.prompts = prompts;
        tr.order = ds.index();
        tr.num_samples = ds.num_samples();
        tr.num_episodes = ds.episodes.len();
        if tr.unnorm_key.is_empty() {
            tr.unnorm_key = ds.episodes[0].task.clone();
        }
        Ok(tr)
    }

    /// The policy on the tape with the recipe's parameters trainable, normalising with the
    /// given statistics; no data attached (batches are then given to [`Trainer::micro_step`]
    /// directly, as the gradient fixtures do).
    pub fn with_stats(
        b: &'b B,
        ck: &mut Checkpoint,
        opts: &TrainOptions,
        action_stats: Stats,
        proprio_stats: Option<Stats>,
    ) -> Result<Self> {
        let cfg = ck.cfg.clone();
        let targets = if opts.full {
            Vec::new()
        } else {
            lora_targets(&cfg, ck, opts.tactile() == TactileTraining::Lora)
        };
        insert_fresh_adapters(ck, &targets, opts.lora_rank, opts.seed);
        let tape = Tape::new(b);
        tape.set_checkpointing(opts.checkpointing);
        let loader = crate::model::layers::Loader {
            no_stacking: true,
            ..crate::model::layers::Loader::new(&tape, &ck.store)
        };
        let mut policy = Policy::build_with(&loader, &cfg)?;
        let mut keys: Vec<ParamKey> = Vec::new();
        let mut lora_modules = 0;
        let store = &ck.store;
        policy.visit_params(&mut |part, slot| {
            let mode = mode_of(part, opts);
            match (slot, mode) {
                (_, Mode::Frozen) => {}
                (Slot::Linear(lin), Mode::Lora) => {
                    if let Some((a, bm, _)) = &mut lin.lora {
                        let name = &lin.origin.name;
                        let (ar, ac) = tape.weight_shape(a);
                        let (br, bc) = tape.weight_shape(bm);
                        for (w, factor, rows, cols) in
                            [(a, "lora_A", ar, ac), (bm, "lora_B", br, bc)]
                        {
                            let key = format!("{name}.{factor}.default.weight");
                            let vals = store.f32s(
                                &key,
                                &[rows, cols],
                                crate::checkpoint::random::Init::Small,
                            )?;
                            *w = tape.param_weight(&key, &vals, rows, cols)?;
                            keys.push(ParamKey {
                                name: key,
                                shape: vec![rows, cols],
                                rows: None,
                                part,
                            });
                        }
                        lora_modules += 1;
                    }
                }
                // Under LoRA everything but the adapters stays frozen.
                (_, Mode::Lora) => {}
                (slot, Mode::Full) => train_fully(&tape, store, part, slot, &mut keys)?,
            }
            Ok(())
        })?;
        ensure!(!keys.is_empty(), "nothing to train: every part is frozen");
        Ok(Trainer {
            tape,
            policy,
            keys,
            lora_modules,
            action_stats,
            proprio_stats,
            opts: opts.clone(),
            unnorm_key: cfg.unnorm_key.clone(),
            num_samples: 0,
            num_episodes: 0,
            prompts: Vec::new(),
            order: Vec::new(),
        })
    }

    pub fn num_params(&self) -> usize {
        self.tape.params().iter().map(|p| p.rows * p.cols).sum()
    }

    /// The samples of micro-batch `m` (counting from 0 over the whole run): with shuffling, a
    /// fresh permutation of all samples per epoch (seeded); without, episode order.
    fn batch_indices(&self, m: u64) -> Vec<(usize, usize)> {
        let n = self.order.len() as u64;
        let b = self.opts.batch as u64;
        (0..b)
            .map(|i| {
                let g = m * b + i;
                let (epoch, j) = (g / n, g % n);
                if self.opts.shuffle {
                    let mut perm: Vec<usize> = (0..n as usize).collect();
                    let mut rng = SplitMix64::new(self.opts.seed ^ (epoch.wrapping_mul(0x9E37)));
                    for k in (1..perm.len()).rev() {
                        let r = rng.below(k as u64 + 1) as usize;
                        perm.swap(k, r);
                    }
                    self.order[perm[j as usize]]
                } else {
                    self.order[j as usize]
                }
            })
            .collect()
    }

    /// Build micro-batch `m`: augmentation draws seeded by the sample's place in the run, so a
    /// resumed run sees what an uninterrupted one would.
    pub fn batch(&self, ds: &TrainingSet, m: u64) -> Result<Batch> {
        let cfg = &self.policy.cfg;
        let (k, size) = (cfg.chunk, cfg.towers[0].img_size);
        let mut bt = Batch {
            images: Vec::new(),
            tactile: Vec::new(),
            proprio_raw: Vec::new(),
            proprio: Vec::new(),
            targets: Vec::new(),
            prompt_ids: Vec::new(),
        };
        for (i, (e, t)) in self.batch_indices(m).into_iter().enumerate() {
            let ep = &ds.episodes[e];
            let mut rng = SplitMix64::new(
                self.opts.seed ^ (m.wrapping_mul(1_000_003) + i as u64).wrapping_mul(0xA5A5),
            );
            let imgs = ep.images[t]
                .iter()
                .map(|img| {
                    if self.opts.image_aug {
                        data::augment(img, size, &AugDraw::sample(&mut rng))
                    } else {
                        img.as_ref().clone()
                    }
                })
                .collect();
            bt.images.push(imgs);
            bt.tactile.push(ep.tactile[t].clone());
            let raw = ep.proprio[t].clone();
            bt.proprio.push(match &self.proprio_stats {
                Some(s) => s.normalize(&raw),
                None => Vec::new(),
            });
            bt.proprio_raw.push(raw);
            let last = ep.actions.len() - 1;
            let mut tgt = Vec::with_capacity(k * cfg.action_dim);
            for j in 0..k {
                tgt.extend(self.action_stats.normalize(&ep.actions[(t + j).min(last)]));
            }
            bt.targets.push(tgt);
            bt.prompt_ids.push(self.prompts[e].clone());
        }
        Ok(bt)
    }

    /// Forward and backward of one micro-batch, each sample's loss scaled by `grad_scale`
    /// (so that the gradients add up to those of the mean over the optimiser step's samples).
    /// Returns the sum of the scaled losses.
    pub fn micro_step(&self, bt: &Batch, grad_scale: f32) -> Result<f64> {
        Ok(self.micro_step_timed(bt, grad_scale, false)?.0)
    }

    /// [`Trainer::micro_step`], also returning the seconds spent in the forwards and in the
    /// backwards (`sync`: wait for the backend at each boundary, so the split is real on a GPU).
    pub fn micro_step_timed(
        &self,
        bt: &Batch,
        grad_scale: f32,
        sync: bool,
    ) -> Result<(f64, f64, f64)> {
        let b = self.tape.b;
        let cfg = &self.policy.cfg;
        let mut total = 0.0;
        let (mut fwd, mut bwd) = (0.0, 0.0);
        for i in 0..bt.images.len() {
            let inp = StepInputs {
                images: bt.images[i].clone(),
                tactile: bt.tactile[i].clone(),
                proprio: None,
                prompt_ids: bt.prompt_ids[i].clone(),
            };
            let prop = (cfg.proprio_dim > 0).then(|| bt.proprio[i].as_slice());
            let t0 = std::time::Instant::now();
            let out = self.policy.forward_chunk(&self.tape, &inp, prop)?;
            let target = b.upload(&bt.targets[i], cfg.chunk, cfg.action_dim)?;
            let l = b.l1_loss(&self.tape.value(&out), &target, grad_scale)?;
            let loss = b.download(&l.loss)?[0] as f64;
            ensure!(
                loss.is_finite(),
                "the loss is not finite at sample {i} (diverged, or a non-finite input)"
            );
            total += loss;
            let t1 = std::time::Instant::now();
            self.tape.backward(&out, l.dpred)?;
            self.tape.clear();
            if sync {
                b.sync()?;
            }
            fwd += (t1 - t0).as_secs_f64();
            bwd += t1.elapsed().as_secs_f64();
        }
        Ok((total, fwd, bwd))
    }

    /// Global-norm clipping (when asked) and one AdamW step of every parameter that has a
    /// gradient (as `torch.optim` skips those without), at step `step` (from 1).
    pub fn optimizer_step(&self, step: u64, lr: f64) -> Result<Option<f32>> {
        let hp = AdamW {
            lr,
            ..AdamW::default()
        };
        self.tape.adamw_step(step, &hp, self.opts.clip_grad)
    }

    /// Every trainable parameter (`grads`: its gradient instead) as `<file stem>/<key>` →
    /// `(shape, f32 values)`, generator halves joined back into their stored tensor.
    pub fn named_values(&self, grads: bool) -> Result<Vec<(String, Vec<usize>, Vec<f32>)>> {
        let b = self.tape.b;
        let ps = self.tape.params();
        let mut out: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
        for (p, key) in ps.iter().zip(&self.keys) {
            let vals = match (grads, &p.grad) {
                (false, _) => b.download(&p.value)?,
                (true, Some(g)) => b.download(g)?,
                (true, None) => vec![0.0; p.rows * p.cols],
            };
            let (stem, file_key) = output::file_of(&key.name);
            let full = format!("{stem}/{file_key}");
            match key.rows {
                None => out.push((full, key.shape.clone(), vals)),
                Some((r0, n)) => {
                    let cols: usize = key.shape[1..].iter().product();
                    let total: usize = key.shape.iter().product();
                    let i = match out.iter().position(|(nm, _, _)| *nm == full) {
                        Some(i) => i,
                        None => {
                            out.push((full, key.shape.clone(), vec![f32::NAN; total]));
                            out.len() - 1
                        }
                    };
                    out[i].2[r0 * cols.max(1)..(r0 + n) * cols.max(1)].copy_from_slice(&vals);
                }
            }
        }
        for (n, _, v) in &out {
            ensure!(
                v.iter().all(|x| !x.is_nan()),
                "{n}: only part of its rows are trained"
            );
        }
        Ok(out)
    }
}

/// Train as `opts` says, on backend `b`, from `ck` and the read dataset `ds`.
pub fn train<B: Backward>(
    b: &B,
    ck: &mut Checkpoint,
    ds: &TrainingSet,
    opts: &TrainOptions,
    progress: &mut dyn FnMut(&LogRow, u64),
) -> Result<TrainSummary>
where
    B::Tensor: Clone,
{
    opts.validate()?;
    let t0 = std::time::Instant::now();
    let mut notes = Vec::new();
    if ds.tactile_pairing == Some(data::TactilePairing::ControlRate) {
        notes.push(
            "the logs hold one tactile frame per control step, not the sensor's stream: each pair's \
             earlier frame is the one logged closest to frame_stride sensor frames before"
                .to_string(),
        );
    }
    let tr = Trainer::new(b, ck, ds, opts)?;
    let mut start = 0u64;
    let _lock = output::lock_out(&opts.out)?;
    if opts.resume {
        start = output::load_state(&tr, &opts.out)?;
        ensure!(
            start < opts.steps,
            "{}: already trained for {start} steps (--steps {})",
            opts.out.display(),
            opts.steps
        );
    }
    output::prepare_dir(ck, &opts.out, opts.resume)?;
    let g = opts.grad_accum as u64;
    let per_step = (opts.batch * opts.grad_accum) as f32;
    let mut log: Vec<LogRow> = if opts.resume {
        output::read_log(&opts.out).unwrap_or_default()
    } else {
        Vec::new()
    };
    let (mut first, mut last) = (f64::NAN, f64::NAN);
    let mut interrupted = false;
    let mut done = start;
    for s in start..opts.steps {
        let ts = std::time::Instant::now();
        let lr = opts.lr_at(s);
        tr.tape.zero_grads();
        let mut loss = 0.0;
        for mb in 0..g {
            let bt = tr.batch(ds, s * g + mb)?;
            if s == 0 && mb == 0 {
                if let Some(f) = &opts.dump_batch {
                    output::dump_batch(&tr, &bt, f)?;
                }
            }
            loss += tr.micro_step(&bt, 1.0 / per_step)?;
        }
        if s == 0 {
            if let Some(f) = &opts.dump_grads {
                output::dump_grads(&tr, f)?;
            }
        }
        tr.optimizer_step(s + 1, lr)?;
        done = s + 1;
        if first.is_nan() {
            first = loss;
        }
        last = loss;
        let row = LogRow {
            step: s + 1,
            loss,
            lr,
            samples_per_s: per_step as f64 / ts.elapsed().as_secs_f64().max(1e-9),
        };
        progress(&row, opts.steps);
        log.push(row);
        if INTERRUPTED.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        if opts.save_every.is_some_and(|n| n > 0 && done % n == 0) && done < opts.steps {
            output::save(&tr, ck, &opts.out, done, &log)?;
        }
    }
    output::save(&tr, ck, &opts.out, done, &log)?;
    let secs = t0.elapsed().as_secs_f64();
    let trained = done - start;
    Ok(TrainSummary {
        out: opts.out.display().to_string(),
        backend: b.describe(),
        episodes: ds.episodes.len(),
        skipped_episodes: ds.skipped.len(),
        samples: ds.num_samples(),
        steps: done,
        first_loss: first,
        final_loss: last,
        trainable_params: tr.num_params(),
        lora_modules: tr.lora_modules,
        samples_per_s: if trained > 0 {
            trained as f64 * per_step as f64 / secs
        } else {
            0.0
        },
        seconds: secs,
        tactile_pairing: ds.tactile_pairing,
        interrupted,
        notes,
    })
}

/// The statistics file's entry for `cfg` as OFT writes it.
pub fn statistics_json(
    action: &Stats,
    proprio: Option<&Stats>,
    ds_samples: usize,
    episodes: usize,
) -> serde_json::Value {
    let mut v = serde_json::json!({
        "action": action,
        "num_transitions": ds_samples,
        "num_trajectories": episodes,
    });
    if let Some(p) = proprio {
        v["proprio"] = serde_json::to_value(p).unwrap();
    }
    v
}

/// A one-line error naming what is wrong with a bad `--data` before anything is loaded.
pub fn read_dataset(
    paths: &[PathBuf],
    cfg: &PolicyConfig,
    include_failures: bool,
) -> Result<TrainingSet> {
    if paths.is_empty() {
        bail!("no episodes: give --data EPISODE_OR_DIR");
    }
    data::load(paths, cfg, include_failures).context("reading the training episodes")
}
