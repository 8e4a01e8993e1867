//! The one case list both directions run ([`all`]): every kernel × weight dtype × a list of
//! shapes chosen for the paths the kernels take (matrix-vector, tiled, off the tile grid), then
//! what training needs beyond them (which gradients are wanted, grouped-query attention in a
//! fused QKV, one realistic width per matrix op, the loss and the optimiser). The forward
//! harness runs every case with a forward op, the backward harness every case with a training
//! op ([`super::case::in_mode`]), so a shape written here is checked both ways.

use super::case::{AttnShape, Case};
use crate::dtype::DType;
use crate::ops::backward::{AdamW as AdamWParams, LinearWants};
use crate::ops::Act;

/// Every case. `real_shapes` adds the full model shapes (for real GPUs: on the software
/// adapter they take minutes).
pub fn all(real_shapes: bool) -> Vec<Case> {
    let mut v = inference_shapes(real_shapes);
    v.extend(training_shapes());
    v
}

/// An attention shape both ways: training's forward with statistics, then the inference
/// forward and the backward.
fn attention(v: &mut Vec<Case>, s: AttnShape) {
    v.push(Case::AttentionStats(s));
    v.push(Case::Attention(s));
}

/// The block-quantized weights (q8_0, q4_0) through every product path: K below one block, off
/// the 32-value block grid by one either way (the last block's padding), a whole number of
/// blocks, odd and quad K, an odd number of blocks (a padded scale word), M on both sides of
/// the matrix-vector limit, the fused residual and LoRA over a quantized base. Parity is
/// against the CPU's exact dequantization, so the float tolerances apply.
pub fn quantized() -> Vec<Case> {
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
            v.push(Case::linear(m, k, n, dtype, Act::None, true));
        }
        v.push(Case::linear(21, 36, 70, dtype, Act::Silu, false));
        for &(m, k, n, scale) in &[(1, 40, 33, true), (19, 37, 70, false)] {
            v.push(Case::linear_residual(m, k, n, dtype, scale));
        }
        v.push(Case::lora(33, 70, 45, 8, dtype));
    }
    v
}

/// The shapes inference runs, every op of the forward among them.
fn inference_shapes(real_shapes: bool) -> Vec<Case> {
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
            v.push(Case::linear(m, k, n, dtype, Act::None, true));
        }
        v.push(Case::linear(5, 48, 31, dtype, Act::None, false));
        v.push(Case::lora(5, 64, 48, 8, dtype));
        v.push(Case::lora(33, 70, 45, 16, dtype));
        // The fused residual on each path: M = 1 (matrix-vector on GPUs), odd K, quad K,
        // with and without LayerScale.
        for &(m, k, n, scale) in &[(1, 40, 33, true), (19, 37, 70, false), (70, 64, 130, true)] {
            v.push(Case::linear_residual(m, k, n, dtype, scale));
        }
        // K a multiple of 4 with M > 8: the barrier-free kernel's quad loads plus LoRA.
        v.push(Case::lora(40, 64, 72, 8, dtype));
        v.push(Case::linear(21, 36, 70, dtype, Act::Silu, true));
        v.push(Case::lora(1, 256, 128, 64, dtype));
        v.push(Case::PatchEmbed {
            c: 3,
            h: 28,
            w: 42,
            patch: 14,
            d: 20,
            dtype,
        });
        v.push(Case::GatherRows {
            vocab: 101,
            cols: 33,
            ids: 9,
            dtype,
        });
    }
    v.extend(quantized());
    for act in [Act::Gelu, Act::GeluTanh, Act::Relu, Act::Silu] {
        v.push(Case::linear(7, 96, 50, DType::F32, act, true));
        v.push(Case::linear(70, 96, 50, DType::BF16, act, true));
        v.push(Case::Activation {
            rows: 3,
            cols: 1001,
            act,
        });
    }
    v.push(Case::PatchEmbed {
        c: 6,
        h: 32,
        w: 32,
        patch: 16,
        d: 24,
        dtype: DType::F32,
    });
    v.push(Case::PatchEmbed {
        c: 3,
        h: 56,
        w: 56,
        patch: 14,
        d: 64,
        dtype: DType::BF16,
    });
    for &(rows, cols) in &[(1, 1), (1, 7), (5, 1024), (3, 1000), (257, 72), (2, 4099)] {
        for film in [false, true] {
            v.push(Case::LayerNorm {
                rows,
                cols,
                film,
                want_params: true,
            });
        }
        v.push(Case::RmsNorm {
            rows,
            cols,
            want_params: true,
        });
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
        attention(
            &mut v,
            AttnShape::new(lq, lk, heads, kv_heads, hd, causal, fused),
        );
    }
    for &(rows, heads, hd, theta, offset, extra) in &[
        (7, 2, 16, 10000.0, 0, 0),
        (33, 4, 128, 10000.0, 5, 0),
        // A fused [Q | K | V] with GQA: 3 query + 1 key heads rotated, one V head copied (plus
        // an odd tail, so the pass-through is not only whole heads).
        (9, 4, 16, 10000.0, 0, 19),
        (600, 1, 64, 500000.0, 0, 0),
    ] {
        v.push(Case::Rope {
            rows,
            heads,
            hd,
            theta,
            offset,
            extra,
        });
    }
    v.push(Case::SiluMul { rows: 5, cols: 333 });
    v.push(Case::SiluMul { rows: 40, cols: 64 });
    for scale in [false, true] {
        v.push(Case::Residual {
            rows: 7,
            cols: 129,
            scale,
            want_dscale: scale,
        });
    }
    v.push(Case::Film { rows: 9, cols: 77 });
    v.push(Case::MeanTokens {
        rows: 196,
        cols: 65,
    });
    v.push(Case::MeanTokens { rows: 1, cols: 10 });
    v.push(Case::ConcatTokens {
        rows: vec![1, 5, 3],
        cols: 33,
    });
    v.push(Case::ConcatChannels {
        rows: 9,
        cols: vec![10, 13],
    });
    v.push(Case::SliceTokens {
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
                v.push(Case::linear(m, k, n, dtype, Act::None, true));
            }
            v.push(Case::lora(600, 4096, 4096, 32, dtype));
            v.push(Case::PatchEmbed {
                c: 3,
                h: 224,
                w: 224,
                patch: 14,
                d: 1024,
                dtype,
            });
            // Its backward (the whole table's gradient) is left out: see Case::backward_op.
            v.push(Case::GatherRows {
                vocab: 32064,
                cols: 4096,
                ids: 600,
                dtype,
            });
        }
        attention(&mut v, AttnShape::new(600, 600, 32, 32, 128, false, true));
        attention(&mut v, AttnShape::new(600, 600, 32, 32, 64, false, false));
        attention(&mut v, AttnShape::new(256, 256, 16, 16, 72, false, true));
        v.push(Case::LayerNorm {
            rows: 600,
            cols: 4096,
            film: true,
            want_params: true,
        });
        v.push(Case::RmsNorm {
            rows: 600,
            cols: 4096,
            want_params: true,
        });
    }
    v
}

/// What training needs beyond the inference shapes.
fn training_shapes() -> Vec<Case> {
    let mut v = Vec::new();
    let dx_only = LinearWants::DX;
    let params_only = LinearWants {
        dx: false,
        dw: true,
        db: true,
    };
    let linear = |m, k, n, dtype, want: LinearWants| Case::Linear {
        m,
        k,
        n,
        dtype,
        act: Act::None,
        bias: want.db,
        want,
    };
    #[allow(clippy::too_many_arguments)]
    let linear_residual = |m, k, n, dtype, bias, scale, want, want_dscale| Case::LinearResidual {
        m,
        k,
        n,
        dtype,
        bias,
        scale,
        want,
        want_dscale,
    };
    let lora = |m, k, n, r, dtype, want_dx, want_dbias| Case::Lora {
        m,
        k,
        n,
        r,
        dtype,
        want_dx,
        want_dbias,
    };
    for dtype in DType::ALL {
        // One realistic width per matrix op (a ViT-L / projector layer), on the tiled paths.
        v.push(linear(64, 1024, 1024, dtype, LinearWants::ALL));
        v.push(Case::lora(64, 1024, 1024, 32, dtype));
        v.push(Case::linear_residual(64, 1024, 1024, dtype, true));
        // A frozen layer (dx only), a first layer (no dx) and dW alone, off the tile grid.
        v.push(linear(9, 129, 17, dtype, dx_only));
        v.push(linear(65, 100, 130, dtype, params_only));
        let dw_only = LinearWants {
            dx: false,
            dw: true,
            db: false,
        };
        v.push(linear(3, 37, 53, dtype, dw_only));
        // `--full`'s trained base bias, and a LoRA layer first in its tower (no dx).
        v.push(lora(5, 64, 48, 8, dtype, true, true));
        v.push(lora(33, 70, 45, 16, dtype, false, true));
        // LayerScale without a bias, LayerScale frozen, and neither.
        v.push(linear_residual(
            19, 37, 70, dtype, false, true, dx_only, true,
        ));
        v.push(linear_residual(
            70,
            64,
            130,
            dtype,
            true,
            true,
            LinearWants::ALL,
            false,
        ));
        v.push(linear_residual(
            1,
            40,
            33,
            dtype,
            false,
            false,
            params_only,
            false,
        ));
    }
    v.push(Case::PatchEmbed {
        c: 3,
        h: 112,
        w: 112,
        patch: 14,
        d: 1024,
        dtype: DType::F32,
    });
    for film in [false, true] {
        v.push(Case::LayerNorm {
            rows: 5,
            cols: 1024,
            film,
            want_params: false,
        });
    }
    v.push(Case::RmsNorm {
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
        attention(
            &mut v,
            AttnShape::new(lq, lk, heads, kv_heads, hd, causal, fused),
        );
    }
    v.push(Case::Activation {
        rows: 3,
        cols: 1001,
        act: Act::None,
    });
    v.push(Case::Residual {
        rows: 7,
        cols: 129,
        scale: true,
        want_dscale: false,
    });
    v.push(Case::MeanTokens {
        rows: 257,
        cols: 1024,
    });
    v.push(Case::ConcatTokens {
        rows: vec![1],
        cols: 7,
    });
    v.push(Case::ConcatChannels {
        rows: 64,
        cols: vec![1024, 1, 31],
    });
    for &(rows, cols, start, len) in &[(20, 17, 0, 20), (20, 17, 11, 9), (1, 1, 0, 1)] {
        v.push(Case::SliceTokens {
            rows,
            cols,
            start,
            len,
        });
    }
    for &(vocab, cols, ids) in &[(7, 130, 40), (1, 5, 3), (300, 1024, 64)] {
        v.push(Case::GatherRows {
            vocab,
            cols,
            ids,
            dtype: DType::F32,
        });
    }
    // OFT's batch (8 samples × chunk 8 × 7 action dims), a micro-batch's 1/G, one element.
    for &(rows, cols, grad_scale) in &[(64, 7, 1.0), (3, 5, 0.25), (1, 1, 1.0), (2048, 7, 0.5)] {
        v.push(Case::L1Loss {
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
        v.push(Case::AdamW {
            rows,
            cols,
            steps,
            first_step,
            hp,
        });
    }
    for &(rows, cols, parts) in &[(37, 129, 3), (1, 1, 1), (64, 1024, 2)] {
        v.push(Case::Accumulate { rows, cols, parts });
    }
    for &(rows, cols, s) in &[(5, 333, 0.37), (1, 1, 0.0), (64, 1024, -2.5)] {
        v.push(Case::ScaleInPlace { rows, cols, s });
    }
    let lists = [
        vec![(1, 1)],
        vec![(33, 65), (1, 1000), (257, 96), (1, 1)],
        vec![(64, 1024), (1024, 64)],
    ];
    for shapes in &lists {
        v.push(Case::SumSquares {
            shapes: shapes.clone(),
        });
        // Σ g² ≈ 1/3: 0.1 clips, 10 leaves the gradients as they are.
        for max_norm in [0.1, 10.0] {
            v.push(Case::ClipGradNorm {
                shapes: shapes.clone(),
                max_norm,
            });
        }
    }
    for &(rows, cols) in &[(1, 1), (37, 129), (64, 1024)] {
        v.push(Case::Zeros { rows, cols });
    }
    for &(rows, cols) in &[(1, 1), (45, 70), (257, 96)] {
        v.push(Case::WeightFromTensor { rows, cols });
    }
    v
}
