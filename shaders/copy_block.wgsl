// Copy a rows×cols block between row-major matrices at given row/column offsets: the one
// kernel behind concat and slice along tokens and along channels.
//#include grid

struct Params {
    rows: u32,
    cols: u32,
    src_stride: u32,
    src_row0: u32,
    src_col0: u32,
    dst_stride: u32,
    dst_row0: u32,
    dst_col0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e >= p.rows * p.cols) {
        return;
    }
    let r = e / p.cols;
    let c = e % p.cols;
    dst[(p.dst_row0 + r) * p.dst_stride + p.dst_col0 + c] =
        src[(p.src_row0 + r) * p.src_stride + p.src_col0 + c];
}
