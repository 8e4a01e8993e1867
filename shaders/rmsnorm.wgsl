// Llama RMSNorm over each row: y = x / sqrt(mean(x²) + eps) · w.
//#include grid

struct Params {
    rows: u32,
    cols: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

//#if SG_REDUCE
// One subgroup per row (see layernorm.wgsl): the sum is one subgroupAdd, no barrier.
const WG: u32 = {{WG}}u;
//#else
const WG: u32 = 256u;
var<workgroup> red: array<f32, WG>;
//#endif

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let row = flat_group(wid, nwg);
    if (row >= p.rows) {
        return;   // uniform across the workgroup
    }
    let base = row * p.cols;
    var q = 0.0;
    for (var c = li; c < p.cols; c += WG) {
        let v = x[base + c];
        q = fma(v, v, q);
    }
//#if SG_REDUCE
    let total = subgroupAdd(q);
//#else
    red[li] = q;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (li < s) {
            red[li] += red[li + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
//#endif
    let inv = inverseSqrt(total / f32(p.cols) + p.eps);
    for (var c = li; c < p.cols; c += WG) {
        y[base + c] = x[base + c] * inv * weight[c];
    }
}
