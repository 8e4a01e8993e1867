//! The backward op contract: [`Backward`], the gradient of every [`Ops`] method a training step
//! differentiates, with the loss, the optimiser and the gradient bookkeeping of
//! `../shared/reference/training.md` (the L1 loss of §2, AdamW and global-norm clipping of §3).
//!
//! Conventions are the forward's: tensors are row-major f32 `[rows, cols]`, per-channel
//! gradients (biases, norm weights, LayerScale, FiLM γ/β) are `[1, cols]`, a weight's gradient
//! is an f32 tensor in the weight's PyTorch layout (`dW [N, K]` for `W [N, K]`). Every method
//! takes the upstream gradient `dy` of its forward's output and returns the gradients of the
//! forward's inputs; inputs that are never trained or never need a gradient (an image, token
//! ids, a frozen base weight) get none, and what is wanted is said per call where it varies.
//! A forward input whose gradient is `dy` itself (the residual of `residual` and
//! `linear_residual`) gets no copy: the caller reuses `dy`.
//!
//! [`shapes`] holds each backward op's shape contract, built on the forward's
//! [`crate::ops::check`]; a backend runs it before it computes, so a bad shape is the same error
//! text on every backend.
//!
//! Implemented twice: the CPU reference (`crate::cpu::backward`, checked against central
//! finite differences of independent f64 forwards) and the WGSL kernels (`crate::gpu::backward`,
//! checked against the reference by `crate::parity::backward`). `crate::train` differentiates the
//! whole policy with them; `tests/train_fixtures.rs` checks that against PyTorch autograd.

use super::check::{self, Shape};
use super::{Act, AttnParams, Ops, RopeParams};
use anyhow::Result;

/// Which gradients of a `linear`-like op to compute. The frozen base of a LoRA layer never has
/// `dw`; a layer's first input (pixels, the first activation of a frozen tower) needs no `dx`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LinearWants {
    pub dx: bool,
    pub dw: bool,
    pub db: bool,
}

impl LinearWants {
    /// A layer trained fully, inside the network: `dx`, `dW` and `db`.
    pub const ALL: LinearWants = LinearWants {
        dx: true,
        dw: true,
        db: true,
    };
    /// A frozen layer inside the network: only `dx`.
    pub const DX: LinearWants = LinearWants {
        dx: true,
        dw: false,
        db: false,
    };
}

/// Gradients of `linear` (of its pre-activation output; see [`Backward::linear_backward`]).
#[derive(Clone, Debug)]
pub struct LinearGrads<T> {
    /// `[M, K]`.
    pub dx: Option<T>,
    /// `[N, K]`.
    pub dw: Option<T>,
    /// `[1, N]`.
    pub db: Option<T>,
}

/// Gradients of `lora_linear`: the factors always, the input and the bias when asked.
#[derive(Clone, Debug)]
pub struct LoraGrads<T> {
    /// `[M, K]`.
    pub dx: Option<T>,
    /// `[r, K]`, the gradient of `lora_A`.
    pub da: T,
    /// `[N, r]`, the gradient of `lora_B`.
    pub db_lora: T,
    /// `[1, N]`, the gradient of the base bias (frozen in the paper's recipe; `--full` trains it).
    pub dbias: Option<T>,
}

/// Gradients of `linear_residual` (the residual's gradient is `dy` itself).
#[derive(Clone, Debug)]
pub struct LinearResidualGrads<T> {
    pub dx: Option<T>,
    pub dw: Option<T>,
    pub db: Option<T>,
    /// `[1, N]`, the LayerScale's gradient.
    pub dscale: Option<T>,
}

/// Gradients of a normalisation: `layernorm` (`dw`, `db`), `rmsnorm` (`dw`) and
/// `layernorm_film` (also `dgamma`, `dbeta`, always: FiLM generators are trained).
#[derive(Clone, Debug)]
pub struct NormGrads<T> {
    pub dx: T,
    pub dw: Option<T>,
    pub db: Option<T>,
    pub dgamma: Option<T>,
    pub dbeta: Option<T>,
}

/// Gradients of `attention`, one per input, each holding only the columns the op reads:
/// `dq [Lq, H·hd]`, `dk`/`dv [Lk, Hkv·hd]`. For a fused QKV input laid out
/// `[Q | K | V]` (`q_col = 0`, `k_col = H·hd`, `v_col = (H + Hkv)·hd`), its gradient is
/// `concat_channels(dq, dk, dv)`.
#[derive(Clone, Debug)]
pub struct AttnGrads<T> {
    pub dq: T,
    pub dk: T,
    pub dv: T,
}

/// Gradients of `residual` `x + s⊙y` (the gradient of `x` is `dout` itself).
#[derive(Clone, Debug)]
pub struct ResidualGrads<T> {
    /// `s ⊙ dout` (a copy of `dout` without a scale).
    pub dy: T,
    pub dscale: Option<T>,
}

/// Gradients of `film` `x·(1 + γ) + β`.
#[derive(Clone, Debug)]
pub struct FilmGrads<T> {
    pub dx: T,
    pub dgamma: T,
    pub dbeta: T,
}

/// The L1 loss of one (micro-)batch and its gradient.
#[derive(Clone, Debug)]
pub struct L1Loss<T> {
    /// `[1, 1]`: `grad_scale · mean |pred − target|`.
    pub loss: T,
    /// The gradient of `loss` with respect to `pred`, of `pred`'s shape.
    pub dpred: T,
}

/// AdamW's hyperparameters, as `torch.optim.AdamW` takes them (Python floats, so f64).
/// [`Default`] is `training.md` §3: lr 5e-4, β = (0.9, 0.999), ε = 1e-8, weight decay 0.01.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamW {
    /// This step's learning rate (warm-up and decay are the caller's schedule).
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamW {
    fn default() -> Self {
        AdamW {
            lr: 5e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// The backward of every op a training step differentiates, written once for every backend
/// like [`Ops`]. The forward of a training step is [`Ops`] itself, with two provisions:
/// attention runs as [`Backward::attention_with_stats`] (keeping each row's softmax max and sum),
/// and a `linear` whose activation has a derivative needing its input runs with `Act::None`
/// followed by [`Ops::activation`], so that the pre-activation is kept.
///
/// Parameters that are trained are f32 tensors; [`Backward::weight_from_tensor`] makes the
/// [`Ops::Weight`] that the forward's matrix ops read from one after each optimiser step.
pub trait Backward: Ops {
    // ---- parameters and gradient bookkeeping ---------------------------------------------
    /// An f32 weight holding `t`'s values (a trained matrix entering the forward).
    fn weight_from_tensor(&self, t: &Self::Tensor) -> Result<Self::Weight>;

    /// A zero tensor (a gradient accumulator).
    fn zeros(&self, rows: usize, cols: usize) -> Result<Self::Tensor> {
        let n = rows
            .checked_mul(cols)
            .ok_or_else(|| anyhow::anyhow!("zeros: [{rows}, {cols}] overflows"))?;
        self.upload(&vec![0.0; n], rows, cols)
    }

    /// `acc += g`: gradient accumulation over micro-batches (each micro-batch's loss already
    /// carries OFT's `1/G`, see [`Backward::l1_loss`]).
    fn accumulate(&self, acc: &mut Self::Tensor, g: &Self::Tensor) -> Result<()>;

    /// `t *= s` in place.
    fn scale_in_place(&self, t: &mut Self::Tensor, s: f32) -> Result<()>;

    /// `Σ g²` over every element of every tensor, accumulated in f64 in a fixed order.
    fn sum_squares(&self, grads: &[&Self::Tensor]) -> Result<f64>;

    /// `torch.nn.utils.clip_grad_norm_` (L2): the global norm `n` of all `grads` is returned and
    /// every gradient multiplied by `min(max_norm / (n + 1e-6), 1)`.
    fn clip_grad_norm(&self, grads: &mut [&mut Self::Tensor], max_norm: f32) -> Result<f32> {
        let norm = {
            let all: Vec<&Self::Tensor> = grads.iter().map(|g| &**g).collect();
            self.sum_squares(&all)?.sqrt()
        };
        let coef = max_norm as f64 / (norm + 1e-6);
        if coef < 1.0 {
            for g in grads.iter_mut() {
                self.scale_in_place(g, coef as f32)?;
            }
        }
        Ok(norm as f32)
    }

    /// One AdamW step of `torch.optim.AdamW` (no amsgrad): `step` counts from 1;
    /// `p ← p·(1 − lr·wd)`, `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
    /// `p ← p − lr/(1−β₁ᵗ) · m / (√v/√(1−β₂ᵗ) + ε)`. `m` and `v` start at zero.
    fn adamw(
        &self,
        p: &mut Self::Tensor,
        g: &Self::Tensor,
        m: &mut Self::Tensor,
        v: &mut Self::Tensor,
        step: u64,
        hp: &AdamW,
    ) -> Result<()>;

    // ---- loss ----------------------------------------------------------------------------
    /// `training.md` §2's loss: the mean absolute error over every element of `pred`
    /// (`[B·K, A]`: batch × chunk × action dims), times `grad_scale` (`1/G` with `G`
    /// accumulated micro-batches, as OFT divides each micro-batch's loss; 1 otherwise).
    /// The gradient is `grad_scale · sign(pred − target) / (B·K·A)`, with `sign(0) = 0` as
    /// PyTorch's.
    fn l1_loss(
        &self,
        pred: &Self::Tensor,
        target: &Self::Tensor,
        grad_scale: f32,
    ) -> Result<L1Loss<Self::Tensor>>;

    // ---- matrix products -----------------------------------------------------------------
    /// `linear` backward, from `dy`, the gradient of the pre-activation output `x·Wᵀ + b`
    /// (chain [`Backward::activation_backward`] first for a fused activation):
    /// `dx = dy·W`, `dW = dyᵀ·x`, `db = Σ_rows dy`. `W` is read in its stored dtype, a block of
    /// rows widened at a time.
    fn linear_backward(
        &self,
        x: &Self::Tensor,
        w: &Self::Weight,
        dy: &Self::Tensor,
        want: LinearWants,
    ) -> Result<LinearGrads<Self::Tensor>>;

    /// `lora_linear` backward with `t = x·Aᵀ`, `u = dy·B`: `dB = s·dyᵀ·t`, `dA = s·uᵀ·x`,
    /// `dx = dy·W + s·u·A`, `dbias = Σ_rows dy`. The frozen base `W` is read in place in its
    /// stored dtype (never widened into a whole f32 copy) and gets no gradient.
    #[allow(clippy::too_many_arguments)]
    fn lora_linear_backward(
        &self,
        x: &Self::Tensor,
        w: &Self::Weight,
        lora_a: &Self::Weight,
        lora_b: &Self::Weight,
        scale: f32,
        dy: &Self::Tensor,
        want_dx: bool,
        want_dbias: bool,
    ) -> Result<LoraGrads<Self::Tensor>>;

    /// `linear_residual` `res + s ⊙ (x·Wᵀ + b)` backward: the product's gradients from
    /// `s ⊙ dy`, and `ds = Σ_rows dy ⊙ (x·Wᵀ + b)` when `want_dscale` (the branch is recomputed;
    /// `b` is the forward's bias). The residual's gradient is `dy`.
    #[allow(clippy::too_many_arguments)]
    fn linear_residual_backward(
        &self,
        x: &Self::Tensor,
        w: &Self::Weight,
        b: Option<&Self::Tensor>,
        scale: Option<&Self::Tensor>,
        dy: &Self::Tensor,
        want: LinearWants,
        want_dscale: bool,
    ) -> Result<LinearResidualGrads<Self::Tensor>>;

    /// `patch_embed` backward for its parameters (the image needs no gradient):
    /// `(dW [D, C·p·p], db [1, D])`.
    fn patch_embed_backward(
        &self,
        img: &Self::Tensor,
        height: usize,
        width: usize,
        patch: usize,
        w: &Self::Weight,
        dy: &Self::Tensor,
    ) -> Result<(Self::Tensor, Self::Tensor)>;

    // ---- normalisation -------------------------------------------------------------------
    /// `layernorm` backward; the row statistics are recomputed from `x`. With `x̂` the
    /// normalised row and `g = dy ⊙ w`: `dx = (g − mean(g) − x̂·mean(g ⊙ x̂))/σ`,
    /// `dw = Σ_rows dy ⊙ x̂`, `db = Σ_rows dy` (when `want_params`).
    fn layernorm_backward(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        eps: f32,
        dy: &Self::Tensor,
        want_params: bool,
    ) -> Result<NormGrads<Self::Tensor>>;

    /// `layernorm_film` `z·(1 + γ) + β`, `z = LN(x)·w + b`, backward: `dγ = Σ_rows dy ⊙ z`,
    /// `dβ = Σ_rows dy`, then `layernorm_backward` of `dy ⊙ (1 + γ)`.
    #[allow(clippy::too_many_arguments)]
    fn layernorm_film_backward(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: &Self::Tensor,
        gamma: &Self::Tensor,
        eps: f32,
        dy: &Self::Tensor,
        want_params: bool,
    ) -> Result<NormGrads<Self::Tensor>>;

    /// `rmsnorm` backward: with `x̂ = x/rms`, `g = dy ⊙ w`: `dx = (g − x̂·mean(g ⊙ x̂))/rms`,
    /// `dw = Σ_rows dy ⊙ x̂`.
    fn rmsnorm_backward(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        eps: f32,
        dy: &Self::Tensor,
        want_params: bool,
    ) -> Result<NormGrads<Self::Tensor>>;

    // ---- attention -----------------------------------------------------------------------
    /// [`Ops::attention`] that also returns its softmax statistics `[Lq, 2·H]`: column `h` the
    /// row max `mᵢ` of head `h`'s scaled scores over visible keys, column `H + h` the row sum
    /// `lᵢ = Σⱼ exp(sᵢⱼ − mᵢ)`. The training forward runs this in place of `attention`.
    fn attention_with_stats(
        &self,
        q: &Self::Tensor,
        k: &Self::Tensor,
        v: &Self::Tensor,
        p: &AttnParams,
    ) -> Result<(Self::Tensor, Self::Tensor)>;

    /// `attention` backward as flash attention's: per block of queries, the scores are
    /// recomputed, `P = exp(s − m)/l` from the saved statistics, `Dᵢ = Σ dOᵢ ⊙ Oᵢ`,
    /// `dS = P ⊙ (dO·Vᵀ − D)`, `dQ = scale·dS·K`, `dK += scale·dSᵀ·Q`, `dV += Pᵀ·dO`; no more than
    /// one block of queries' scores exists at a time per head in flight. Bidirectional, causal
    /// and cross attention, grouped-query heads and column offsets as the forward.
    #[allow(clippy::too_many_arguments)]
    fn attention_backward(
        &self,
        q: &Self::Tensor,
        k: &Self::Tensor,
        v: &Self::Tensor,
        out: &Self::Tensor,
        stats: &Self::Tensor,
        dout: &Self::Tensor,
        p: &AttnParams,
    ) -> Result<AttnGrads<Self::Tensor>>;

    /// `rope` backward: each pair rotated by the transposed rotation (the same cos/sin table);
    /// the copied columns pass `dy` through.
    fn rope_backward(&self, dy: &Self::Tensor, p: &RopeParams) -> Result<Self::Tensor>;

    // ---- element-wise --------------------------------------------------------------------
    /// `dy ⊙ act'(x)` with `x` the activation's input. ReLU's derivative at 0 is 0 (PyTorch's).
    fn activation_backward(
        &self,
        x: &Self::Tensor,
        act: Act,
        dy: &Self::Tensor,
    ) -> Result<Self::Tensor>;

    /// `silu_mul` backward: `d gu [M, 2I]` = `[dy ⊙ u ⊙ silu'(g) | dy ⊙ silu(g)]`.
    fn silu_mul_backward(&self, gu: &Self::Tensor, dy: &Self::Tensor) -> Result<Self::Tensor>;

    /// `residual` `x + s⊙y` backward: `dy = s ⊙ dout`, `ds = Σ_rows dout ⊙ y` when
    /// `want_dscale` (`y` is then needed; it is not read otherwise).
    fn residual_backward(
        &self,
        y: &Self::Tensor,
        scale: Option<&Self::Tensor>,
        dout: &Self::Tensor,
        want_dscale: bool,
    ) -> Result<ResidualGrads<Self::Tensor>>;

    /// `film` backward: `dx = dout ⊙ (1 + γ)`, `dγ = Σ_rows dout ⊙ x`, `dβ = Σ_rows dout`.
    fn film_backward(
        &self,
        x: &Self::Tensor,
        gamma: &Self::Tensor,
        dout: &Self::Tensor,
    ) -> Result<FilmGrads<Self::Tensor>>;

    // ---- token bookkeeping ---------------------------------------------------------------
    /// `mean_tokens` backward: `dy [1, D]` / `rows`, broadcast to `[rows, D]`.
    fn mean_tokens_backward(&self, dy: &Self::Tensor, rows: usize) -> Result<Self::Tensor>;

    /// `concat_tokens` backward: `dy` split into parts of `rows[i]` rows.
    fn concat_tokens_backward(
        &self,
        dy: &Self::Tensor,
        rows: &[usize],
    ) -> Result<Vec<Self::Tensor>>;

    /// `concat_channels` backward: `dy` split into parts of `cols[i]` columns.
    fn concat_channels_backward(
        &self,
        dy: &Self::Tensor,
        cols: &[usize],
    ) -> Result<Vec<Self::Tensor>>;

    /// `slice_tokens` backward: `[rows, D]`, zero but for `dy` at rows `[start, start + len)`.
    fn slice_tokens_backward(
        &self,
        dy: &Self::Tensor,
        rows: usize,
        start: usize,
    ) -> Result<Self::Tensor>;

    /// `gather_rows` backward (the embedding's): `[table_rows, D]`, row `ids[i]` accumulating
    /// `dy`'s row `i` (a scatter-add, in the order of `ids`, so repeated ids add up).
    fn gather_rows_backward(
        &self,
        dy: &Self::Tensor,
        ids: &[u32],
        table_rows: usize,
    ) -> Result<Self::Tensor>;
}

/// The shape contract of every backward op: each function takes the shapes of the op's
/// arguments, checks the forward's contract with [`crate::ops::check`] and that every gradient
/// argument has the shape of what it is the gradient of.
pub mod shapes {
    use super::*;
    use anyhow::ensure;

    /// `dy` is the gradient of an output of shape `out`.
    pub fn grad(op: &str, name: &str, dy: Shape, out: Shape) -> Result<()> {
        ensure!(
            dy == out,
            "{op}: {name} is [{}, {}], the output [{}, {}]",
            dy.0,
            dy.1,
            out.0,
            out.1
        );
        Ok(())
    }

    pub fn linear(x: Shape, w: Shape, dy: Shape) -> Result<()> {
        grad("linear_backward", "dy", dy, check::linear(x, w, None)?)
    }

    pub fn lora(x: Shape, w: Shape, a: Shape, bm: Shape, dy: Shape) -> Result<()> {
        grad(
            "lora_linear_backward",
            "dy",
            dy,
            check::lora(x, w, None, a, bm)?,
        )
    }

    pub fn linear_residual(
        x: Shape,
        w: Shape,
        b: Option<Shape>,
        scale: Option<Shape>,
        dy: Shape,
    ) -> Result<()> {
        let out = check::linear(x, w, b)?;
        check::linear_residual(x, w, b, out, scale)?;
        grad("linear_residual_backward", "dy", dy, out)
    }

    pub fn patch_embed(
        img: Shape,
        height: usize,
        width: usize,
        patch: usize,
        w: Shape,
        dy: Shape,
    ) -> Result<()> {
        let out = check::patch_embed(img, height, width, patch, w, (1, w.0))?;
        grad("patch_embed_backward", "dy", dy, out)
    }

    pub fn layernorm(x: Shape, w: Shape, dy: Shape) -> Result<()> {
        grad("layernorm_backward", "dy", dy, check::layernorm(x, w, w)?)
    }

    pub fn layernorm_film(x: Shape, w: Shape, b: Shape, gamma: Shape, dy: Shape) -> Result<()> {
        let out = check::layernorm_film(x, w, b, gamma, gamma)?;
        grad("layernorm_film_backward", "dy", dy, out)
    }

    pub fn rmsnorm(x: Shape, w: Shape, dy: Shape) -> Result<()> {
        grad("rmsnorm_backward", "dy", dy, check::rmsnorm(x, w)?)
    }

    pub fn attention(
        q: Shape,
        k: Shape,
        v: Shape,
        out: Shape,
        stats: Shape,
        dout: Shape,
        p: &AttnParams,
    ) -> Result<()> {
        let o = check::attention(q, k, v, p)?;
        grad("attention_backward", "out", out, o)?;
        grad("attention_backward", "dout", dout, o)?;
        grad("attention_backward", "stats", stats, (q.0, 2 * p.num_heads))
    }

    pub fn rope(dy: Shape, p: &RopeParams) -> Result<()> {
        check::rope(dy, p).map(drop)
    }

    pub fn activation(x: Shape, dy: Shape) -> Result<()> {
        grad("activation_backward", "dy", dy, check::activation(x)?)
    }

    pub fn silu_mul(gu: Shape, dy: Shape) -> Result<()> {
        grad("silu_mul_backward", "dy", dy, check::silu_mul(gu)?)
    }

    pub fn residual(y: Shape, scale: Option<Shape>, dout: Shape) -> Result<()> {
        grad(
            "residual_backward",
            "dout",
            dout,
            check::residual(y, y, scale)?,
        )
    }

    pub fn film(x: Shape, gamma: Shape, dout: Shape) -> Result<()> {
        grad("film_backward", "dout", dout, check::film(x, gamma, gamma)?)
    }

    pub fn mean_tokens(dy: Shape, rows: usize) -> Result<()> {
        ensure!(rows > 0, "mean_tokens_backward: no tokens");
        ensure!(
            dy.0 == 1,
            "mean_tokens_backward: dy is [{}, {}], expected [1, {}]",
            dy.0,
            dy.1,
            dy.1
        );
        Ok(())
    }

    pub fn concat_tokens(dy: Shape, rows: &[usize]) -> Result<()> {
        ensure!(!rows.is_empty(), "concat_tokens_backward: no parts");
        let total = rows.iter().try_fold(0usize, |a, &r| a.checked_add(r));
        ensure!(
            total == Some(dy.0),
            "concat_tokens_backward: parts of {rows:?} rows, dy has {}",
            dy.0
        );
        Ok(())
    }

    pub fn concat_channels(dy: Shape, cols: &[usize]) -> Result<()> {
        ensure!(!cols.is_empty(), "concat_channels_backward: no parts");
        let total = cols.iter().try_fold(0usize, |a, &c| a.checked_add(c));
        ensure!(
            total == Some(dy.1),
            "concat_channels_backward: parts of {cols:?} columns, dy has {}",
            dy.1
        );
        Ok(())
    }

    pub fn slice_tokens(dy: Shape, rows: usize, start: usize) -> Result<()> {
        check::slice_tokens((rows, dy.1), start, dy.0).map(drop)
    }

    pub fn gather_rows(dy: Shape, ids: &[u32], table_rows: usize) -> Result<()> {
        let out = check::gather_rows((table_rows, dy.1), ids)?;
        grad("gather_rows_backward", "dy", dy, out)
    }

    pub fn l1_loss(pred: Shape, target: Shape) -> Result<()> {
        check::same_shape("l1_loss", pred, target)?;
        ensure!(pred.0 * pred.1 > 0, "l1_loss: no elements");
        Ok(())
    }

    pub fn adamw(p: Shape, g: Shape, m: Shape, v: Shape, step: u64) -> Result<()> {
        check::same_shape("adamw gradient", p, g)?;
        check::same_shape("adamw first moment", p, m)?;
        check::same_shape("adamw second moment", p, v)?;
        ensure!(step >= 1, "adamw: steps count from 1");
        Ok(())
    }

    pub fn accumulate(acc: Shape, g: Shape) -> Result<()> {
        check::same_shape("accumulate", acc, g)
    }
}
