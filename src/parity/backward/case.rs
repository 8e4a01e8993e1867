//! One backward case: its shape, the inputs it builds from a seed, the op it runs and the
//! values it reads back.

use super::*;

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

pub(super) fn wants(w: LinearWants) -> String {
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
pub(super) fn gather_ids(seed: u64, vocab: usize, ids: usize) -> Vec<u32> {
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
pub(super) struct Inputs<'a, B: Ops> {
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

pub(super) struct Outputs<'a, B: Ops> {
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
