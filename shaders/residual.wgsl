// Residual add with optional per-channel scale (LayerScale): out = x + s ⊙ y.
//#include grid

struct Params {
    count: u32,
    cols: u32,
    has_scale: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read> scale: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e >= p.count) {
        return;
    }
    var s = 1.0;
    if (p.has_scale != 0u) {
        s = scale[e % p.cols];
    }
    out[e] = fma(s, y[e], x[e]);
}
