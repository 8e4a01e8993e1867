// Σ x² of one tensor into per-workgroup partial sums (the global gradient norm of
// clip_grad_norm; the host adds every tensor's partials in f64, in order). Workgroup g owns
// elements [2048·g, 2048·(g + 1)): invocation i adds the squares of elements i, i + 256, … (8 of
// them, fused multiply-adds), then the 256 sums are added in a fixed tree. Partials go to
// out[out_off + g], so one buffer (one read-back) holds the partials of every tensor.
//#include grid

struct Params {
    count: u32,
    groups: u32,
    out_off: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

const PER_GROUP: u32 = 2048u;

var<workgroup> part: array<f32, 256>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let g = flat_group(wid, nwg);
    var s = 0.0;
    if (g < p.groups) {
        let base = g * PER_GROUP;
        for (var j = 0u; j < PER_GROUP / 256u; j++) {
            let e = base + j * 256u + li;
            if (e < p.count) {
                let v = x[e];
                s = fma(v, v, s);
            }
        }
    }
    part[li] = s;
    workgroupBarrier();
    for (var h = 128u; h > 0u; h >>= 1u) {
        if (li < h) {
            part[li] += part[li + h];
        }
        workgroupBarrier();
    }
    if (li == 0u && g < p.groups) {
        out[p.out_off + g] = part[0];
    }
}
