// The optimiser's element-wise bookkeeping, in place on `out`: op 0 out = 0 (a fresh
// accumulator), 1 out = x (a copy: copy-on-write of a shared tensor, an f32 weight from a
// tensor), 2 out = out + x (gradient accumulation), 3 out = out · s (scale_in_place, the clip
// coefficient). Each is the one f32 operation of the CPU reference, so results are identical.
//#include grid

struct Params {
    count: u32,
    op: u32,
    s: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e >= p.count) {
        return;
    }
    switch p.op {
        case 0u: {
            out[e] = 0.0;
        }
        case 1u: {
            out[e] = x[e];
        }
        case 2u: {
            out[e] = out[e] + x[e];
        }
        default: {
            out[e] = out[e] * p.s;
        }
    }
}
