// SwiGLU's gate over a stacked gate/up product: gu [M, 2I] holds gate in columns [0, I) and
// up in [I, 2I); y [M, I] = silu(gate) · up.
//#include activations
//#include grid

struct Params {
    count: u32,
    half: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> gu: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e < p.count) {
        let g = (e / p.half) * 2u * p.half + e % p.half;
        y[e] = silu(gu[g]) * gu[g + p.half];
    }
}
