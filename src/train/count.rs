//! What one training step costs, without computing it: [`MemOps`] is a backend that allocates
//! nothing but counts FLOPs (through [`CountOps`]'s formulas for the forward, and the backward
//! ops' own below) and the bytes of every tensor alive, so that running the real training step
//! on a [`super::tape::Tape`] over it gives exact saved-activation, gradient and optimiser
//! memory. `tacfilm bench --train --count-only` reports it.
//!
//! Activation checkpointing per transformer block (`Tape::set_checkpointing`) is measured the
//! same way: the step is run again with it on, so its peak and its extra forward of the blocks
//! are counted as they happen.

use crate::ops::backward::{
    AdamW, AttnGrads, Backward, FilmGrads, L1Loss, LinearGrads, LinearResidualGrads, LinearWants,
    LoraGrads, NormGrads, ResidualGrads,
};
use crate::ops::count::CountOps;
use crate::ops::{Act, AttnParams, HostWeight, Ops, RopeParams};
use anyhow::Result;
use std::cell::{Cell, RefCell};
use std::rc::Rc;

struct Alloc {
    bytes: u64,
    live: Rc<Cell<u64>>,
}

impl Drop for Alloc {
    fn drop(&mut self) {
        self.live.set(self.live.get() - self.bytes);
    }
}

/// A tensor that is only a shape and an allocation's worth of bytes.
#[derive(Clone)]
pub struct MemTensor {
    rows: usize,
    cols: usize,
    _a: Rc<Alloc>,
}

/// One block mark: the live bytes when the block started, and its input's bytes.
#[derive(Clone, Debug)]
pub struct Mark {
    pub what: String,
    pub live: u64,
    pub input: u64,
    /// FLOPs counted so far.
    pub flops: f64,
}

#[derive(Default)]
pub struct MemOps {
    c: CountOps,
    live: Rc<Cell<u64>>,
    peak: Cell<u64>,
    weight_bytes: Cell<u64>,
    pub marks: RefCell<Vec<Mark>>,
}

type S = (usize, usize);

impl MemOps {
    fn alloc(&self, s: S) -> MemTensor {
        let bytes = (s.0 * s.1 * 4) as u64;
        self.live.set(self.live.get() + bytes);
        self.peak.set(self.peak.get().max(self.live.get()));
        MemTensor {
            rows: s.0,
            cols: s.1,
            _a: Rc::new(Alloc {
                bytes,
                live: self.live.clone(),
            }),
        }
    }

    fn add(&self, f: f64) {
        self.c.flops.set(self.c.flops.get() + f);
    }

    pub fn take_flops(&self) -> f64 {
        self.c.take_flops()
    }

    /// Bytes of f32 tensors alive now, and the most alive at once since the last reset.
    pub fn live(&self) -> u64 {
        self.live.get()
    }

    pub fn peak(&self) -> u64 {
        self.peak.get()
    }

    pub fn reset_peak(&self) {
        self.peak.set(self.live.get());
    }

    /// Weight bytes uploaded, in their stored dtypes.
    pub fn weight_bytes(&self) -> u64 {
        self.weight_bytes.get()
    }
}

fn sh(t: &MemTensor) -> S {
    (t.rows, t.cols)
}

impl Ops for MemOps {
    type Tensor = MemTensor;
    type Weight = S;

    fn describe(&self) -> String {
        "memory and flop counter".into()
    }
    fn upload(&self, data: &[f32], rows: usize, cols: usize) -> Result<MemTensor> {
        anyhow::ensure!(data.len() == rows * cols, "upload: shape mismatch");
        Ok(self.alloc((rows, cols)))
    }
    fn download(&self, t: &MemTensor) -> Result<Vec<f32>> {
        // A positive loss, never NaN, so the training loop's checks pass.
        Ok(vec![0.5; t.rows * t.cols])
    }
    fn shape(&self, t: &MemTensor) -> (usize, usize) {
        sh(t)
    }
    fn upload_weight(&self, w: &HostWeight<'_>) -> Result<S> {
        self.weight_bytes
            .set(self.weight_bytes.get() + (w.rows * w.cols * w.dtype.size_bytes()) as u64);
        Ok((w.rows, w.cols))
    }
    fn weight_shape(&self, w: &S) -> (usize, usize) {
        *w
    }
    fn mark(&self, what: &str, x: &MemTensor) {
        self.marks.borrow_mut().push(Mark {
            what: what.to_string(),
            live: self.live.get(),
            input: (x.rows * x.cols * 4) as u64,
            flops: self.c.flops.get(),
        });
    }
    fn linear(&self, x: &MemTensor, w: &S, b: Option<&MemTensor>, a: Act) -> Result<MemTensor> {
        let bs = b.map(sh);
        Ok(self.alloc(self.c.linear(&sh(x), w, bs.as_ref(), a)?))
    }
    fn lora_linear(
        &self,
        x: &MemTensor,
        w: &S,
        b: Option<&MemTensor>,
        a: &S,
        bm: &S,
        s: f32,
    ) -> Result<MemTensor> {
        let bs = b.map(sh);
        Ok(self.alloc(self.c.lora_linear(&sh(x), w, bs.as_ref(), a, bm, s)?))
    }
    fn patch_embed(
        &self,
        img: &MemTensor,
        h: usize,
        wd: usize,
        p: usize,
        w: &S,
        b: &MemTensor,
    ) -> Result<MemTensor> {
        Ok(self.alloc(self.c.patch_embed(&sh(img), h, wd, p, w, &sh(b))?))
    }
    fn layernorm(&self, x: &MemTensor, w: &MemTensor, b: &MemTensor, e: f32) -> Result<MemTensor> {
        Ok(self.alloc(self.c.layernorm(&sh(x), &sh(w), &sh(b), e)?))
    }
    fn layernorm_film(
        &self,
        x: &MemTensor,
        w: &MemTensor,
        b: &MemTensor,
        g: &MemTensor,
        be: &MemTensor,
        e: f32,
    ) -> Result<MemTensor> {
        Ok(self.alloc(
            self.c
                .layernorm_film(&sh(x), &sh(w), &sh(b), &sh(g), &sh(be), e)?,
        ))
    }
    fn rmsnorm(&self, x: &MemTensor, w: &MemTensor, e: f32) -> Result<MemTensor> {
        Ok(self.alloc(self.c.rmsnorm(&sh(x), &sh(w), e)?))
    }
    fn attention(
        &self,
        q: &MemTensor,
        k: &MemTensor,
        v: &MemTensor,
        p: &AttnParams,
    ) -> Result<MemTensor> {
        Ok(self.alloc(self.c.attention(&sh(q), &sh(k), &sh(v), p)?))
    }
    fn rope(&self, x: &MemTensor, p: &RopeParams) -> Result<MemTensor> {
        Ok(self.alloc(self.c.rope(&sh(x), p)?))
    }
    fn activation(&self, x: &MemTensor, a: Act) -> Result<MemTensor> {
        Ok(self.alloc(self.c.activation(&sh(x), a)?))
    }
    fn silu_mul(&self, gu: &MemTensor) -> Result<MemTensor> {
        Ok(self.alloc(self.c.silu_mul(&sh(gu))?))
    }
    fn residual(&self, x: &MemTensor, y: &MemTensor, s: Option<&MemTensor>) -> Result<MemTensor> {
        let ss = s.map(sh);
        Ok(self.alloc(self.c.residual(&sh(x), &sh(y), ss.as_ref())?))
    }
    fn film(&self, x: &MemTensor, g: &MemTensor, b: &MemTensor) -> Result<MemTensor> {
        Ok(self.alloc(self.c.film(&sh(x), &sh(g), &sh(b))?))
    }
    fn mean_tokens(&self, x: &MemTensor) -> Result<MemTensor> {
        Ok(self.alloc(self.c.mean_tokens(&sh(x))?))
    }
    fn concat_tokens(&self, parts: &[&MemTensor]) -> Result<MemTensor> {
        let s: Vec<S> = parts.iter().map(|p| sh(p)).collect();
        let r: Vec<&S> = s.iter().collect();
        Ok(self.alloc(self.c.concat_tokens(&r)?))
    }
    fn concat_channels(&self, parts: &[&MemTensor]) -> Result<MemTensor> {
        let s: Vec<S> = parts.iter().map(|p| sh(p)).collect();
        let r: Vec<&S> = s.iter().collect();
        Ok(self.alloc(self.c.concat_channels(&r)?))
    }
    fn reshape(&self, x: &MemTensor, rows: usize, cols: usize) -> Result<MemTensor> {
        self.c.reshape(&sh(x), rows, cols)?;
        // A view: shares the allocation.
        Ok(MemTensor {
            rows,
            cols,
            _a: x._a.clone(),
        })
    }
    fn slice_tokens(&self, x: &MemTensor, start: usize, len: usize) -> Result<MemTensor> {
        Ok(self.alloc(self.c.slice_tokens(&sh(x), start, len)?))
    }
    fn gather_rows(&self, table: &S, ids: &[u32]) -> Result<MemTensor> {
        Ok(self.alloc(self.c.gather_rows(table, ids)?))
    }
}

impl Backward for MemOps {
    fn weight_from_tensor(&self, t: &MemTensor) -> Result<S> {
        Ok(sh(t))
    }
    fn accumulate(&self, acc: &mut MemTensor, g: &MemTensor) -> Result<()> {
        self.add((g.rows * g.cols) as f64);
        let _ = acc;
        Ok(())
    }
    fn scale_in_place(&self, t: &mut MemTensor, _s: f32) -> Result<()> {
        self.add((t.rows * t.cols) as f64);
        Ok(())
    }
    fn sum_squares(&self, grads: &[&MemTensor]) -> Result<f64> {
        self.add(grads.iter().map(|g| 2 * g.rows * g.cols).sum::<usize>() as f64);
        Ok(1.0)
    }
    fn adamw(
        &self,
        p: &mut MemTensor,
        _g: &MemTensor,
        _m: &mut MemTensor,
        _v: &mut MemTensor,
        _step: u64,
        _hp: &AdamW,
    ) -> Result<()> {
        self.add(12.0 * (p.rows * p.cols) as f64);
        Ok(())
    }
    fn l1_loss(&self, pred: &MemTensor, _t: &MemTensor, _s: f32) -> Result<L1Loss<MemTensor>> {
        self.add(3.0 * (pred.rows * pred.cols) as f64);
        Ok(L1Loss {
            loss: self.alloc((1, 1)),
            dpred: self.alloc(sh(pred)),
        })
    }
    fn linear_backward(
        &self,
        x: &MemTensor,
        w: &S,
        dy: &MemTensor,
        want: LinearWants,
    ) -> Result<LinearGrads<MemTensor>> {
        let f = 2.0 * (x.rows * x.cols * w.0) as f64;
        self.add(f * (want.dx as u8 + want.dw as u8) as f64);
        Ok(LinearGrads {
            dx: want.dx.then(|| self.alloc(sh(x))),
            dw: want.dw.then(|| self.alloc(*w)),
            db: want.db.then(|| self.alloc((1, dy.cols))),
        })
    }
    fn lora_linear_backward(
        &self,
        x: &MemTensor,
        w: &S,
        a: &S,
        bm: &S,
        _s: f32,
        dy: &MemTensor,
        want_dx: bool,
        want_dbias: bool,
    ) -> Result<LoraGrads<MemTensor>> {
        let (m, r) = (x.rows as f64, a.0 as f64);
        // t = x·Aᵀ, u = dy·B, dB, dA, and dx's two products.
        let mut f = 2.0 * m * r * (2.0 * x.cols as f64 + 2.0 * w.0 as f64);
        if want_dx {
            f += 2.0 * m * (x.cols * w.0) as f64 + 2.0 * m * r * x.cols as f64;
        }
        self.add(f);
        Ok(LoraGrads {
            dx: want_dx.then(|| self.alloc(sh(x))),
            da: self.alloc(*a),
            db_lora: self.alloc(*bm),
            dbias: want_dbias.then(|| self.alloc((1, dy.cols))),
        })
    }
    fn linear_residual_backward(
        &self,
        x: &MemTensor,
        w: &S,
        _b: Option<&MemTensor>,
        scale: Option<&MemTensor>,
        dy: &MemTensor,
        want: LinearWants,
        want_dscale: bool,
    ) -> Result<LinearResidualGrads<MemTensor>> {
        let r = self.linear_backward(x, w, dy, want)?;
        if want_dscale {
            self.add(2.0 * (x.rows * x.cols * w.0) as f64);
        }
        Ok(LinearResidualGrads {
            dx: r.dx,
            dw: r.dw,
            db: r.db,
            dscale: (want_dscale && scale.is_some()).then(|| self.alloc((1, dy.cols))),
        })
    }
    fn patch_embed_backward(
        &self,
        _img: &MemTensor,
        _h: usize,
        _w: usize,
        _p: usize,
        w: &S,
        dy: &MemTensor,
    ) -> Result<(MemTensor, MemTensor)> {
        self.add(2.0 * (dy.rows * w.0 * w.1) as f64);
        Ok((self.alloc(*w), self.alloc((1, w.0))))
    }
    fn layernorm_backward(
        &self,
        x: &MemTensor,
        w: &MemTensor,
        _e: f32,
        _dy: &MemTensor,
        want: bool,
    ) -> Result<NormGrads<MemTensor>> {
        self.add(12.0 * (x.rows * x.cols) as f64);
        Ok(NormGrads {
            dx: self.alloc(sh(x)),
            dw: want.then(|| self.alloc(sh(w))),
            db: want.then(|| self.alloc(sh(w))),
            dgamma: None,
            dbeta: None,
        })
    }
    fn layernorm_film_backward(
        &self,
        x: &MemTensor,
        w: &MemTensor,
        _b: &MemTensor,
        _g: &MemTensor,
        _e: f32,
        _dy: &MemTensor,
        want: bool,
    ) -> Result<NormGrads<MemTensor>> {
        self.add(16.0 * (x.rows * x.cols) as f64);
        Ok(NormGrads {
            dx: self.alloc(sh(x)),
            dw: want.then(|| self.alloc(sh(w))),
            db: want.then(|| self.alloc(sh(w))),
            dgamma: Some(self.alloc(sh(w))),
            dbeta: Some(self.alloc(sh(w))),
        })
    }
    fn rmsnorm_backward(
        &self,
        x: &MemTensor,
        w: &MemTensor,
        _e: f32,
        _dy: &MemTensor,
        want: bool,
    ) -> Result<NormGrads<MemTensor>> {
        self.add(8.0 * (x.rows * x.cols) as f64);
        Ok(NormGrads {
            dx: self.alloc(sh(x)),
            dw: want.then(|| self.alloc(sh(w))),
            db: None,
            dgamma: None,
            dbeta: None,
        })
    }
    fn attention_with_stats(
        &self,
        q: &MemTensor,
        k: &MemTensor,
        v: &MemTensor,
        p: &AttnParams,
    ) -> Result<(MemTensor, MemTensor)> {
        let o = self.attention(q, k, v, p)?;
        Ok((o, self.alloc((q.rows, 2 * p.num_heads))))
    }
    fn attention_backward(
        &self,
        q: &MemTensor,
        k: &MemTensor,
        v: &MemTensor,
        _out: &MemTensor,
        _stats: &MemTensor,
        _dout: &MemTensor,
        p: &AttnParams,
    ) -> Result<AttnGrads<MemTensor>> {
        // Scores recomputed (2·hd), dO·Vᵀ, dQ, dK, dV (2·hd each), the softmax's (≈6).
        let scores = (q.rows * k.rows * p.num_heads) as f64;
        self.add(scores * (10.0 * p.head_dim as f64 + 6.0));
        let kv = p.num_kv_heads.max(1) * p.head_dim;
        Ok(AttnGrads {
            dq: self.alloc((q.rows, p.num_heads * p.head_dim)),
            dk: self.alloc((k.rows, kv)),
            dv: self.alloc((v.rows, kv)),
        })
    }
    fn rope_backward(&self, dy: &MemTensor, p: &RopeParams) -> Result<MemTensor> {
        Ok(self.alloc(self.c.rope(&sh(dy), p)?))
    }
    fn activation_backward(&self, x: &MemTensor, _a: Act, _dy: &MemTensor) -> Result<MemTensor> {
        self.add(10.0 * (x.rows * x.cols) as f64);
        Ok(self.alloc(sh(x)))
    }
    fn silu_mul_backward(&self, gu: &MemTensor, _dy: &MemTensor) -> Result<MemTensor> {
        self.add(8.0 * (gu.rows * gu.cols) as f64);
        Ok(self.alloc(sh(gu)))
    }
    fn residual_backward(
        &self,
        y: &MemTensor,
        scale: Option<&MemTensor>,
        dout: &MemTensor,
        want: bool,
    ) -> Result<ResidualGrads<MemTensor>> {
        self.add(2.0 * (dout.rows * dout.cols) as f64);
        Ok(ResidualGrads {
            dy: self.alloc(sh(dout)),
            dscale: (want && scale.is_some()).then(|| self.alloc((1, y.cols))),
        })
    }
    fn film_backward(
        &self,
        x: &MemTensor,
        g: &MemTensor,
        _dout: &MemTensor,
    ) -> Result<FilmGrads<MemTensor>> {
        self.add(4.0 * (x.rows * x.cols) as f64);
        Ok(FilmGrads {
            dx: self.alloc(sh(x)),
            dgamma: self.alloc(sh(g)),
            dbeta: self.alloc(sh(g)),
        })
    }
    fn mean_tokens_backward(&self, dy: &MemTensor, rows: usize) -> Result<MemTensor> {
        Ok(self.alloc((rows, dy.cols)))
    }
    fn concat_tokens_backward(&self, dy: &MemTensor, rows: &[usize]) -> Result<Vec<MemTensor>> {
        Ok(rows.iter().map(|&r| self.alloc((r, dy.cols))).collect())
    }
    fn concat_channels_backward(&self, dy: &MemTensor, cols: &[usize]) -> Result<Vec<MemTensor>> {
        Ok(cols.iter().map(|&c| self.alloc((dy.rows, c))).collect())
    }
    fn slice_tokens_backward(
        &self,
        dy: &MemTensor,
        rows: usize,
        _start: usize,
    ) -> Result<MemTensor> {
        Ok(self.alloc((rows, dy.cols)))
    }
    fn gather_rows_backward(
        &self,
        dy: &MemTensor,
        _ids: &[u32],
        table_rows: usize,
    ) -> Result<MemTensor> {
        Ok(self.alloc((table_rows, dy.cols)))
    }
}

/// One training step's cost at a batch size (`tacfilm bench --train --count-only`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainCount {
    pub batch: usize,
    /// Forward, backward and AdamW of one optimiser step.
    pub flops: f64,
    /// With activation checkpointing: one more forward of every block.
    pub flops_checkpointed: f64,
    pub trainable_params: u64,
    /// Frozen (and LoRA-base) weights in their stored dtype, shared with inference.
    pub weight_bytes: u64,
    /// Trainable values and AdamW's two moments, f32.
    pub trainable_state_bytes: u64,
    /// The most activation and gradient bytes alive at once during a sample's forward and
    /// backward (samples run one at a time, their gradients accumulated, so this does not
    /// grow with the batch).
    pub activation_bytes: u64,
    pub activation_bytes_checkpointed: u64,
    pub total_bytes: u64,
    pub total_bytes_checkpointed: u64,
}

/// Count one optimiser step of `opts`' recipe on `cfg` at `batch`, without weights or data.
pub fn count_train_step(
    cfg: &crate::checkpoint::config::PolicyConfig,
    batch: usize,
    opts: &super::TrainOptions,
) -> Result<TrainCount> {
    use super::Trainer;
    let mem = MemOps::default();
    let mut ck = crate::load::Checkpoint {
        cfg: cfg.clone(),
        store: crate::checkpoint::WeightStore::shapes_only(crate::DType::BF16),
        tokenizer: None,
        files: None,
        merge_lora: false,
        preset: Some(("count".into(), 0)),
    };
    let proprio = (cfg.proprio_dim > 0).then(|| unit_stats(cfg.proprio_dim));
    let tr = Trainer::with_stats(&mem, &mut ck, opts, unit_stats(cfg.action_dim), proprio)?;
    let params: u64 = tr
        .tape
        .params()
        .iter()
        .map(|p| (p.rows * p.cols) as u64)
        .sum();
    let live0 = mem.live();
    let one = |n: usize| stand_in_batch(cfg, n, 0.0);
    // One sample first: its peak and its block marks.
    tr.tape.zero_grads();
    mem.reset_peak();
    mem.marks.borrow_mut().clear();
    let f0 = mem.take_flops();
    let _ = f0;
    tr.micro_step(&one(1), 1.0)?;
    let grads: u64 = tr
        .tape
        .params()
        .iter()
        .filter(|p| p.grad.is_some())
        .map(|p| (p.rows * p.cols * 4) as u64)
        .sum();
    let act = mem.peak().saturating_sub(live0);
    // The same sample with activation checkpointing on: measured, not estimated.
    tr.tape.zero_grads();
    tr.tape.set_checkpointing(true);
    mem.take_flops();
    mem.reset_peak();
    tr.micro_step(&one(1), 1.0)?;
    let act_ckpt = mem.peak().saturating_sub(live0);
    let ckpt_flops_one = mem.take_flops();
    tr.tape.set_checkpointing(false);
    tr.tape.zero_grads();
    mem.take_flops();
    tr.micro_step(&one(1), 1.0)?;
    let block_flops = ckpt_flops_one - mem.take_flops();
    // The whole step at `batch`: FLOPs.
    mem.take_flops();
    tr.tape.zero_grads();
    tr.micro_step(&one(batch), 1.0 / batch as f32)?;
    tr.optimizer_step(1, opts.lr)?;
    let flops = mem.take_flops();
    let state = params * 12;
    let weights = mem.weight_bytes();
    let _ = grads;
    Ok(TrainCount {
        batch,
        flops,
        flops_checkpointed: flops + block_flops * batch as f64,
        trainable_params: params,
        weight_bytes: weights,
        trainable_state_bytes: state,
        activation_bytes: act,
        activation_bytes_checkpointed: act_ckpt,
        total_bytes: weights + state + act,
        total_bytes_checkpointed: weights + state + act_ckpt,
    })
}

/// One timed training step (`tacfilm bench --train`): medians over `reps` of the forwards, the
/// backwards and the optimiser step of a batch of stand-in samples, on random weights.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainTiming {
    pub backend: String,
    pub batch: usize,
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub optimizer_ms: f64,
    pub step_ms: f64,
    pub samples_per_s: f64,
    pub trainable_params: u64,
    /// Minor page faults per timed step (the untimed first step excluded): each one is a page
    /// of a fresh buffer touched for the first time, so this counts what an allocation plan
    /// would save. Process-wide, as `getrusage` counts them.
    pub minor_faults_per_step: f64,
    /// The process's peak resident set after the timed steps.
    pub peak_rss_bytes: u64,
}

/// [`time_train_step_with`] at the default recipe's LoRA rank, 32.
pub fn time_train_step<B: Backward>(
    b: &B,
    cfg: &crate::checkpoint::config::PolicyConfig,
    batch: usize,
    reps: usize,
) -> Result<TrainTiming>
where
    B::Tensor: Clone,
{
    time_train_step_with(b, cfg, batch, reps, 32)
}

/// One untimed and `reps` timed training steps of `batch` stand-in samples on random weights,
/// LoRA rank `lora_rank` on every linear layer.
pub fn time_train_step_with<B: Backward>(
    b: &B,
    cfg: &crate::checkpoint::config::PolicyConfig,
    batch: usize,
    reps: usize,
    lora_rank: usize,
) -> Result<TrainTiming>
where
    B::Tensor: Clone,
{
    use super::{TrainOptions, Trainer};
    let mut ck = crate::load::Checkpoint::random_config(cfg, 0x7AC);
    let proprio = (cfg.proprio_dim > 0).then(|| unit_stats(cfg.proprio_dim));
    let opts = TrainOptions {
        batch,
        lora_rank,
        ..TrainOptions::default()
    };
    let tr = Trainer::with_stats(b, &mut ck, &opts, unit_stats(cfg.action_dim), proprio)?;
    let bt = stand_in_batch(cfg, batch, 0.1);
    let mut rows = Vec::new();
    let mut faults_after_warmup = 0;
    // One untimed step: pipelines compiled, buffers pooled.
    for rep in 0..reps + 1 {
        if rep == 1 {
            faults_after_warmup = crate::cpu::profile::process_usage().minor_faults;
        }
        tr.tape.zero_grads();
        let (_, f, bw) = tr.micro_step_timed(&bt, 1.0 / batch as f32, true)?;
        let t = std::time::Instant::now();
        tr.optimizer_step(rep as u64 + 1, opts.lr)?;
        b.sync()?;
        let o = t.elapsed().as_secs_f64();
        if rep > 0 {
            rows.push((f, bw, o));
        }
    }
    let med = |k: fn(&(f64, f64, f64)) -> f64| {
        let mut v: Vec<f64> = rows.iter().map(k).collect();
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2] * 1e3
    };
    let usage = crate::cpu::profile::process_usage();
    let (f, bw, o) = (med(|r| r.0), med(|r| r.1), med(|r| r.2));
    let params = tr
        .tape
        .params()
        .iter()
        .map(|p| (p.rows * p.cols) as u64)
        .sum();
    Ok(TrainTiming {
        backend: b.describe(),
        batch,
        forward_ms: f,
        backward_ms: bw,
        optimizer_ms: o,
        step_ms: f + bw + o,
        samples_per_s: batch as f64 / ((f + bw + o) / 1e3),
        trainable_params: params,
        minor_faults_per_step: (usage.minor_faults - faults_after_warmup) as f64
            / reps.max(1) as f64,
        peak_rss_bytes: usage.peak_rss_bytes,
    })
}

/// Statistics that leave values in [−1, 1] as they are (the counted and timed steps have no
/// dataset).
fn unit_stats(d: usize) -> super::data::Stats {
    super::data::Stats {
        mean: vec![0.0; d],
        std: vec![1.0; d],
        max: vec![1.0; d],
        min: vec![-1.0; d],
        q01: vec![-1.0; d],
        q99: vec![1.0; d],
        mask: vec![true; d],
    }
}

/// `n` copies of `cfg`'s stand-in step inputs, every target `target`.
fn stand_in_batch(
    cfg: &crate::checkpoint::config::PolicyConfig,
    n: usize,
    target: f32,
) -> super::Batch {
    let inp = crate::model::StepInputs::stand_in(cfg);
    super::Batch {
        images: vec![inp.images.clone(); n],
        tactile: vec![inp.tactile.clone(); n],
        proprio_raw: vec![vec![0.0; cfg.proprio_dim]; n],
        proprio: vec![vec![0.0; cfg.proprio_dim]; n],
        targets: vec![vec![target; cfg.chunk * cfg.action_dim]; n],
        prompt_ids: vec![inp.prompt_ids.clone(); n],
    }
}
