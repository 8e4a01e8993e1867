// LayerNorm over each row (biased variance, two passes for accuracy), optionally followed in
// the same pass by TacFiLM's affine: y = (LN(x)·w + b)·(1 + γ) + β. One workgroup per row.
//#include grid

struct Params {
    rows: u32,
    cols: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
//#if FILM
@group(0) @binding(5) var<storage, read> gamma: array<f32>;
@group(0) @binding(6) var<storage, read> beta: array<f32>;
//#endif

//#if SG_REDUCE
// The adapter's subgroup size is fixed and the workgroup is exactly one subgroup: the row sum
// is one subgroupAdd, with no workgroup memory and no barrier (barriers are what costs on CPU
// adapters, where every one suspends and resumes each invocation).
const WG: u32 = {{WG}}u;
fn reduce_sum(li: u32, v: f32) -> f32 {
    return subgroupAdd(v);
}
//#else
const WG: u32 = 256u;
var<workgroup> red: array<f32, WG>;

fn reduce_sum(li: u32, v: f32) -> f32 {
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

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let row = flat_group(wid, nwg);
    if (row >= p.rows) {
        return;   // uniform across the workgroup: every invocation shares `row`
    }
    let base = row * p.cols;
    var s = 0.0;
    for (var c = li; c < p.cols; c += WG) {
        s += x[base + c];
    }
    let mean = reduce_sum(li, s) / f32(p.cols);
    var q = 0.0;
    for (var c = li; c < p.cols; c += WG) {
        let d = x[base + c] - mean;
        q = fma(d, d, q);
    }
    let rstd = inverseSqrt(reduce_sum(li, q) / f32(p.cols) + p.eps);
    for (var c = li; c < p.cols; c += WG) {
        var v = fma((x[base + c] - mean) * rstd, weight[c], bias[c]);
//#if FILM
        v = fma(v, 1.0 + gamma[c], beta[c]);
//#endif
        y[base + c] = v;
    }
}
