// Rotary position embedding backward: each pair (i, i + hd/2) of each head rotated by the
// transposed rotation, with the forward's host-made cos/sin table [positions, hd/2]
// (rope.wgsl); the columns past num_heads·hd pass the gradient through unchanged.
//#include grid

struct Params {
    rows: u32,
    cols: u32,
    num_heads: u32,
    head_dim: u32,
    pos_offset: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(2) var<storage, read> cos_t: array<f32>;
@group(0) @binding(3) var<storage, read> sin_t: array<f32>;
@group(0) @binding(4) var<storage, read_write> dx: array<f32>;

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
            dx[idx] = dy[idx];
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
    let d1 = dy[base + i];
    let d2 = dy[base + half + i];
    dx[base + i] = fma(d1, c, d2 * s);
    dx[base + half + i] = fma(d2, c, -(d1 * s));
}
