// Per-channel scaling of a gradient: out = a ⊙ s (LayerScale's residual backward) or, with
// ONE_PLUS, a ⊙ (1 + s) rounded once (FiLM's backward through x·(1 + γ)).
//#include grid

struct Params {
    count: u32,
    cols: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> s: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e < p.count) {
        let v = a[e];
//#if ONE_PLUS
        out[e] = fma(v, s[e % p.cols], v);
//#else
        out[e] = v * s[e % p.cols];
//#endif
    }
}
