//! The Llama-2 decoder as OpenVLA-OFT runs it: bidirectional attention (parallel decoding),
//! RoPE in the HF `rotate_half` layout, SwiGLU, RMSNorm. `lm_head` is never needed.

use super::layers::{Linear, Loader, Norm, Part, Slot, Visit};
use super::names::LLAMA as PREFIX;
use crate::checkpoint::config::LlamaConfig;
use crate::ops::{Act, AttnParams, Ops, RopeParams};
use anyhow::Result;

/// The attention input projections: one stacked `[q; k; v]` product where the weights allow
/// (plain or merged checkpoints), three where q/k/v carry unmerged LoRA.
pub enum QkvProj<O: Ops> {
    Fused(Linear<O>),
    Split {
        q: Linear<O>,
        k: Linear<O>,
        v: Linear<O>,
    },
}

/// The SwiGLU input projections: one stacked `[gate; up]` product where the weights allow,
/// else two products joined side by side for `silu_mul`.
pub enum GateUpProj<O: Ops> {
    Fused(Linear<O>),
    Split { gate: Linear<O>, up: Linear<O> },
}

pub struct LlamaLayer<O: Ops> {
    pub input_norm: Norm<O>,
    pub qkv: QkvProj<O>,
    pub o: Linear<O>,
    pub post_norm: Norm<O>,
    pub gate_up: GateUpProj<O>,
    pub down: Linear<O>,
}

pub struct Llama<O: Ops> {
    pub cfg: LlamaConfig,
    pub embed: O::Weight,
    pub layers: Vec<LlamaLayer<O>>,
    pub norm: Norm<O>,
}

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
            let names = ["q_proj", "k_proj", "v_proj"].map(|n| format!("{p}.self_attn.{n}"));
            let prefixes = names.each_ref().map(String::as_str);
            let qkv = match l.linear_stacked(&prefixes, d, &[d, kv, kv], false)? {
                Some(fused) => QkvProj::Fused(fused),
                None => QkvProj::Split {
                    q: l.linear(&names[0], d, d, false)?,
                    k: l.linear(&names[1], d, kv, false)?,
                    v: l.linear(&names[2], d, kv, false)?,
                },
            };
            let names = ["gate_proj", "up_proj"].map(|n| format!("{p}.mlp.{n}"));
            let prefixes = names.each_ref().map(String::as_str);
            let inter = cfg.intermediate;
            let gate_up = match l.linear_stacked(&prefixes, d, &[inter, inter], false)? {
                Some(fused) => GateUpProj::Fused(fused),
                None => GateUpProj::Split {
                    gate: l.linear(&names[0], d, inter, false)?,
                    up: l.linear(&names[1], d, inter, false)?,
                },
            };
            layers.push(LlamaLayer {
                input_norm: l.rmsnorm(&format!("{p}.input_layernorm"), d, cfg.rms_eps)?,
                qkv,
                o: l.linear(&format!("{p}.self_attn.o_proj"), d, d, false)?,
                post_norm: l.rmsnorm(&format!("{p}.post_attention_layernorm"), d, cfg.rms_eps)?,
                gate_up,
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

    /// The token embeddings, every layer's projections and norms, then the final norm.
    pub fn visit(&mut self, f: &mut Visit<'_, O>) -> Result<()> {
        let p = Part::Llm;
        f(
            p,
            Slot::Table {
                w: &mut self.embed,
                name: format!("{PREFIX}embed_tokens.weight"),
                rows: self.cfg.vocab,
                cols: self.cfg.hidden,
            },
        )?;
        for l in &mut self.layers {
            f(p, Slot::Norm(&mut l.input_norm))?;
            match &mut l.qkv {
                QkvProj::Fused(qkv) => f(p, Slot::Linear(qkv))?,
                QkvProj::Split { q, k, v } => {
                    f(p, Slot::Linear(q))?;
                    f(p, Slot::Linear(k))?;
                    f(p, Slot::Linear(v))?;
                }
            }
            f(p, Slot::Linear(&mut l.o))?;
            f(p, Slot::Norm(&mut l.post_norm))?;
            match &mut l.gate_up {
                GateUpProj::Fused(gu) => f(p, Slot::Linear(gu))?,
                GateUpProj::Split { gate, up } => {
                    f(p, Slot::Linear(gate))?;
                    f(p, Slot::Linear(up))?;
                }
            }
            f(p, Slot::Linear(&mut l.down))?;
        }
        f(p, Slot::Norm(&mut self.norm))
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
        let rqk = RopeParams {
            num_heads: c.heads + c.kv_heads,
            ..rq
        };
        let (d, kv) = (c.heads * hd, c.kv_heads * hd);
        let fused = AttnParams {
            q_col: 0,
            k_col: d,
            v_col: d + kv,
            ..attn
        };
        for layer in &self.layers {
            ops.mark("llama_layer", &x);
            let h = layer.input_norm.rms(ops, &x)?;
            let a = match &layer.qkv {
                QkvProj::Fused(qkv) => {
                    // Q and K sit side by side, so one RoPE over heads + kv_heads rotates
                    // both and copies V; attention reads the three as column views.
                    let qkv = ops.rope(&qkv.fwd(ops, &h, Act::None)?, &rqk)?;
                    ops.attention(&qkv, &qkv, &qkv, &fused)?
                }
                QkvProj::Split { q, k, v } => {
                    let q = ops.rope(&q.fwd(ops, &h, Act::None)?, &rq)?;
                    let k = ops.rope(&k.fwd(ops, &h, Act::None)?, &rk)?;
                    let v = v.fwd(ops, &h, Act::None)?;
                    ops.attention(&q, &k, &v, &attn)?
                }
            };
            x = layer.o.fwd_residual(ops, &a, &x, None)?;
            let h = layer.post_norm.rms(ops, &x)?;
            let gu = match &layer.gate_up {
                GateUpProj::Fused(gu) => gu.fwd(ops, &h, Act::None)?,
                GateUpProj::Split { gate, up } => {
                    let g = gate.fwd(ops, &h, Act::None)?;
                    let u = up.fwd(ops, &h, Act::None)?;
                    ops.concat_channels(&[&g, &u])?
                }
            };
            let m = ops.silu_mul(&gu)?;
            x = layer.down.fwd_residual(ops, &m, &x, None)?;
        }
        ops.mark("llama_end", &x);
        self.norm.rms(ops, &x)
    }
}
