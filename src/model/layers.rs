//! Building blocks shared by every part of the policy, generic over the op interface.

use super::names::Optional;
use crate::checkpoint::random::Init;
use crate::checkpoint::store::TensorInfo;
use crate::checkpoint::WeightStore;
use crate::dtype::DType;
use crate::ops::{Act, HostWeight, Ops};
use anyhow::{ensure, Result};
use std::borrow::Cow;
use std::cell::Cell;

/// Told how a load goes, in bytes of checkpoint tensors (their stored dtype; a random store's
/// are those it generates): first what the whole load will read, then each tensor's bytes
/// once they have been read and handed to the backend. Both backends load through the same
/// [`Loader`], so they report the same.
pub trait LoadObserver {
    /// Before the first tensor: the bytes the load will read, in all.
    fn begin(&self, _total_bytes: u64) {}
    /// After an upload: the bytes of the tensor `name` it carried.
    fn uploaded(&self, name: &str, bytes: u64);
}

/// What a load has read and uploaded, shared by a [`Loader`]'s reader and uploader: reads
/// leave their bytes pending, the next upload hands them on to the observer.
pub struct Tally<'a> {
    /// Sizing the load: count every read, read nothing, report nothing.
    plan: bool,
    pending: Cell<u64>,
    /// The first tensor read since the last upload (what the observer is told it was).
    pending_name: Cell<Option<String>>,
    done: Cell<u64>,
    /// The most bytes one upload read (one tensor, or the parts stacked into one).
    largest: Cell<u64>,
    observer: Option<&'a dyn LoadObserver>,
}

impl<'a> Tally<'a> {
    fn new(plan: bool, observer: Option<&'a dyn LoadObserver>) -> Self {
        Tally {
            plan,
            pending: Cell::new(0),
            pending_name: Cell::new(None),
            done: Cell::new(0),
            largest: Cell::new(0),
            observer,
        }
    }

    /// For the pass that sizes a load up front (over [`crate::ops::count::CountOps`]): the reader
    /// reads no bytes and generates no values, it only adds up the sizes.
    pub fn planning() -> Self {
        Self::new(true, None)
    }

    /// For a real load, reporting to `observer`.
    pub fn observed(observer: &'a dyn LoadObserver) -> Self {
        Self::new(false, Some(observer))
    }

    /// Bytes read and uploaded so far.
    pub fn done(&self) -> u64 {
        self.done.get()
    }

    /// The most bytes one upload read.
    pub fn largest(&self) -> u64 {
        self.largest.get()
    }

    fn read(&self, name: &str, bytes: u64) {
        self.pending.set(self.pending.get() + bytes);
        if self.observer.is_some() {
            let first = self.pending_name.take();
            self.pending_name
                .set(Some(first.unwrap_or_else(|| name.to_string())));
        }
    }

    fn uploaded(&self) {
        let bytes = self.pending.replace(0);
        let name = self.pending_name.take();
        if bytes == 0 {
            return;
        }
        self.done.set(self.done.get() + bytes);
        self.largest.set(self.largest.get().max(bytes));
        if let Some(o) = self.observer {
            o.uploaded(name.as_deref().unwrap_or(""), bytes);
        }
    }
}

/// The [`Loader`]'s view of the [`WeightStore`]: the same accessors, each counting the bytes
/// it reads into the loader's [`Tally`] (everything else derefs to the store).
#[derive(Clone, Copy)]
pub struct Reader<'a> {
    pub store: &'a WeightStore,
    tally: Option<&'a Tally<'a>>,
}

impl<'a> std::ops::Deref for Reader<'a> {
    type Target = WeightStore;
    fn deref(&self) -> &WeightStore {
        self.store
    }
}

impl<'a> Reader<'a> {
    fn planning(&self) -> bool {
        self.tally.is_some_and(|t| t.plan)
    }

    /// Count `part = (n, of)` of tensor `name`'s bytes (rows `n` of `of` are used).
    fn count(&self, name: &str, shape: &[usize], part: Option<(usize, usize)>) -> Result<()> {
        if let Some(t) = self.tally {
            let all = self.store.tensor_bytes(name, shape)?;
            let bytes = match part {
                Some((n, of)) if of > 0 => all / of as u64 * n as u64,
                _ => all,
            };
            t.read(name, bytes);
        }
        Ok(())
    }

    /// [`WeightStore::matrix`], counted.
    pub fn matrix(
        &self,
        name: &str,
        shape: &[usize],
        rows: usize,
        cols: usize,
    ) -> Result<HostWeight<'a>> {
        self.matrix_part(name, shape, rows, cols, None)
    }

    fn matrix_part(
        &self,
        name: &str,
        shape: &[usize],
        rows: usize,
        cols: usize,
        part: Option<(usize, usize)>,
    ) -> Result<HostWeight<'a>> {
        let w = if self.planning() {
            // Calloc'd and never touched: the sizing pass costs no memory traffic.
            let dtype = self.stored_dtype(name);
            HostWeight {
                dtype,
                rows,
                cols,
                bytes: Cow::Owned(vec![0u8; dtype.bytes_for(rows, cols)]),
            }
        } else {
            self.store.matrix(name, shape, rows, cols)?
        };
        self.count(name, shape, part)?;
        Ok(w)
    }

    /// [`WeightStore::linear`], counted.
    pub fn linear(&self, name: &str, out_dim: usize, in_dim: usize) -> Result<HostWeight<'a>> {
        self.matrix(name, &[out_dim, in_dim], out_dim, in_dim)
    }

    /// [`WeightStore::f32s`], counted.
    pub fn f32s(&self, name: &str, shape: &[usize], init: Init) -> Result<Vec<f32>> {
        self.f32s_part(name, shape, init, None)
    }

    fn f32s_part(
        &self,
        name: &str,
        shape: &[usize],
        init: Init,
        part: Option<(usize, usize)>,
    ) -> Result<Vec<f32>> {
        let v = if self.planning() {
            vec![0.0; shape.iter().product()]
        } else {
            self.store.f32s(name, shape, init)?
        };
        self.count(name, shape, part)?;
        Ok(v)
    }

    /// [`WeightStore::info`] (metadata only: nothing is read, nothing counted).
    pub fn info(&self, name: &str) -> Result<&'a TensorInfo> {
        self.store.info(name)
    }

    /// The dtype a stored tensor is uploaded in, for the sizing pass. The sizing backend looks
    /// at shapes only, so a random store's tensors (all of one dtype) may say any.
    fn stored_dtype(&self, name: &str) -> DType {
        self.store.info(name).map_or(DType::BF16, |t| t.dtype)
    }
}

/// The [`Loader`]'s view of the backend: uploads hand the bytes read for them on to the
/// loader's [`Tally`] (everything else derefs to the backend).
pub struct Uploader<'a, O: Ops> {
    pub ops: &'a O,
    tally: Option<&'a Tally<'a>>,
}

impl<'a, O: Ops> std::ops::Deref for Uploader<'a, O> {
    type Target = O;
    fn deref(&self) -> &O {
        self.ops
    }
}

impl<'a, O: Ops> Uploader<'a, O> {
    fn done(&self) {
        if let Some(t) = self.tally {
            t.uploaded();
        }
    }

    /// [`Ops::upload`], counted.
    pub fn upload(&self, data: &[f32], rows: usize, cols: usize) -> Result<O::Tensor> {
        let t = self.ops.upload(data, rows, cols)?;
        self.done();
        Ok(t)
    }

    /// [`Ops::upload_weight`], counted.
    pub fn upload_weight(&self, w: &HostWeight<'_>) -> Result<O::Weight> {
        let t = self.ops.upload_weight(w)?;
        self.done();
        Ok(t)
    }
}

/// Uploads named checkpoint tensors to a backend, checking their shapes. With a [`Tally`]
/// (see [`Loader::counted`]) every tensor it reads is counted, in the one place both backends
/// go through.
pub struct Loader<'a, O: Ops> {
    pub ops: Uploader<'a, O>,
    pub store: Reader<'a>,
    /// Fold unmerged LoRA factors into their base weight at load (`--merge-lora`) instead of
    /// running them through `lora_linear` every step.
    pub merge_lora: bool,
    /// Never stack Linears into one product (training: each keeps its own parameters).
    pub no_stacking: bool,
}

pub struct Linear<O: Ops> {
    pub w: O::Weight,
    pub b: Option<O::Tensor>,
    pub out_dim: usize,
    /// Unmerged LoRA `(A [r, in], B [out, r], α/r)`.
    pub lora: Option<(O::Weight, O::Weight, f32)>,
    /// Where it was loaded from, for training to find its tensors again.
    pub origin: Origin,
}

/// Where a [`Linear`] came from in the checkpoint: its module path (`{name}.weight`,
/// `{name}.bias`, LoRA factors at `{name}.lora_A.default.weight`), the stored weight's shape,
/// and for a generator half the rows it holds.
#[derive(Clone, Debug, Default)]
pub struct Origin {
    pub name: String,
    /// The stored weight's shape (`[out, in]`, or a patch embedding's `[D, C, p, p]`).
    pub shape: Vec<usize>,
    /// Rows `[r0, r0 + n)` of the stored weight (a FiLM generator's γ or β half).
    pub rows: Option<(usize, usize)>,
    /// Several stored Linears stacked into one product (never trained as such).
    pub stacked: bool,
    /// Where the base weight is (`{name}.base_layer` for OFT+'s wrapped LoRA layers).
    pub base: String,
}

impl<O: Ops> Linear<O> {
    pub fn fwd(&self, ops: &O, x: &O::Tensor, act: Act) -> Result<O::Tensor> {
        match &self.lora {
            None => ops.linear(x, &self.w, self.b.as_ref(), act),
            Some((a, bm, s)) => {
                let y = ops.lora_linear(x, &self.w, self.b.as_ref(), a, bm, *s)?;
                if act == Act::None {
                    Ok(y)
                } else {
                    ops.activation(&y, act)
                }
            }
        }
    }
}

impl<O: Ops> Linear<O> {
    /// `res + scale ⊙ self(x)`: an output projection with the residual add fused into it
    /// (unmerged LoRA runs its product, then the add).
    pub fn fwd_residual(
        &self,
        ops: &O,
        x: &O::Tensor,
        res: &O::Tensor,
        scale: Option<&O::Tensor>,
    ) -> Result<O::Tensor> {
        match &self.lora {
            None => ops.linear_residual(x, &self.w, self.b.as_ref(), res, scale),
            Some(_) => ops.residual(res, &self.fwd(ops, x, Act::None)?, scale),
        }
    }
}

/// The part of the policy a parameter belongs to: `training.md` §1 decides per part what is
/// trained and how.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// Both vision towers' blocks that run (and their patch embeddings).
    Towers,
    Tactile,
    Projector,
    Llm,
    /// FiLM generators, the concat projector, the cross-attention blocks.
    Fusion,
    /// OFT+'s language FiLM (`scale`/`shift`).
    LanguageFilm,
    ActionHead,
    Proprio,
}

/// A parameter site as training walks the model.
pub enum Slot<'m, O: Ops> {
    Linear(&'m mut Linear<O>),
    Norm(&'m mut Norm<O>),
    /// A tensor read as it is stored: position embeddings, class and register tokens,
    /// LayerScale.
    Tensor(&'m mut Stored<O>),
    /// A table read by rows (the LLM's token embeddings): `{name}` `[rows, cols]`.
    Table {
        w: &'m mut O::Weight,
        name: String,
        rows: usize,
        cols: usize,
    },
}

/// A tensor the forward reads whole, uploaded as `[rows, cols]`, with where it is stored.
pub struct Stored<O: Ops> {
    pub t: O::Tensor,
    /// The stored tensor's name, its stored shape and how a random store draws it; `None`
    /// for one the model computes (sinusoidal positions), which nothing trains.
    pub key: Option<(String, Vec<usize>, Init)>,
}

impl<O: Ops> Stored<O> {
    /// A tensor computed by the model, not stored.
    pub fn computed(t: O::Tensor) -> Self {
        Stored { t, key: None }
    }
}

/// What walks the model's parameters (see `Policy::visit_params`).
pub type Visit<'v, O> = dyn FnMut(Part, Slot<'_, O>) -> Result<()> + 'v;

/// OFT's LoRA scale: `α = min(r, 16)` (α is not stored; r is `lora_A`'s row count).
pub fn lora_scale(r: usize) -> f32 {
    r.min(16) as f32 / r as f32
}

pub struct Norm<O: Ops> {
    pub w: O::Tensor,
    pub b: Option<O::Tensor>,
    pub eps: f32,
    /// Its module path (`{name}.weight`, `{name}.bias`).
    pub name: String,
    pub dim: usize,
}

impl<O: Ops> Norm<O> {
    /// LayerNorm (with bias); `film` fuses TacFiLM's `(1 + γ)`, `β` into the same kernel.
    pub fn ln(
        &self,
        ops: &O,
        x: &O::Tensor,
        film: Option<(&O::Tensor, &O::Tensor)>,
    ) -> Result<O::Tensor> {
        let b = self.b.as_ref().expect("LayerNorm has a bias");
        match film {
            Some((g, be)) => ops.layernorm_film(x, &self.w, b, g, be, self.eps),
            None => ops.layernorm(x, &self.w, b, self.eps),
        }
    }

    pub fn rms(&self, ops: &O, x: &O::Tensor) -> Result<O::Tensor> {
        ops.rmsnorm(x, &self.w, self.eps)
    }
}

impl<'a, O: Ops> Loader<'a, O> {
    pub fn new(ops: &'a O, store: &'a WeightStore) -> Self {
        Self::with_tally(ops, store, None)
    }

    /// A loader that counts every tensor it reads into `tally` (see [`LoadObserver`]).
    pub fn counted(ops: &'a O, store: &'a WeightStore, tally: &'a Tally<'a>) -> Self {
        Self::with_tally(ops, store, Some(tally))
    }

    fn with_tally(ops: &'a O, store: &'a WeightStore, tally: Option<&'a Tally<'a>>) -> Self {
        Loader {
            ops: Uploader { ops, tally },
            store: Reader { store, tally },
            merge_lora: false,
            no_stacking: false,
        }
    }

    /// Whether the checkpoint has an optional part (a random store answers from the part's
    /// declaration).
    pub fn has(&self, part: &Optional) -> bool {
        part.present_in(self.store.store)
    }

    /// A `[1, len]` f32 tensor from any stored dtype (biases, norms, LayerScale are small);
    /// `init` says what kind of tensor it is, for random weights to draw it so.
    pub fn vec(&self, name: &str, len: usize, init: Init) -> Result<O::Tensor> {
        let v = self.store.f32s(name, &[len], init)?;
        self.ops.upload(&v, 1, len)
    }

    /// [`Loader::tensor`], remembering where it came from (see [`Stored`]).
    pub fn stored(
        &self,
        name: &str,
        shape: &[usize],
        rows: usize,
        cols: usize,
        init: Init,
    ) -> Result<Stored<O>> {
        Ok(Stored {
            t: self.tensor(name, shape, rows, cols, init)?,
            key: Some((name.to_string(), shape.to_vec(), init)),
        })
    }

    /// A tensor of the given stored shape as `[rows, cols]` f32.
    pub fn tensor(
        &self,
        name: &str,
        shape: &[usize],
        rows: usize,
        cols: usize,
        init: Init,
    ) -> Result<O::Tensor> {
        let v = self.store.f32s(name, shape, init)?;
        self.ops.upload(&v, rows, cols)
    }

    /// `Linear(in→out)` at `{prefix}.weight` (+ `{prefix}.bias`), or a PEFT LoRA layer there
    /// (`{prefix}.base_layer.*`, `{prefix}.lora_A.default.weight`, `{prefix}.lora_B.default.weight`).
    pub fn linear(
        &self,
        prefix: &str,
        in_dim: usize,
        out_dim: usize,
        bias: bool,
    ) -> Result<Linear<O>> {
        if self.has(&Optional::lora(prefix)) {
            // OFT+'s wrapped layers keep the base under `base_layer`; adapters over a plain
            // checkpoint (`adapter_model.safetensors`) leave it where it was.
            let base = if self.has(&Optional::lora_base_layer(prefix)) {
                format!("{prefix}.base_layer")
            } else {
                prefix.to_string()
            };
            return self.lora_linear(prefix, &base, in_dim, out_dim, bias);
        }
        self.linear_rows(prefix, in_dim, out_dim, 0, out_dim, bias)
    }

    fn lora_linear(
        &self,
        prefix: &str,
        base: &str,
        in_dim: usize,
        out_dim: usize,
        bias: bool,
    ) -> Result<Linear<O>> {
        let a_name = format!("{prefix}.lora_A.default.weight");
        let b_name = format!("{prefix}.lora_B.default.weight");
        let r = self
            .store
            .info(&a_name)?
            .shape
            .first()
            .copied()
            .unwrap_or(0);
        ensure!(r > 0, "{a_name}: empty LoRA rank");
        let a = self.store.linear(&a_name, r, in_dim)?;
        let bm = self.store.linear(&b_name, out_dim, r)?;
        let s = lora_scale(r);
        let w = self
            .store
            .linear(&format!("{base}.weight"), out_dim, in_dim)?;
        let b = if bias {
            Some(self.vec(&format!("{base}.bias"), out_dim, Init::Small)?)
        } else {
            None
        };
        let origin = Origin {
            name: prefix.to_string(),
            shape: vec![out_dim, in_dim],
            base: base.to_string(),
            ..Origin::default()
        };
        if self.merge_lora && self.store.planning() {
            // Sizing: A, B and W were counted; the merged W is uploaded in their place.
            return Ok(Linear {
                w: self.ops.upload_weight(&w)?,
                b,
                out_dim,
                lora: None,
                origin,
            });
        }
        if self.merge_lora {
            // W + s·B·A, in f64, rounded back to the stored dtype.
            let (wv, av, bv) = (w.to_f32(), a.to_f32(), bm.to_f32());
            let mut merged = vec![0f32; out_dim * in_dim];
            for o in 0..out_dim {
                for i in 0..in_dim {
                    let d: f64 = (0..r)
                        .map(|k| bv[o * r + k] as f64 * av[k * in_dim + i] as f64)
                        .sum();
                    merged[o * in_dim + i] = (wv[o * in_dim + i] as f64 + s as f64 * d) as f32;
                }
            }
            let hw = HostWeight::from_f32(w.dtype, out_dim, in_dim, &merged);
            return Ok(Linear {
                w: self.ops.upload_weight(&hw)?,
                b,
                out_dim,
                lora: None,
                origin,
            });
        }
        Ok(Linear {
            w: self.ops.upload_weight(&w)?,
            b,
            out_dim,
            lora: Some((self.ops.upload_weight(&a)?, self.ops.upload_weight(&bm)?, s)),
            origin,
        })
    }

    /// Several `Linear(in→out_i)` reading the same input as one product, their output rows
    /// stacked in order (Llama's q/k/v: one pass over the activations instead of three).
    /// `None` when one of them is a LoRA layer (unmerged LoRA keeps its own product per
    /// projection) or their dtypes differ; the caller then loads them one by one.
    pub fn linear_stacked(
        &self,
        prefixes: &[&str],
        in_dim: usize,
        out_dims: &[usize],
        bias: bool,
    ) -> Result<Option<Linear<O>>> {
        ensure!(
            prefixes.len() == out_dims.len(),
            "one output size per prefix"
        );
        if self.no_stacking || prefixes.iter().any(|p| self.has(&Optional::lora(p))) {
            return Ok(None);
        }
        // Dtypes from the metadata, before anything is read (and counted) for nothing.
        let names: Vec<String> = prefixes.iter().map(|p| format!("{p}.weight")).collect();
        let first = self.store.stored_dtype(&names[0]);
        if names.iter().any(|n| self.store.stored_dtype(n) != first) {
            return Ok(None);
        }
        let mut parts = Vec::with_capacity(prefixes.len());
        for (n, &out) in names.iter().zip(out_dims) {
            parts.push(self.store.linear(n, out, in_dim)?);
        }
        let dtype = parts[0].dtype;
        if parts.iter().any(|w| w.dtype != dtype) {
            return Ok(None);
        }
        let total: usize = out_dims.iter().sum();
        let bytes = if self.store.planning() {
            vec![0u8; dtype.bytes_for(total, in_dim)]
        } else {
            let mut bytes = Vec::with_capacity(dtype.bytes_for(total, in_dim));
            for w in &parts {
                bytes.extend_from_slice(&w.bytes);
            }
            bytes
        };
        drop(parts);
        let w =
            self.ops
                .upload_weight(&HostWeight::new(dtype, total, in_dim, Cow::Owned(bytes))?)?;
        let b = if bias {
            let mut v = Vec::with_capacity(total);
            for (p, &out) in prefixes.iter().zip(out_dims) {
                v.extend(self.store.f32s(&format!("{p}.bias"), &[out], Init::Small)?);
            }
            Some(self.ops.upload(&v, 1, total)?)
        } else {
            None
        };
        Ok(Some(Linear {
            w,
            b,
            out_dim: total,
            lora: None,
            origin: Origin {
                name: prefixes.join("+"),
                shape: vec![total, in_dim],
                stacked: true,
                ..Origin::default()
            },
        }))
    }

    /// Output rows `[r0, r0 + n)` of a `Linear(in→out)`: FiLM generators emit `[γ; β]` stacked
    /// and are loaded as two halves so no column split is needed at run time.
    pub fn linear_rows(
        &self,
        prefix: &str,
        in_dim: usize,
        out_dim: usize,
        r0: usize,
        n: usize,
        bias: bool,
    ) -> Result<Linear<O>> {
        // Only the rows used are counted: both halves of a generator add up to it once.
        let part = Some((n, out_dim));
        let full = self.store.matrix_part(
            &format!("{prefix}.weight"),
            &[out_dim, in_dim],
            out_dim,
            in_dim,
            part,
        )?;
        let rb = full.dtype.row_bytes(in_dim);
        let bytes = &full.bytes[r0 * rb..(r0 + n) * rb];
        let w = self.ops.upload_weight(&HostWeight::new(
            full.dtype,
            n,
            in_dim,
            Cow::Borrowed(bytes),
        )?)?;
        let b = if bias {
            let v =
                self.store
                    .f32s_part(&format!("{prefix}.bias"), &[out_dim], Init::Small, part)?;
            Some(self.ops.upload(&v[r0..r0 + n], 1, n)?)
        } else {
            None
        };
        Ok(Linear {
            w,
            b,
            out_dim: n,
            lora: None,
            origin: Origin {
                name: prefix.to_string(),
                shape: vec![out_dim, in_dim],
                rows: (n != out_dim).then_some((r0, n)),
                base: prefix.to_string(),
                ..Origin::default()
            },
        })
    }

    /// A Conv2d with kernel = stride = patch, viewed as `[D, C·p·p]`.
    pub fn patch_conv(&self, prefix: &str, d: usize, c: usize, p: usize) -> Result<Linear<O>> {
        let w = self
            .store
            .matrix(&format!("{prefix}.weight"), &[d, c, p, p], d, c * p * p)?;
        let w = self.ops.upload_weight(&w)?;
        let b = Some(self.vec(&format!("{prefix}.bias"), d, Init::Small)?);
        Ok(Linear {
            w,
            b,
            out_dim: d,
            lora: None,
            origin: Origin {
                name: prefix.to_string(),
                shape: vec![d, c, p, p],
                base: prefix.to_string(),
                ..Origin::default()
            },
        })
    }

    pub fn layernorm(&self, prefix: &str, d: usize, eps: f32) -> Result<Norm<O>> {
        Ok(Norm {
            w: self.vec(&format!("{prefix}.weight"), d, Init::Norm)?,
            b: Some(self.vec(&format!("{prefix}.bias"), d, Init::Small)?),
            eps,
            name: prefix.to_string(),
            dim: d,
        })
    }

    pub fn rmsnorm(&self, prefix: &str, d: usize, eps: f32) -> Result<Norm<O>> {
        Ok(Norm {
            w: self.vec(&format!("{prefix}.weight"), d, Init::Norm)?,
            b: None,
            eps,
            name: prefix.to_string(),
            dim: d,
        })
    }

    /// The first of `names` that exists (checkpoints name LayerScale `gamma` or `scale_factor`).
    pub fn first_of(&self, names: &[String]) -> Result<String> {
        for (i, n) in names.iter().enumerate() {
            if self.has(&Optional::alias(n, i)) {
                return Ok(n.clone());
            }
        }
        ensure!(!names.is_empty(), "no candidate names");
        // Report the canonical name.
        self.store.info(&names[0]).map(|_| names[0].clone())
    }
}
