//! What parity accepts: the per-op thresholds and the comparison they are applied to. A leaf:
//! the runtime's kernel self-check (`gpu::verify`) and the benches use it without the harness.

use crate::ops::OpKind;
use serde::Serialize;

/// Acceptance thresholds of one op. Inputs are scaled so outputs are O(1), which makes the
/// absolute bound meaningful.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Tolerance {
    pub nmse: f64,
    pub max_abs: f64,
}

/// The per-op thresholds, all in one place. Both backends compute with the same (widened)
/// weight values, so what remains is f32 rounding in a different order, and the accuracy of the
/// GPU's transcendental functions. The match is exhaustive, so a new op must be given its own;
/// an op known only by name goes through `OpKind::from_str`, which refuses unknown names.
pub fn tolerance(op: OpKind) -> Tolerance {
    use OpKind::*;
    let t = |nmse, max_abs| Tolerance { nmse, max_abs };
    match op {
        // Dot products of length K in another summation order: relative error grows like
        // √K·2⁻²⁴ (~1e-6 at K = 4096 worst case), NMSE like its square. 1e-9 leaves two orders
        // of margin at K = 11008 while an off-by-one in a tile shows up as NMSE ~1e-2.
        Linear | LoraLinear | LinearResidual | PatchEmbed => t(1e-9, 1e-4),
        // Two f32 reductions per row (mean, variance) in a tree instead of a sequential f64 sum.
        LayerNorm | LayerNormFilm | RmsNorm => t(1e-10, 2e-5),
        // exp() on GPUs is accurate to a few ulp (Vulkan allows 3 + 2|x| ulp) and the online
        // softmax rescales the running sum once per key tile.
        Attention => t(1e-10, 2e-5),
        // erf is a 1.2e-7-relative fit (WGSL has none); tanh/exp come from the driver.
        Activation => t(1e-10, 1e-5),
        // One exp() per element in silu; the rest is a multiply-add.
        SiluMul => t(1e-12, 2e-6),
        // Same cos/sin table on both sides: only the rounding of two products and a sum.
        Rope | Residual | Film => t(1e-12, 1e-6),
        // An f32 sum over at most a few hundred rows against an f64 one.
        MeanTokens => t(1e-12, 1e-6),
        // Pure data movement and exact widening: must be bit-identical.
        ConcatTokens | ConcatChannels | SliceTokens | GatherRows => t(0.0, 0.0),
    }
}

/// NMSE `Σ(a−r)²/Σr²` (0 when both are zero) and max |a−r|; `None` if `a` has NaN/Inf.
pub fn compare(got: &[f32], reference: &[f32]) -> (f64, f64, bool) {
    let mut num = 0.0f64;
    let mut den = 0.0f64;
    let mut max_abs = 0.0f64;
    let mut finite = true;
    for (&a, &r) in got.iter().zip(reference) {
        if !a.is_finite() {
            finite = false;
            continue;
        }
        let d = a as f64 - r as f64;
        num += d * d;
        den += (r as f64) * (r as f64);
        max_abs = max_abs.max(d.abs());
    }
    let nmse = if den > 0.0 {
        num / den
    } else if num > 0.0 {
        f64::INFINITY
    } else {
        0.0
    };
    (nmse, max_abs, finite)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every op's thresholds, pinned: a change here is a change of what parity accepts.
    #[test]
    fn tolerances_are_as_documented() {
        let pinned = |op: OpKind| match op.name() {
            "linear" | "lora_linear" | "linear_residual" | "patch_embed" => (1e-9, 1e-4),
            "layernorm" | "layernorm_film" | "rmsnorm" | "attention" => (1e-10, 2e-5),
            "activation" => (1e-10, 1e-5),
            "silu_mul" => (1e-12, 2e-6),
            "rope" | "residual" | "film" | "mean_tokens" => (1e-12, 1e-6),
            "concat_tokens" | "concat_channels" | "slice_tokens" | "gather_rows" => (0.0, 0.0),
            other => panic!("no pinned tolerance for {other}"),
        };
        for op in OpKind::ALL {
            let t = tolerance(op);
            assert_eq!((t.nmse, t.max_abs), pinned(op), "{op}");
        }
    }

    #[test]
    fn op_names_parse_and_a_misspelled_one_is_an_error() {
        for op in OpKind::ALL {
            assert_eq!(op.name().parse::<OpKind>().unwrap(), op);
        }
        for bad in ["", "linera", "Linear", "layernorm ", "reshape"] {
            let e = bad.parse::<OpKind>().unwrap_err();
            assert!(format!("{e}").contains("no op named"), "{bad:?}: {e}");
        }
    }
}
