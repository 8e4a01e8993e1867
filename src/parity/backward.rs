//! The backward ops' parity: every [`Backward`] method on the GPU against the CPU reference.
//!
//! The forward harness's method ([`super`]) applied to training: each case builds its
//! inputs from one seed on both backends (uploaded identically; attention's saved output and
//! softmax statistics come from the CPU reference on both sides, so the backward kernel is
//! judged on its own), runs one backward op, reads back every gradient it returns and checks
//! each against the CPU's with NMSE and max-abs error against the op's line in [`tolerance`],
//! for NaN/Inf (in guard mode every fresh GPU output is NaN-filled, so an element never written
//! fails), and through [`Ops::check_output`] for guard bytes around every output (an
//! out-of-bounds write fails the case). A gradient returned that was not asked for, or missing
//! when asked for, fails too. One rule differs from the forward's: a gradient that is zero by
//! the math (a one-key attention's dq) is rounding noise on both sides, so where every reference
//! value is within the op's absolute bound of zero, that bound alone judges it.
//!
//! The cases follow the forward's ([`super::cases`]): every forward case's shape and
//! weight dtype gets the backward of its op (see `from_forward`), plus what only the backward
//! has: which gradients are wanted, grouped-query and cross attention with fused QKV, repeated
//! ids, one realistic width (K = N = 1024) per matrix op, the loss, AdamW over several steps,
//! accumulation, scaling, the global norm and clipping. The harness is generic over the
//! backend under test, so it runs (and is tested) with [`CpuOps`] on both sides too. Used by
//! `tacfilm parity` and `cargo test -p kernels-test --test parity_backward`.

use super::forward::{self as parity, weight};
use super::{compare, CaseResult, OutputResult, Report, Tolerance};
use crate::cpu::CpuOps;
use crate::dtype::DType;
use crate::ops::backward::{AdamW as AdamWParams, Backward, LinearWants};
use crate::ops::{Act, AttnParams, Ops, RopeParams};
use crate::rng::SplitMix64;
use anyhow::{bail, Result};

/// Every [`Backward`] method, for what is said per op: tolerances, reports, `--op`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum BackwardOp {
    LinearBackward,
    LoraLinearBackward,
    LinearResidualBackward,
    PatchEmbedBackward,
    LayerNormBackward,
    LayerNormFilmBackward,
    RmsNormBackward,
    AttentionWithStats,
    AttentionBackward,
    RopeBackward,
    ActivationBackward,
    SiluMulBackward,
    ResidualBackward,
    FilmBackward,
    MeanTokensBackward,
    ConcatTokensBackward,
    ConcatChannelsBackward,
    SliceTokensBackward,
    GatherRowsBackward,
    L1Loss,
    AdamW,
    Accumulate,
    ScaleInPlace,
    SumSquares,
    ClipGradNorm,
    Zeros,
    WeightFromTensor,
}

impl BackwardOp {
    pub const ALL: [BackwardOp; 27] = [
        BackwardOp::LinearBackward,
        BackwardOp::LoraLinearBackward,
        BackwardOp::LinearResidualBackward,
        BackwardOp::PatchEmbedBackward,
        BackwardOp::LayerNormBackward,
        BackwardOp::LayerNormFilmBackward,
        BackwardOp::RmsNormBackward,
        BackwardOp::AttentionWithStats,
        BackwardOp::AttentionBackward,
        BackwardOp::RopeBackward,
        BackwardOp::ActivationBackward,
        BackwardOp::SiluMulBackward,
        BackwardOp::ResidualBackward,
        BackwardOp::FilmBackward,
        BackwardOp::MeanTokensBackward,
        BackwardOp::ConcatTokensBackward,
        BackwardOp::ConcatChannelsBackward,
        BackwardOp::SliceTokensBackward,
        BackwardOp::GatherRowsBackward,
        BackwardOp::L1Loss,
        BackwardOp::AdamW,
        BackwardOp::Accumulate,
        BackwardOp::ScaleInPlace,
        BackwardOp::SumSquares,
        BackwardOp::ClipGradNorm,
        BackwardOp::Zeros,
        BackwardOp::WeightFromTensor,
    ];

    /// The name of the [`Backward`] method.
    pub fn name(self) -> &'static str {
        use BackwardOp::*;
        match self {
            LinearBackward => "linear_backward",
            LoraLinearBackward => "lora_linear_backward",
            LinearResidualBackward => "linear_residual_backward",
            PatchEmbedBackward => "patch_embed_backward",
            LayerNormBackward => "layernorm_backward",
            LayerNormFilmBackward => "layernorm_film_backward",
            RmsNormBackward => "rmsnorm_backward",
            AttentionWithStats => "attention_with_stats",
            AttentionBackward => "attention_backward",
            RopeBackward => "rope_backward",
            ActivationBackward => "activation_backward",
            SiluMulBackward => "silu_mul_backward",
            ResidualBackward => "residual_backward",
            FilmBackward => "film_backward",
            MeanTokensBackward => "mean_tokens_backward",
            ConcatTokensBackward => "concat_tokens_backward",
            ConcatChannelsBackward => "concat_channels_backward",
            SliceTokensBackward => "slice_tokens_backward",
            GatherRowsBackward => "gather_rows_backward",
            L1Loss => "l1_loss",
            AdamW => "adamw",
            Accumulate => "accumulate",
            ScaleInPlace => "scale_in_place",
            SumSquares => "sum_squares",
            ClipGradNorm => "clip_grad_norm",
            Zeros => "zeros",
            WeightFromTensor => "weight_from_tensor",
        }
    }
}

impl std::fmt::Display for BackwardOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for BackwardOp {
    type Err = anyhow::Error;

    /// The op named exactly so; any other name is an error.
    fn from_str(s: &str) -> Result<BackwardOp> {
        BackwardOp::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = BackwardOp::ALL.iter().map(|k| k.name()).collect();
                anyhow::anyhow!("no backward op named {s:?} (ops: {})", names.join(", "))
            })
    }
}

/// The per-op thresholds of the backward, all in one place, applied to every gradient the op
/// returns. As in the forward, both backends read the same (widened) weight values, inputs are
/// scaled so that gradients are O(1) (upstream gradients feeding a sum over rows are scaled by
/// 1/√rows), and what remains is f32 rounding in another order (the CPU reference sums
/// reductions over rows in f64, a GPU in f32) and the GPU's transcendental functions. The match
/// is exhaustive, so a new op must be given its own line.
pub fn tolerance(op: BackwardOp) -> Tolerance {
    use BackwardOp::*;
    let t = |nmse, max_abs| Tolerance { nmse, max_abs };
    match op {
        // Three products per op (dx = dy·W of length N, dW = dyᵀ·x and db = Σ dy of length M),
        // each f32 dot products in another order: the forward's bound (relative √len·2⁻²⁴,
        // NMSE its square, two orders of margin at 11008), while a dropped row of a reduction or
        // a tile off by one is NMSE ≳ 1e-4. LoRA chains two (u = dy·B, then uᵀ·x), which only
        // rounds u once more; linear_residual's dscale recomputes the branch (length K) and sums
        // it over M.
        LinearBackward | LoraLinearBackward | LinearResidualBackward | PatchEmbedBackward => {
            t(1e-9, 1e-4)
        }
        // Four row reductions per row (mean, variance, mean(g), mean(g⊙x̂)) in f32 trees against
        // f64, the recomputed 1/σ through the GPU's inverseSqrt (a few ulp), a difference of
        // O(1) terms in dx, and column sums over up to 600 rows for the parameters: the
        // forward's NMSE and 2.5× its absolute bound.
        LayerNormBackward | LayerNormFilmBackward | RmsNormBackward => t(1e-10, 5e-5),
        // The output is the forward's (NMSE 1e-10); the statistics hold the row max (a dot
        // product, exact up to its rounding) and the row sum l = Σ exp(s − m), which reaches Lk
        // (257 in the suite) and carries the GPU exp's few ulp per term: 5e-4 absolute is 2e-6
        // relative at the largest l. NMSE keeps the output as tight as the forward's.
        AttentionWithStats => t(1e-10, 5e-4),
        // P = exp(s − m)/l recomputed with the GPU's exp from the saved statistics, D = Σ dO⊙O,
        // then three products of length hd, Lk and Lq (dQ over keys, dK and dV over every query
        // block): the matrix products' bound. A key block skipped, a query block missing from
        // dK/dV or a mask off by one is NMSE ≳ 1e-4.
        AttentionBackward => t(1e-9, 1e-4),
        // The transposed rotation from the same host cos/sin table: two products and a sum per
        // element, as the forward.
        RopeBackward => t(1e-12, 1e-6),
        // The derivatives use the forward's functions (erf fit accurate to 1.2e-7 relative,
        // exp, tanh) on inputs up to |x| = 8, GELU-tanh's 1 − tanh² cancelling near saturation:
        // the forward's bound.
        ActivationBackward => t(1e-10, 1e-5),
        // silu'(g) = σ(g)(1 + g(1 − σ(g))) from one exp, times u and dy (up to 4 each): a few
        // ulp of values up to ~20.
        SiluMulBackward => t(1e-11, 5e-6),
        // One product per element (exact in f32 on both sides) and a column sum of products
        // over at most a few hundred rows in f32 against f64.
        ResidualBackward | FilmBackward => t(1e-12, 1e-6),
        // dy/rows broadcast: one division (WGSL allows 2.5 ulp) against f64-then-rounded.
        MeanTokensBackward => t(1e-12, 1e-6),
        // Pure data movement, zero fill, and a scatter-add that the contract orders by ids
        // (f32 additions in the same order as the reference): bit-identical.
        ConcatTokensBackward
        | ConcatChannelsBackward
        | SliceTokensBackward
        | GatherRowsBackward => t(0.0, 0.0),
        // dpred = ±grad_scale/n rounded once either side; the loss is an f32 reduction over up
        // to 14k elements on a GPU (≈√n·2⁻²⁴ relative, 7e-6 at 14k if summed sequentially)
        // against f64.
        L1Loss => t(1e-10, 1e-5),
        // Per step: moments in f32 (β as f32 on a GPU against f64 on the CPU: an ulp or two),
        // sqrt and a division of a few ulp each, the update at most lr in size; parameters are
        // O(1), so a few steps stay within ~10 ulp. A missing bias correction moves p by ~lr.
        AdamW => t(1e-12, 1e-6),
        // f32 additions and products are correctly rounded everywhere: bit-identical.
        Accumulate | ScaleInPlace => t(0.0, 0.0),
        // WGSL has no f64: Σ g² (scaled to ≈ 1/3 here) is an f32 reduction on the GPU against
        // f64 in a fixed order on the CPU, and clipping scales every gradient by a coefficient
        // derived from it. 5e-6 is ~40 ulp of the sum, NMSE 1e-11 a relative 3e-6.
        SumSquares | ClipGradNorm => t(1e-11, 5e-6),
        // Exact zeros; the f32 values of a tensor copied into a weight and read back by
        // gather_rows (itself exact in the forward's parity).
        Zeros | WeightFromTensor => t(0.0, 0.0),
    }
}

/// The shape of an attention case. Fused cases read q, k and v from one `[L, (H + 2·Hkv)·hd]`
/// tensor at column offsets `0`, `H·hd`, `(H + Hkv)·hd`; they need `lq == lk`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AttnShape {
    pub lq: usize,
    pub lk: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub hd: usize,
    pub causal: bool,
    pub fused: bool,
}

impl AttnShape {
    pub fn params(&self) -> AttnParams {
        let mut p = AttnParams::new(self.heads, self.hd);
        p.num_kv_heads = self.kv_heads;
        p.causal = self.causal;
        if self.fused {
            p.q_col = 0;
            p.k_col = self.heads * self.hd;
            p.v_col = (self.heads + self.kv_heads) * self.hd;
        }
        p
    }

    fn describe(&self) -> String {
        let AttnShape {
            lq,
            lk,
            heads,
            kv_heads,
            hd,
            causal,
            fused,
        } = *self;
        format!(
            "lq={lq} lk={lk} heads={heads} kv_heads={kv_heads} hd={hd} causal={causal} fused_qkv={fused}"
        )
    }
}

/// One backward parity case: an op, the dtype of the weights it reads (f32 where it reads none)
/// and its shape, with which gradients are wanted where the op lets the caller choose.
#[derive(Clone, Debug)]
pub enum BackwardCase {
    Linear {
        m: usize,
        k: usize,
        n: usize,
        dtype: DType,
        want: LinearWants,
    },
    Lora {
        m: usize,
        k: usize,
        n: usize,
        r: usize,
        dtype: DType,
        want_dx: bool,
        want_dbias: bool,
    },
    LinearResidual {
        m: usize,
        k: usize,
        n: usize,
        dtype: DType,
        bias: bool,
        scale: bool,
        want: LinearWants,
        want_dscale: bool,
    },
    /// The weight is only a shape here (the backward reads the image and dy), so f32 only.
    PatchEmbed {
        c: usize,
        h: usize,
        w: usize,
        patch: usize,
        d: usize,
    },
    LayerNorm {
        rows: usize,
        cols: usize,
        film: bool,
        want_params: bool,
    },
    RmsNorm {
        rows: usize,
        cols: usize,
        want_params: bool,
    },
    /// `attention_with_stats`: the output and the statistics.
    AttentionStats(AttnShape),
    /// `attention_backward` from the CPU's output and statistics.
    Attention(AttnShape),
    Rope {
        rows: usize,
        heads: usize,
        hd: usize,
        theta: f32,
        offset: usize,
        extra: usize,
    },
    Activation {
        rows: usize,
        cols: usize,
        act: Act,
    },
    SiluMul {
        rows: usize,
        cols: usize,
    },
    Residual {
        rows: usize,
        cols: usize,
        scale: bool,
        want_dscale: bool,
    },
    Film {
        rows: usize,
        cols: usize,
    },
    MeanTokens {
        rows: usize,
        cols: usize,
    },
    ConcatTokens {
        rows: Vec<usize>,
        cols: usize,
    },
    ConcatChannels {
        rows: usize,
        cols: Vec<usize>,
    },
    SliceTokens {
        rows: usize,
        cols: usize,
        start: usize,
        len: usize,
    },
    /// `ids` ids into a table of `vocab` rows, the first and last rows among them and every
    /// third id a repeat of an earlier one.
    GatherRows {
        vocab: usize,
        cols: usize,
        ids: usize,
    },
    L1Loss {
        rows: usize,
        cols: usize,
        grad_scale: f32,
    },
    /// `steps` AdamW steps numbered from `first_step`, moments from zero, a fresh gradient each.
    AdamW {
        rows: usize,
        cols: usize,
        steps: u64,
        first_step: u64,
        hp: AdamWParams,
    },
    /// `parts` gradients accumulated into a non-zero accumulator.
    Accumulate {
        rows: usize,
        cols: usize,
        parts: usize,
    },
    ScaleInPlace {
        rows: usize,
        cols: usize,
        s: f32,
    },
    SumSquares {
        shapes: Vec<(usize, usize)>,
    },
    ClipGradNorm {
        shapes: Vec<(usize, usize)>,
        max_norm: f32,
    },
    Zeros {
        rows: usize,
        cols: usize,
    },
    /// A tensor made a weight, read back whole through `gather_rows`.
    WeightFromTensor {
        rows: usize,
        cols: usize,
    },
}

fn wants(w: LinearWants) -> String {
    let names: Vec<&str> = [(w.dx, "dx"), (w.dw, "dw"), (w.db, "db")]
        .into_iter()
        .filter_map(|(on, n)| on.then_some(n))
        .collect();
    if names.is_empty() {
        "none".into()
    } else {
        names.join("+")
    }
}

impl BackwardCase {
    /// The op the case runs.
    pub fn kind(&self) -> BackwardOp {
        use BackwardCase as C;
        use BackwardOp as K;
        match self {
            C::Linear { .. } => K::LinearBackward,
            C::Lora { .. } => K::LoraLinearBackward,
            C::LinearResidual { .. } => K::LinearResidualBackward,
            C::PatchEmbed { .. } => K::PatchEmbedBackward,
            C::LayerNorm { film: false, .. } => K::LayerNormBackward,
            C::LayerNorm { film: true, .. } => K::LayerNormFilmBackward,
            C::RmsNorm { .. } => K::RmsNormBackward,
            C::AttentionStats(_) => K::AttentionWithStats,
            C::Attention(_) => K::AttentionBackward,
            C::Rope { .. } => K::RopeBackward,
            C::Activation { .. } => K::ActivationBackward,
            C::SiluMul { .. } => K::SiluMulBackward,
            C::Residual { .. } => K::ResidualBackward,
            C::Film { .. } => K::FilmBackward,
            C::MeanTokens { .. } => K::MeanTokensBackward,
            C::ConcatTokens { .. } => K::ConcatTokensBackward,
            C::ConcatChannels { .. } => K::ConcatChannelsBackward,
            C::SliceTokens { .. } => K::SliceTokensBackward,
            C::GatherRows { .. } => K::GatherRowsBackward,
            C::L1Loss { .. } => K::L1Loss,
            C::AdamW { .. } => K::AdamW,
            C::Accumulate { .. } => K::Accumulate,
            C::ScaleInPlace { .. } => K::ScaleInPlace,
            C::SumSquares { .. } => K::SumSquares,
            C::ClipGradNorm { .. } => K::ClipGradNorm,
            C::Zeros { .. } => K::Zeros,
            C::WeightFromTensor { .. } => K::WeightFromTensor,
        }
    }

    /// The op's name (its [`Backward`] method).
    pub fn op(&self) -> &'static str {
        self.kind().name()
    }

    /// The dtype of the weights the op reads (f32 for ops that read none).
    pub fn dtype(&self) -> DType {
        match self {
            BackwardCase::Linear { dtype, .. }
            | BackwardCase::Lora { dtype, .. }
            | BackwardCase::LinearResidual { dtype, .. } => *dtype,
            _ => DType::F32,
        }
    }

    pub fn shape(&self) -> String {
        use BackwardCase as C;
        match self {
            C::Linear { m, k, n, want, .. } => format!("m={m} k={k} n={n} wants={}", wants(*want)),
            C::Lora {
                m,
                k,
                n,
                r,
                want_dx,
                want_dbias,
                ..
            } => format!("m={m} k={k} n={n} r={r} dx={want_dx} dbias={want_dbias}"),
            C::LinearResidual {
                m,
                k,
                n,
                bias,
                scale,
                want,
                want_dscale,
                ..
            } => format!(
                "m={m} k={k} n={n} bias={bias} scale={scale} wants={} dscale={want_dscale}",
                wants(*want)
            ),
            C::PatchEmbed { c, h, w, patch, d } => format!("c={c} {h}x{w} patch={patch} d={d}"),
            C::LayerNorm {
                rows,
                cols,
                want_params,
                ..
            }
            | C::RmsNorm {
                rows,
                cols,
                want_params,
            } => format!("{rows}x{cols} params={want_params}"),
            C::AttentionStats(s) | C::Attention(s) => s.describe(),
            C::Rope {
                rows,
                heads,
                hd,
                theta,
                offset,
                extra,
            } => format!(
                "rows={rows} heads={heads} hd={hd} theta={theta} offset={offset} extra={extra}"
            ),
            C::Activation { rows, cols, act } => format!("{rows}x{cols} {}", act.name()),
            C::SiluMul { rows, cols }
            | C::Film { rows, cols }
            | C::MeanTokens { rows, cols }
            | C::Zeros { rows, cols }
            | C::WeightFromTensor { rows, cols } => format!("{rows}x{cols}"),
            C::Residual {
                rows,
                cols,
                scale,
                want_dscale,
            } => format!("{rows}x{cols} scale={scale} dscale={want_dscale}"),
            C::ConcatTokens { rows, cols } => format!("rows={rows:?} cols={cols}"),
            C::ConcatChannels { rows, cols } => format!("rows={rows} cols={cols:?}"),
            C::SliceTokens {
                rows,
                cols,
                start,
                len,
            } => format!("{rows}x{cols} [{start}..+{len}]"),
            C::GatherRows { vocab, cols, ids } => format!("vocab={vocab} cols={cols} ids={ids}"),
            C::L1Loss {
                rows,
                cols,
                grad_scale,
            } => format!("{rows}x{cols} grad_scale={grad_scale}"),
            C::AdamW {
                rows,
                cols,
                steps,
                first_step,
                hp,
            } => format!(
                "{rows}x{cols} steps {first_step}..={} lr={} betas=({}, {}) eps={} wd={}",
                first_step + steps - 1,
                hp.lr,
                hp.beta1,
                hp.beta2,
                hp.eps,
                hp.weight_decay
            ),
            C::Accumulate { rows, cols, parts } => format!("{rows}x{cols} parts={parts}"),
            C::ScaleInPlace { rows, cols, s } => format!("{rows}x{cols} s={s}"),
            C::SumSquares { shapes } => format!("{shapes:?}"),
            C::ClipGradNorm { shapes, max_norm } => format!("{shapes:?} max_norm={max_norm}"),
        }
    }

    /// Run the case on `o` from inputs made from `seed` (both backends see identical inputs;
    /// `cpu` makes attention's saved output and statistics) and read back every value it
    /// returns, in a fixed order, after the backend's output check (guard bytes on the GPU).
    pub fn run<B: Backward>(&self, o: &B, cpu: &CpuOps, seed: u64) -> Result<Vec<Output>> {
        let mut inp = Inputs {
            o,
            rng: SplitMix64::new(seed),
        };
        let mut out = Outputs {
            o,
            list: Vec::new(),
        };
        let inv_sqrt = |rows: usize| 1.0 / (rows.max(1) as f32).sqrt();
        match *self {
            BackwardCase::Linear {
                m,
                k,
                n,
                dtype,
                want,
            } => {
                let x = inp.t(m, k, 1.0)?;
                let w = weight(o, seed ^ 1, dtype, n, k)?;
                let dy = inp.t(m, n, inv_sqrt(m))?;
                let g = o.linear_backward(&x, &w, &dy, want)?;
                out.want("dx", want.dx, g.dx.as_ref())?;
                out.want("dw", want.dw, g.dw.as_ref())?;
                out.want("db", want.db, g.db.as_ref())?;
            }
            BackwardCase::Lora {
                m,
                k,
                n,
                r,
                dtype,
                want_dx,
                want_dbias,
            } => {
                let x = inp.t(m, k, 1.0)?;
                let w = weight(o, seed ^ 1, dtype, n, k)?;
                let a = weight(o, seed ^ 2, dtype, r, k)?;
                let bm = weight(o, seed ^ 3, dtype, n, r)?;
                let dy = inp.t(m, n, inv_sqrt(m))?;
                // OFT's α = min(r, 16).
                let s = (r.min(16) as f32) / r as f32;
                let g = o.lora_linear_backward(&x, &w, &a, &bm, s, &dy, want_dx, want_dbias)?;
                out.want("dx", want_dx, g.dx.as_ref())?;
                out.put("da", &g.da)?;
                out.put("db_lora", &g.db_lora)?;
                out.want("dbias", want_dbias, g.dbias.as_ref())?;
            }
            BackwardCase::LinearResidual {
                m,
                k,
                n,
                dtype,
                bias,
                scale,
                want,
                want_dscale,
            } => {
                let x = inp.t(m, k, 1.0)?;
                let w = weight(o, seed ^ 1, dtype, n, k)?;
                let b = inp.t(1, n, 0.5)?;
                let s = inp.t(1, n, 0.3)?;
                let dy = inp.t(m, n, inv_sqrt(m))?;
                let g = o.linear_residual_backward(
                    &x,
                    &w,
                    bias.then_some(&b),
                    scale.then_some(&s),
                    &dy,
                    want,
                    want_dscale,
                )?;
                out.want("dx", want.dx, g.dx.as_ref())?;
                out.want("dw", want.dw, g.dw.as_ref())?;
                out.want("db", want.db, g.db.as_ref())?;
                out.want("dscale", want_dscale, g.dscale.as_ref())?;
            }
            BackwardCase::PatchEmbed {
                c,
                h,
                w: width,
                patch,
                d,
            } => {
                let img = inp.t(c, h * width, 1.0)?;
                let w = weight(o, seed ^ 1, DType::F32, d, c * patch * patch)?;
                let np = (h / patch) * (width / patch);
                let dy = inp.t(np, d, inv_sqrt(np))?;
                let (dw, db) = o.patch_embed_backward(&img, h, width, patch, &w, &dy)?;
                out.put("dw", &dw)?;
                out.put("db", &db)?;
            }
            BackwardCase::LayerNorm {
                rows,
                cols,
                film,
                want_params,
            } => {
                let x = inp.t(rows, cols, 3.0)?;
                let w = inp.t(1, cols, 1.0)?;
                let b = inp.t(1, cols, 0.5)?;
                let gamma = inp.t(1, cols, 0.5)?;
                let dy = inp.t(rows, cols, inv_sqrt(rows))?;
                let g = if film {
                    o.layernorm_film_backward(&x, &w, &b, &gamma, 1e-6, &dy, want_params)?
                } else {
                    o.layernorm_backward(&x, &w, 1e-6, &dy, want_params)?
                };
                out.put("dx", &g.dx)?;
                out.want("dw", want_params, g.dw.as_ref())?;
                out.want("db", want_params, g.db.as_ref())?;
                out.want("dgamma", film, g.dgamma.as_ref())?;
                out.want("dbeta", film, g.dbeta.as_ref())?;
            }
            BackwardCase::RmsNorm {
                rows,
                cols,
                want_params,
            } => {
                let x = inp.t(rows, cols, 3.0)?;
                let w = inp.t(1, cols, 1.0)?;
                let dy = inp.t(rows, cols, inv_sqrt(rows))?;
                let g = o.rmsnorm_backward(&x, &w, 1e-6, &dy, want_params)?;
                out.put("dx", &g.dx)?;
                out.want("dw", want_params, g.dw.as_ref())?;
                out.want("db", false, g.db.as_ref())?;
                out.want("dgamma", false, g.dgamma.as_ref())?;
                out.want("dbeta", false, g.dbeta.as_ref())?;
            }
            BackwardCase::AttentionStats(s) | BackwardCase::Attention(s) => {
                let p = s.params();
                // Scale q and k up so the softmax is peaked as well as flat across cases.
                let host: Vec<(Vec<f32>, usize, usize)> = if s.fused {
                    let cols = (s.heads + 2 * s.kv_heads) * s.hd;
                    vec![(inp.host(s.lq, cols, 1.5), s.lq, cols)]
                } else {
                    let (qc, kc) = (s.heads * s.hd, s.kv_heads * s.hd);
                    vec![
                        (inp.host(s.lq, qc, 1.5), s.lq, qc),
                        (inp.host(s.lk, kc, 1.5), s.lk, kc),
                        (inp.host(s.lk, kc, 1.0), s.lk, kc),
                    ]
                };
                let ts = host
                    .iter()
                    .map(|(v, r, c)| o.upload(v, *r, *c))
                    .collect::<Result<Vec<_>>>()?;
                let (q, k, v) = (&ts[0], &ts[1 % ts.len()], &ts[2 % ts.len()]);
                if matches!(self, BackwardCase::AttentionStats(_)) {
                    let (y, stats) = o.attention_with_stats(q, k, v, &p)?;
                    out.put("out", &y)?;
                    out.put("stats", &stats)?;
                } else {
                    // The saved output and statistics are the reference's on both sides.
                    let cts = host
                        .iter()
                        .map(|(v, r, c)| cpu.upload(v, *r, *c))
                        .collect::<Result<Vec<_>>>()?;
                    let n = cts.len();
                    let (y, stats) =
                        cpu.attention_with_stats(&cts[0], &cts[1 % n], &cts[2 % n], &p)?;
                    let y = o.upload(&cpu.download(&y)?, y.rows, y.cols)?;
                    let stats = o.upload(&cpu.download(&stats)?, stats.rows, stats.cols)?;
                    let dout = inp.t(s.lq, s.heads * s.hd, 1.0)?;
                    let g = o.attention_backward(q, k, v, &y, &stats, &dout, &p)?;
                    out.put("dq", &g.dq)?;
                    out.put("dk", &g.dk)?;
                    out.put("dv", &g.dv)?;
                }
            }
            BackwardCase::Rope {
                rows,
                heads,
                hd,
                theta,
                offset,
                extra,
            } => {
                let dy = inp.t(rows, heads * hd + extra, 1.0)?;
                let p = RopeParams {
                    num_heads: heads,
                    head_dim: hd,
                    theta,
                    pos_offset: offset,
                };
                out.put("dx", &o.rope_backward(&dy, &p)?)?;
            }
            BackwardCase::Activation { rows, cols, act } => {
                // Exact zeros among the inputs: ReLU's derivative there is 0 (PyTorch's).
                let mut xv = inp.host(rows, cols, 8.0);
                for i in (0..xv.len()).step_by(97) {
                    xv[i] = 0.0;
                }
                let x = o.upload(&xv, rows, cols)?;
                let dy = inp.t(rows, cols, 1.0)?;
                out.put("dx", &o.activation_backward(&x, act, &dy)?)?;
            }
            BackwardCase::SiluMul { rows, cols } => {
                let gu = inp.t(rows, 2 * cols, 4.0)?;
                let dy = inp.t(rows, cols, 1.0)?;
                out.put("dgu", &o.silu_mul_backward(&gu, &dy)?)?;
            }
            BackwardCase::Residual {
                rows,
                cols,
                scale,
                want_dscale,
            } => {
                let y = inp.t(rows, cols, 1.0)?;
                let s = inp.t(1, cols, 1.0)?;
                let dout = inp.t(rows, cols, inv_sqrt(rows))?;
                let g = o.residual_backward(&y, scale.then_some(&s), &dout, want_dscale)?;
                out.put("dy", &g.dy)?;
                out.want("dscale", want_dscale, g.dscale.as_ref())?;
            }
            BackwardCase::Film { rows, cols } => {
                let x = inp.t(rows, cols, 1.0)?;
                let gamma = inp.t(1, cols, 0.5)?;
                let dout = inp.t(rows, cols, inv_sqrt(rows))?;
                let g = o.film_backward(&x, &gamma, &dout)?;
                out.put("dx", &g.dx)?;
                out.put("dgamma", &g.dgamma)?;
                out.put("dbeta", &g.dbeta)?;
            }
            BackwardCase::MeanTokens { rows, cols } => {
                let dy = inp.t(1, cols, 1.0)?;
                out.put("dx", &o.mean_tokens_backward(&dy, rows)?)?;
            }
            BackwardCase::ConcatTokens { ref rows, cols } => {
                let dy = inp.t(rows.iter().sum(), cols, 1.0)?;
                for (i, part) in o.concat_tokens_backward(&dy, rows)?.iter().enumerate() {
                    out.put(format!("dpart{i}"), part)?;
                }
            }
            BackwardCase::ConcatChannels { rows, ref cols } => {
                let dy = inp.t(rows, cols.iter().sum(), 1.0)?;
                for (i, part) in o.concat_channels_backward(&dy, cols)?.iter().enumerate() {
                    out.put(format!("dpart{i}"), part)?;
                }
            }
            BackwardCase::SliceTokens {
                rows,
                cols,
                start,
                len,
            } => {
                let dy = inp.t(len, cols, 1.0)?;
                out.put("dx", &o.slice_tokens_backward(&dy, rows, start)?)?;
            }
            BackwardCase::GatherRows { vocab, cols, ids } => {
                let dy = inp.t(ids, cols, 1.0)?;
                let list = gather_ids(seed, vocab, ids);
                out.put("dtable", &o.gather_rows_backward(&dy, &list, vocab)?)?;
            }
            BackwardCase::L1Loss {
                rows,
                cols,
                grad_scale,
            } => {
                let pred = inp.host(rows, cols, 1.0);
                let mut target = inp.host(rows, cols, 1.0);
                // Ties, where the gradient is 0 (sign(0) = 0, PyTorch's).
                for i in (1..target.len()).step_by(5) {
                    target[i] = pred[i];
                }
                let (p, t) = (o.upload(&pred, rows, cols)?, o.upload(&target, rows, cols)?);
                let l = o.l1_loss(&p, &t, grad_scale)?;
                out.put("loss", &l.loss)?;
                out.put("dpred", &l.dpred)?;
            }
            BackwardCase::AdamW {
                rows,
                cols,
                steps,
                first_step,
                ref hp,
            } => {
                let mut p = inp.t(rows, cols, 1.0)?;
                let mut m = o.zeros(rows, cols)?;
                let mut v = o.zeros(rows, cols)?;
                for step in first_step..first_step + steps {
                    // Some zero gradients: m and v decay there and the step is m/(√v + ε).
                    let mut g = inp.host(rows, cols, 1.0);
                    for i in (step as usize % 7..g.len()).step_by(7) {
                        g[i] = 0.0;
                    }
                    let g = o.upload(&g, rows, cols)?;
                    o.adamw(&mut p, &g, &mut m, &mut v, step, hp)?;
                }
                out.put("p", &p)?;
                out.put("m", &m)?;
                out.put("v", &v)?;
            }
            BackwardCase::Accumulate { rows, cols, parts } => {
                let mut acc = inp.t(rows, cols, 1.0)?;
                for _ in 0..parts {
                    let g = inp.t(rows, cols, 1.0)?;
                    o.accumulate(&mut acc, &g)?;
                }
                out.put("acc", &acc)?;
            }
            BackwardCase::ScaleInPlace { rows, cols, s } => {
                let mut t = inp.t(rows, cols, 1.0)?;
                o.scale_in_place(&mut t, s)?;
                out.put("t", &t)?;
            }
            BackwardCase::SumSquares { ref shapes } => {
                let gs = inp.grads(shapes)?;
                let s = o.sum_squares(&gs.iter().collect::<Vec<_>>())?;
                out.scalar("sum", s);
            }
            BackwardCase::ClipGradNorm {
                ref shapes,
                max_norm,
            } => {
                let mut gs = inp.grads(shapes)?;
                let norm = {
                    let mut refs: Vec<&mut B::Tensor> = gs.iter_mut().collect();
                    o.clip_grad_norm(&mut refs, max_norm)?
                };
                out.scalar("norm", norm as f64);
                for (i, g) in gs.iter().enumerate() {
                    out.put(format!("g{i}"), g)?;
                }
            }
            BackwardCase::Zeros { rows, cols } => {
                out.put("zeros", &o.zeros(rows, cols)?)?;
            }
            BackwardCase::WeightFromTensor { rows, cols } => {
                let t = inp.t(rows, cols, 1.0)?;
                let w = o.weight_from_tensor(&t)?;
                if o.weight_shape(&w) != (rows, cols) {
                    bail!(
                        "weight_from_tensor: a [{rows}, {cols}] tensor made a {:?} weight",
                        o.weight_shape(&w)
                    );
                }
                let all: Vec<u32> = (0..rows as u32).collect();
                out.put("rows", &o.gather_rows(&w, &all)?)?;
            }
        }
        Ok(out.list)
    }
}

/// `ids` ids below `vocab`: row 0 first, the last row last, and every third id (from the
/// third on) a repeat of the one two before it, so that repeated ids must add up.
fn gather_ids(seed: u64, vocab: usize, ids: usize) -> Vec<u32> {
    let mut r = SplitMix64::new(seed ^ 7);
    let mut list: Vec<u32> = (0..ids).map(|_| r.below(vocab as u64) as u32).collect();
    for i in (2..ids).step_by(3) {
        list[i] = list[i - 2];
    }
    list[0] = 0;
    if ids > 1 {
        list[ids - 1] = (vocab - 1) as u32;
    }
    list
}

/// Seeded inputs, uploaded to the backend under test.
struct Inputs<'a, B: Ops> {
    o: &'a B,
    rng: SplitMix64,
}

impl<B: Ops> Inputs<'_, B> {
    fn host(&mut self, rows: usize, cols: usize, scale: f32) -> Vec<f32> {
        self.rng.vec(rows * cols, scale)
    }

    fn t(&mut self, rows: usize, cols: usize, scale: f32) -> Result<B::Tensor> {
        let v = self.host(rows, cols, scale);
        self.o.upload(&v, rows, cols)
    }

    /// Gradients of these shapes whose squares sum to about 1/3.
    fn grads(&mut self, shapes: &[(usize, usize)]) -> Result<Vec<B::Tensor>> {
        let total: usize = shapes.iter().map(|(r, c)| r * c).sum();
        let scale = 1.0 / (total.max(1) as f32).sqrt();
        shapes.iter().map(|&(r, c)| self.t(r, c, scale)).collect()
    }
}

/// A value a case returned, read back: `None` where a gradient was not asked for (and was not
/// returned).
#[derive(Clone, Debug)]
pub struct Output {
    pub name: String,
    pub value: Option<Value>,
}

/// `[rows, cols]` values read back (a scalar is `[1, 1]`).
#[derive(Clone, Debug)]
pub struct Value {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

struct Outputs<'a, B: Ops> {
    o: &'a B,
    list: Vec<Output>,
}

impl<B: Ops> Outputs<'_, B> {
    fn put(&mut self, name: impl Into<String>, t: &B::Tensor) -> Result<()> {
        let name = name.into();
        let data = self.o.download(t)?;
        self.o
            .check_output(t)
            .map_err(|e| e.context(name.clone()))?;
        let (rows, cols) = self.o.shape(t);
        self.list.push(Output {
            name,
            value: Some(Value { rows, cols, data }),
        });
        Ok(())
    }

    /// An optional gradient: asked for or not, and what came back.
    fn want(&mut self, name: &str, wanted: bool, t: Option<&B::Tensor>) -> Result<()> {
        match (wanted, t) {
            (_, Some(t)) => self.put(name, t),
            (true, None) => bail!("{name} was asked for and not returned"),
            (false, None) => {
                self.list.push(Output {
                    name: name.into(),
                    value: None,
                });
                Ok(())
            }
        }
    }

    fn scalar(&mut self, name: &str, v: f64) {
        self.list.push(Output {
            name: name.into(),
            value: Some(Value {
                rows: 1,
                cols: 1,
                data: vec![v as f32],
            }),
        });
    }
}

/// The verdict on one value a case returned.
/// Compare one value with the reference's: NMSE and max-abs error against the op's line in
/// [`tolerance`], except that NMSE is not judged where every reference value is within the
/// absolute bound of zero (see below).
fn judge(op: BackwardOp, got: &Output, reference: &Output) -> Option<OutputResult> {
    let tol = tolerance(op);
    let name = reference.name.clone();
    let mut res = OutputResult {
        name: name.clone(),
        rows: 0,
        cols: 0,
        nmse: f64::NAN,
        max_abs: f64::NAN,
        pass: false,
        error: None,
    };
    let (g, r) = match (&got.value, &reference.value) {
        (None, None) => return None,
        (None, Some(r)) => {
            (res.rows, res.cols) = (r.rows, r.cols);
            res.error = Some(format!("{name}: not returned"));
            return Some(res);
        }
        (Some(g), None) => {
            (res.rows, res.cols) = (g.rows, g.cols);
            res.error = Some(format!("{name}: returned, but not asked for"));
            return Some(res);
        }
        (Some(g), Some(r)) => (g, r),
    };
    (res.rows, res.cols) = (r.rows, r.cols);
    if (g.rows, g.cols) != (r.rows, r.cols) || g.data.len() != r.data.len() {
        res.error = Some(format!(
            "{name}: [{}, {}] with {} values, the reference [{}, {}]",
            g.rows,
            g.cols,
            g.data.len(),
            r.rows,
            r.cols
        ));
        return Some(res);
    }
    let (nmse, max_abs, finite) = compare(&g.data, &r.data);
    res.nmse = nmse;
    res.max_abs = max_abs;
    if !finite {
        res.error = Some(format!(
            "{name}: NaN or Inf in the output (an element never written?)"
        ));
    } else if !r.data.iter().all(|v| v.is_finite()) {
        res.error = Some(format!("{name}: the reference has NaN or Inf"));
    } else {
        // A gradient that is zero by the math (a one-key attention's dq and dk, a one-column
        // norm's dx) is rounding noise on both sides, and its NMSE noise over noise: where
        // every reference value is within the absolute bound of zero, that bound alone judges.
        let at_noise_floor =
            tol.max_abs > 0.0 && r.data.iter().all(|v| (v.abs() as f64) <= tol.max_abs);
        res.pass = (nmse <= tol.nmse || at_noise_floor) && max_abs <= tol.max_abs;
        if !res.pass {
            res.error = Some(format!(
                "{name}: over tolerance (nmse {nmse:.2e} ≤ {:e}, max_abs {max_abs:.2e} ≤ {:e})",
                tol.nmse, tol.max_abs
            ));
        }
    }
    Some(res)
}

/// Run one case on the backend under test and on the CPU reference, and judge every output.
pub fn check_case<G: Backward>(
    gpu: &G,
    cpu: &CpuOps,
    case: &BackwardCase,
    seed: u64,
) -> CaseResult {
    check_case_with(gpu, cpu, case, seed, &|_| {})
}

/// [`check_case`] with `tamper` applied to the outputs under test before they are judged (the
/// harness's own tests break outputs this way).
pub(crate) fn check_case_with<G: Backward>(
    gpu: &G,
    cpu: &CpuOps,
    case: &BackwardCase,
    seed: u64,
    tamper: &dyn Fn(&mut Vec<Output>),
) -> CaseResult {
    let mut res = CaseResult {
        op: case.op().to_string(),
        dtype: case.dtype().to_string(),
        shape: case.shape(),
        nmse: f64::NAN,
        max_abs: f64::NAN,
        pass: false,
        gpu_ms: 0.0,
        outputs: Some(Vec::new()),
        error: None,
    };
    let t0 = std::time::Instant::now();
    let got = case.run(gpu, cpu, seed);
    res.gpu_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut got = match got {
        Ok(g) => g,
        Err(e) => {
            res.error = Some(format!("{e:#}"));
            return res;
        }
    };
    tamper(&mut got);
    let reference = match case.run(cpu, cpu, seed) {
        Ok(r) => r,
        Err(e) => {
            res.error = Some(format!("the CPU reference failed: {e:#}"));
            return res;
        }
    };
    let names = |v: &[Output]| v.iter().map(|o| o.name.clone()).collect::<Vec<_>>();
    if names(&got) != names(&reference) {
        res.error = Some(format!(
            "returned {:?}, the reference {:?}",
            names(&got),
            names(&reference)
        ));
        return res;
    }
    let kind = case.kind();
    let outputs: Vec<OutputResult> = got
        .iter()
        .zip(&reference)
        .filter_map(|(g, r)| judge(kind, g, r))
        .collect();
    let worst = |f: fn(&OutputResult) -> f64| {
        outputs.iter().map(f).fold(0.0f64, |a, b| {
            if b.is_nan() || a.is_nan() {
                f64::NAN
            } else {
                a.max(b)
            }
        })
    };
    res.nmse = worst(|o| o.nmse);
    res.max_abs = worst(|o| o.max_abs);
    res.pass = !outputs.is_empty() && outputs.iter().all(|o| o.pass);
    let errors: Vec<&str> = outputs.iter().filter_map(|o| o.error.as_deref()).collect();
    if !errors.is_empty() {
        res.error = Some(errors.join("; "));
    } else if outputs.is_empty() {
        res.error = Some("the case returned nothing to compare".into());
    }
    res.outputs = Some(outputs);
    res
}

/// Run `cases` on `gpu` against the CPU reference and build the report.
pub fn run<G: Backward>(
    gpu: &G,
    cases: &[BackwardCase],
    mut progress: impl FnMut(&CaseResult),
) -> Report {
    let cpu = CpuOps::new();
    let mut results = Vec::with_capacity(cases.len());
    for (i, case) in cases.iter().enumerate() {
        let r = check_case(gpu, &cpu, case, 0xBAC_C0DE + i as u64);
        progress(&r);
        results.push(r);
    }
    let passed = results.iter().all(|r| r.pass);
    Report {
        backend: gpu.describe(),
        cases: results,
        passed,
    }
}

/// The backward of every forward case (its shape and weight dtype), where the op has one.
fn from_forward(c: &parity::Case, v: &mut Vec<BackwardCase>) {
    use parity::Case as F;
    use BackwardCase as B;
    match *c {
        F::Linear {
            m,
            k,
            n,
            dtype,
            bias,
            ..
        } => v.push(B::Linear {
            m,
            k,
            n,
            dtype,
            want: LinearWants {
                dx: true,
                dw: true,
                db: bias,
            },
        }),
        F::LinearResidual {
            m,
            k,
            n,
            dtype,
            scale,
        } => v.push(B::LinearResidual {
            m,
            k,
            n,
            dtype,
            bias: true,
            scale,
            want: LinearWants::ALL,
            want_dscale: scale,
        }),
        // The paper's recipe: the adapter and the input's gradient, the base bias frozen.
        F::Lora { m, k, n, r, dtype } => v.push(B::Lora {
            m,
            k,
            n,
            r,
            dtype,
            want_dx: true,
            want_dbias: false,
        }),
        F::PatchEmbed {
            c, h, w, patch, d, ..
        } => v.push(B::PatchEmbed { c, h, w, patch, d }),
        F::LayerNorm { rows, cols, film } => v.push(B::LayerNorm {
            rows,
            cols,
            film,
            want_params: true,
        }),
        F::RmsNorm { rows, cols } => v.push(B::RmsNorm {
            rows,
            cols,
            want_params: true,
        }),
        F::Attention {
            lq,
            lk,
            heads,
            kv_heads,
            hd,
            causal,
            fused,
        } => {
            let s = AttnShape {
                lq,
                lk,
                heads,
                kv_heads,
                hd,
                causal,
                fused,
            };
            v.push(B::AttentionStats(s));
            v.push(B::Attention(s));
        }
        F::Rope {
            rows,
            heads,
            hd,
            theta,
            offset,
            extra,
        } => v.push(B::Rope {
            rows,
            heads,
            hd,
            theta,
            offset,
            extra,
        }),
        F::Activation { rows, cols, act } => v.push(B::Activation { rows, cols, act }),
        F::SiluMul { rows, cols } => v.push(B::SiluMul { rows, cols }),
        F::Residual { rows, cols, scale } => v.push(B::Residual {
            rows,
            cols,
            scale,
            want_dscale: scale,
        }),
        F::Film { rows, cols } => v.push(B::Film { rows, cols }),
        F::MeanTokens { rows, cols } => v.push(B::MeanTokens { rows, cols }),
        F::ConcatTokens { ref rows, cols } => v.push(B::ConcatTokens {
            rows: rows.clone(),
            cols,
        }),
        F::ConcatChannels { rows, ref cols } => v.push(B::ConcatChannels {
            rows,
            cols: cols.clone(),
        }),
        F::SliceTokens {
            rows,
            cols,
            start,
            len,
        } => v.push(B::SliceTokens {
            rows,
            cols,
            start,
            len,
        }),
        // The embedding's gradient is a whole table: the full vocabulary (32064 × 4096, half a
        // gigabyte) is left out, as token embeddings are frozen in training.md §1.
        F::GatherRows {
            vocab, cols, ids, ..
        } => {
            if vocab * cols <= 1 << 22 {
                v.push(B::GatherRows { vocab, cols, ids });
            }
        }
    }
}

/// The backward case list: the backward of every forward case of
/// [`super::cases`]`(real_shapes)` and the backward-only cases, each once.
pub fn cases(real_shapes: bool) -> Vec<BackwardCase> {
    use BackwardCase::*;
    let mut v = Vec::new();
    for c in parity::cases(real_shapes) {
        from_forward(&c, &mut v);
    }
    let dx_only = LinearWants::DX;
    let params_only = LinearWants {
        dx: false,
        dw: true,
        db: true,
    };
    for dtype in DType::ALL {
        // One realistic width per matrix op (a ViT-L / projector layer), on the tiled paths.
        v.push(Linear {
            m: 64,
            k: 1024,
            n: 1024,
            dtype,
            want: LinearWants::ALL,
        });
        v.push(Lora {
            m: 64,
            k: 1024,
            n: 1024,
            r: 32,
            dtype,
            want_dx: true,
            want_dbias: false,
        });
        v.push(LinearResidual {
            m: 64,
            k: 1024,
            n: 1024,
            dtype,
            bias: true,
            scale: true,
            want: LinearWants::ALL,
            want_dscale: true,
        });
        // A frozen layer (dx only), a first layer (no dx) and dW alone, off the tile grid.
        v.push(Linear {
            m: 9,
            k: 129,
            n: 17,
            dtype,
            want: dx_only,
        });
        v.push(Linear {
            m: 65,
            k: 100,
            n: 130,
            dtype,
            want: params_only,
        });
        v.push(Linear {
            m: 3,
            k: 37,
            n: 53,
            dtype,
            want: LinearWants {
                dx: false,
                dw: true,
                db: false,
            },
        });
        // `--full`'s trained base bias, and a LoRA layer first in its tower (no dx).
        v.push(Lora {
            m: 5,
            k: 64,
            n: 48,
            r: 8,
            dtype,
            want_dx: true,
            want_dbias: true,
        });
        v.push(Lora {
            m: 33,
            k: 70,
            n: 45,
            r: 16,
            dtype,
            want_dx: false,
            want_dbias: true,
        });
        // LayerScale without a bias, LayerScale frozen, and neither.
        v.push(LinearResidual {
            m: 19,
            k: 37,
            n: 70,
            dtype,
            bias: false,
            scale: true,
            want: dx_only,
            want_dscale: true,
        });
        v.push(LinearResidual {
            m: 70,
            k: 64,
            n: 130,
            dtype,
            bias: true,
            scale: true,
            want: LinearWants::ALL,
            want_dscale: false,
        });
        v.push(LinearResidual {
            m: 1,
            k: 40,
            n: 33,
            dtype,
            bias: false,
            scale: false,
            want: params_only,
            want_dscale: false,
        });
    }
    v.push(PatchEmbed {
        c: 3,
        h: 112,
        w: 112,
        patch: 14,
        d: 1024,
    });
    for film in [false, true] {
        v.push(LayerNorm {
            rows: 5,
            cols: 1024,
            film,
            want_params: false,
        });
    }
    v.push(RmsNorm {
        rows: 5,
        cols: 1024,
        want_params: false,
    });
    // Grouped-query heads in a fused QKV, cross attention with GQA (a single kv head too),
    // a causal offset over two key blocks, and three query blocks (the last partial).
    for &(lq, lk, heads, kv_heads, hd, causal, fused) in &[
        (9, 9, 4, 2, 16, true, true),
        (33, 33, 6, 2, 32, false, true),
        (17, 40, 4, 1, 32, false, false),
        (5, 70, 4, 2, 64, true, false),
        (130, 130, 2, 1, 64, true, false),
    ] {
        let s = AttnShape {
            lq,
            lk,
            heads,
            kv_heads,
            hd,
            causal,
            fused,
        };
        v.push(AttentionStats(s));
        v.push(Attention(s));
    }
    v.push(Activation {
        rows: 3,
        cols: 1001,
        act: Act::None,
    });
    v.push(Residual {
        rows: 7,
        cols: 129,
        scale: true,
        want_dscale: false,
    });
    v.push(MeanTokens {
        rows: 257,
        cols: 1024,
    });
    v.push(ConcatTokens {
        rows: vec![1],
        cols: 7,
    });
    v.push(ConcatChannels {
        rows: 64,
        cols: vec![1024, 1, 31],
    });
    for &(rows, cols, start, len) in &[(20, 17, 0, 20), (20, 17, 11, 9), (1, 1, 0, 1)] {
        v.push(SliceTokens {
            rows,
            cols,
            start,
            len,
        });
    }
    for &(vocab, cols, ids) in &[(7, 130, 40), (1, 5, 3), (300, 1024, 64)] {
        v.push(GatherRows { vocab, cols, ids });
    }
    // OFT's batch (8 samples × chunk 8 × 7 action dims), a micro-batch's 1/G, one element.
    for &(rows, cols, grad_scale) in &[(64, 7, 1.0), (3, 5, 0.25), (1, 1, 1.0), (2048, 7, 0.5)] {
        v.push(L1Loss {
            rows,
            cols,
            grad_scale,
        });
    }
    let custom = AdamWParams {
        lr: 1e-2,
        beta1: 0.8,
        beta2: 0.99,
        eps: 1e-6,
        weight_decay: 0.1,
    };
    for &(rows, cols, steps, first_step, hp) in &[
        (37, 129, 3, 1, AdamWParams::default()),
        (1, 1, 1, 1, AdamWParams::default()),
        (64, 1024, 4, 1, custom),
        (5, 7, 2, 1000, AdamWParams::default()),
    ] {
        v.push(AdamW {
            rows,
            cols,
            steps,
            first_step,
            hp,
        });
    }
    for &(rows, cols, parts) in &[(37, 129, 3), (1, 1, 1), (64, 1024, 2)] {
        v.push(Accumulate { rows, cols, parts });
    }
    for &(rows, cols, s) in &[(5, 333, 0.37), (1, 1, 0.0), (64, 1024, -2.5)] {
        v.push(ScaleInPlace { rows, cols, s });
    }
    let lists = [
        vec![(1, 1)],
        vec![(33, 65), (1, 1000), (257, 96), (1, 1)],
        vec![(64, 1024), (1024, 64)],
    ];
    for shapes in &lists {
        v.push(SumSquares {
            shapes: shapes.clone(),
        });
        // Σ g² ≈ 1/3: 0.1 clips, 10 leaves the gradients as they are.
        for max_norm in [0.1, 10.0] {
            v.push(ClipGradNorm {
                shapes: shapes.clone(),
                max_norm,
            });
        }
    }
    for &(rows, cols) in &[(1, 1), (37, 129), (64, 1024)] {
        v.push(Zeros { rows, cols });
    }
    for &(rows, cols) in &[(1, 1), (45, 70), (257, 96)] {
        v.push(WeightFromTensor { rows, cols });
    }
    // Each case once (forward cases differing only in what the backward ignores, such as a
    // fused activation or the dtype of a weight it does not read, give the same case).
    let mut seen = std::collections::HashSet::new();
    v.retain(|c| seen.insert((c.op(), c.dtype(), c.shape())));
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every op's thresholds, pinned: a change here is a change of what parity accepts.
    #[test]
    fn tolerances_are_as_documented() {
        let pinned = |op: BackwardOp| match op.name() {
            "linear_backward"
            | "lora_linear_backward"
            | "linear_residual_backward"
            | "patch_embed_backward"
            | "attention_backward" => (1e-9, 1e-4),
            "layernorm_backward" | "layernorm_film_backward" | "rmsnorm_backward" => (1e-10, 5e-5),
            "attention_with_stats" => (1e-10, 5e-4),
            "rope_backward" | "residual_backward" | "film_backward" | "mean_tokens_backward" => {
                (1e-12, 1e-6)
            }
            "activation_backward" => (1e-10, 1e-5),
            "silu_mul_backward" => (1e-11, 5e-6),
            "l1_loss" => (1e-10, 1e-5),
            "adamw" => (1e-12, 1e-6),
            "sum_squares" | "clip_grad_norm" => (1e-11, 5e-6),
            "concat_tokens_backward"
            | "concat_channels_backward"
            | "slice_tokens_backward"
            | "gather_rows_backward"
            | "accumulate"
            | "scale_in_place"
            | "zeros"
            | "weight_from_tensor" => (0.0, 0.0),
            other => panic!("no pinned tolerance for {other}"),
        };
        for op in BackwardOp::ALL {
            let t = tolerance(op);
            assert_eq!((t.nmse, t.max_abs), pinned(op), "{op}");
        }
    }

    #[test]
    fn op_names_parse_and_a_misspelled_one_is_an_error() {
        for op in BackwardOp::ALL {
            assert_eq!(op.name().parse::<BackwardOp>().unwrap(), op);
        }
        for bad in ["", "linear", "linear_backwards", "AdamW", "adamw ", "sgd"] {
            let e = bad.parse::<BackwardOp>().unwrap_err();
            assert!(
                format!("{e}").contains("no backward op named"),
                "{bad:?}: {e}"
            );
        }
        let mut names: Vec<_> = BackwardOp::ALL.iter().map(|o| o.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), BackwardOp::ALL.len());
    }

    /// Every op has cases, every op reading a weight has them in every dtype, every forward
    /// op's backward has a case of each forward case's shape, and no case is listed twice.
    #[test]
    fn every_op_has_cases_in_every_dtype_it_reads() {
        for real in [false, true] {
            let list = cases(real);
            for op in BackwardOp::ALL {
                assert!(list.iter().any(|c| c.kind() == op), "no case for {op}");
            }
            for op in [
                "linear_backward",
                "lora_linear_backward",
                "linear_residual_backward",
            ] {
                for dtype in DType::ALL {
                    assert!(
                        list.iter().any(|c| c.op() == op && c.dtype() == dtype),
                        "no {dtype} case for {op}"
                    );
                }
            }
            let mut keys: Vec<_> = list
                .iter()
                .map(|c| (c.op(), c.dtype().name(), c.shape()))
                .collect();
            let n = keys.len();
            keys.sort();
            keys.dedup();
            assert_eq!(keys.len(), n, "a case is listed twice");
        }
        let fwd = parity::cases(false);
        let bwd = cases(false);
        for f in &fwd {
            let mut mapped = Vec::new();
            from_forward(f, &mut mapped);
            for b in mapped {
                assert!(
                    bwd.iter()
                        .any(|c| (c.op(), c.dtype(), c.shape()) == (b.op(), b.dtype(), b.shape())),
                    "the backward of {} {} {} is not in the list",
                    f.op(),
                    f.dtype(),
                    f.shape()
                );
            }
        }
        assert!(bwd.len() > 150, "{} cases", bwd.len());
    }

    /// The harness itself, with the CPU reference on both sides: every case runs, the
    /// reference is finite, every case has a value that is not zero, and so has every output of
    /// every op in some case (a comparison against zeros would prove little; a 1-column
    /// LayerNorm's dx is zero by the math), and every output matches exactly (the reference is
    /// deterministic).
    #[test]
    fn the_cpu_reference_against_itself_passes_every_case() {
        let cpu = CpuOps::new();
        let list = cases(false);
        let report = run(&cpu, &list, |_| {});
        for r in &report.cases {
            assert!(r.pass, "{} {} {}: {:?}", r.op, r.dtype, r.shape, r.error);
            assert_eq!((r.nmse, r.max_abs), (0.0, 0.0), "{} {}", r.op, r.shape);
        }
        assert!(report.passed);
        let mut nonzero = std::collections::BTreeMap::<(&str, String), bool>::new();
        for (i, case) in list.iter().enumerate() {
            let out = case.run(&cpu, &cpu, 99 + i as u64).unwrap();
            let mut any = false;
            for (o, v) in out.iter().filter_map(|o| o.value.as_ref().map(|v| (o, v))) {
                assert!(
                    v.data.iter().all(|x| x.is_finite()),
                    "{} {}",
                    case.op(),
                    o.name
                );
                let nz = v.data.iter().any(|&x| x != 0.0);
                any |= nz;
                *nonzero.entry((case.op(), o.name.clone())).or_default() |= nz;
            }
            let zero_by_design = matches!(
                case,
                BackwardCase::Zeros { .. } | BackwardCase::ScaleInPlace { s: 0.0, .. }
            );
            assert!(
                any || zero_by_design,
                "{} {}: every value is zero",
                case.op(),
                case.shape()
            );
        }
        for ((op, name), nz) in nonzero {
            assert!(nz || op == "zeros", "{op}: {name} is zero in every case");
        }
    }

    fn tampered(case: &BackwardCase, tamper: &dyn Fn(&mut Vec<Output>)) -> CaseResult {
        let cpu = CpuOps::new();
        check_case_with(&cpu, &cpu, case, 5, tamper)
    }

    /// Every case can fail: its largest value moved by just over the op's max-abs bound (one
    /// ulp for exact ops) in any one output fails it as over tolerance.
    #[test]
    fn every_case_fails_on_an_error_just_over_its_bound() {
        for case in cases(false) {
            let tol = tolerance(case.kind());
            let cpu = CpuOps::new();
            let out = case.run(&cpu, &cpu, 5).unwrap();
            for (idx, o) in out.iter().enumerate() {
                if o.value.is_none() {
                    continue;
                }
                let r = tampered(&case, &|got| {
                    let v = got[idx].value.as_mut().unwrap();
                    let (i, &x) = v
                        .data
                        .iter()
                        .enumerate()
                        .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
                        .unwrap();
                    v.data[i] = if tol.max_abs == 0.0 {
                        f32::from_bits(x.to_bits() + 1)
                    } else {
                        x + 1.5 * tol.max_abs as f32 + 2.0 * f32::EPSILON * x.abs()
                    };
                });
                assert!(!r.pass, "{} {} {}: passed", case.op(), case.shape(), o.name);
                let e = r.error.unwrap();
                assert!(
                    e.contains("over tolerance") && e.contains(&o.name),
                    "{}: {e}",
                    case.op()
                );
            }
        }
    }

    fn case_linear() -> BackwardCase {
        BackwardCase::Linear {
            m: 65,
            k: 100,
            n: 130,
            dtype: DType::BF16,
            want: LinearWants::ALL,
        }
    }

    #[test]
    fn an_unwritten_element_a_missing_or_extra_gradient_and_a_wrong_shape_fail() {
        let case = case_linear();
        let r = tampered(&case, &|g| g[1].value.as_mut().unwrap().data[7] = f32::NAN);
        assert!(!r.pass && r.error.unwrap().contains("dw: NaN"));
        let r = tampered(&case, &|g| g[0].value = None);
        assert!(!r.pass && r.error.unwrap().contains("dx: not returned"));
        let r = tampered(&case, &|g| {
            let v = g[2].value.as_mut().unwrap();
            v.cols -= 1;
            v.data.pop();
        });
        assert!(!r.pass && r.error.unwrap().contains("db: [1, 129]"));
        let r = tampered(&case, &|g| g.truncate(2));
        assert!(!r.pass && r.error.unwrap().contains("returned"));
        let frozen = BackwardCase::Linear {
            m: 65,
            k: 100,
            n: 130,
            dtype: DType::BF16,
            want: LinearWants::DX,
        };
        let r = tampered(&frozen, &|g| {
            g[1].value = Some(Value {
                rows: 1,
                cols: 1,
                data: vec![0.0],
            })
        });
        assert!(!r.pass && r.error.unwrap().contains("dw: returned, but not asked for"));
    }

    /// A gradient zero by the math is judged by the absolute bound alone: noise within it
    /// passes (its NMSE is noise over noise), anything over it fails.
    #[test]
    fn a_gradient_zero_by_the_math_is_judged_by_max_abs() {
        let one_key = BackwardCase::Attention(AttnShape {
            lq: 1,
            lk: 1,
            heads: 1,
            kv_heads: 1,
            hd: 8,
            causal: false,
            fused: false,
        });
        let noise = |by: f32| {
            move |g: &mut Vec<Output>| {
                for v in g[0].value.as_mut().unwrap().data.iter_mut() {
                    *v += by;
                }
            }
        };
        let r = tampered(&one_key, &noise(2e-8));
        assert!(r.pass, "{:?}", r.error);
        assert!(
            r.outputs.as_ref().unwrap()[0].nmse > 1e-9,
            "dq should be zero by the math"
        );
        let r = tampered(&one_key, &noise(2e-4));
        assert!(!r.pass && r.error.unwrap().contains("dq: over tolerance"));
    }

    /// What the mutation tests break in the kernels, done to the read-back values: a weight
    /// gradient without the last row of its reduction, a dK without its last key block, AdamW
    /// without bias correction. Each must fail.
    #[test]
    fn realistic_kernel_bugs_fail() {
        let cpu = CpuOps::new();
        // dW = Σ_m dyᵀ·x without row m − 1: recomputed from the case's own inputs.
        let (m, k, n) = (65, 100, 130);
        let case = case_linear();
        let mut rng = SplitMix64::new(5);
        let x = rng.vec(m * k, 1.0);
        let dy = rng.vec(m * n, 1.0 / (m as f32).sqrt());
        let r = tampered(&case, &|g| {
            let dw = g[1].value.as_mut().unwrap();
            for i in 0..n {
                for j in 0..k {
                    dw.data[i * k + j] -= dy[(m - 1) * n + i] * x[(m - 1) * k + j];
                }
            }
        });
        assert!(!r.pass && r.error.unwrap().contains("dw: over tolerance"));
        // dK with its last key block (keys 64..) zero, as a kernel skipping it would leave it.
        let s = AttnShape {
            lq: 130,
            lk: 130,
            heads: 2,
            kv_heads: 1,
            hd: 64,
            causal: true,
            fused: false,
        };
        let r = tampered(&BackwardCase::Attention(s), &|g| {
            let dk = g[1].value.as_mut().unwrap();
            let cols = dk.cols;
            dk.data[128 * cols..].fill(0.0);
        });
        assert!(!r.pass && r.error.unwrap().contains("dk: over tolerance"));
        // AdamW without bias correction, computed for the case's inputs.
        let hp = AdamWParams::default();
        let case = BackwardCase::AdamW {
            rows: 37,
            cols: 129,
            steps: 3,
            first_step: 1,
            hp,
        };
        let no_bias_correction = {
            let mut rng = SplitMix64::new(5);
            let mut p = rng.vec(37 * 129, 1.0);
            let (mut mm, mut vv) = (vec![0.0f64; p.len()], vec![0.0f64; p.len()]);
            for step in 1..=3usize {
                let mut g = rng.vec(37 * 129, 1.0);
                for i in (step % 7..g.len()).step_by(7) {
                    g[i] = 0.0;
                }
                for i in 0..p.len() {
                    let gi = g[i] as f64;
                    mm[i] = hp.beta1 * mm[i] + (1.0 - hp.beta1) * gi;
                    vv[i] = hp.beta2 * vv[i] + (1.0 - hp.beta2) * gi * gi;
                    let pi = p[i] as f64 * (1.0 - hp.lr * hp.weight_decay);
                    p[i] = (pi - hp.lr * mm[i] / (vv[i].sqrt() + hp.eps)) as f32;
                }
            }
            p
        };
        let r = tampered(&case, &|g| {
            g[0].value.as_mut().unwrap().data = no_bias_correction.clone();
        });
        assert!(!r.pass && r.error.unwrap().contains("p: over tolerance"));
        // And the backend's own error is the case's error.
        let bad = BackwardCase::LinearResidual {
            m: 3,
            k: 4,
            n: 5,
            dtype: DType::F32,
            bias: true,
            scale: false,
            want: LinearWants::ALL,
            want_dscale: true,
        };
        let r = check_case(&cpu, &cpu, &bad, 1);
        assert!(!r.pass && r.error.unwrap().contains("without a LayerScale"));
    }
}
