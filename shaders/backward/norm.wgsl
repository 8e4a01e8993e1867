// LayerNorm / RMSNorm backward, the input gradient of each row (`Backward::layernorm_backward`,
// `layernorm_film_backward`, `rmsnorm_backward`), one workgroup per row as the forward. The row
// statistics are recomputed from x exactly as layernorm.wgsl / rmsnorm.wgsl compute them and
// written to `stats [rows, 2]` (mean, 1/σ; RMS: 0, 1/rms) for norm_params.wgsl. With
// g = dy ⊙ w (FILM: dy ⊙ (1 + γ) ⊙ w) and x̂ the normalised row:
//   LN:  dx = (g − mean(g) − x̂·mean(g ⊙ x̂)) / σ
//   RMS: dx = (g − x̂·mean(g ⊙ x̂)) / rms
//#include grid

struct Params {
    rows: u32,
    cols: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> dx: array<f32>;
@group(0) @binding(5) var<storage, read_write> stats: array<f32>;
//#if FILM
@group(0) @binding(6) var<storage, read> gamma: array<f32>;
//#endif

//#if SG_REDUCE
// The workgroup is exactly one subgroup of the adapter's fixed size (see layernorm.wgsl).
const WG: u32 = {{WG}}u;
fn reduce_sum(li: u32, v: vec2<f32>) -> vec2<f32> {
    return subgroupAdd(v);
}
//#else
const WG: u32 = 256u;
var<workgroup> red: array<vec2<f32>, WG>;

fn reduce_sum(li: u32, v: vec2<f32>) -> vec2<f32> {
    red[li] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (li < s) {
            red[li] += red[li + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}
//#endif

// The upstream gradient of the normalisation's affine output at (row base, column c).
fn grad_out(base: u32, c: u32) -> f32 {
    let d = dy[base + c];
//#if FILM
    // dz = dy·(1 + γ), rounded once.
    return fma(d, gamma[c], d);
//#else
    return d;
//#endif
}

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let row = flat_group(wid, nwg);
    if (row >= p.rows) {
        return;   // uniform across the workgroup: every invocation shares `row`
    }
    let base = row * p.cols;
    let n = f32(p.cols);
//#if RMS
    var q = 0.0;
    for (var c = li; c < p.cols; c += WG) {
        let v = x[base + c];
        q = fma(v, v, q);
    }
    let mean = 0.0;
    let rstd = inverseSqrt(reduce_sum(li, vec2<f32>(q, 0.0)).x / n + p.eps);
//#else
    var s = 0.0;
    for (var c = li; c < p.cols; c += WG) {
        s += x[base + c];
    }
    let mean = reduce_sum(li, vec2<f32>(s, 0.0)).x / n;
    var q = 0.0;
    for (var c = li; c < p.cols; c += WG) {
        let d = x[base + c] - mean;
        q = fma(d, d, q);
    }
    let rstd = inverseSqrt(reduce_sum(li, vec2<f32>(q, 0.0)).x / n + p.eps);
//#endif
    // (Σ g, Σ g·x̂) over the row.
    var acc = vec2<f32>(0.0);
    for (var c = li; c < p.cols; c += WG) {
        let g = grad_out(base, c) * weight[c];
        let h = (x[base + c] - mean) * rstd;
        acc += vec2<f32>(g, g * h);
    }
    let sums = reduce_sum(li, acc) / n;
    for (var c = li; c < p.cols; c += WG) {
        let g = grad_out(base, c) * weight[c];
        let h = (x[base + c] - mean) * rstd;
//#if RMS
        dx[base + c] = rstd * (g - h * sums.y);
//#else
        dx[base + c] = rstd * (g - sums.x - h * sums.y);
//#endif
    }
    if (li == 0u) {
        stats[2u * row] = mean;
        stats[2u * row + 1u] = rstd;
    }
}
