// Rotary position embedding, Hugging Face `rotate_half` layout: in each head, channel i pairs
// with channel i + hd/2. cos/sin come from a host-made table [positions, hd/2] (see
// `ops::rope_table`): GPU sin/cos are only specified on [-π, π]. Columns past num_heads·hd
// (V in a fused QKV) are copied unchanged by the invocations after the rotated pairs.
//
// With BACKWARD, its gradient (x = dy, y = dx): each pair rotated by the transposed rotation,
// from the same table, and the columns past num_heads·hd passing the gradient through.
//#include grid

struct Params {
    rows: u32,
    cols: u32,
    num_heads: u32,
    head_dim: u32,
    pos_offset: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> cos_t: array<f32>;
@group(0) @binding(3) var<storage, read> sin_t: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let half = p.head_dim / 2u;
    let e = flat_group(wid, nwg) * 256u + li;
    let pairs = p.rows * p.num_heads * half;
    if (e >= pairs) {
        let rest = p.cols - p.num_heads * p.head_dim;
        let f = e - pairs;
        if (rest > 0u && f < p.rows * rest) {
            let idx = (f / rest) * p.cols + p.num_heads * p.head_dim + f % rest;
            y[idx] = x[idx];
        }
        return;
    }
    let i = e % half;
    let h = (e / half) % p.num_heads;
    let r = e / (half * p.num_heads);
    let t = (p.pos_offset + r) * half + i;
    let c = cos_t[t];
    let s = sin_t[t];
    let base = r * p.cols + h * p.head_dim;
    let x1 = x[base + i];
    let x2 = x[base + half + i];
//#if BACKWARD
    y[base + i] = fma(x1, c, x2 * s);
    y[base + half + i] = fma(x2, c, -(x1 * s));
//#else
    y[base + i] = x1 * c - x2 * s;
    y[base + half + i] = x2 * c + x1 * s;
//#endif
}
