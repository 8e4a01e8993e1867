//! The forward direction: each case's inference op ([`Ops`]) runs on the backend under test
//! and on the CPU reference from the same seeded inputs, and the outputs are compared (see
//! [`super`]). The cases are [`super::cases::all`]'s, those with a forward op.

use super::case::{in_mode, weight, Case, Mode};
use super::{compare, CaseResult, Report, Tolerance};
use crate::cpu::CpuOps;
use crate::dtype::DType;
use crate::ops::{Ops, RopeParams};
use crate::rng::SplitMix64;
use anyhow::{bail, Result};

/// The forward cases: every case of [`super::cases::all`] with a forward op, each once.
pub fn cases(real_shapes: bool) -> Vec<Case> {
    in_mode(super::cases::all(real_shapes), Mode::Forward)
}

/// The block-quantized weights through every product path ([`super::cases::quantized`]).
pub fn quantized_cases() -> Vec<Case> {
    in_mode(super::cases::quantized(), Mode::Forward)
}

impl Case {
    /// Run the case's forward op on `o` from inputs made from `seed`; both backends see
    /// identical inputs.
    pub fn run_forward<O: Ops>(&self, o: &O, seed: u64) -> Result<O::Tensor> {
        let mut rng = SplitMix64::new(seed);
        let mut t = |rows: usize, cols: usize, scale: f32| -> Result<O::Tensor> {
            let v = rng.vec(rows * cols, scale);
            o.upload(&v, rows, cols)
        };
        match *self {
            Case::Linear {
                m,
                k,
                n,
                dtype,
                act,
                bias,
                ..
            } => {
                let x = t(m, k, 1.0)?;
                let b = t(1, n, 0.5)?;
                let w = weight(o, seed ^ 1, dtype, n, k)?;
                o.linear(&x, &w, bias.then_some(&b), act)
            }
            Case::LinearResidual {
                m,
                k,
                n,
                dtype,
                bias,
                scale,
                ..
            } => {
                let x = t(m, k, 1.0)?;
                let b = t(1, n, 0.5)?;
                let w = weight(o, seed ^ 1, dtype, n, k)?;
                let res = t(m, n, 1.0)?;
                let s = t(1, n, 0.3)?;
                o.linear_residual(&x, &w, bias.then_some(&b), &res, scale.then_some(&s))
            }
            Case::Lora {
                m, k, n, r, dtype, ..
            } => {
                let x = t(m, k, 1.0)?;
                let b = t(1, n, 0.5)?;
                let w = weight(o, seed ^ 1, dtype, n, k)?;
                // LoRA factors are never quantized: f32 over a quantized base.
                let fd = if dtype.is_quantized() {
                    DType::F32
                } else {
                    dtype
                };
                let a = weight(o, seed ^ 2, fd, r, k)?;
                let bm = weight(o, seed ^ 3, fd, n, r)?;
                // OFT's α = min(r, 16).
                o.lora_linear(&x, &w, Some(&b), &a, &bm, (r.min(16) as f32) / r as f32)
            }
            Case::PatchEmbed {
                c,
                h,
                w: width,
                patch,
                d,
                dtype,
            } => {
                let img = t(c, h * width, 1.0)?;
                let b = t(1, d, 0.5)?;
                let w = weight(o, seed ^ 1, dtype, d, c * patch * patch)?;
                o.patch_embed(&img, h, width, patch, &w, &b)
            }
            Case::LayerNorm {
                rows, cols, film, ..
            } => {
                let x = t(rows, cols, 3.0)?;
                let w = t(1, cols, 1.0)?;
                let b = t(1, cols, 0.5)?;
                if film {
                    let g = t(1, cols, 0.5)?;
                    let be = t(1, cols, 0.5)?;
                    o.layernorm_film(&x, &w, &b, &g, &be, 1e-6)
                } else {
                    o.layernorm(&x, &w, &b, 1e-6)
                }
            }
            Case::RmsNorm { rows, cols, .. } => {
                let x = t(rows, cols, 3.0)?;
                let w = t(1, cols, 1.0)?;
                o.rmsnorm(&x, &w, 1e-6)
            }
            Case::Attention(s) => {
                let p = s.params();
                // Scale q up so the softmax is peaked as well as flat across cases.
                if s.fused {
                    let qkv = t(s.lq, s.fused_cols(), 1.5)?;
                    o.attention(&qkv, &qkv, &qkv, &p)
                } else {
                    let q = t(s.lq, s.heads * s.hd, 1.5)?;
                    let k = t(s.lk, s.kv_heads * s.hd, 1.5)?;
                    let v = t(s.lk, s.kv_heads * s.hd, 1.0)?;
                    o.attention(&q, &k, &v, &p)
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
                let x = t(rows, heads * hd + extra, 1.0)?;
                o.rope(
                    &x,
                    &RopeParams {
                        num_heads: heads,
                        head_dim: hd,
                        theta,
                        pos_offset: offset,
                    },
                )
            }
            Case::Activation { rows, cols, act } => {
                let x = t(rows, cols, 8.0)?;
                o.activation(&x, act)
            }
            Case::SiluMul { rows, cols } => {
                // `cols` outputs from gate and up side by side.
                let gu = t(rows, 2 * cols, 4.0)?;
                o.silu_mul(&gu)
            }
            Case::Residual {
                rows, cols, scale, ..
            } => {
                let x = t(rows, cols, 1.0)?;
                let y = t(rows, cols, 1.0)?;
                let s = t(1, cols, 1.0)?;
                o.residual(&x, &y, scale.then_some(&s))
            }
            Case::Film { rows, cols } => {
                let x = t(rows, cols, 1.0)?;
                let g = t(1, cols, 0.5)?;
                let b = t(1, cols, 0.5)?;
                o.film(&x, &g, &b)
            }
            Case::MeanTokens { rows, cols } => {
                let x = t(rows, cols, 1.0)?;
                o.mean_tokens(&x)
            }
            Case::ConcatTokens { ref rows, cols } => {
                let parts: Vec<O::Tensor> = rows
                    .iter()
                    .map(|&r| t(r, cols, 1.0))
                    .collect::<Result<_>>()?;
                o.concat_tokens(&parts.iter().collect::<Vec<_>>())
            }
            Case::ConcatChannels { rows, ref cols } => {
                let parts: Vec<O::Tensor> = cols
                    .iter()
                    .map(|&c| t(rows, c, 1.0))
                    .collect::<Result<_>>()?;
                o.concat_channels(&parts.iter().collect::<Vec<_>>())
            }
            Case::SliceTokens {
                rows,
                cols,
                start,
                len,
            } => {
                let x = t(rows, cols, 1.0)?;
                o.slice_tokens(&x, start, len)
            }
            Case::GatherRows {
                vocab,
                cols,
                ids,
                dtype,
            } => {
                let table = weight(o, seed ^ 1, dtype, vocab, cols)?;
                let mut r = SplitMix64::new(seed ^ 7);
                // Always include the first and last rows: the edges of every chunk's range.
                let mut list: Vec<u32> = (0..ids).map(|_| r.below(vocab as u64) as u32).collect();
                list[0] = 0;
                if ids > 1 {
                    list[ids - 1] = (vocab - 1) as u32;
                }
                o.gather_rows(&table, &list)
            }
            _ => bail!("{}: no forward op", self.shape(Mode::Backward)),
        }
    }
}

/// Run one case on the backend under test and on the CPU reference, and judge it.
/// A case without a forward op fails, saying so.
pub fn check_case<G: Ops>(gpu: &G, cpu: &CpuOps, case: &Case, seed: u64) -> CaseResult {
    // Unjudged where there is no op: running it fails first.
    let tol = case.tolerance(Mode::Forward).unwrap_or(Tolerance {
        nmse: 0.0,
        max_abs: 0.0,
    });
    check_case_within(gpu, cpu, case, seed, tol)
}

/// [`check_case`] against the tolerance `tol` instead of the op's own (a kernel variant with
/// a tolerance of its own, e.g. f16 products).
pub fn check_case_within<G: Ops>(
    gpu: &G,
    cpu: &CpuOps,
    case: &Case,
    seed: u64,
    tol: Tolerance,
) -> CaseResult {
    let mut res = CaseResult {
        op: case.op(Mode::Forward).unwrap_or("none").to_string(),
        dtype: case.dtype(Mode::Forward).to_string(),
        shape: case.shape(Mode::Forward),
        nmse: f64::NAN,
        max_abs: f64::NAN,
        pass: false,
        gpu_ms: 0.0,
        outputs: None,
        error: None,
    };
    let outcome = (|| -> Result<(Vec<f32>, Vec<f32>)> {
        let t0 = std::time::Instant::now();
        let g = case.run_forward(gpu, seed)?;
        let got = gpu.download(&g)?;
        gpu.check_output(&g)?;
        res.gpu_ms = t0.elapsed().as_secs_f64() * 1e3;
        let c = case.run_forward(cpu, seed)?;
        Ok((got, cpu.download(&c)?))
    })();
    match outcome {
        Err(e) => res.error = Some(format!("{e:#}")),
        Ok((got, reference)) => {
            if got.len() != reference.len() {
                res.error = Some(format!(
                    "output has {} values, reference {}",
                    got.len(),
                    reference.len()
                ));
                return res;
            }
            let (nmse, max_abs, finite) = compare(&got, &reference);
            res.nmse = nmse;
            res.max_abs = max_abs;
            if !finite {
                res.error = Some("output has NaN or Inf (an element never written?)".into());
            } else if !reference.iter().all(|v| v.is_finite()) {
                res.error = Some("reference has NaN or Inf".into());
            } else {
                res.pass = nmse <= tol.nmse && max_abs <= tol.max_abs;
                if !res.pass {
                    res.error = Some(format!(
                        "over tolerance (nmse ≤ {:e}, max_abs ≤ {:e})",
                        tol.nmse, tol.max_abs
                    ));
                }
            }
        }
    }
    res
}

/// Run `cases` on `gpu` against the CPU reference and build the report.
pub fn run<G: Ops>(gpu: &G, cases: &[Case], mut progress: impl FnMut(&CaseResult)) -> Report {
    let cpu = CpuOps::new();
    let mut results = Vec::with_capacity(cases.len());
    for (i, case) in cases.iter().enumerate() {
        let r = check_case(gpu, &cpu, case, 0x7AC_F11A + i as u64);
        progress(&r);
        results.push(r);
    }
    let passed = results.iter().all(|r| r.pass);
    Report {
        backend: gpu.describe(),
        cases: results,
        passed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::OpKind;

    /// Every op has cases in the suite the tests run, and no case is listed twice.
    #[test]
    fn every_op_has_a_case() {
        for real in [false, true] {
            let list = cases(real);
            for op in OpKind::ALL {
                assert!(
                    list.iter().any(|c| c.forward_op() == Some(op)),
                    "no case for {op}"
                );
            }
            let mut keys: Vec<_> = list
                .iter()
                .map(|c| {
                    (
                        c.op(Mode::Forward),
                        c.dtype(Mode::Forward),
                        c.shape(Mode::Forward),
                    )
                })
                .collect();
            let n = keys.len();
            keys.sort_by_key(|k| format!("{k:?}"));
            keys.dedup();
            assert_eq!(keys.len(), n, "a case is listed twice");
        }
    }
}
