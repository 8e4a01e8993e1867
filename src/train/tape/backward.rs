//! The backward pass: the nodes walked in reverse, checkpointed segments replayed, each
//! node's gradients sent to its inputs and parameters.

use super::*;
use crate::ops::backward::{Backward, LinearWants};
use crate::ops::Act;
use anyhow::{bail, ensure, Result};
use std::rc::Rc;

impl<'b, B: Backward> Tape<'b, B>
where
    B::Tensor: Clone,
{
    /// Recompute block `[start, end)`'s values from what it kept and put them back into the
    /// record, so that its backward runs as without checkpointing.
    pub(super) fn replay(
        &self,
        nodes: &mut [Option<Saved<B>>],
        start: usize,
        end: usize,
    ) -> Result<()> {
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

    pub(super) fn send(
        &self,
        t: &TapeTensor<B>,
        g: B::Tensor,
        grads: &mut [Option<B::Tensor>],
    ) -> Result<()> {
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

    pub(super) fn send_weight(&self, w: &TapeWeight<B>, g: Option<B::Tensor>) -> Result<()> {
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

    pub(super) fn send_opt(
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

    pub(super) fn node_backward(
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
