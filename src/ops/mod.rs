//! The op interface. Model code is written once against [`Ops`]; the GPU backend
//! ([`crate::gpu::GpuOps`]) and the CPU reference ([`crate::cpu::CpuOps`]) implement it with the
//! same signatures, so that GPU/CPU parity is checked op by op rather than hoped for.
//!
//! Conventions: every activation is a row-major f32 matrix `[rows, cols]` (tokens × channels).
//! Per-channel vectors (biases, norm weights, FiLM γ/β, LayerScale) are `[1, cols]` tensors.
//! Matrices that come from checkpoints are [`Ops::Weight`]s, kept in their stored dtype and laid
//! out as PyTorch does (`Linear(a→b)` stores `[b, a]`).
//!
//! [`check`] holds every op's shape contract; both backends run it before they compute.

pub mod backward;
pub mod check;
pub mod count;

use crate::dtype::DType;
use anyhow::Result;
use std::borrow::Cow;

/// The ops that compute (every [`Ops`] method but data movement and `reshape`), for what is
/// said per op: parity tolerances, reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum OpKind {
    Linear,
    LoraLinear,
    LinearResidual,
    PatchEmbed,
    LayerNorm,
    LayerNormFilm,
    RmsNorm,
    Attention,
    Rope,
    Activation,
    SiluMul,
    Residual,
    Film,
    MeanTokens,
    ConcatTokens,
    ConcatChannels,
    SliceTokens,
    GatherRows,
}

impl OpKind {
    pub const ALL: [OpKind; 18] = [
        OpKind::Linear,
        OpKind::LoraLinear,
        OpKind::LinearResidual,
        OpKind::PatchEmbed,
        OpKind::LayerNorm,
        OpKind::LayerNormFilm,
        OpKind::RmsNorm,
        OpKind::Attention,
        OpKind::Rope,
        OpKind::Activation,
        OpKind::SiluMul,
        OpKind::Residual,
        OpKind::Film,
        OpKind::MeanTokens,
        OpKind::ConcatTokens,
        OpKind::ConcatChannels,
        OpKind::SliceTokens,
        OpKind::GatherRows,
    ];

    /// The name of the [`Ops`] method.
    pub fn name(self) -> &'static str {
        match self {
            OpKind::Linear => "linear",
            OpKind::LoraLinear => "lora_linear",
            OpKind::LinearResidual => "linear_residual",
            OpKind::PatchEmbed => "patch_embed",
            OpKind::LayerNorm => "layernorm",
            OpKind::LayerNormFilm => "layernorm_film",
            OpKind::RmsNorm => "rmsnorm",
            OpKind::Attention => "attention",
            OpKind::Rope => "rope",
            OpKind::Activation => "activation",
            OpKind::SiluMul => "silu_mul",
            OpKind::Residual => "residual",
            OpKind::Film => "film",
            OpKind::MeanTokens => "mean_tokens",
            OpKind::ConcatTokens => "concat_tokens",
            OpKind::ConcatChannels => "concat_channels",
            OpKind::SliceTokens => "slice_tokens",
            OpKind::GatherRows => "gather_rows",
        }
    }
}

impl std::fmt::Display for OpKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for OpKind {
    type Err = anyhow::Error;

    /// The op named exactly so; any other name is an error.
    fn from_str(s: &str) -> Result<OpKind> {
        OpKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = OpKind::ALL.iter().map(|k| k.name()).collect();
                anyhow::anyhow!("no op named {s:?} (ops: {})", names.join(", "))
            })
    }
}

/// An activation fused into the epilogue of `linear`, or applied on its own by [`Ops::activation`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Act {
    None,
    /// Exact GELU, `x·Φ(x)` with the erf form (PyTorch's default `nn.GELU()`).
    Gelu,
    /// GELU with the tanh approximation (`approximate="tanh"`).
    GeluTanh,
    Relu,
    /// `x·sigmoid(x)`.
    Silu,
}

impl Act {
    /// The code the shaders use (`shaders/common/activations.wgsl`).
    pub fn code(self) -> u32 {
        match self {
            Act::None => 0,
            Act::Gelu => 1,
            Act::GeluTanh => 2,
            Act::Relu => 3,
            Act::Silu => 4,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Act::None => "none",
            Act::Gelu => "gelu",
            Act::GeluTanh => "gelu_tanh",
            Act::Relu => "relu",
            Act::Silu => "silu",
        }
    }

    /// The reference definition, in f64, shared by the CPU backend.
    pub fn apply_f64(self, x: f64) -> f64 {
        match self {
            Act::None => x,
            Act::Gelu => 0.5 * x * (1.0 + libm::erf(x / std::f64::consts::SQRT_2)),
            Act::GeluTanh => {
                let c = (2.0 / std::f64::consts::PI).sqrt();
                0.5 * x * (1.0 + (c * (x + 0.044715 * x * x * x)).tanh())
            }
            Act::Relu => x.max(0.0),
            Act::Silu => x / (1.0 + (-x).exp()),
        }
    }
}

/// Multi-head scaled dot-product attention over `q [Lq, *]`, `k`/`v [Lk, *]`.
///
/// Heads are contiguous column blocks of `head_dim`. The column offsets let the three inputs be
/// views into one fused QKV projection (`q_col = 0, k_col = D, v_col = 2D`) without copies.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AttnParams {
    pub num_heads: usize,
    /// Key/value heads (grouped-query attention when smaller than `num_heads`).
    pub num_kv_heads: usize,
    pub head_dim: usize,
    pub q_col: usize,
    pub k_col: usize,
    pub v_col: usize,
    /// Causal mask: key `j` is visible to query `i` when `j <= i + (Lk - Lq)`.
    pub causal: bool,
    /// Softmax scale, normally `1/sqrt(head_dim)`.
    pub scale: f32,
}

impl AttnParams {
    pub fn new(num_heads: usize, head_dim: usize) -> Self {
        AttnParams {
            num_heads,
            num_kv_heads: num_heads,
            head_dim,
            q_col: 0,
            k_col: 0,
            v_col: 0,
            causal: false,
            scale: 1.0 / (head_dim as f32).sqrt(),
        }
    }

    /// Views into a fused `[L, 3·H·hd]` QKV tensor, q then k then v (timm's layout).
    pub fn fused_qkv(num_heads: usize, head_dim: usize) -> Self {
        let d = num_heads * head_dim;
        AttnParams {
            q_col: 0,
            k_col: d,
            v_col: 2 * d,
            ..Self::new(num_heads, head_dim)
        }
    }
}

/// Rotary position embedding in the Hugging Face `rotate_half` layout: within each head the
/// first half of the channels pairs with the second half. The first `num_heads · head_dim`
/// columns are rotated and any further ones copied unchanged, so a fused `[Q | K | V]`
/// projection is rotated in one op with Q and K counted as `heads + kv_heads` heads.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RopeParams {
    pub num_heads: usize,
    pub head_dim: usize,
    pub theta: f32,
    /// Position of row 0.
    pub pos_offset: usize,
}

/// The cos/sin table `[positions, head_dim/2]` both backends use, computed as transformers'
/// `LlamaRotaryEmbedding` does: `inv_freq` in f32, the angle `pos·inv_freq` rounded to f32, and
/// its cosine/sine correctly rounded. The table is made on the host because GPU `sin`/`cos` are
/// only specified on [-π, π] and positions reach hundreds of radians.
pub fn rope_table(theta: f32, head_dim: usize, positions: usize) -> (Vec<f32>, Vec<f32>) {
    let half = head_dim / 2;
    let inv_freq: Vec<f32> = (0..half)
        .map(|i| 1.0 / theta.powf((2 * i) as f32 / head_dim as f32))
        .collect();
    let mut cos = Vec::with_capacity(positions * half);
    let mut sin = Vec::with_capacity(positions * half);
    for p in 0..positions {
        for &f in &inv_freq {
            let angle = (p as f32 * f) as f64;
            cos.push(angle.cos() as f32);
            sin.push(angle.sin() as f32);
        }
    }
    (cos, sin)
}

/// A weight matrix on the host, in its stored dtype: `rows × cols` little-endian values.
#[derive(Clone, Debug)]
pub struct HostWeight<'a> {
    pub dtype: DType,
    pub rows: usize,
    pub cols: usize,
    pub bytes: Cow<'a, [u8]>,
}

impl<'a> HostWeight<'a> {
    pub fn new(dtype: DType, rows: usize, cols: usize, bytes: Cow<'a, [u8]>) -> Result<Self> {
        let want = dtype.bytes_for(rows, cols);
        anyhow::ensure!(
            bytes.len() == want,
            "weight [{rows}, {cols}] {dtype} needs {want} bytes, got {}",
            bytes.len()
        );
        Ok(HostWeight {
            dtype,
            rows,
            cols,
            bytes,
        })
    }

    /// Round f32 values to `dtype` (quantize them, for a block-quantized one) and keep them in
    /// that dtype.
    pub fn from_f32(dtype: DType, rows: usize, cols: usize, values: &[f32]) -> HostWeight<'static> {
        assert_eq!(values.len(), rows * cols);
        HostWeight {
            dtype,
            rows,
            cols,
            bytes: Cow::Owned(dtype.encode_rows(values, cols.max(1))),
        }
    }

    /// The values widened (dequantized) to f32: what every kernel computes with.
    pub fn to_f32(&self) -> Vec<f32> {
        if self.dtype.is_quantized() {
            let mut v = vec![0.0; self.rows * self.cols];
            self.dtype.decode_rows_into(&self.bytes, self.cols, &mut v);
            return v;
        }
        self.dtype.decode(&self.bytes)
    }
}

/// The ops a policy step is made of. On the CPU each method is a reference function of the same
/// name in [`crate::cpu`] (`linear_residual` is the default below). On the GPU each is a wrapper
/// in `gpu::kernels` over one or more WGSL files in `shaders/`: most have a file of their own;
/// `linear`, `lora_linear` and `linear_residual` share the `linear*.wgsl` variants (picked by
/// shape and adapter), `layernorm_film` is `layernorm.wgsl` with FiLM switched on,
/// `patch_embed` is a gather then `linear`, the concats and `slice_tokens` share
/// `copy_block.wgsl`, and `reshape` runs no kernel. Both backends check shapes with
/// [`check`] first, so a bad shape is the same error on either.
pub trait Ops {
    type Tensor;
    type Weight;

    /// What this backend runs on, e.g. `"gpu: llvmpipe (vulkan)"` or `"cpu: faer"`.
    fn describe(&self) -> String;

    // ---- data movement -------------------------------------------------------------------
    fn upload(&self, data: &[f32], rows: usize, cols: usize) -> Result<Self::Tensor>;
    fn download(&self, t: &Self::Tensor) -> Result<Vec<f32>>;
    fn shape(&self, t: &Self::Tensor) -> (usize, usize);
    fn upload_weight(&self, w: &HostWeight<'_>) -> Result<Self::Weight>;
    fn weight_shape(&self, w: &Self::Weight) -> (usize, usize);
    /// Whether uploaded weights live in host memory (the CPU backend), so that a model's weights
    /// count against the host memory budget ([`crate::memory`]); a GPU backend copies each to
    /// the device and keeps no host copy.
    fn weights_in_host_memory(&self) -> bool {
        false
    }
    /// Wait until every op issued so far has finished (for timing; a no-op on the CPU).
    fn sync(&self) -> Result<()> {
        Ok(())
    }
    /// Backend-specific checks on an op's output (the GPU backend verifies guard bytes).
    fn check_output(&self, _t: &Self::Tensor) -> Result<()> {
        Ok(())
    }

    /// The model is about to run a transformer block (`what`) on `x`, or has finished a stack
    /// of them (`what` ending in `_end`). Computes nothing; the training cost counter
    /// (`crate::train::count`) sizes activation checkpointing from these marks.
    fn mark(&self, _what: &str, _x: &Self::Tensor) {}

    // ---- matrix products -----------------------------------------------------------------
    /// `act(x·Wᵀ + b)`: `x [M, K]`, `W [N, K]`, `b [1, N]` → `[M, N]`.
    fn linear(
        &self,
        x: &Self::Tensor,
        w: &Self::Weight,
        b: Option<&Self::Tensor>,
        act: Act,
    ) -> Result<Self::Tensor>;

    /// `x·Wᵀ + b + s·(x·Aᵀ)·Bᵀ` with unmerged LoRA factors `A [r, K]`, `B [N, r]`, `s = α/r`.
    fn lora_linear(
        &self,
        x: &Self::Tensor,
        w: &Self::Weight,
        b: Option<&Self::Tensor>,
        lora_a: &Self::Weight,
        lora_b: &Self::Weight,
        scale: f32,
    ) -> Result<Self::Tensor>;

    /// `res + s ⊙ (x·Wᵀ + b)`, `s [1, N]` LayerScale or none: a residual branch's output
    /// projection with the residual add in its epilogue. The default is `linear` then
    /// `residual`, which is also the reference the fused GPU kernels are checked against.
    fn linear_residual(
        &self,
        x: &Self::Tensor,
        w: &Self::Weight,
        b: Option<&Self::Tensor>,
        res: &Self::Tensor,
        scale: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor> {
        check::linear_residual(
            self.shape(x),
            self.weight_shape(w),
            b.map(|b| self.shape(b)),
            self.shape(res),
            scale.map(|s| self.shape(s)),
        )?;
        let y = self.linear(x, w, b, Act::None)?;
        self.residual(res, &y, scale)
    }

    /// Conv2d with kernel = stride = `patch`: `img [C, H·W]` (channel planes, row-major),
    /// `W [D, C·patch·patch]` (PyTorch's `[D, C, p, p]` flattened), `b [1, D]` →
    /// `[(H/p)·(W/p), D]`, patches row-major.
    fn patch_embed(
        &self,
        img: &Self::Tensor,
        height: usize,
        width: usize,
        patch: usize,
        w: &Self::Weight,
        b: &Self::Tensor,
    ) -> Result<Self::Tensor>;

    // ---- normalisation -------------------------------------------------------------------
    fn layernorm(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: &Self::Tensor,
        eps: f32,
    ) -> Result<Self::Tensor>;
    /// `(LN(x)·w + b)·(1 + γ) + β` in one pass (TacFiLM's pre-attention FiLM).
    fn layernorm_film(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: &Self::Tensor,
        gamma: &Self::Tensor,
        beta: &Self::Tensor,
        eps: f32,
    ) -> Result<Self::Tensor>;
    fn rmsnorm(&self, x: &Self::Tensor, w: &Self::Tensor, eps: f32) -> Result<Self::Tensor>;

    // ---- attention -----------------------------------------------------------------------
    /// Softmax attention; output `[Lq, num_heads·head_dim]`.
    fn attention(
        &self,
        q: &Self::Tensor,
        k: &Self::Tensor,
        v: &Self::Tensor,
        p: &AttnParams,
    ) -> Result<Self::Tensor>;
    fn rope(&self, x: &Self::Tensor, p: &RopeParams) -> Result<Self::Tensor>;

    // ---- element-wise --------------------------------------------------------------------
    fn activation(&self, x: &Self::Tensor, act: Act) -> Result<Self::Tensor>;
    /// SwiGLU: `silu(gate)·up`.
    /// `gu [M, 2I]`, the gate and up projections side by side (one stacked product) →
    /// `silu(gate)·up [M, I]`.
    fn silu_mul(&self, gu: &Self::Tensor) -> Result<Self::Tensor>;
    /// Residual add `x + s⊙y`, with `s [1, cols]` a per-channel scale (LayerScale) or none.
    fn residual(
        &self,
        x: &Self::Tensor,
        y: &Self::Tensor,
        scale: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor>;
    /// FiLM affine `x·(1 + γ) + β` with per-channel `γ`, `β` (post-attention placement).
    fn film(
        &self,
        x: &Self::Tensor,
        gamma: &Self::Tensor,
        beta: &Self::Tensor,
    ) -> Result<Self::Tensor>;

    // ---- token bookkeeping ---------------------------------------------------------------
    /// Mean over rows: `[L, D]` → `[1, D]`.
    fn mean_tokens(&self, x: &Self::Tensor) -> Result<Self::Tensor>;
    /// Stack along rows (all inputs share `cols`).
    fn concat_tokens(&self, parts: &[&Self::Tensor]) -> Result<Self::Tensor>;
    /// Place side by side along columns (all inputs share `rows`).
    fn concat_channels(&self, parts: &[&Self::Tensor]) -> Result<Self::Tensor>;
    /// The same row-major data viewed as `[rows, cols]` (no kernel: metadata only).
    fn reshape(&self, x: &Self::Tensor, rows: usize, cols: usize) -> Result<Self::Tensor>;
    /// Rows `[start, start + len)`.
    fn slice_tokens(&self, x: &Self::Tensor, start: usize, len: usize) -> Result<Self::Tensor>;
    /// Embedding lookup: row `ids[i]` of `table [V, D]` → `[ids.len(), D]`.
    fn gather_rows(&self, table: &Self::Weight, ids: &[u32]) -> Result<Self::Tensor>;
}
