// Parameters and bindings shared by the three `linear` kernels (tiled, barrier-free,
// matrix-vector), matching `LinearParams` in src/gpu/params.rs. X [M, K] f32, W [N, K]
// in its stored dtype (needs `weights` included first), Y [M, n_total] f32; a dispatch writes
// columns [n_offset, n_offset + N) so that a weight split across bindings fills one output.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    n_total: u32,
    n_offset: u32,
    act: u32,
    has_bias: u32,
    lora_rank: u32,
    lora_scale: f32,
    res_has_scale: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
//#if QUAD_IO
// K is a multiple of 4: X and W are read four K values per load (see linear_direct.wgsl).
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
//#if W_QUANT
@group(0) @binding(2) var<storage, read> w: array<u32>;
//#else
@group(0) @binding(2) var<storage, read> w: array<WQuad>;
//#endif
//#else
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<WWord>;
//#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;

// W[n, k] widened to f32 (dequantized in registers for the block-quantized dtypes).
//#if W_QUANT
fn w_at(n: u32, k: u32) -> f32 {
    return wq_value(w[wq_data_index(n, k, p.k)], k, wq_scale(w[wq_scale_index(n, k, p.k)], k));
}
//#else
//#if !QUAD_IO
fn w_at(n: u32, k: u32) -> f32 {
    let idx = n * p.k + k;
    return w_decode(w[idx / W_PER_WORD], idx % W_PER_WORD);
}
//#endif
//#endif
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
//#if LORA
// T = X·Aᵀ [M, r] (computed by a preceding dispatch) and B [n_total, r].
@group(0) @binding(5) var<storage, read> lora_t: array<f32>;
@group(0) @binding(6) var<storage, read> lora_b: array<WWord>;

// s·(T·Bᵀ)[row, col]: the LoRA term of one output.
fn lora_term(row: u32, col: u32) -> f32 {
    var l = 0.0;
    for (var r = 0u; r < p.lora_rank; r++) {
        let bi = col * p.lora_rank + r;
        l = fma(lora_t[row * p.lora_rank + r], w_decode(lora_b[bi / W_PER_WORD], bi % W_PER_WORD), l);
    }
    return p.lora_scale * l;
}
//#endif
//#if RESIDUAL
// R [M, n_total] and the optional LayerScale S [1, n_total]: y = R + S ⊙ v.
@group(0) @binding({{RES_BINDING}}) var<storage, read> res: array<f32>;
@group(0) @binding({{RES_SCALE_BINDING}}) var<storage, read> res_scale: array<f32>;
//#endif

// The epilogue every linear kernel ends with: activation, then the residual add if fused
// (the same fma as residual.wgsl, so fused and unfused results are bit-identical).
fn finish(row: u32, col: u32, v: f32) -> f32 {
    let a = apply_act(p.act, v);
//#if RESIDUAL
    var s = 1.0;
    if (p.res_has_scale != 0u) {
        s = res_scale[col];
    }
    return fma(s, a, res[row * p.n_total + col]);
//#else
    return a;
//#endif
}
