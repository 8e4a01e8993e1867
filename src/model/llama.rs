//! The Llama-2 decoder as OpenVLA-OFT runs it: bidirectional attention (parallel decoding),
//! RoPE in the HF `rotate_half` layout, SwiGLU, RMSNorm. `lm_head` is never needed.

use super::layers::{Linear, Loader, Norm};
use crate::checkpoint::config::LlamaConfig;
use crate::ops::{Act, AttnParams, Ops, RopeParams};
use anyhow::Result;

pub struct LlamaLayer<O: Ops> {
    pub input_norm: Norm<O>,
    pub q: Linear<O>,
    pub k: Linear<O>,
    pub v: Linear<O>,
    pub o: Linear<O>,
    pub post_norm: Norm<O>,
    pub gate: Linear<O>,
    pub up: Linear<O>,
    pub down: Linear<O>,
}

pub struct Llama<O: Ops> {
    pub cfg: LlamaConfig,
    pub embed: O::Weight,
    pub layers: Vec<LlamaLayer<O>>,
    pub norm: Norm<O>,
}

const PREFIX: &str = "language_model.model.";

impl<O: Ops> Llama<O> {
    pub fn load(l: &Loader<'_, O>, cfg: &LlamaConfig) -> Result<Self> {
        let (d, kv) = (cfg.hidden, cfg.kv_heads * cfg.head_dim());
        let embed = l.ops.upload_weight(&l.store.linear(
            &format!("{PREFIX}embed_tokens.weight"),
            cfg.vocab,
            d,
        )?)?;
        let mut layers = Vec::with_capacity(cfg.layers);
        for i in 0..cfg.layers {
            let p = format!("{PREFIX}layers.{i}");
            layers.push(LlamaLayer {
                input_norm: l.rmsnorm(&format!("{p}.input_layernorm"), d, cfg.rms_eps)?,
                q: l.linear(&format!("{p}.self_attn.q_proj"), d, d, false)?,
                k: l.linear(&format!("{p}.self_attn.k_proj"), d, kv, false)?,
                v: l.linear(&format!("{p}.self_attn.v_proj"), d, kv, false)?,
                o: l.linear(&format!("{p}.self_attn.o_proj"), d, d, false)?,
                post_norm: l.rmsnorm(&format!("{p}.post_attention_layernorm"), d, cfg.rms_eps)?,
                gate: l.linear(&format!("{p}.mlp.gate_proj"), d, cfg.intermediate, false)?,
                up: l.linear(&format!("{p}.mlp.up_proj"), d, cfg.intermediate, false)?,
                down: l.linear(&format!("{p}.mlp.down_proj"), cfg.intermediate, d, false)?,
            });
        }
        let norm = l.rmsnorm(&format!("{PREFIX}norm"), d, cfg.rms_eps)?;
        Ok(Llama {
            cfg: cfg.clone(),
            embed,
            layers,
            norm,
        })
    }

    pub fn embed(&self, ops: &O, ids: &[u32]) -> Result<O::Tensor> {
        ops.gather_rows(&self.embed, ids)
    }

    /// Input embeddings `[L, D]` at positions 0..L−1 → final hidden states after the norm.
    pub fn forward(&self, ops: &O, mut x: O::Tensor) -> Result<O::Tensor> {
        let c = &self.cfg;
        let hd = c.head_dim();
        let attn = AttnParams {
            num_kv_heads: c.kv_heads,
            ..AttnParams::new(c.heads, hd)
        };
        let rq = RopeParams {
            num_heads: c.heads,
            head_dim: hd,
            theta: c.rope_theta,
            pos_offset: 0,
        };
        let rk = RopeParams {
            num_heads: c.kv_heads,
            ..rq
        };
        for layer in &self.layers {
            let h = layer.input_norm.rms(ops, &x)?;
            let q = ops.rope(&layer.q.fwd(ops, &h, Act::None)?, &rq)?;
            let k = ops.rope(&layer.k.fwd(ops, &h, Act::None)?, &rk)?;
            let v = layer.v.fwd(ops, &h, Act::None)?;
            let a = ops.attention(&q, &k, &v, &attn)?;
            x = ops.residual(&x, &layer.o.fwd(ops, &a, Act::None)?, None)?;
            let h = layer.post_norm.rms(ops, &x)?;
            let g = layer.gate.fwd(ops, &h, Act::None)?;
            let u = layer.up.fwd(ops, &h, Act::None)?;
            let m = ops.silu_mul(&g, &u)?;
            x = ops.residual(&x, &layer.down.fwd(ops, &m, Act::None)?, None)?;
        }
        self.norm.rms(ops, &x)
    }
}
