//! Reverse-mode differentiation of the policy, over any [`Backward`] backend.
//!
//! [`Tape`] is itself an [`Ops`] backend: the model code runs on it unchanged (the same
//! `Policy` the runtime steps), and every op whose inputs need a gradient is recorded with
//! what its backward reads. [`Tape::backward`] then walks the record in reverse, calling the
//! backend's [`Backward`] ops, and adds each trainable parameter's gradient to its slot.
//!
//! Tensors that need no gradient (frozen weights, the image planes, everything computed only
//! from them) are not recorded: a frozen tower's first layers cost no saved activations.
//! Trainable parameters live in the tape ([`Tape::param_tensor`], [`Tape::param_weight`]), so
//! the model keeps handles and an optimiser step updates them in one place.

use crate::ops::backward::{AdamW, Backward, LinearWants};
use crate::ops::{Act, AttnParams, HostWeight, Ops, RopeParams};
use anyhow::{bail, ensure, Result};
use std::cell::{Cell, RefCell};
use std::rc::Rc;

/// Where a tape tensor's value comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Src {
    /// Needs no gradient.
    Const,
    /// Trainable parameter `i` (its value is the tape's current one).
    Param(usize),
    /// Output of recorded op `i`.
    Node(usize),
}

/// A tensor on the tape: its value and where it came from.
pub struct TapeTensor<B: Backward> {
    src: Src,
    val: Rc<B::Tensor>,
}

impl<B: Backward> Clone for TapeTensor<B> {
    fn clone(&self) -> Self {
        TapeTensor {
            src: self.src,
            val: self.val.clone(),
        }
    }
}

/// A weight matrix on the tape: frozen (the backend's weight, read in its stored dtype) or a
/// trainable parameter.
pub struct TapeWeight<B: Backward> {
    param: Option<usize>,
    w: Rc<B::Weight>,
    rows: usize,
    cols: usize,
}

impl<B: Backward> Clone for TapeWeight<B> {
    fn clone(&self) -> Self {
        TapeWeight {
            param: self.param,
            w: self.w.clone(),
            rows: self.rows,
            cols: self.cols,
        }
    }
}

/// One trainable parameter: its f32 value (the optimiser's master copy), the weight the
/// forward reads for a matrix, the gradient accumulated since the last step, AdamW's moments.
pub struct Param<B: Backward> {
    /// Where it is saved: see `crate::train::names`.
    pub name: String,
    pub rows: usize,
    pub cols: usize,
    /// Shared with the record of the forward that read it; an update writes through
    /// `Rc::make_mut` once the record is gone, so no copy is made.
    pub value: Rc<B::Tensor>,
    /// For matrices: `weight_from_tensor(value)`, rebuilt after each update.
    weight: Option<Rc<B::Weight>>,
    pub grad: Option<B::Tensor>,
    pub m: Option<B::Tensor>,
    pub v: Option<B::Tensor>,
}

/// What a recorded op's backward needs.
enum Saved<B: Backward> {
    Linear {
        x: TapeTensor<B>,
        w: TapeWeight<B>,
        b: Option<TapeTensor<B>>,
        act: Act,
        /// The pre-activation output, when `act` is not `None`.
        pre: Option<Rc<B::Tensor>>,
    },
    Lora {
        x: TapeTensor<B>,
        w: TapeWeight<B>,
        bias: Option<TapeTensor<B>>,
        a: TapeWeight<B>,
        bm: TapeWeight<B>,
        scale: f32,
    },
    LinearResidual {
        x: TapeTensor<B>,
        w: TapeWeight<B>,
        b: Option<TapeTensor<B>>,
        res: TapeTensor<B>,
        scale: Option<TapeTensor<B>>,
    },
    PatchEmbed {
        img: TapeTensor<B>,
        height: usize,
        width: usize,
        patch: usize,
        w: TapeWeight<B>,
        b: TapeTensor<B>,
    },
    LayerNorm {
        x: TapeTensor<B>,
        w: TapeTensor<B>,
        b: TapeTensor<B>,
        film: Option<(TapeTensor<B>, TapeTensor<B>)>,
        eps: f32,
    },
    RmsNorm {
        x: TapeTensor<B>,
        w: TapeTensor<B>,
        eps: f32,
    },
    Attention {
        q: TapeTensor<B>,
        k: TapeTensor<B>,
        v: TapeTensor<B>,
        out: Rc<B::Tensor>,
        stats: Rc<B::Tensor>,
        p: AttnParams,
    },
    Rope {
        x: TapeTensor<B>,
        p: RopeParams,
    },
    Activation {
        x: TapeTensor<B>,
        act: Act,
    },
    SiluMul {
        gu: TapeTensor<B>,
    },
    Residual {
        x: TapeTensor<B>,
        y: TapeTensor<B>,
        scale: Option<TapeTensor<B>>,
    },
    Film {
        x: TapeTensor<B>,
        gamma: TapeTensor<B>,
        beta: TapeTensor<B>,
    },
    MeanTokens {
        x: TapeTensor<B>,
        rows: usize,
    },
    ConcatTokens {
        parts: Vec<TapeTensor<B>>,
        rows: Vec<usize>,
    },
    ConcatChannels {
        parts: Vec<TapeTensor<B>>,
        cols: Vec<usize>,
    },
    Reshape {
        x: TapeTensor<B>,
        rows: usize,
        cols: usize,
        /// The output's shape (what a checkpointed block's replay reshapes to).
        out: (usize, usize),
    },
    SliceTokens {
        x: TapeTensor<B>,
        rows: usize,
        start: usize,
        len: usize,
    },
    GatherRows {
        table: TapeWeight<B>,
        ids: Vec<u32>,
    },
}

/// The record of one forward and the trainable parameters.
pub struct Tape<'b, B: Backward> {
    pub b: &'b B,
    nodes: RefCell<Vec<Option<Saved<B>>>>,
    params: RefCell<Vec<Param<B>>>,
    /// Off: nothing is recorded (an evaluation forward on the training weights).
    recording: Cell<bool>,
    /// Activation checkpointing per transformer block (see [`Tape::set_checkpointing`]).
    checkpointing: Cell<bool>,
    /// The first node of the block being recorded.
    open_segment: Cell<Option<usize>>,
    /// Closed blocks `[start, end)` whose internal values were dropped, not yet recomputed.
    segments: RefCell<Vec<(usize, usize)>>,
    /// What a dropped value is replaced by.
    placeholder: RefCell<Option<Rc<B::Tensor>>>,
}

impl<'b, B: Backward> Tape<'b, B>
where
    B::Tensor: Clone,
{
    pub fn new(b: &'b B) -> Self {
        Tape {
            b,
            nodes: RefCell::new(Vec::new()),
            params: RefCell::new(Vec::new()),
            recording: Cell::new(true),
            checkpointing: Cell::new(false),
            open_segment: Cell::new(None),
            segments: RefCell::new(Vec::new()),
            placeholder: RefCell::new(None),
        }
    }

    /// Activation checkpointing per transformer block: during the forward each block (between
    /// the model's block marks, [`Ops::mark`]) keeps only what enters it from outside (its
    /// input, the FiLM parameters, the weights); its internal values are dropped and
    /// recomputed, bit for bit, when the backward reaches the block.
    pub fn set_checkpointing(&self, on: bool) {
        self.checkpointing.set(on);
    }

    /// Record (the default) or not.
    pub fn set_recording(&self, on: bool) {
        self.recording.set(on);
    }

    /// Drop the record of the last forward (its saved activations).
    pub fn clear(&self) {
        self.nodes.borrow_mut().clear();
        self.segments.borrow_mut().clear();
        self.open_segment.set(None);
    }

    /// A new trainable `[rows, cols]` tensor (a bias, a norm's weight, LayerScale).
    pub fn param_tensor(
        &self,
        name: &str,
        data: &[f32],
        rows: usize,
        cols: usize,
    ) -> Result<TapeTensor<B>> {
        let value = Rc::new(self.b.upload(data, rows, cols)?);
        let val = value.clone();
        let i = self.push_param(name, rows, cols, value, None);
        Ok(TapeTensor {
            src: Src::Param(i),
            val,
        })
    }

    /// A new trainable `[rows, cols]` matrix (a `Linear`'s weight, a LoRA factor), kept in f32.
    pub fn param_weight(
        &self,
        name: &str,
        data: &[f32],
        rows: usize,
        cols: usize,
    ) -> Result<TapeWeight<B>> {
        let value = Rc::new(self.b.upload(data, rows, cols)?);
        let w = Rc::new(self.b.weight_from_tensor(&value)?);
        let i = self.push_param(name, rows, cols, value, Some(w.clone()));
        Ok(TapeWeight {
            param: Some(i),
            w,
            rows,
            cols,
        })
    }

    fn push_param(
        &self,
        name: &str,
        rows: usize,
        cols: usize,
        value: Rc<B::Tensor>,
        weight: Option<Rc<B::Weight>>,
    ) -> usize {
        let mut ps = self.params.borrow_mut();
        ps.push(Param {
            name: name.to_string(),
            rows,
            cols,
            value,
            weight,
            grad: None,
            m: None,
            v: None,
        });
        ps.len() - 1
    }

    /// The trainable parameters (names, values, gradients, moments).
    pub fn params(&self) -> std::cell::Ref<'_, Vec<Param<B>>> {
        self.params.borrow()
    }

    pub fn params_mut(&self) -> std::cell::RefMut<'_, Vec<Param<B>>> {
        self.params.borrow_mut()
    }

    /// After `value` changed (an optimiser step, a resumed state): rebuild the matrices'
    /// weights.
    pub fn refresh_weights(&self) -> Result<()> {
        let mut ps = self.params.borrow_mut();
        for p in ps.iter_mut() {
            if p.weight.is_some() {
                p.weight = Some(Rc::new(self.b.weight_from_tensor(&p.value)?));
            }
        }
        Ok(())
    }

    /// Global-norm clipping to `clip` (when given) and one AdamW step (`hp`) at step `step`
    /// (from 1) of every parameter that has a gradient (as `torch.optim` skips those without),
    /// its moments made on first use; then the matrices' weights are rebuilt. Returns the
    /// gradients' global norm before clipping, when clipping.
    pub fn adamw_step(&self, step: u64, hp: &AdamW, clip: Option<f32>) -> Result<Option<f32>> {
        let b = self.b;
        let mut norm = None;
        let mut ps = self.params.borrow_mut();
        if let Some(max) = clip {
            let mut grads: Vec<&mut B::Tensor> =
                ps.iter_mut().filter_map(|p| p.grad.as_mut()).collect();
            norm = Some(b.clip_grad_norm(&mut grads, max)?);
        }
        for p in ps.iter_mut() {
            let Some(g) = &p.grad else { continue };
            if p.m.is_none() {
                p.m = Some(b.zeros(p.rows, p.cols)?);
                p.v = Some(b.zeros(p.rows, p.cols)?);
            }
            let (m, v) = (p.m.as_mut().unwrap(), p.v.as_mut().unwrap());
            b.adamw(Rc::make_mut(&mut p.value), g, m, v, step, hp)?;
        }
        drop(ps);
        self.refresh_weights()?;
        Ok(norm)
    }

    /// Drop every accumulated gradient (before a new optimiser step's micro-batches).
    pub fn zero_grads(&self) {
        for p in self.params.borrow_mut().iter_mut() {
            p.grad = None;
        }
    }

    // ---- value lookup ----------------------------------------------------------------------

    /// A tape tensor's current value on the backend.
    pub fn value(&self, t: &TapeTensor<B>) -> Rc<B::Tensor> {
        self.val(t)
    }

    fn val(&self, t: &TapeTensor<B>) -> Rc<B::Tensor> {
        match t.src {
            // A parameter's handle may be older than the last update: read the tape's value.
            Src::Param(i) => self.params.borrow()[i].value.clone(),
            _ => t.val.clone(),
        }
    }

    fn wval(&self, w: &TapeWeight<B>) -> Rc<B::Weight> {
        match w.param {
            Some(i) => self.params.borrow()[i]
                .weight
                .clone()
                .expect("a matrix parameter has a weight"),
            None => w.w.clone(),
        }
    }

    fn needs(&self, t: &TapeTensor<B>) -> bool {
        t.src != Src::Const
    }

    fn record(&self, out: B::Tensor, saved: Saved<B>) -> TapeTensor<B> {
        let mut nodes = self.nodes.borrow_mut();
        nodes.push(Some(saved));
        TapeTensor {
            src: Src::Node(nodes.len() - 1),
            val: Rc::new(out),
        }
    }

    fn constant(out: B::Tensor) -> TapeTensor<B> {
        TapeTensor {
            src: Src::Const,
            val: Rc::new(out),
        }
    }

    /// Record `saved` for `out` when any input needs a gradient and the tape records.
    fn maybe(&self, out: B::Tensor, any: bool, saved: impl FnOnce() -> Saved<B>) -> TapeTensor<B> {
        if any && self.recording.get() {
            self.record(out, saved())
        } else {
            Self::constant(out)
        }
    }

    // ---- activation checkpointing ----------------------------------------------------------

    /// End the open block: every value produced inside it and read inside it is dropped
    /// (replaced by a placeholder); values read from outside stay.
    fn close_segment(&self) {
        let Some(start) = self.open_segment.take() else {
            return;
        };
        let mut nodes = self.nodes.borrow_mut();
        let end = nodes.len();
        if end <= start + 1 {
            return;
        }
        let ph = {
            let mut p = self.placeholder.borrow_mut();
            if p.is_none() {
                match self.b.upload(&[0.0], 1, 1) {
                    Ok(t) => *p = Some(Rc::new(t)),
                    Err(_) => return, // no placeholder: keep everything (correct, bigger)
                }
            }
            p.clone().unwrap()
        };
        let inside = |t: &TapeTensor<B>| matches!(t.src, Src::Node(j) if j >= start && j < end);
        for n in nodes[start..end].iter_mut().flatten() {
            for_each_input(n, &mut |t| {
                if inside(t) {
                    t.val = ph.clone();
                }
            });
            match n {
                Saved::Linear { pre, .. } => *pre = None,
                Saved::Attention { out, stats, .. } => {
                    *out = ph.clone();
                    *stats = ph.clone();
                }
                _ => {}
            }
        }
        self.segments.borrow_mut().push((start, end));
    }

    /// Recompute block `[start, end)`'s values from what it kept and put them back into the
    /// record, so that its backward runs as without checkpointing.
    fn replay(&self, nodes: &mut [Option<Saved<B>>], start: usize, end: usize) -> Result<()> {
        let b = self.b;
        let mut vals: Vec<Option<Rc<B::Tensor>>> = vec![None; end - start];
        for id in start..end {
            let Some(n) = nodes[id].as_mut() else {
                continue;
            };
            // Inputs made inside the block get their recomputed values; the rest kept theirs.
            let mut missing = false;
            for_each_input(n, &mut |t| {
                if let Src::Node(j) = t.src {
                    if j >= start && j < end {
                        match &vals[j - start] {
                            Some(v) => t.val = v.clone(),
                            None => missing = true,
                        }
                    }
                }
            });
            ensure!(
                !missing,
                "checkpoint replay: a value of the block was not recomputed"
            );
            let v = |t: &TapeTensor<B>| self.val(t);
            let out: B::Tensor = match n {
                Saved::Linear {
                    x,
                    w,
                    b: bias,
                    act,
                    pre,
                } => {
                    let bv = bias.as_ref().map(v);
                    if *act != Act::None {
                        let p =
                            Rc::new(b.linear(&v(x), &self.wval(w), bv.as_deref(), Act::None)?);
                        let o = b.activation(&p, *act)?;
                        *pre = Some(p);
                        o
                    } else {
                        b.linear(&v(x), &self.wval(w), bv.as_deref(), Act::None)?
                    }
                }
                Saved::Lora {
                    x,
                    w,
                    bias,
                    a,
                    bm,
                    scale,
                } => {
                    let bv = bias.as_ref().map(v);
                    b.lora_linear(
                        &v(x),
                        &self.wval(w),
                        bv.as_deref(),
                        &self.wval(a),
                        &self.wval(bm),
                        *scale,
                    )?
                }
                Saved::LinearResidual {
                    x,
                    w,
                    b: bias,
                    res,
                    scale,
                } => {
                    let (bv, sv) = (bias.as_ref().map(v), scale.as_ref().map(v));
                    b.linear_residual(&v(x), &self.wval(w), bv.as_deref(), &v(res), sv.as_deref())?
                }
                Saved::PatchEmbed {
                    img,
                    height,
                    width,
                    patch,
                    w,
                    b: bias,
                } => b.patch_embed(&v(img), *height, *width, *patch, &self.wval(w), &v(bias))?,
                Saved::LayerNorm {
                    x,
                    w,
                    b: bias,
                    film,
                    eps,
                } => match film {
                    Some((g, be)) => {
                        b.layernorm_film(&v(x), &v(w), &v(bias), &v(g), &v(be), *eps)?
                    }
                    None => b.layernorm(&v(x), &v(w), &v(bias), *eps)?,
                },
                Saved::RmsNorm { x, w, eps } => b.rmsnorm(&v(x), &v(w), *eps)?,
                Saved::Attention {
                    q,
                    k,
                    v: vv,
                    out,
                    stats,
                    p,
                } => {
                    let (o, st) = b.attention_with_stats(&v(q), &v(k), &v(vv), p)?;
                    let o = Rc::new(o);
                    *out = o.clone();
                    *stats = Rc::new(st);
                    (*o).clone()
                }
                Saved::Rope { x, p } => b.rope(&v(x), p)?,
                Saved::Activation { x, act } => b.activation(&v(x), *act)?,
                Saved::SiluMul { gu } => b.silu_mul(&v(gu))?,
                Saved::Residual { x, y, scale } => {
                    let sv = scale.as_ref().map(v);
                    b.residual(&v(x), &v(y), sv.as_deref())?
                }
                Saved::Film { x, gamma, beta } => b.film(&v(x), &v(gamma), &v(beta))?,
                Saved::MeanTokens { x, .. } => b.mean_tokens(&v(x))?,
                Saved::ConcatTokens { parts, .. } => {
                    let pv: Vec<Rc<B::Tensor>> = parts.iter().map(v).collect();
                    b.concat_tokens(&pv.iter().map(|t| &**t).collect::<Vec<_>>())?
                }
                Saved::ConcatChannels { parts, .. } => {
                    let pv: Vec<Rc<B::Tensor>> = parts.iter().map(v).collect();
                    b.concat_channels(&pv.iter().map(|t| &**t).collect::<Vec<_>>())?
                }
                Saved::Reshape { x, out, .. } => b.reshape(&v(x), out.0, out.1)?,
                Saved::SliceTokens {
                    x, start: s0, len, ..
                } => b.slice_tokens(&v(x), *s0, *len)?,
                Saved::GatherRows { table, ids } => b.gather_rows(&self.wval(table), ids)?,
            };
            vals[id - start] = Some(Rc::new(out));
        }
        Ok(())
    }

    // ---- the reverse pass ------------------------------------------------------------------

    /// Back-propagate `dout` (the gradient of a scalar loss with respect to `out`) through
    /// the record, adding every parameter's gradient to its slot. The record is consumed.
    pub fn backward(&self, out: &TapeTensor<B>, dout: B::Tensor) -> Result<()> {
        let Src::Node(last) = out.src else {
            bail!("the loss does not depend on any trainable parameter");
        };
        self.close_segment();
        let mut nodes = std::mem::take(&mut *self.nodes.borrow_mut());
        let mut segments = std::mem::take(&mut *self.segments.borrow_mut());
        let mut grads: Vec<Option<B::Tensor>> = (0..nodes.len()).map(|_| None).collect();
        grads[last] = Some(dout);
        for id in (0..=last).rev() {
            let Some(g) = grads[id].take() else {
                nodes[id] = None;
                continue;
            };
            if let Some(k) = segments.iter().position(|&(a, b)| a <= id && id < b) {
                let (a, b) = segments.swap_remove(k);
                self.replay(&mut nodes, a, b)?;
            }
            let Some(saved) = nodes[id].take() else {
                continue;
            };
            self.node_backward(saved, g, &mut grads)?;
        }
        Ok(())
    }

    fn send(&self, t: &TapeTensor<B>, g: B::Tensor, grads: &mut [Option<B::Tensor>]) -> Result<()> {
        let slot = match t.src {
            Src::Const => return Ok(()),
            Src::Node(i) => &mut grads[i],
            Src::Param(i) => {
                let mut ps = self.params.borrow_mut();
                let p = &mut ps[i];
                match &mut p.grad {
                    Some(acc) => self.b.accumulate(acc, &g)?,
                    None => p.grad = Some(g),
                }
                return Ok(());
            }
        };
        match slot {
            Some(acc) => self.b.accumulate(acc, &g)?,
            None => *slot = Some(g),
        }
        Ok(())
    }

    fn send_weight(&self, w: &TapeWeight<B>, g: Option<B::Tensor>) -> Result<()> {
        if let (Some(i), Some(g)) = (w.param, g) {
            let mut ps = self.params.borrow_mut();
            let p = &mut ps[i];
            match &mut p.grad {
                Some(acc) => self.b.accumulate(acc, &g)?,
                None => p.grad = Some(g),
            }
        }
        Ok(())
    }

    fn send_opt(
        &self,
        t: Option<&TapeTensor<B>>,
        g: Option<B::Tensor>,
        grads: &mut [Option<B::Tensor>],
    ) -> Result<()> {
        match (t, g) {
            (Some(t), Some(g)) => self.send(t, g, grads),
            _ => Ok(()),
        }
    }

    fn node_backward(
        &self,
        saved: Saved<B>,
        g: B::Tensor,
        grads: &mut [Option<B::Tensor>],
    ) -> Result<()> {
        let b = self.b;
        match saved {
            Saved::Linear {
                x,
                w,
                b: bias,
                act,
                pre,
            } => {
                let g = match pre {
                    Some(pre) => b.activation_backward(&pre, act, &g)?,
                    None => g,
                };
                let want = LinearWants {
                    dx: self.needs(&x),
                    dw: w.param.is_some(),
                    db: bias.as_ref().is_some_and(|t| self.needs(t)),
                };
                let r = b.linear_backward(&self.val(&x), &self.wval(&w), &g, want)?;
                self.send_opt(Some(&x), r.dx, grads)?;
                self.send_weight(&w, r.dw)?;
                self.send_opt(bias.as_ref(), r.db, grads)?;
            }
            Saved::Lora {
                x,
                w,
                bias,
                a,
                bm,
                scale,
            } => {
                let want_bias = bias.as_ref().is_some_and(|t| self.needs(t));
                let r = b.lora_linear_backward(
                    &self.val(&x),
                    &self.wval(&w),
                    &self.wval(&a),
                    &self.wval(&bm),
                    scale,
                    &g,
                    self.needs(&x),
                    want_bias,
                )?;
                self.send_opt(Some(&x), r.dx, grads)?;
                self.send_weight(&a, Some(r.da))?;
                self.send_weight(&bm, Some(r.db_lora))?;
                self.send_opt(bias.as_ref(), r.dbias, grads)?;
            }
            Saved::LinearResidual {
                x,
                w,
                b: bias,
                res,
                scale,
            } => {
                let want = LinearWants {
                    dx: self.needs(&x),
                    dw: w.param.is_some(),
                    db: bias.as_ref().is_some_and(|t| self.needs(t)),
                };
                let want_scale = scale.as_ref().is_some_and(|t| self.needs(t));
                let bv = bias.as_ref().map(|t| self.val(t));
                let sv = scale.as_ref().map(|t| self.val(t));
                let r = b.linear_residual_backward(
                    &self.val(&x),
                    &self.wval(&w),
                    bv.as_deref(),
                    sv.as_deref(),
                    &g,
                    want,
                    want_scale,
                )?;
                self.send_opt(Some(&x), r.dx, grads)?;
                self.send_weight(&w, r.dw)?;
                self.send_opt(bias.as_ref(), r.db, grads)?;
                self.send_opt(scale.as_ref(), r.dscale, grads)?;
                self.send(&res, g, grads)?;
            }
            Saved::PatchEmbed {
                img,
                height,
                width,
                patch,
                w,
                b: bias,
            } => {
                let (dw, db) = b.patch_embed_backward(
                    &self.val(&img),
                    height,
                    width,
                    patch,
                    &self.wval(&w),
                    &g,
                )?;
                self.send_weight(&w, Some(dw))?;
                self.send(&bias, db, grads)?;
            }
            Saved::LayerNorm {
                x,
                w,
                b: bias,
                film,
                eps,
            } => {
                let want = self.needs(&w) || self.needs(&bias);
                let r = match &film {
                    Some((gamma, _)) => b.layernorm_film_backward(
                        &self.val(&x),
                        &self.val(&w),
                        &self.val(&bias),
                        &self.val(gamma),
                        eps,
                        &g,
                        want,
                    )?,
                    None => b.layernorm_backward(&self.val(&x), &self.val(&w), eps, &g, want)?,
                };
                self.send(&x, r.dx, grads)?;
                self.send_opt(Some(&w), r.dw, grads)?;
                self.send_opt(Some(&bias), r.db, grads)?;
                if let Some((gamma, beta)) = &film {
                    self.send_opt(Some(gamma), r.dgamma, grads)?;
                    self.send_opt(Some(beta), r.dbeta, grads)?;
                }
            }
            Saved::RmsNorm { x, w, eps } => {
                let r =
                    b.rmsnorm_backward(&self.val(&x), &self.val(&w), eps, &g, self.needs(&w))?;
                self.send(&x, r.dx, grads)?;
                self.send_opt(Some(&w), r.dw, grads)?;
            }
            Saved::Attention {
                q,
                k,
                v,
                out,
                stats,
                p,
            } => {
                let r = b.attention_backward(
                    &self.val(&q),
                    &self.val(&k),
                    &self.val(&v),
                    &out,
                    &stats,
                    &g,
                    &p,
                )?;
                if q.src == k.src && k.src == v.src {
                    // A fused QKV input: its gradient is the three side by side.
                    let (_, cols) = b.shape(&q.val);
                    let (qw, kw, vw) = (b.shape(&r.dq).1, b.shape(&r.dk).1, b.shape(&r.dv).1);
                    ensure!(
                        p.q_col == 0 && p.k_col == qw && p.v_col == qw + kw && cols == qw + kw + vw,
                        "attention backward: a fused input must be laid out [Q | K | V]"
                    );
                    let d = b.concat_channels(&[&r.dq, &r.dk, &r.dv])?;
                    self.send(&q, d, grads)?;
                } else {
                    for (t, d, col) in [
                        (&q, r.dq, p.q_col),
                        (&k, r.dk, p.k_col),
                        (&v, r.dv, p.v_col),
                    ] {
                        let (_, cols) = b.shape(&t.val);
                        ensure!(
                            col == 0 && cols == b.shape(&d).1,
                            "attention backward: separate inputs must be read whole"
                        );
                        self.send(t, d, grads)?;
                    }
                }
            }
            Saved::Rope { x, p } => {
                let d = b.rope_backward(&g, &p)?;
                self.send(&x, d, grads)?;
            }
            Saved::Activation { x, act } => {
                let d = b.activation_backward(&self.val(&x), act, &g)?;
                self.send(&x, d, grads)?;
            }
            Saved::SiluMul { gu } => {
                let d = b.silu_mul_backward(&self.val(&gu), &g)?;
                self.send(&gu, d, grads)?;
            }
            Saved::Residual { x, y, scale } => {
                let want_scale = scale.as_ref().is_some_and(|t| self.needs(t));
                if self.needs(&y) || want_scale {
                    let sv = scale.as_ref().map(|t| self.val(t));
                    let r = b.residual_backward(&self.val(&y), sv.as_deref(), &g, want_scale)?;
                    self.send(&y, r.dy, grads)?;
                    self.send_opt(scale.as_ref(), r.dscale, grads)?;
                }
                self.send(&x, g, grads)?;
            }
            Saved::Film { x, gamma, beta } => {
                let r = b.film_backward(&self.val(&x), &self.val(&gamma), &g)?;
                self.send(&x, r.dx, grads)?;
                self.send(&gamma, r.dgamma, grads)?;
                self.send(&beta, r.dbeta, grads)?;
            }
            Saved::MeanTokens { x, rows } => {
                let d = b.mean_tokens_backward(&g, rows)?;
                self.send(&x, d, grads)?;
            }
            Saved::ConcatTokens { parts, rows } => {
                let ds = b.concat_tokens_backward(&g, &rows)?;
                for (t, d) in parts.iter().zip(ds) {
                    self.send(t, d, grads)?;
                }
            }
            Saved::ConcatChannels { parts, cols } => {
                let ds = b.concat_channels_backward(&g, &cols)?;
                for (t, d) in parts.iter().zip(ds) {
                    self.send(t, d, grads)?;
                }
            }
            Saved::Reshape { x, rows, cols, .. } => {
                let d = b.reshape(&g, rows, cols)?;
                self.send(&x, d, grads)?;
            }
            Saved::SliceTokens { x, rows, start, .. } => {
                let d = b.slice_tokens_backward(&g, rows, start)?;
                self.send(&x, d, grads)?;
            }
            Saved::GatherRows { table, ids } => {
                let d = b.gather_rows_backward(&g, &ids, table.rows)?;
                self.send_weight(&table, Some(d))?;
            }
        }
        Ok(())
    }
}

impl<'b, B: Backward> Ops for Tape<'b, B>
where
    B::Tensor: Clone,
{
    type Tensor = TapeTensor<B>;
    type Weight = TapeWeight<B>;

    fn describe(&self) -> String {
        format!("{} (training)", self.b.describe())
    }

    fn upload(&self, data: &[f32], rows: usize, cols: usize) -> Result<TapeTensor<B>> {
        Ok(Self::constant(self.b.upload(data, rows, cols)?))
    }

    fn download(&self, t: &TapeTensor<B>) -> Result<Vec<f32>> {
        self.b.download(&self.val(t))
    }

    fn shape(&self, t: &TapeTensor<B>) -> (usize, usize) {
        self.b.shape(&t.val)
    }

    fn upload_weight(&self, w: &HostWeight<'_>) -> Result<TapeWeight<B>> {
        Ok(TapeWeight {
            param: None,
            w: Rc::new(self.b.upload_weight(w)?),
            rows: w.rows,
            cols: w.cols,
        })
    }

    fn weight_shape(&self, w: &TapeWeight<B>) -> (usize, usize) {
        (w.rows, w.cols)
    }

    fn weights_in_host_memory(&self) -> bool {
        self.b.weights_in_host_memory()
    }

    fn sync(&self) -> Result<()> {
        self.b.sync()
    }

    fn check_output(&self, t: &TapeTensor<B>) -> Result<()> {
        self.b.check_output(&t.val)
    }

    fn mark(&self, what: &str, x: &TapeTensor<B>) {
        if self.checkpointing.get() && self.recording.get() {
            self.close_segment();
            if !what.ends_with("_end") {
                self.open_segment.set(Some(self.nodes.borrow().len()));
            }
        }
        self.b.mark(what, &x.val)
    }

    fn linear(
        &self,
        x: &TapeTensor<B>,
        w: &TapeWeight<B>,
        b: Option<&TapeTensor<B>>,
        act: Act,
    ) -> Result<TapeTensor<B>> {
        let any = self.needs(x) || w.param.is_some() || b.is_some_and(|t| self.needs(t));
        let (xv, wv, bv) = (self.val(x), self.wval(w), b.map(|t| self.val(t)));
        if any && self.recording.get() && act != Act::None {
            let pre = Rc::new(self.b.linear(&xv, &wv, bv.as_deref(), Act::None)?);
            let out = self.b.activation(&pre, act)?;
            return Ok(self.record(
                out,
                Saved::Linear {
                    x: x.clone(),
                    w: w.clone(),
                    b: b.cloned(),
                    act,
                    pre: Some(pre),
                },
            ));
        }
        let out = self.b.linear(&xv, &wv, bv.as_deref(), act)?;
        Ok(self.maybe(out, any, || Saved::Linear {
            x: x.clone(),
            w: w.clone(),
            b: b.cloned(),
            act,
            pre: None,
        }))
    }

    fn lora_linear(
        &self,
        x: &TapeTensor<B>,
        w: &TapeWeight<B>,
        b: Option<&TapeTensor<B>>,
        lora_a: &TapeWeight<B>,
        lora_b: &TapeWeight<B>,
        scale: f32,
    ) -> Result<TapeTensor<B>> {
        ensure!(
            w.param.is_none(),
            "a LoRA layer's base weight is frozen; train it fully without LoRA instead"
        );
        let any = self.needs(x)
            || lora_a.param.is_some()
            || lora_b.param.is_some()
            || b.is_some_and(|t| self.needs(t));
        let bv = b.map(|t| self.val(t));
        let out = self.b.lora_linear(
            &self.val(x),
            &self.wval(w),
            bv.as_deref(),
            &self.wval(lora_a),
            &self.wval(lora_b),
            scale,
        )?;
        Ok(self.maybe(out, any, || Saved::Lora {
            x: x.clone(),
            w: w.clone(),
            bias: b.cloned(),
            a: lora_a.clone(),
            bm: lora_b.clone(),
            scale,
        }))
    }

    fn linear_residual(
        &self,
        x: &TapeTensor<B>,
        w: &TapeWeight<B>,
        b: Option<&TapeTensor<B>>,
        res: &TapeTensor<B>,
        scale: Option<&TapeTensor<B>>,
    ) -> Result<TapeTensor<B>> {
        let any = self.needs(x)
            || self.needs(res)
            || w.param.is_some()
            || b.is_some_and(|t| self.needs(t))
            || scale.is_some_and(|t| self.needs(t));
        let (bv, sv) = (b.map(|t| self.val(t)), scale.map(|t| self.val(t)));
        let out = self.b.linear_residual(
            &self.val(x),
            &self.wval(w),
            bv.as_deref(),
            &self.val(res),
            sv.as_deref(),
        )?;
        Ok(self.maybe(out, any, || Saved::LinearResidual {
            x: x.clone(),
            w: w.clone(),
            b: b.cloned(),
            res: res.clone(),
            scale: scale.cloned(),
        }))
    }

    fn patch_embed(
        &self,
        img: &TapeTensor<B>,
        height: usize,
        width: usize,
        patch: usize,
        w: &TapeWeight<B>,
        b: &TapeTensor<B>,
    ) -> Result<TapeTensor<B>> {
        let any = w.param.is_some() || self.needs(b);
        let out = self.b.patch_embed(
            &self.val(img),
            height,
            width,
            patch,
            &self.wval(w),
            &self.val(b),
        )?;
        Ok(self.maybe(out, any, || Saved::PatchEmbed {
            img: img.clone(),
            height,
            width,
            patch,
            w: w.clone(),
            b: b.clone(),
        }))
    }

    fn layernorm(
        &self,
        x: &TapeTensor<B>,
        w: &TapeTensor<B>,
        b: &TapeTensor<B>,
        eps: f32,
    ) -> Result<TapeTensor<B>> {
        let any = self.needs(x) || self.needs(w) || self.needs(b);
        let out = self
            .b
            .layernorm(&self.val(x), &self.val(w), &self.val(b), eps)?;
        Ok(self.maybe(out, any, || Saved::LayerNorm {
            x: x.clone(),
            w: w.clone(),
            b: b.clone(),
            film: None,
            eps,
        }))
    }

    fn layernorm_film(
        &self,
        x: &TapeTensor<B>,
        w: &TapeTensor<B>,
        b: &TapeTensor<B>,
        gamma: &TapeTensor<B>,
        beta: &TapeTensor<B>,
        eps: f32,
    ) -> Result<TapeTensor<B>> {
        let any = [x, w, b, gamma, beta].iter().any(|t| self.needs(t));
        let out = self.b.layernorm_film(
            &self.val(x),
            &self.val(w),
            &self.val(b),
            &self.val(gamma),
            &self.val(beta),
            eps,
        )?;
        Ok(self.maybe(out, any, || Saved::LayerNorm {
            x: x.clone(),
            w: w.clone(),
            b: b.clone(),
            film: Some((gamma.clone(), beta.clone())),
            eps,
        }))
    }

    fn rmsnorm(&self, x: &TapeTensor<B>, w: &TapeTensor<B>, eps: f32) -> Result<TapeTensor<B>> {
        let any = self.needs(x) || self.needs(w);
        let out = self.b.rmsnorm(&self.val(x), &self.val(w), eps)?;
        Ok(self.maybe(out, any, || Saved::RmsNorm {
            x: x.clone(),
            w: w.clone(),
            eps,
        }))
    }

    fn attention(
        &self,
        q: &TapeTensor<B>,
        k: &TapeTensor<B>,
        v: &TapeTensor<B>,
        p: &AttnParams,
    ) -> Result<TapeTensor<B>> {
        let any = self.needs(q) || self.needs(k) || self.needs(v);
        if !(any && self.recording.get()) {
            let out = self
                .b
                .attention(&self.val(q), &self.val(k), &self.val(v), p)?;
            return Ok(Self::constant(out));
        }
        let (out, stats) =
            self.b
                .attention_with_stats(&self.val(q), &self.val(k), &self.val(v), p)?;
        let out = Rc::new(out);
        let mut nodes = self.nodes.borrow_mut();
        nodes.push(Some(Saved::Attention {
            q: q.clone(),
            k: k.clone(),
            v: v.clone(),
            out: out.clone(),
            stats: Rc::new(stats),
            p: *p,
        }));
        Ok(TapeTensor {
            src: Src::Node(nodes.len() - 1),
            val: out,
        })
    }

    fn rope(&self, x: &TapeTensor<B>, p: &RopeParams) -> Result<TapeTensor<B>> {
        let out = self.b.rope(&self.val(x), p)?;
        Ok(self.maybe(out, self.needs(x), || Saved::Rope {
            x: x.clone(),
            p: *p,
        }))
    }

    fn activation(&self, x: &TapeTensor<B>, act: Act) -> Result<TapeTensor<B>> {
        let out = self.b.activation(&self.val(x), act)?;
        Ok(self.maybe(out, self.needs(x), || Saved::Activation {
            x: x.clone(),
            act,
        }))
    }

    fn silu_mul(&self, gu: &TapeTensor<B>) -> Result<TapeTensor<B>> {
        let out = self.b.silu_mul(&self.val(gu))?;
        Ok(self.maybe(out, self.needs(gu), || Saved::SiluMul { gu: gu.clone() }))
    }

    fn residual(
        &self,
        x: &TapeTensor<B>,
        y: &TapeTensor<B>,
        scale: Option<&TapeTensor<B>>,
    ) -> Result<TapeTensor<B>> {
        let any = self.needs(x) || self.needs(y) || scale.is_some_and(|t| self.needs(t));
        let sv = scale.map(|t| self.val(t));
        let out = self.b.residual(&self.val(x), &self.val(y), sv.as_deref())?;
        Ok(self.maybe(out, any, || Saved::Residual {
            x: x.clone(),
            y: y.clone(),
            scale: scale.cloned(),
        }))
    }

    fn film(
        &self,
        x: &TapeTensor<B>,
        gamma: &TapeTensor<B>,
        beta: &TapeTensor<B>,
    ) -> Result<TapeTensor<B>> {
        let any = self.needs(x) || self.needs(gamma) || self.needs(beta);
        let out = self
            .b
            .film(&self.val(x), &self.val(gamma), &self.val(beta))?;
        Ok(self.maybe(out, any, || Saved::Film {
            x: x.clone(),
            gamma: gamma.clone(),
            beta: beta.clone(),
        }))
    }

    fn mean_tokens(&self, x: &TapeTensor<B>) -> Result<TapeTensor<B>> {
        let rows = self.shape(x).0;
        let out = self.b.mean_tokens(&self.val(x))?;
        Ok(self.maybe(out, self.needs(x), || Saved::MeanTokens {
            x: x.clone(),
            rows,
        }))
    }

    fn concat_tokens(&self, parts: &[&TapeTensor<B>]) -> Result<TapeTensor<B>> {
        let vals: Vec<Rc<B::Tensor>> = parts.iter().map(|t| self.val(t)).collect();
        let refs: Vec<&B::Tensor> = vals.iter().map(|v| &**v).collect();
        let out = self.b.concat_tokens(&refs)?;
        let any = parts.iter().any(|t| self.needs(t));
        Ok(self.maybe(out, any, || Saved::ConcatTokens {
            rows: parts.iter().map(|t| self.shape(t).0).collect(),
            parts: parts.iter().map(|t| (*t).clone()).collect(),
        }))
    }

    fn concat_channels(&self, parts: &[&TapeTensor<B>]) -> Result<TapeTensor<B>> {
        let vals: Vec<Rc<B::Tensor>> = parts.iter().map(|t| self.val(t)).collect();
        let refs: Vec<&B::Tensor> = vals.iter().map(|v| &**v).collect();
        let out = self.b.concat_channels(&refs)?;
        let any = parts.iter().any(|t| self.needs(t));
        Ok(self.maybe(out, any, || Saved::ConcatChannels {
            cols: parts.iter().map(|t| self.shape(t).1).collect(),
            parts: parts.iter().map(|t| (*t).clone()).collect(),
        }))
    }

    fn reshape(&self, x: &TapeTensor<B>, rows: usize, cols: usize) -> Result<TapeTensor<B>> {
        let (r0, c0) = self.shape(x);
        let out = self.b.reshape(&self.val(x), rows, cols)?;
        Ok(self.maybe(out, self.needs(x), || Saved::Reshape {
            x: x.clone(),
            rows: r0,
            cols: c0,
            out: (rows, cols),
        }))
    }

    fn slice_tokens(&self, x: &TapeTensor<B>, start: usize, len: usize) -> Result<TapeTensor<B>> {
        let rows = self.shape(x).0;
        let out = self.b.slice_tokens(&self.val(x), start, len)?;
        Ok(self.maybe(out, self.needs(x), || Saved::SliceTokens {
            x: x.clone(),
            rows,
            start,
            len,
        }))
    }

    fn gather_rows(&self, table: &TapeWeight<B>, ids: &[u32]) -> Result<TapeTensor<B>> {
        let out = self.b.gather_rows(&self.wval(table), ids)?;
        Ok(
            self.maybe(out, table.param.is_some(), || Saved::GatherRows {
                table: table.clone(),
                ids: ids.to_vec(),
            }),
        )
    }
}

/// Every tape tensor a recorded op reads (not the weights, which are never dropped).
fn for_each_input<B: Backward>(n: &mut Saved<B>, f: &mut dyn FnMut(&mut TapeTensor<B>)) {
    let opt = |t: &mut Option<TapeTensor<B>>, f: &mut dyn FnMut(&mut TapeTensor<B>)| {
        if let Some(t) = t {
            f(t)
        }
    };
    match n {
        Saved::Linear { x, b, .. } => {
            f(x);
            opt(b, f);
        }
        Saved::Lora { x, bias, .. } => {
            f(x);
            opt(bias, f);
        }
        Saved::LinearResidual {
            x, b, res, scale, ..
        } => {
            f(x);
            opt(b, f);
            f(res);
            opt(scale, f);
        }
        Saved::PatchEmbed { img, b, .. } => {
            f(img);
            f(b);
        }
        Saved::LayerNorm { x, w, b, film, .. } => {
            f(x);
            f(w);
            f(b);
            if let Some((g, be)) = film {
                f(g);
                f(be);
            }
        }
        Saved::RmsNorm { x, w, .. } => {
            f(x);
            f(w);
        }
        Saved::Attention { q, k, v, .. } => {
            f(q);
            f(k);
            f(v);
        }
        Saved::Rope { x, .. }
        | Saved::Activation { x, .. }
        | Saved::MeanTokens { x, .. }
        | Saved::Reshape { x, .. }
        | Saved::SliceTokens { x, .. } => f(x),
        Saved::SiluMul { gu } => f(gu),
        Saved::Residual { x, y, scale } => {
            f(x);
            f(y);
            opt(scale, f);
        }
        Saved::Film { x, gamma, beta } => {
            f(x);
            f(gamma);
            f(beta);
        }
        Saved::ConcatTokens { parts, .. } | Saved::ConcatChannels { parts, .. } => {
            for p in parts {
                f(p);
            }
        }
        Saved::GatherRows { .. } => {}
    }
}
