//! The shape contract of every op, over `(rows, cols)` shapes: one function per op, called by
//! both backends before they compute, so that the same bad shapes give the same error text on
//! the GPU and on the CPU. Each function returns the shape of the op's output.
//!
//! What is here is what every backend accepts. Limits of one backend (the GPU kernels' 32-bit
//! indices, their LoRA rank bound, the GPU's refusal of empty tensors) stay with that backend.

use super::{AttnParams, RopeParams};
use anyhow::{ensure, Result};

/// `(rows, cols)` of a tensor or weight.
pub type Shape = (usize, usize);

/// The shape of a backend's tensor or weight, for the checks below.
pub trait Dims {
    fn dims(&self) -> Shape;
}

/// A per-channel vector: `[1, cols]`.
pub fn vector(name: &str, v: Shape, cols: usize) -> Result<()> {
    ensure!(
        v == (1, cols),
        "{name}: expected [1, {cols}], got [{}, {}]",
        v.0,
        v.1
    );
    Ok(())
}

/// Two operands of an element-wise op.
pub fn same_shape(op: &str, a: Shape, b: Shape) -> Result<()> {
    ensure!(
        a == b,
        "{op}: shapes [{}, {}] and [{}, {}] differ",
        a.0,
        a.1,
        b.0,
        b.1
    );
    Ok(())
}

/// `values` f32s laid out as `[rows, cols]` (an upload).
pub fn values(values: usize, rows: usize, cols: usize) -> Result<Shape> {
    let want = rows.checked_mul(cols);
    ensure!(
        want == Some(values),
        "tensor [{rows}, {cols}] needs {} values, got {values}",
        rows.saturating_mul(cols)
    );
    Ok((rows, cols))
}

/// `x [M, K]`, `W [N, K]`, `b [1, N]` → `[M, N]`.
pub fn linear(x: Shape, w: Shape, b: Option<Shape>) -> Result<Shape> {
    ensure!(
        x.1 == w.1,
        "linear: x is [{}, {}] but W is [{}, {}]",
        x.0,
        x.1,
        w.0,
        w.1
    );
    if let Some(b) = b {
        vector("linear bias", b, w.0)?;
    }
    Ok((x.0, w.0))
}

/// `linear` plus the LoRA factors `A [r, K]`, `B [N, r]` → `[M, N]`.
pub fn lora(x: Shape, w: Shape, b: Option<Shape>, a: Shape, bm: Shape) -> Result<Shape> {
    let out = linear(x, w, b)?;
    let r = a.0;
    ensure!(
        a.1 == x.1,
        "lora_linear: A is [{}, {}], x has {} columns",
        a.0,
        a.1,
        x.1
    );
    ensure!(
        bm == (w.0, r),
        "lora_linear: B is [{}, {}], expected [{}, {r}]",
        bm.0,
        bm.1,
        w.0
    );
    Ok(out)
}

/// `linear` plus the residual `res [M, N]` and its LayerScale `s [1, N]` → `[M, N]`.
pub fn linear_residual(
    x: Shape,
    w: Shape,
    b: Option<Shape>,
    res: Shape,
    scale: Option<Shape>,
) -> Result<Shape> {
    let (m, n) = linear(x, w, b)?;
    ensure!(
        res == (m, n),
        "linear residual is [{}, {}], the product [{m}, {n}]",
        res.0,
        res.1
    );
    if let Some(s) = scale {
        vector("linear residual scale", s, n)?;
    }
    Ok((m, n))
}

/// `img [C, H·W]`, `W [D, C·p·p]`, `b [1, D]` → `[(H/p)·(W/p), D]`.
pub fn patch_embed(
    img: Shape,
    height: usize,
    width: usize,
    patch: usize,
    w: Shape,
    b: Shape,
) -> Result<Shape> {
    let c = img.0;
    ensure!(
        height.checked_mul(width) == Some(img.1),
        "patch_embed: image has {} pixels per channel, expected {height}×{width}",
        img.1
    );
    ensure!(
        patch > 0 && height.is_multiple_of(patch) && width.is_multiple_of(patch),
        "patch_embed: {height}×{width} is not a multiple of patch {patch}"
    );
    let row_len = c.saturating_mul(patch).saturating_mul(patch);
    ensure!(
        w.1 == row_len,
        "patch_embed: W is [{}, {}] but {c} channels × {patch}² = {row_len}",
        w.0,
        w.1
    );
    linear(((height / patch) * (width / patch), row_len), w, Some(b))
}

pub fn layernorm(x: Shape, w: Shape, b: Shape) -> Result<Shape> {
    vector("layernorm weight", w, x.1)?;
    vector("layernorm bias", b, x.1)?;
    Ok(x)
}

/// `layernorm` plus FiLM's per-channel `γ`, `β`.
pub fn layernorm_film(x: Shape, w: Shape, b: Shape, gamma: Shape, beta: Shape) -> Result<Shape> {
    layernorm(x, w, b)?;
    film(x, gamma, beta)
}

pub fn rmsnorm(x: Shape, w: Shape) -> Result<Shape> {
    vector("rmsnorm weight", w, x.1)?;
    Ok(x)
}

/// `q [Lq, *]`, `k`/`v [Lk, *]` holding the heads at the column offsets of `p` →
/// `[Lq, num_heads·head_dim]`.
pub fn attention(q: Shape, k: Shape, v: Shape, p: &AttnParams) -> Result<Shape> {
    let ((lq, qc), (lk, kc), (lv, vc)) = (q, k, v);
    let (h, hk, hd) = (p.num_heads, p.num_kv_heads, p.head_dim);
    ensure!(
        h > 0 && hk > 0 && h % hk == 0,
        "attention: {h} heads over {hk} kv heads"
    );
    ensure!(
        hd > 0 && hd <= 128,
        "attention: head dim {hd} not in 1..=128"
    );
    // Saturating: a column bound past usize is as unmet as one just past the tensor.
    let end = |col: usize, heads: usize| col.saturating_add(heads * hd);
    ensure!(
        end(p.q_col, h) <= qc,
        "attention: q needs columns up to {}, has {qc}",
        end(p.q_col, h)
    );
    ensure!(
        end(p.k_col, hk) <= kc,
        "attention: k needs columns up to {}, has {kc}",
        end(p.k_col, hk)
    );
    ensure!(
        end(p.v_col, hk) <= vc,
        "attention: v needs columns up to {}, has {vc}",
        end(p.v_col, hk)
    );
    ensure!(lk == lv && lk > 0, "attention: {lk} keys but {lv} values");
    ensure!(lq > 0, "attention: no queries");
    ensure!(
        !p.causal || lk >= lq,
        "attention: causal mask needs Lk >= Lq"
    );
    Ok((lq, h * hd))
}

/// The first `num_heads·head_dim` columns of `x` are rotated, the rest copied.
pub fn rope(x: Shape, p: &RopeParams) -> Result<Shape> {
    ensure!(
        p.head_dim.is_multiple_of(2),
        "rope: head dim {} is odd",
        p.head_dim
    );
    ensure!(
        p.num_heads
            .checked_mul(p.head_dim)
            .is_some_and(|c| c <= x.1),
        "rope: {} columns, fewer than {} heads × {}",
        x.1,
        p.num_heads,
        p.head_dim
    );
    Ok(x)
}

/// Element-wise: any shape.
pub fn activation(x: Shape) -> Result<Shape> {
    Ok(x)
}

/// `gu [M, 2I]` → `[M, I]`.
pub fn silu_mul(gu: Shape) -> Result<Shape> {
    ensure!(
        gu.1.is_multiple_of(2),
        "silu_mul: {} columns is not gate and up side by side",
        gu.1
    );
    Ok((gu.0, gu.1 / 2))
}

/// `x + s⊙y`: `x`, `y` of one shape, `s [1, cols]`.
pub fn residual(x: Shape, y: Shape, scale: Option<Shape>) -> Result<Shape> {
    same_shape("residual", x, y)?;
    if let Some(s) = scale {
        vector("residual scale", s, x.1)?;
    }
    Ok(x)
}

/// `x·(1 + γ) + β` with `γ`, `β [1, cols]`.
pub fn film(x: Shape, gamma: Shape, beta: Shape) -> Result<Shape> {
    vector("film gamma", gamma, x.1)?;
    vector("film beta", beta, x.1)?;
    Ok(x)
}

/// `[L, D]` → `[1, D]`, `L > 0`.
pub fn mean_tokens(x: Shape) -> Result<Shape> {
    ensure!(x.0 > 0, "mean_tokens: no tokens");
    Ok((1, x.1))
}

/// Parts sharing `cols`, stacked along rows.
pub fn concat_tokens(parts: impl IntoIterator<Item = Shape>) -> Result<Shape> {
    let mut parts = parts.into_iter();
    let Some((mut rows, cols)) = parts.next() else {
        anyhow::bail!("concat_tokens: nothing to concatenate");
    };
    for (r, c) in parts {
        ensure!(c == cols, "concat_tokens: {c} columns vs {cols}");
        rows += r;
    }
    Ok((rows, cols))
}

/// Parts sharing `rows`, side by side along columns.
pub fn concat_channels(parts: impl IntoIterator<Item = Shape>) -> Result<Shape> {
    let mut parts = parts.into_iter();
    let Some((rows, mut cols)) = parts.next() else {
        anyhow::bail!("concat_channels: nothing to concatenate");
    };
    for (r, c) in parts {
        ensure!(r == rows, "concat_channels: {r} rows vs {rows}");
        cols += c;
    }
    Ok((rows, cols))
}

/// The same number of values viewed as `[rows, cols]`.
pub fn reshape(x: Shape, rows: usize, cols: usize) -> Result<Shape> {
    ensure!(
        rows.checked_mul(cols) == Some(x.0 * x.1),
        "reshape: [{}, {}] to [{rows}, {cols}]",
        x.0,
        x.1
    );
    Ok((rows, cols))
}

/// Rows `[start, start + len)` of `x`.
pub fn slice_tokens(x: Shape, start: usize, len: usize) -> Result<Shape> {
    ensure!(
        start.checked_add(len).is_some_and(|end| end <= x.0),
        "slice_tokens: rows [{start}, {}) outside [0, {})",
        start.saturating_add(len),
        x.0
    );
    Ok((len, x.1))
}

/// Rows `ids` of `table [V, D]` → `[ids.len(), D]`.
pub fn gather_rows(table: Shape, ids: &[u32]) -> Result<Shape> {
    if let Some(&id) = ids.iter().find(|&&id| id as usize >= table.0) {
        anyhow::bail!("gather_rows: id {id} outside a table of {} rows", table.0);
    }
    Ok((ids.len(), table.1))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::CpuOps;
    use crate::dtype::DType;
    use crate::ops::{Act, HostWeight, Ops};

    fn err<T: std::fmt::Debug>(r: Result<T>) -> String {
        format!("{:#}", r.expect_err("a bad shape was accepted"))
    }

    #[test]
    fn good_shapes_give_the_output_shape() {
        assert_eq!(linear((3, 5), (4, 5), Some((1, 4))).unwrap(), (3, 4));
        assert_eq!(lora((3, 5), (4, 5), None, (2, 5), (4, 2)).unwrap(), (3, 4));
        assert_eq!(
            linear_residual((3, 5), (4, 5), None, (3, 4), Some((1, 4))).unwrap(),
            (3, 4)
        );
        assert_eq!(
            patch_embed((3, 28 * 42), 28, 42, 14, (20, 3 * 14 * 14), (1, 20)).unwrap(),
            (6, 20)
        );
        let p = AttnParams::fused_qkv(2, 8);
        assert_eq!(attention((5, 48), (5, 48), (5, 48), &p).unwrap(), (5, 16));
        assert_eq!(silu_mul((3, 10)).unwrap(), (3, 5));
        assert_eq!(mean_tokens((7, 4)).unwrap(), (1, 4));
        assert_eq!(concat_tokens([(1, 3), (4, 3)]).unwrap(), (5, 3));
        assert_eq!(concat_channels([(2, 3), (2, 4)]).unwrap(), (2, 7));
        assert_eq!(slice_tokens((9, 3), 2, 7).unwrap(), (7, 3));
        assert_eq!(gather_rows((10, 3), &[0, 9]).unwrap(), (2, 3));
    }

    /// Bounds that overflow `usize` are errors, not wrapped sums that pass.
    #[test]
    fn overflowing_bounds_are_errors() {
        assert!(slice_tokens((4, 2), 2, usize::MAX).is_err());
        assert!(values(0, usize::MAX, 2).is_err());
        assert!(reshape((2, 3), usize::MAX, 2).is_err());
        assert!(patch_embed((3, 4), usize::MAX, 2, 1, (1, 3), (1, 1)).is_err());
        let mut p = AttnParams::new(1, 8);
        p.k_col = usize::MAX;
        assert!(attention((1, 8), (1, 8), (1, 8), &p).is_err());
        let r = RopeParams {
            num_heads: usize::MAX,
            head_dim: 2,
            theta: 1e4,
            pos_offset: 0,
        };
        assert!(rope((1, 8), &r).is_err());
    }

    /// The CPU backend reports exactly the contract's text (the GPU twin of this test, against
    /// both backends, is in `kernels-test/tests/contract.rs`).
    #[test]
    fn the_cpu_backend_gives_the_contract_text() {
        let o = CpuOps::new();
        let t = |r, c| o.upload(&vec![0.5; r * c], r, c).unwrap();
        let w = |r, c| {
            o.upload_weight(&HostWeight::from_f32(DType::F32, r, c, &vec![0.5; r * c]))
                .unwrap()
        };
        assert_eq!(
            err(o.linear(&t(3, 5), &w(4, 6), None, Act::None)),
            err(linear((3, 5), (4, 6), None))
        );
        assert_eq!(
            err(o.lora_linear(&t(2, 8), &w(6, 8), None, &w(2, 8), &w(6, 3), 1.0)),
            "lora_linear: B is [6, 3], expected [6, 2]"
        );
        assert_eq!(
            err(o.linear_residual(&t(2, 5), &w(6, 5), None, &t(2, 5), None)),
            "linear residual is [2, 5], the product [2, 6]"
        );
        assert_eq!(
            err(o.layernorm_film(&t(2, 8), &t(1, 7), &t(1, 8), &t(1, 6), &t(1, 8), 1e-6)),
            "layernorm weight: expected [1, 8], got [1, 7]"
        );
        assert_eq!(
            err(o.slice_tokens(&t(4, 2), 3, usize::MAX)),
            format!("slice_tokens: rows [3, {}) outside [0, 4)", usize::MAX)
        );
        assert_eq!(
            err(o.upload(&[0.0; 5], 2, 3)),
            "tensor [2, 3] needs 6 values, got 5"
        );
    }
}
