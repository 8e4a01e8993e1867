//! Running one case's training op: the inputs it builds from a seed, the [`Backward`] method
//! it calls and the values it reads back.

use super::super::case::{weight, Case};
use crate::cpu::CpuOps;
use crate::dtype::DType;
use crate::ops::backward::Backward;
use crate::ops::{Ops, RopeParams};
use crate::rng::SplitMix64;
use anyhow::{bail, Result};

impl Case {
    /// Run the case's training op on `o` from inputs made from `seed` (both backends see identical inputs;
    /// `cpu` makes attention's saved output and statistics) and read back every value it
    /// returns, in a fixed order, after the backend's output check (guard bytes on the GPU).
    pub fn run_backward<B: Backward>(&self, o: &B, cpu: &CpuOps, seed: u64) -> Result<Vec<Output>> {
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
            Case::Linear {
                m,
                k,
                n,
                dtype,
                want,
                ..
            } => {
                let x = inp.t(m, k, 1.0)?;
                let w = weight(o, seed ^ 1, dtype, n, k)?;
                let dy = inp.t(m, n, inv_sqrt(m))?;
                let g = o.linear_backward(&x, &w, &dy, want)?;
                out.want("dx", want.dx, g.dx.as_ref())?;
                out.want("dw", want.dw, g.dw.as_ref())?;
                out.want("db", want.db, g.db.as_ref())?;
            }
            Case::Lora {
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
            Case::LinearResidual {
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
            Case::PatchEmbed {
                c,
                h,
                w: width,
                patch,
                d,
                ..
            } => {
                let img = inp.t(c, h * width, 1.0)?;
                let w = weight(o, seed ^ 1, DType::F32, d, c * patch * patch)?;
                let np = (h / patch) * (width / patch);
                let dy = inp.t(np, d, inv_sqrt(np))?;
                let (dw, db) = o.patch_embed_backward(&img, h, width, patch, &w, &dy)?;
                out.put("dw", &dw)?;
                out.put("db", &db)?;
            }
            Case::LayerNorm {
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
            Case::RmsNorm {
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
            Case::AttentionStats(s) | Case::Attention(s) => {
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
                if matches!(self, Case::AttentionStats(_)) {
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
            Case::Rope {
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
            Case::Activation { rows, cols, act } => {
                // Exact zeros among the inputs: ReLU's derivative there is 0 (PyTorch's).
                let mut xv = inp.host(rows, cols, 8.0);
                for i in (0..xv.len()).step_by(97) {
                    xv[i] = 0.0;
                }
                let x = o.upload(&xv, rows, cols)?;
                let dy = inp.t(rows, cols, 1.0)?;
                out.put("dx", &o.activation_backward(&x, act, &dy)?)?;
            }
            Case::SiluMul { rows, cols } => {
                let gu = inp.t(rows, 2 * cols, 4.0)?;
                let dy = inp.t(rows, cols, 1.0)?;
                out.put("dgu", &o.silu_mul_backward(&gu, &dy)?)?;
            }
            Case::Residual {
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
            Case::Film { rows, cols } => {
                let x = inp.t(rows, cols, 1.0)?;
                let gamma = inp.t(1, cols, 0.5)?;
                let dout = inp.t(rows, cols, inv_sqrt(rows))?;
                let g = o.film_backward(&x, &gamma, &dout)?;
                out.put("dx", &g.dx)?;
                out.put("dgamma", &g.dgamma)?;
                out.put("dbeta", &g.dbeta)?;
            }
            Case::MeanTokens { rows, cols } => {
                let dy = inp.t(1, cols, 1.0)?;
                out.put("dx", &o.mean_tokens_backward(&dy, rows)?)?;
            }
            Case::ConcatTokens { ref rows, cols } => {
                let dy = inp.t(rows.iter().sum(), cols, 1.0)?;
                for (i, part) in o.concat_tokens_backward(&dy, rows)?.iter().enumerate() {
                    out.put(format!("dpart{i}"), part)?;
                }
            }
            Case::ConcatChannels { rows, ref cols } => {
                let dy = inp.t(rows, cols.iter().sum(), 1.0)?;
                for (i, part) in o.concat_channels_backward(&dy, cols)?.iter().enumerate() {
                    out.put(format!("dpart{i}"), part)?;
                }
            }
            Case::SliceTokens {
                rows,
                cols,
                start,
                len,
            } => {
                let dy = inp.t(len, cols, 1.0)?;
                out.put("dx", &o.slice_tokens_backward(&dy, rows, start)?)?;
            }
            Case::GatherRows {
                vocab, cols, ids, ..
            } => {
                let dy = inp.t(ids, cols, 1.0)?;
                let list = gather_ids(seed, vocab, ids);
                out.put("dtable", &o.gather_rows_backward(&dy, &list, vocab)?)?;
            }
            Case::L1Loss {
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
            Case::AdamW {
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
            Case::Accumulate { rows, cols, parts } => {
                let mut acc = inp.t(rows, cols, 1.0)?;
                for _ in 0..parts {
                    let g = inp.t(rows, cols, 1.0)?;
                    o.accumulate(&mut acc, &g)?;
                }
                out.put("acc", &acc)?;
            }
            Case::ScaleInPlace { rows, cols, s } => {
                let mut t = inp.t(rows, cols, 1.0)?;
                o.scale_in_place(&mut t, s)?;
                out.put("t", &t)?;
            }
            Case::SumSquares { ref shapes } => {
                let gs = inp.grads(shapes)?;
                let s = o.sum_squares(&gs.iter().collect::<Vec<_>>())?;
                out.scalar("sum", s);
            }
            Case::ClipGradNorm {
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
            Case::Zeros { rows, cols } => {
                out.put("zeros", &o.zeros(rows, cols)?)?;
            }
            Case::WeightFromTensor { rows, cols } => {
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
