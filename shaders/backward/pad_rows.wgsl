// slice_tokens backward: [rows, D], zero but for dy [len, D] at rows [start, start + len).
//#include grid

struct Params {
    rows: u32,
    cols: u32,
    start: u32,
    len: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(2) var<storage, read_write> dx: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e >= p.rows * p.cols) {
        return;
    }
    let r = e / p.cols;
    var v = 0.0;
    if (r >= p.start && r - p.start < p.len) {
        v = dy[e - p.start * p.cols];
    }
    dx[e] = v;
}
