//! The small MLPs around the backbone: the fused projector, the proprio projector, and OFT's
//! L1 regression action head.

use super::layers::{Linear, Loader, Norm, Part, Slot, Visit};
use super::names::{Optional, ACTION_HEAD_MODEL, PROJECTOR};
use crate::ops::{Act, Ops};
use anyhow::Result;

/// `fc3(GELU(fc2(GELU(fc1(x)))))`: fused vision features → LLM width.
pub struct Projector<O: Ops> {
    fc1: Linear<O>,
    fc2: Linear<O>,
    fc3: Linear<O>,
}

impl<O: Ops> Projector<O> {
    pub fn load(l: &Loader<'_, O>, vision_dim: usize, llm_dim: usize) -> Result<Self> {
        Ok(Projector {
            fc1: l.linear(&format!("{PROJECTOR}fc1"), vision_dim, 4 * vision_dim, true)?,
            fc2: l.linear(&format!("{PROJECTOR}fc2"), 4 * vision_dim, llm_dim, true)?,
            fc3: l.linear(&format!("{PROJECTOR}fc3"), llm_dim, llm_dim, true)?,
        })
    }

    pub fn visit(&mut self, f: &mut Visit<'_, O>) -> Result<()> {
        for l in [&mut self.fc1, &mut self.fc2, &mut self.fc3] {
            f(Part::Projector, Slot::Linear(l))?;
        }
        Ok(())
    }

    pub fn forward(&self, ops: &O, x: &O::Tensor) -> Result<O::Tensor> {
        let h = self.fc1.fwd(ops, x, Act::Gelu)?;
        let h = self.fc2.fwd(ops, &h, Act::Gelu)?;
        self.fc3.fwd(ops, &h, Act::None)
    }
}

/// `fc2(GELU(fc1(x)))`: the proprio projector and the concat baseline's tactile projector.
pub struct Mlp2<O: Ops> {
    fc1: Linear<O>,
    fc2: Linear<O>,
}

impl<O: Ops> Mlp2<O> {
    /// From `{prefix}fc1.*` and `{prefix}fc2.*` (`prefix` ends in `.`).
    pub fn load(
        l: &Loader<'_, O>,
        prefix: &str,
        in_dim: usize,
        hidden: usize,
        out_dim: usize,
    ) -> Result<Self> {
        Ok(Mlp2 {
            fc1: l.linear(&format!("{prefix}fc1"), in_dim, hidden, true)?,
            fc2: l.linear(&format!("{prefix}fc2"), hidden, out_dim, true)?,
        })
    }

    pub fn forward(&self, ops: &O, x: &O::Tensor) -> Result<O::Tensor> {
        let h = self.fc1.fwd(ops, x, Act::Gelu)?;
        self.fc2.fwd(ops, &h, Act::None)
    }

    pub fn visit(&mut self, part: Part, f: &mut Visit<'_, O>) -> Result<()> {
        f(part, Slot::Linear(&mut self.fc1))?;
        f(part, Slot::Linear(&mut self.fc2))
    }
}

/// OFT's `L1RegressionActionHead` (an `MLPResNet`): `[K, A·D]` → `[K, A]` in [−1, 1].
pub struct ActionHead<O: Ops> {
    ln1: Norm<O>,
    fc1: Linear<O>,
    blocks: Vec<(Norm<O>, Linear<O>)>,
    ln2: Norm<O>,
    fc2: Linear<O>,
}

const HEAD_LN_EPS: f32 = 1e-5;

impl<O: Ops> ActionHead<O> {
    pub fn load(
        l: &Loader<'_, O>,
        in_dim: usize,
        hidden: usize,
        action_dim: usize,
    ) -> Result<Self> {
        let p = ACTION_HEAD_MODEL;
        let mut blocks = Vec::new();
        while l.has(&Optional::head_block(blocks.len())) {
            let b = format!("{p}mlp_resnet_blocks.{}.ffn", blocks.len());
            blocks.push((
                l.layernorm(&format!("{b}.0"), hidden, HEAD_LN_EPS)?,
                l.linear(&format!("{b}.1"), hidden, hidden, true)?,
            ));
        }
        Ok(ActionHead {
            ln1: l.layernorm(&format!("{p}layer_norm1"), in_dim, HEAD_LN_EPS)?,
            fc1: l.linear(&format!("{p}fc1"), in_dim, hidden, true)?,
            blocks,
            ln2: l.layernorm(&format!("{p}layer_norm2"), hidden, HEAD_LN_EPS)?,
            fc2: l.linear(&format!("{p}fc2"), hidden, action_dim, true)?,
        })
    }

    pub fn visit(&mut self, f: &mut Visit<'_, O>) -> Result<()> {
        let p = Part::ActionHead;
        f(p, Slot::Norm(&mut self.ln1))?;
        f(p, Slot::Linear(&mut self.fc1))?;
        for (n, l) in &mut self.blocks {
            f(p, Slot::Norm(n))?;
            f(p, Slot::Linear(l))?;
        }
        f(p, Slot::Norm(&mut self.ln2))?;
        f(p, Slot::Linear(&mut self.fc2))
    }

    pub fn forward(&self, ops: &O, x: &O::Tensor) -> Result<O::Tensor> {
        let h = self.ln1.ln(ops, x, None)?;
        let mut h = self.fc1.fwd(ops, &h, Act::Relu)?;
        for (norm, lin) in &self.blocks {
            let r = lin.fwd(ops, &norm.ln(ops, &h, None)?, Act::Relu)?;
            h = ops.residual(&h, &r, None)?;
        }
        let h = self.ln2.ln(ops, &h, None)?;
        self.fc2.fwd(ops, &h, Act::None)
    }
}
