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

use crate::ops::backward::{AdamW, Backward};
use crate::ops::{Act, AttnParams, RopeParams};
use anyhow::Result;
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
}

mod backward;
mod record;

use record::for_each_input;
