//! Which backward cases run: the backward of every forward case, and what only training has.

use super::*;

/// The backward of every forward case (its shape and weight dtype), where the op has one.
pub(super) fn from_forward(c: &parity::Case, v: &mut Vec<BackwardCase>) {
    use parity::Case as F;
    use BackwardCase as B;
    match *c {
        F::Linear {
            m,
            k,
            n,
            dtype,
            bias,
            ..
        } => v.push(B::Linear {
            m,
            k,
            n,
            dtype,
            want: LinearWants {
                dx: true,
                dw: true,
                db: bias,
            },
        }),
        F::LinearResidual {
            m,
            k,
            n,
            dtype,
            scale,
        } => v.push(B::LinearResidual {
            m,
            k,
            n,
            dtype,
            bias: true,
            scale,
            want: LinearWants::ALL,
            want_dscale: scale,
        }),
        // The paper's recipe: the adapter and the input's gradient, the base bias frozen.
        F::Lora { m, k, n, r, dtype } => v.push(B::Lora {
            m,
            k,
            n,
            r,
            dtype,
            want_dx: true,
            want_dbias: false,
        }),
        F::PatchEmbed {
            c, h, w, patch, d, ..
        } => v.push(B::PatchEmbed { c, h, w, patch, d }),
        F::LayerNorm { rows, cols, film } => v.push(B::LayerNorm {
            rows,
            cols,
            film,
            want_params: true,
        }),
        F::RmsNorm { rows, cols } => v.push(B::RmsNorm {
            rows,
            cols,
            want_params: true,
        }),
        F::Attention {
            lq,
            lk,
            heads,
            kv_heads,
            hd,
            causal,
            fused,
        } => {
            let s = AttnShape {
                lq,
                lk,
                heads,
                kv_heads,
                hd,
                causal,
                fused,
            };
            v.push(B::AttentionStats(s));
            v.push(B::Attention(s));
        }
        F::Rope {
            rows,
            heads,
            hd,
            theta,
            offset,
            extra,
        } => v.push(B::Rope {
            rows,
            heads,
            hd,
            theta,
            offset,
            extra,
        }),
        F::Activation { rows, cols, act } => v.push(B::Activation { rows, cols, act }),
        F::SiluMul { rows, cols } => v.push(B::SiluMul { rows, cols }),
        F::Residual { rows, cols, scale } => v.push(B::Residual {
            rows,
            cols,
            scale,
            want_dscale: scale,
        }),
        F::Film { rows, cols } => v.push(B::Film { rows, cols }),
        F::MeanTokens { rows, cols } => v.push(B::MeanTokens { rows, cols }),
        F::ConcatTokens { ref rows, cols } => v.push(B::ConcatTokens {
            rows: rows.clone(),
            cols,
        }),
        F::ConcatChannels { rows, ref cols } => v.push(B::ConcatChannels {
            rows,
            cols: cols.clone(),
        }),
        F::SliceTokens {
            rows,
            cols,
            start,
            len,
        } => v.push(B::SliceTokens {
            rows,
            cols,
            start,
            len,
        }),
        // The embedding's gradient is a whole table: the full vocabulary (32064 × 4096, half a
        // gigabyte) is left out, as token embeddings are frozen in training.md §1.
        F::GatherRows {
            vocab, cols, ids, ..
        } => {
            if vocab * cols <= 1 << 22 {
                v.push(B::GatherRows { vocab, cols, ids });
            }
        }
    }
}

/// The backward case list: the backward of every forward case of
/// [`super::cases`]`(real_shapes)` and the backward-only cases, each once.
pub fn cases(real_shapes: bool) -> Vec<BackwardCase> {
    use BackwardCase::*;
    let mut v = Vec::new();
    for c in parity::cases(real_shapes) {
        from_forward(&c, &mut v);
    }
    let dx_only = LinearWants::DX;
    let params_only = LinearWants {
        dx: false,
        dw: true,
        db: true,
    };
    for dtype in DType::ALL {
        // One realistic width per matrix op (a ViT-L / projector layer), on the tiled paths.
        v.push(Linear {
            m: 64,
            k: 1024,
            n: 1024,
            dtype,
            want: LinearWants::ALL,
        });
        v.push(Lora {
            m: 64,
            k: 1024,
            n: 1024,
            r: 32,
            dtype,
            want_dx: true,
            want_dbias: false,
        });
        v.push(LinearResidual {
            m: 64,
            k: 1024,
            n: 1024,
            dtype,
            bias: true,
            scale: true,
            want: LinearWants::ALL,
            want_dscale: true,
        });
        // A frozen layer (dx only), a first layer (no dx) and dW alone, off the tile grid.
        v.push(Linear {
            m: 9,
            k: 129,
            n: 17,
            dtype,
            want: dx_only,
        });
        v.push(Linear {
            m: 65,
            k: 100,
            n: 130,
            dtype,
            want: params_only,
        });
        v.push(Linear {
            m: 3,
            k: 37,
            n: 53,
            dtype,
            want: LinearWants {
                dx: false,
                dw: true,
                db: false,
            },
        });
        // `--full`'s trained base bias, and a LoRA layer first in its tower (no dx).
        v.push(Lora {
            m: 5,
            k: 64,
            n: 48,
            r: 8,
            dtype,
            want_dx: true,
            want_dbias: true,
        });
        v.push(Lora {
            m: 33,
            k: 70,
            n: 45,
            r: 16,
            dtype,
            want_dx: false,
            want_dbias: true,
        });
        // LayerScale without a bias, LayerScale frozen, and neither.
        v.push(LinearResidual {
            m: 19,
            k: 37,
            n: 70,
            dtype,
            bias: false,
            scale: true,
            want: dx_only,
            want_dscale: true,
        });
        v.push(LinearResidual {
            m: 70,
            k: 64,
            n: 130,
            dtype,
            bias: true,
            scale: true,
            want: LinearWants::ALL,
            want_dscale: false,
        });
        v.push(LinearResidual {
            m: 1,
            k: 40,
            n: 33,
            dtype,
            bias: false,
            scale: false,
            want: params_only,
            want_dscale: false,
        });
    }
    v.push(PatchEmbed {
        c: 3,
        h: 112,
        w: 112,
        patch: 14,
        d: 1024,
    });
    for film in [false, true] {
        v.push(LayerNorm {
            rows: 5,
            cols: 1024,
            film,
            want_params: false,
        });
    }
    v.push(RmsNorm {
        rows: 5,
        cols: 1024,
        want_params: false,
    });
    // Grouped-query heads in a fused QKV, cross attention with GQA (a single kv head too),
    // a causal offset over two key blocks, and three query blocks (the last partial).
    for &(lq, lk, heads, kv_heads, hd, causal, fused) in &[
        (9, 9, 4, 2, 16, true, true),
        (33, 33, 6, 2, 32, false, true),
        (17, 40, 4, 1, 32, false, false),
        (5, 70, 4, 2, 64, true, false),
        (130, 130, 2, 1, 64, true, false),
    ] {
        let s = AttnShape {
            lq,
            lk,
            heads,
            kv_heads,
            hd,
            causal,
            fused,
        };
        v.push(AttentionStats(s));
        v.push(Attention(s));
    }
    v.push(Activation {
        rows: 3,
        cols: 1001,
        act: Act::None,
    });
    v.push(Residual {
        rows: 7,
        cols: 129,
        scale: true,
        want_dscale: false,
    });
    v.push(MeanTokens {
        rows: 257,
        cols: 1024,
    });
    v.push(ConcatTokens {
        rows: vec![1],
        cols: 7,
    });
    v.push(ConcatChannels {
        rows: 64,
        cols: vec![1024, 1, 31],
    });
    for &(rows, cols, start, len) in &[(20, 17, 0, 20), (20, 17, 11, 9), (1, 1, 0, 1)] {
        v.push(SliceTokens {
            rows,
            cols,
            start,
            len,
        });
    }
    for &(vocab, cols, ids) in &[(7, 130, 40), (1, 5, 3), (300, 1024, 64)] {
        v.push(GatherRows { vocab, cols, ids });
    }
    // OFT's batch (8 samples × chunk 8 × 7 action dims), a micro-batch's 1/G, one element.
    for &(rows, cols, grad_scale) in &[(64, 7, 1.0), (3, 5, 0.25), (1, 1, 1.0), (2048, 7, 0.5)] {
        v.push(L1Loss {
            rows,
            cols,
            grad_scale,
        });
    }
    let custom = AdamWParams {
        lr: 1e-2,
        beta1: 0.8,
        beta2: 0.99,
        eps: 1e-6,
        weight_decay: 0.1,
    };
    for &(rows, cols, steps, first_step, hp) in &[
        (37, 129, 3, 1, AdamWParams::default()),
        (1, 1, 1, 1, AdamWParams::default()),
        (64, 1024, 4, 1, custom),
        (5, 7, 2, 1000, AdamWParams::default()),
    ] {
        v.push(AdamW {
            rows,
            cols,
            steps,
            first_step,
            hp,
        });
    }
    for &(rows, cols, parts) in &[(37, 129, 3), (1, 1, 1), (64, 1024, 2)] {
        v.push(Accumulate { rows, cols, parts });
    }
    for &(rows, cols, s) in &[(5, 333, 0.37), (1, 1, 0.0), (64, 1024, -2.5)] {
        v.push(ScaleInPlace { rows, cols, s });
    }
    let lists = [
        vec![(1, 1)],
        vec![(33, 65), (1, 1000), (257, 96), (1, 1)],
        vec![(64, 1024), (1024, 64)],
    ];
    for shapes in &lists {
        v.push(SumSquares {
            shapes: shapes.clone(),
        });
        // Σ g² ≈ 1/3: 0.1 clips, 10 leaves the gradients as they are.
        for max_norm in [0.1, 10.0] {
            v.push(ClipGradNorm {
                shapes: shapes.clone(),
                max_norm,
            });
        }
    }
    for &(rows, cols) in &[(1, 1), (37, 129), (64, 1024)] {
        v.push(Zeros { rows, cols });
    }
    for &(rows, cols) in &[(1, 1), (45, 70), (257, 96)] {
        v.push(WeightFromTensor { rows, cols });
    }
    // Each case once (forward cases differing only in what the backward ignores, such as a
    // fused activation or the dtype of a weight it does not read, give the same case).
    let mut seen = std::collections::HashSet::new();
    v.retain(|c| seen.insert((c.op(), c.dtype(), c.shape())));
    v
}
