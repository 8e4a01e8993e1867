//! Every forward op through the tape: computed on the backend, and recorded with what its
//! backward needs when a parameter is upstream.

use super::*;
use crate::ops::backward::Backward;
use crate::ops::{Act, AttnParams, HostWeight, Ops, RopeParams};
use anyhow::{ensure, Result};
use std::rc::Rc;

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
pub(super) fn for_each_input<B: Backward>(n: &mut Saved<B>, f: &mut dyn FnMut(&mut TapeTensor<B>)) {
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
