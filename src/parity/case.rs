//! One parity case per op, for both directions (llama.cpp's `test_case`, which serves its
//! eval and its grad mode alike): the op, the dtype of the weight it reads, its shape and the
//! gradients its backward is asked for. [`super::forward`] runs a case's forward op (an
//! [`crate::ops::Ops`] method), [`super::backward`] its training op (a
//! [`crate::ops::backward::Backward`] method); an op only training has (the loss, AdamW,
//! clipping, ...) has no forward, and a few shapes have no backward (the full vocabulary's
//! embedding gradient). The list both run is [`super::cases::all`].

use super::backward::BackwardOp;
use super::Tolerance;
use crate::dtype::DType;
use crate::ops::backward::{AdamW as AdamWParams, LinearWants};
use crate::ops::{Act, AttnParams, HostWeight, OpKind, Ops};
use crate::rng::SplitMix64;
use anyhow::Result;

/// Which of a case's ops runs: the inference op or its training counterpart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Forward,
    Backward,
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
    pub fn new(
        lq: usize,
        lk: usize,
        heads: usize,
        kv_heads: usize,
        hd: usize,
        causal: bool,
        fused: bool,
    ) -> AttnShape {
        AttnShape {
            lq,
            lk,
            heads,
            kv_heads,
            hd,
            causal,
            fused,
        }
    }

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

    /// The columns of the fused `[Q | K | V]` input.
    pub fn fused_cols(&self) -> usize {
        (self.heads + 2 * self.kv_heads) * self.hd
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

/// One parity case. Fields a direction does not read are ignored by it (a fused activation by
/// the backward, which gradients are wanted by the forward).
#[derive(Clone, Debug)]
pub enum Case {
    /// `act(x·Wᵀ + b)`; the backward returns what `want` asks for (`db` where there is a bias).
    Linear {
        m: usize,
        k: usize,
        n: usize,
        dtype: DType,
        act: Act,
        bias: bool,
        want: LinearWants,
    },
    /// `res + s ⊙ (x·Wᵀ + b)`: the residual add in the product's epilogue.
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
    Lora {
        m: usize,
        k: usize,
        n: usize,
        r: usize,
        dtype: DType,
        want_dx: bool,
        want_dbias: bool,
    },
    /// The backward reads the weight only for its shape, so it runs in f32 whatever `dtype`.
    PatchEmbed {
        c: usize,
        h: usize,
        w: usize,
        patch: usize,
        d: usize,
        dtype: DType,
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
    /// Forward: `attention`; backward: `attention_backward` from the CPU's saved output and
    /// statistics.
    Attention(AttnShape),
    /// `attention_with_stats` (training's forward): the output and the statistics.
    AttentionStats(AttnShape),
    Rope {
        rows: usize,
        heads: usize,
        hd: usize,
        theta: f32,
        offset: usize,
        /// Columns past the rotated heads, copied unchanged (V of a fused QKV).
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
    /// `ids` ids into a table of `vocab` rows, the first and last rows among them (in the
    /// backward every third id also a repeat of an earlier one). The backward gathers from an
    /// f32 table whatever `dtype`.
    GatherRows {
        vocab: usize,
        cols: usize,
        ids: usize,
        dtype: DType,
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

/// Largest embedding table whose gradient is checked: the full vocabulary (32064 × 4096, half
/// a gigabyte) is left out, as token embeddings are frozen in training.md §1.
const LARGEST_CHECKED_TABLE: usize = 1 << 22;

impl Case {
    /// A product as the model runs it, trained fully in the backward (`db` where there is a bias).
    pub fn linear(m: usize, k: usize, n: usize, dtype: DType, act: Act, bias: bool) -> Case {
        let want = LinearWants {
            db: bias,
            ..LinearWants::ALL
        };
        Case::Linear {
            m,
            k,
            n,
            dtype,
            act,
            bias,
            want,
        }
    }

    /// The fused residual with a bias, every gradient wanted (`dscale` where there is a scale).
    pub fn linear_residual(m: usize, k: usize, n: usize, dtype: DType, scale: bool) -> Case {
        Case::LinearResidual {
            m,
            k,
            n,
            dtype,
            bias: true,
            scale,
            want: LinearWants::ALL,
            want_dscale: scale,
        }
    }

    /// A LoRA layer under the paper's recipe: the adapter and the input's gradient, the base
    /// bias frozen.
    pub fn lora(m: usize, k: usize, n: usize, r: usize, dtype: DType) -> Case {
        Case::Lora {
            m,
            k,
            n,
            r,
            dtype,
            want_dx: true,
            want_dbias: false,
        }
    }

    /// The op this case runs in `mode`; `None` where it has none.
    pub fn op(&self, mode: Mode) -> Option<&'static str> {
        match mode {
            Mode::Forward => self.forward_op().map(OpKind::name),
            Mode::Backward => self.backward_op().map(BackwardOp::name),
        }
    }

    /// The per-op thresholds this case is judged by in `mode`.
    pub fn tolerance(&self, mode: Mode) -> Option<Tolerance> {
        match mode {
            Mode::Forward => self.forward_op().map(super::tolerance),
            Mode::Backward => self.backward_op().map(super::backward::tolerance),
        }
    }

    /// The inference op ([`crate::ops::Ops`]) the case runs forward.
    pub fn forward_op(&self) -> Option<OpKind> {
        Some(match self {
            Case::Linear { .. } => OpKind::Linear,
            Case::Lora { .. } => OpKind::LoraLinear,
            Case::LinearResidual { .. } => OpKind::LinearResidual,
            Case::PatchEmbed { .. } => OpKind::PatchEmbed,
            Case::LayerNorm { film: false, .. } => OpKind::LayerNorm,
            Case::LayerNorm { film: true, .. } => OpKind::LayerNormFilm,
            Case::RmsNorm { .. } => OpKind::RmsNorm,
            Case::Attention(_) => OpKind::Attention,
            Case::Rope { .. } => OpKind::Rope,
            Case::Activation { .. } => OpKind::Activation,
            Case::SiluMul { .. } => OpKind::SiluMul,
            Case::Residual { .. } => OpKind::Residual,
            Case::Film { .. } => OpKind::Film,
            Case::MeanTokens { .. } => OpKind::MeanTokens,
            Case::ConcatTokens { .. } => OpKind::ConcatTokens,
            Case::ConcatChannels { .. } => OpKind::ConcatChannels,
            Case::SliceTokens { .. } => OpKind::SliceTokens,
            Case::GatherRows { .. } => OpKind::GatherRows,
            Case::AttentionStats(_)
            | Case::L1Loss { .. }
            | Case::AdamW { .. }
            | Case::Accumulate { .. }
            | Case::ScaleInPlace { .. }
            | Case::SumSquares { .. }
            | Case::ClipGradNorm { .. }
            | Case::Zeros { .. }
            | Case::WeightFromTensor { .. } => return None,
        })
    }

    /// The training op ([`crate::ops::backward::Backward`]) the case runs backward.
    pub fn backward_op(&self) -> Option<BackwardOp> {
        use BackwardOp as K;
        Some(match self {
            Case::Linear { .. } => K::LinearBackward,
            Case::Lora { .. } => K::LoraLinearBackward,
            Case::LinearResidual { .. } => K::LinearResidualBackward,
            Case::PatchEmbed { .. } => K::PatchEmbedBackward,
            Case::LayerNorm { film: false, .. } => K::LayerNormBackward,
            Case::LayerNorm { film: true, .. } => K::LayerNormFilmBackward,
            Case::RmsNorm { .. } => K::RmsNormBackward,
            Case::AttentionStats(_) => K::AttentionWithStats,
            Case::Attention(_) => K::AttentionBackward,
            Case::Rope { .. } => K::RopeBackward,
            Case::Activation { .. } => K::ActivationBackward,
            Case::SiluMul { .. } => K::SiluMulBackward,
            Case::Residual { .. } => K::ResidualBackward,
            Case::Film { .. } => K::FilmBackward,
            Case::MeanTokens { .. } => K::MeanTokensBackward,
            Case::ConcatTokens { .. } => K::ConcatTokensBackward,
            Case::ConcatChannels { .. } => K::ConcatChannelsBackward,
            Case::SliceTokens { .. } => K::SliceTokensBackward,
            Case::GatherRows { vocab, cols, .. } if vocab * cols <= LARGEST_CHECKED_TABLE => {
                K::GatherRowsBackward
            }
            Case::GatherRows { .. } => return None,
            Case::L1Loss { .. } => K::L1Loss,
            Case::AdamW { .. } => K::AdamW,
            Case::Accumulate { .. } => K::Accumulate,
            Case::ScaleInPlace { .. } => K::ScaleInPlace,
            Case::SumSquares { .. } => K::SumSquares,
            Case::ClipGradNorm { .. } => K::ClipGradNorm,
            Case::Zeros { .. } => K::Zeros,
            Case::WeightFromTensor { .. } => K::WeightFromTensor,
        })
    }

    /// The dtype of the weight the op reads in `mode` (f32 where it reads none).
    pub fn dtype(&self, mode: Mode) -> DType {
        match (self, mode) {
            (
                Case::Linear { dtype, .. }
                | Case::Lora { dtype, .. }
                | Case::LinearResidual { dtype, .. },
                _,
            ) => *dtype,
            (Case::PatchEmbed { dtype, .. } | Case::GatherRows { dtype, .. }, Mode::Forward) => {
                *dtype
            }
            _ => DType::F32,
        }
    }

    /// The shape and options `mode` reads, as the reports print them (two cases the same in
    /// `mode` describe themselves the same).
    pub fn shape(&self, mode: Mode) -> String {
        match mode {
            Mode::Forward => self.forward_shape(),
            Mode::Backward => self.backward_shape(),
        }
    }

    fn forward_shape(&self) -> String {
        use Case as C;
        match self {
            C::Linear {
                m, k, n, act, bias, ..
            } => {
                format!("m={m} k={k} n={n} act={} bias={bias}", act.name())
            }
            C::Lora { m, k, n, r, .. } => format!("m={m} k={k} n={n} r={r}"),
            C::LinearResidual {
                m,
                k,
                n,
                bias: true,
                scale,
                ..
            } => {
                format!("m={m} k={k} n={n} scale={scale}")
            }
            C::LinearResidual { m, k, n, scale, .. } => {
                format!("m={m} k={k} n={n} scale={scale} bias=false")
            }
            C::PatchEmbed {
                c, h, w, patch, d, ..
            } => format!("c={c} {h}x{w} patch={patch} d={d}"),
            C::LayerNorm { rows, cols, .. } | C::RmsNorm { rows, cols, .. } => {
                format!("{rows}x{cols}")
            }
            C::Residual {
                rows, cols, scale, ..
            } => format!("{rows}x{cols} scale={scale}"),
            _ => self.common_shape(),
        }
    }

    fn backward_shape(&self) -> String {
        use Case as C;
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
            } => {
                format!("m={m} k={k} n={n} r={r} dx={want_dx} dbias={want_dbias}")
            }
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
            C::PatchEmbed {
                c, h, w, patch, d, ..
            } => format!("c={c} {h}x{w} patch={patch} d={d}"),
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
            C::Residual {
                rows,
                cols,
                scale,
                want_dscale,
            } => {
                format!("{rows}x{cols} scale={scale} dscale={want_dscale}")
            }
            _ => self.common_shape(),
        }
    }

    /// The description of the ops whose two directions read the same options.
    fn common_shape(&self) -> String {
        use Case as C;
        match self {
            C::Attention(s) | C::AttentionStats(s) => s.describe(),
            C::Rope {
                rows,
                heads,
                hd,
                theta,
                offset,
                extra,
            } => {
                format!(
                    "rows={rows} heads={heads} hd={hd} theta={theta} offset={offset} extra={extra}"
                )
            }
            C::Activation { rows, cols, act } => format!("{rows}x{cols} {}", act.name()),
            C::SiluMul { rows, cols }
            | C::Film { rows, cols }
            | C::MeanTokens { rows, cols }
            | C::Zeros { rows, cols }
            | C::WeightFromTensor { rows, cols } => format!("{rows}x{cols}"),
            C::ConcatTokens { rows, cols } => format!("rows={rows:?} cols={cols}"),
            C::ConcatChannels { rows, cols } => format!("rows={rows} cols={cols:?}"),
            C::SliceTokens {
                rows,
                cols,
                start,
                len,
            } => format!("{rows}x{cols} [{start}..+{len}]"),
            C::GatherRows {
                vocab, cols, ids, ..
            } => format!("vocab={vocab} cols={cols} ids={ids}"),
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
            C::Linear { .. }
            | C::LinearResidual { .. }
            | C::Lora { .. }
            | C::PatchEmbed { .. }
            | C::LayerNorm { .. }
            | C::RmsNorm { .. }
            | C::Residual { .. } => unreachable!("described per direction"),
        }
    }
}

/// `dx+dw+db`, the gradients asked for (`none` for none).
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

/// The cases of `list` that have an op in `mode`, each once: two cases that read the same in
/// `mode` (differing in a fused activation the backward ignores, or in the gradients the
/// forward does not compute) are one case there, the first kept.
pub fn in_mode(list: Vec<Case>, mode: Mode) -> Vec<Case> {
    let mut seen = std::collections::HashSet::new();
    list.into_iter()
        .filter(|c| {
            c.op(mode)
                .is_some_and(|op| seen.insert((op, c.dtype(mode), c.shape(mode))))
        })
        .collect()
}

/// A `[rows, cols]` weight with values U(−1, 1)/√cols rounded to `dtype`.
pub(crate) fn weight<O: Ops>(
    o: &O,
    seed: u64,
    dtype: DType,
    rows: usize,
    cols: usize,
) -> Result<O::Weight> {
    let v = SplitMix64::new(seed).vec(rows * cols, 1.0 / (cols as f32).sqrt());
    o.upload_weight(&HostWeight::from_f32(dtype, rows, cols, &v))
}
