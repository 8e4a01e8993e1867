// The per-channel gradients of the matrix ops: column sums Σ_rows of a [rows, cols] tensor.
// mode 0: Σ a (a bias's gradient, Σ dy); 1: Σ a ⊙ b with b [rows, cols] (LayerScale's
// gradient, Σ dy ⊙ y); 2: Σ a ⊙ b[col] with b [1, cols] (a bias behind a LayerScale, Σ s ⊙ dy,
// each product rounded before it is added, as the reference's).
// A 16×16 workgroup owns 16 columns: lane y sums rows y, y + 16, … in order, then the 16 partial
// sums are added in a fixed tree, so every column's sum has one order whatever the adapter.
//#include grid

struct Params {
    rows: u32,
    cols: u32,
    mode: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

var<workgroup> part: array<f32, 256>;

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let col = flat_group(wid, nwg) * 16u + lid.x;
    var s = 0.0;
    if (col < p.cols) {
        for (var r = lid.y; r < p.rows; r += 16u) {
            let e = r * p.cols + col;
            if (p.mode == 1u) {
                s = fma(a[e], b[e], s);
            } else if (p.mode == 2u) {
                let v = a[e] * b[col];
                s += v;
            } else {
                s += a[e];
            }
        }
    }
    part[lid.y * 16u + lid.x] = s;
    workgroupBarrier();
    for (var h = 8u; h > 0u; h >>= 1u) {
        if (lid.y < h) {
            part[lid.y * 16u + lid.x] += part[(lid.y + h) * 16u + lid.x];
        }
        workgroupBarrier();
    }
    if (lid.y == 0u && col < p.cols) {
        out[col] = part[lid.x];
    }
}
