//! The forward ops' cases: every kernel × weight dtype × a list of shapes runs on the backend
//! under test and on the CPU reference from the same seeded inputs, and the outputs are
//! compared (see [`super`]).

use super::{compare, tolerance, CaseResult, Report, Tolerance};
use crate::cpu::CpuOps;
use crate::dtype::DType;
use crate::ops::{Act, AttnParams, HostWeight, OpKind, Ops, RopeParams};
use crate::rng::SplitMix64;
use anyhow::Result;

/// One parity case: an op, its weight dtype (f32 for ops without weights) and its shape.
#[derive(Clone, Debug)]
pub enum Case {
    Linear {
        m: usize,
        k: usize,
        n: usize,
        dtype: DType,
        act: Act,
        bias: bool,
    },
    /// `res + s ⊙ (x·Wᵀ + b)`: the residual add in the product's epilogue.
    LinearResidual {
        m: usize,
        k: usize,
        n: usize,
        dtype: DType,
        scale: bool,
    },
    Lora {
        m: usize,
        k: usize,
        n: usize,
        r: usize,
        dtype: DType,
    },
    PatchEmbed {
        c: usize,
        h: usize,
        w: usize,
        patch: usize,
        d: usize,
        dtype: DType,
    },
    LayerNorm {
        rows: usize,
        cols: usize,
        film: bool,
    },
    RmsNorm {
        rows: usize,
        cols: usize,
    },
    Attention {
        lq: usize,
        lk: usize,
        heads: usize,
        kv_heads: usize,
        hd: usize,
        causal: bool,
        fused: bool,
    },
    Rope {
        rows: usize,
        heads: usize,
        hd: usize,
        theta: f32,
        offset: usize,
        /// Columns past the rotated heads, copied unchanged (V of a fused QKV).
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
    GatherRows {
        vocab: usize,
        cols: usize,
        ids: usize,
        dtype: DType,
    },
}

impl Case {
    /// The op the case runs.
    pub fn kind(&self) -> OpKind {
        match self {
            Case::Linear { .. } => OpKind::Linear,
            Case::Lora { .. } => OpKind::LoraLinear,
            Case::LinearResidual { .. } => OpKind::LinearResidual,
            Case::PatchEmbed { .. } => OpKind::PatchEmbed,
            Case::LayerNorm { film: false, .. } => OpKind::LayerNorm,
            Case::LayerNorm { film: true, .. } => OpKind::LayerNormFilm,
            Case::RmsNorm { .. } => OpKind::RmsNorm,
            Case::Attention { .. } => OpKind::Attention,
            Case::Rope { .. } => OpKind::Rope,
            Case::Activation { .. } => OpKind::Activation,
            Case::SiluMul { .. } => OpKind::SiluMul,
            Case::Residual { .. } => OpKind::Residual,
            Case::Film { .. } => OpKind::Film,
            Case::MeanTokens { .. } => OpKind::MeanTokens,
            Case::ConcatTokens { .. } => OpKind::ConcatTokens,
            Case::ConcatChannels { .. } => OpKind::ConcatChannels,
            Case::SliceTokens { .. } => OpKind::SliceTokens,
            Case::GatherRows { .. } => OpKind::GatherRows,
        }
    }

    /// The op's name (its [`Ops`] method).
    pub fn op(&self) -> &'static str {
        self.kind().name()
    }

    pub fn dtype(&self) -> DType {
        match self {
            Case::Linear { dtype, .. }
            | Case::Lora { dtype, .. }
            | Case::LinearResidual { dtype, .. }
            | Case::PatchEmbed { dtype, .. }
            | Case::GatherRows { dtype, .. } => *dtype,
            _ => DType::F32,
        }
    }

    pub fn shape(&self) -> String {
        match self {
            Case::Linear { m, k, n, act, bias, .. } => {
                format!("m={m} k={k} n={n} act={} bias={bias}", act.name())
            }
            Case::Lora { m, k, n, r, .. } => format!("m={m} k={k} n={n} r={r}"),
            Case::LinearResidual { m, k, n, scale, .. } => format!("m={m} k={k} n={n} scale={scale}"),
            Case::PatchEmbed { c, h, w, patch, d, .. } => format!("c={c} {h}x{w} patch={patch} d={d}"),
            Case::LayerNorm { rows, cols, .. } | Case::RmsNorm { rows, cols } => format!("{rows}x{cols}"),
            Case::Attention { lq, lk, heads, kv_heads, hd, causal, fused } => format!(
                "lq={lq} lk={lk} heads={heads} kv_heads={kv_heads} hd={hd} causal={causal} fused_qkv={fused}"
            ),
            Case::Rope { rows, heads, hd, theta, offset, extra } => {
                format!("rows={rows} heads={heads} hd={hd} theta={theta} offset={offset} extra={extra}")
            }
            Case::Activation { rows, cols, act } => format!("{rows}x{cols} {}", act.name()),
            Case::SiluMul { rows, cols } | Case::Film { rows, cols } | Case::MeanTokens { rows, cols } => {
                format!("{rows}x{cols}")
            }
            Case::Residual { rows, cols, scale } => format!("{rows}x{cols} scale={scale}"),
            Case::ConcatTokens { rows, cols } => format!("rows={rows:?} cols={cols}"),
            Case::ConcatChannels { rows, cols } => format!("rows={rows} cols={cols:?}"),
            Case::SliceTokens { rows, cols, start, len } => format!("{rows}x{cols} [{start}..+{len}]"),
            Case::GatherRows { vocab, cols, ids, .. } => format!("vocab={vocab} cols={cols} ids={ids}"),
        }
    }

    /// Run the case on `o` from inputs made from `seed`; both backends see identical inputs.
    pub fn run<O: Ops>(&self, o: &O, seed: u64) -> Result<O::Tensor> {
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
                scale,
            } => {
                let x = t(m, k, 1.0)?;
                let b = t(1, n, 0.5)?;
                let w = weight(o, seed ^ 1, dtype, n, k)?;
                let res = t(m, n, 1.0)?;
                let s = t(1, n, 0.3)?;
                o.linear_residual(&x, &w, Some(&b), &res, scale.then_some(&s))
            }
            Case::Lora { m, k, n, r, dtype } => {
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
            Case::LayerNorm { rows, cols, film } => {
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
            Case::RmsNorm { rows, cols } => {
                let x = t(rows, cols, 3.0)?;
                let w = t(1, cols, 1.0)?;
                o.rmsnorm(&x, &w, 1e-6)
            }
            Case::Attention {
                lq,
                lk,
                heads,
                kv_heads,
                hd,
                causal,
                fused,
            } => {
                let mut p = AttnParams::new(heads, hd);
                p.num_kv_heads = kv_heads;
                p.causal = causal;
                // Scale q up so the softmax is peaked as well as flat across cases.
                if fused {
                    let d = heads * hd;
                    let qkv = t(lq, 3 * d, 1.5)?;
                    p = AttnParams {
                        causal,
                        ..AttnParams::fused_qkv(heads, hd)
                    };
                    o.attention(&qkv, &qkv, &qkv, &p)
                } else {
                    let q = t(lq, heads * hd, 1.5)?;
                    let k = t(lk, kv_heads * hd, 1.5)?;
                    let v = t(lk, kv_heads * hd, 1.0)?;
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
            Case::Residual { rows, cols, scale } => {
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
        }
    }
}

/// A `[rows, cols]` weight with values U(−1, 1)/√cols rounded to `dtype`.
pub(crate) fn weight<O: Ops>(
    o: &O,
    seed: u64,
    dtype: DType,
    rows: usize,
    cols: usize,
) -> Result<O::Weight> {
    let v = SplitMix64::new(seed).vec(rows * cols, 1.0 / (cols as f32).sqrt());
    o.upload_weight(&HostWeight::from_f32(dtype, rows, cols, &v))
}

/// The block-quantized weights (q8_0, q4_0) through every product path: K below one block, off
/// the 32-value block grid by one either way (the last block's padding), a whole number of
/// blocks, odd and quad K, an odd number of blocks (a padded scale word), M on both sides of
/// the matrix-vector limit, the fused residual and LoRA over a quantized base. Parity is
/// against the CPU's exact dequantization, so the float tolerances apply.
pub fn quantized_cases() -> Vec<Case> {
    use Case::*;
    let mut v = Vec::new();
    for dtype in DType::QUANT {
        for &(m, k, n) in &[
            (1, 1, 3),
            (1, 31, 17),
            (3, 33, 53),
            (8, 64, 40),
            (9, 96, 33),
            (5, 100, 31),
            (40, 129, 70),
            (70, 256, 65),
        ] {
            v.push(Linear {
                m,
                k,
                n,
                dtype,
                act: Act::None,
                bias: true,
            });
        }
        v.push(Linear {
            m: 21,
            k: 36,
            n: 70,
            dtype,
            act: Act::Silu,
            bias: false,
        });
        for &(m, k, n, scale) in &[(1, 40, 33, true), (19, 37, 70, false)] {
            v.push(LinearResidual {
                m,
                k,
                n,
                dtype,
                scale,
            });
        }
        v.push(Lora {
            m: 33,
            k: 70,
            n: 45,
            r: 8,
            dtype,
        });
    }
    v
}

/// The case list. `real_shapes` adds the full model shapes (for real GPUs: on the software
/// adapter they take minutes).
pub fn cases(real_shapes: bool) -> Vec<Case> {
    use Case::*;
    let mut v = Vec::new();
    for dtype in DType::ALL {
        // M = 1 and M = 8 (matrix-vector path on GPUs; 1..8 rows per invocation in the
        // barrier-free kernel), M = 9 (first tiled), sizes off the 64×64×16
        // tile grid, K = 1, and scaled-down model shapes.
        for &(m, k, n) in &[
            (1, 1, 1),
            (1, 64, 64),
            (3, 37, 53),
            (8, 129, 17),
            (9, 129, 17),
            (64, 64, 64),
            (65, 100, 130),
            (130, 520, 33),
            (257, 256, 96),
        ] {
            v.push(Linear {
                m,
                k,
                n,
                dtype,
                act: Act::None,
                bias: true,
            });
        }
        v.push(Linear {
            m: 5,
            k: 48,
            n: 31,
            dtype,
            act: Act::None,
            bias: false,
        });
        v.push(Lora {
            m: 5,
            k: 64,
            n: 48,
            r: 8,
            dtype,
        });
        v.push(Lora {
            m: 33,
            k: 70,
            n: 45,
            r: 16,
            dtype,
        });
        // The fused residual on each path: M = 1 (matrix-vector on GPUs), odd K, quad K,
        // with and without LayerScale.
        for &(m, k, n, scale) in &[(1, 40, 33, true), (19, 37, 70, false), (70, 64, 130, true)] {
            v.push(LinearResidual {
                m,
                k,
                n,
                dtype,
                scale,
            });
        }
        // K a multiple of 4 with M > 8: the barrier-free kernel's quad loads plus LoRA.
        v.push(Lora {
            m: 40,
            k: 64,
            n: 72,
            r: 8,
            dtype,
        });
        v.push(Linear {
            m: 21,
            k: 36,
            n: 70,
            dtype,
            act: Act::Silu,
            bias: true,
        });
        v.push(Lora {
            m: 1,
            k: 256,
            n: 128,
            r: 64,
            dtype,
        });
        v.push(PatchEmbed {
            c: 3,
            h: 28,
            w: 42,
            patch: 14,
            d: 20,
            dtype,
        });
        v.push(GatherRows {
            vocab: 101,
            cols: 33,
            ids: 9,
            dtype,
        });
    }
    v.extend(quantized_cases());
    for act in [Act::Gelu, Act::GeluTanh, Act::Relu, Act::Silu] {
        v.push(Linear {
            m: 7,
            k: 96,
            n: 50,
            dtype: DType::F32,
            act,
            bias: true,
        });
        v.push(Linear {
            m: 70,
            k: 96,
            n: 50,
            dtype: DType::BF16,
            act,
            bias: true,
        });
        v.push(Activation {
            rows: 3,
            cols: 1001,
            act,
        });
    }
    v.push(PatchEmbed {
        c: 6,
        h: 32,
        w: 32,
        patch: 16,
        d: 24,
        dtype: DType::F32,
    });
    v.push(PatchEmbed {
        c: 3,
        h: 56,
        w: 56,
        patch: 14,
        d: 64,
        dtype: DType::BF16,
    });
    for &(rows, cols) in &[(1, 1), (1, 7), (5, 1024), (3, 1000), (257, 72), (2, 4099)] {
        v.push(LayerNorm {
            rows,
            cols,
            film: false,
        });
        v.push(LayerNorm {
            rows,
            cols,
            film: true,
        });
        v.push(RmsNorm { rows, cols });
    }
    for &(lq, lk, heads, kv_heads, hd, causal, fused) in &[
        (1, 1, 1, 1, 8, false, false),
        (7, 7, 2, 2, 64, false, true),
        (33, 33, 3, 3, 72, false, true),
        (17, 40, 2, 2, 128, false, false),
        (50, 50, 4, 2, 32, false, false),
        (20, 20, 2, 2, 16, true, false),
        (5, 12, 2, 2, 16, true, false),
        (65, 65, 2, 2, 128, false, true),
        (70, 70, 2, 2, 64, true, true),
        (257, 257, 4, 4, 64, false, true),
        // Barrier-free kernel: 3 quads per head, 2 query rows per invocation (hd > 64) with a
        // causal mask, GQA with a causal offset; hd = 6 runs the tiled kernel on every adapter.
        (9, 9, 2, 2, 12, true, true),
        (19, 19, 2, 2, 96, true, true),
        (5, 12, 4, 2, 16, true, false),
        (6, 6, 1, 1, 6, false, false),
    ] {
        v.push(Attention {
            lq,
            lk,
            heads,
            kv_heads,
            hd,
            causal,
            fused,
        });
    }
    v.push(Rope {
        rows: 7,
        heads: 2,
        hd: 16,
        theta: 10000.0,
        offset: 0,
        extra: 0,
    });
    v.push(Rope {
        rows: 33,
        heads: 4,
        hd: 128,
        theta: 10000.0,
        offset: 5,
        extra: 0,
    });
    // A fused [Q | K | V] with GQA: 3 query + 1 key heads rotated, one V head copied (plus an
    // odd tail, so the pass-through is not only whole heads).
    v.push(Rope {
        rows: 9,
        heads: 4,
        hd: 16,
        theta: 10000.0,
        offset: 0,
        extra: 19,
    });
    v.push(Rope {
        rows: 600,
        heads: 1,
        hd: 64,
        theta: 500000.0,
        offset: 0,
        extra: 0,
    });
    v.push(SiluMul { rows: 5, cols: 333 });
    v.push(SiluMul { rows: 40, cols: 64 });
    v.push(Residual {
        rows: 7,
        cols: 129,
        scale: false,
    });
    v.push(Residual {
        rows: 7,
        cols: 129,
        scale: true,
    });
    v.push(Film { rows: 9, cols: 77 });
    v.push(MeanTokens {
        rows: 196,
        cols: 65,
    });
    v.push(MeanTokens { rows: 1, cols: 10 });
    v.push(ConcatTokens {
        rows: vec![1, 5, 3],
        cols: 33,
    });
    v.push(ConcatChannels {
        rows: 9,
        cols: vec![10, 13],
    });
    v.push(SliceTokens {
        rows: 20,
        cols: 17,
        start: 5,
        len: 9,
    });
    if real_shapes {
        for dtype in DType::ALL {
            for &(m, k, n) in &[
                (256, 1024, 4096),
                (256, 1152, 4304),
                (600, 4096, 11008),
                (1, 4096, 4096),
            ] {
                v.push(Linear {
                    m,
                    k,
                    n,
                    dtype,
                    act: Act::None,
                    bias: true,
                });
            }
            v.push(Lora {
                m: 600,
                k: 4096,
                n: 4096,
                r: 32,
                dtype,
            });
            v.push(PatchEmbed {
                c: 3,
                h: 224,
                w: 224,
                patch: 14,
                d: 1024,
                dtype,
            });
            v.push(GatherRows {
                vocab: 32064,
                cols: 4096,
                ids: 600,
                dtype,
            });
        }
        v.push(Attention {
            lq: 600,
            lk: 600,
            heads: 32,
            kv_heads: 32,
            hd: 128,
            causal: false,
            fused: true,
        });
        v.push(Attention {
            lq: 600,
            lk: 600,
            heads: 32,
            kv_heads: 32,
            hd: 64,
            causal: false,
            fused: false,
        });
        v.push(Attention {
            lq: 256,
            lk: 256,
            heads: 16,
            kv_heads: 16,
            hd: 72,
            causal: false,
            fused: true,
        });
        v.push(LayerNorm {
            rows: 600,
            cols: 4096,
            film: true,
        });
        v.push(RmsNorm {
            rows: 600,
            cols: 4096,
        });
    }
    v
}

/// Run one case on the backend under test and on the CPU reference, and judge it.
pub fn check_case<G: Ops>(gpu: &G, cpu: &CpuOps, case: &Case, seed: u64) -> CaseResult {
    check_case_within(gpu, cpu, case, seed, tolerance(case.kind()))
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
        op: case.op().to_string(),
        dtype: case.dtype().to_string(),
        shape: case.shape(),
        nmse: f64::NAN,
        max_abs: f64::NAN,
        pass: false,
        gpu_ms: 0.0,
        outputs: None,
        error: None,
    };
    let outcome = (|| -> Result<(Vec<f32>, Vec<f32>)> {
        let t0 = std::time::Instant::now();
        let g = case.run(gpu, seed)?;
        let got = gpu.download(&g)?;
        gpu.check_output(&g)?;
        res.gpu_ms = t0.elapsed().as_secs_f64() * 1e3;
        let c = case.run(cpu, seed)?;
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

    /// Every op has cases in the suite the tests run.
    #[test]
    fn every_op_has_a_case() {
        let list = cases(false);
        for op in OpKind::ALL {
            assert!(list.iter().any(|c| c.kind() == op), "no case for {op}");
        }
    }
}
