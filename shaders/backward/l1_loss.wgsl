// training.md §2's L1 loss and its gradient in one pass: loss = g·Σ|pred − target| and
// dpred = g·sign(pred − target) with g = grad_scale / n (rounded once on the host, so each
// gradient element is the reference's value exactly; sign(0) = 0 as PyTorch's, NaN → 0).
// pred is [B·K, A] (batch × chunk × action dims, hundreds to a few thousand values): one
// workgroup, invocation i taking elements i, i + 256, …, its partial sums added in a fixed tree.

struct Params {
    count: u32,
    g: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> pred: array<f32>;
@group(0) @binding(2) var<storage, read> tgt: array<f32>;
@group(0) @binding(3) var<storage, read_write> dpred: array<f32>;
@group(0) @binding(4) var<storage, read_write> loss: array<f32>;

var<workgroup> part: array<f32, 256>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(local_invocation_index) li: u32) {
    var s = 0.0;
    for (var e = li; e < p.count; e += 256u) {
        let a = pred[e];
        let t = tgt[e];
        s += abs(a - t);
        let sgn = select(0.0, 1.0, a > t) - select(0.0, 1.0, a < t);
        dpred[e] = sgn * p.g;
    }
    part[li] = s;
    workgroupBarrier();
    for (var h = 128u; h > 0u; h >>= 1u) {
        if (li < h) {
            part[li] += part[li + h];
        }
        workgroupBarrier();
    }
    if (li == 0u) {
        loss[0] = part[0] * p.g;
    }
}
