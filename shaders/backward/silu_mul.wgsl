// SwiGLU gate backward: gu [M, 2I] holds gate g in columns [0, I) and up u in [I, 2I), the
// forward y = silu(g)·u; d gu = [dy·u·silu'(g) | dy·silu(g)]. One invocation per (row, i).
//#include activations
//#include grid

struct Params {
    count: u32,
    half: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> gu: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> dgu: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e < p.count) {
        let gi = (e / p.half) * 2u * p.half + e % p.half;
        let g = gu[gi];
        let u = gu[gi + p.half];
        let d = dy[e];
        let s = 1.0 / (1.0 + exp(-g));
        dgu[gi] = d * u * (s * (1.0 + g * (1.0 - s)));
        dgu[gi + p.half] = d * silu(g);
    }
}
