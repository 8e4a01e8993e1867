// gather_rows backward (the embedding's), a deterministic scatter-add: out [table_rows, D], row
// t the sum of dy's rows i with ids[i] = t, added in the order of ids. The host groups the
// positions by id (a stable counting sort): `order` holds offsets [table_rows + 1] then the
// positions, so one invocation per (table row, column) sums its own list and no two
// invocations write one element.
//#include grid

struct Params {
    table_rows: u32,
    cols: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> order: array<u32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e >= p.table_rows * p.cols) {
        return;
    }
    let t = e / p.cols;
    let c = e % p.cols;
    let first = p.table_rows + 1u;
    var s = 0.0;
    for (var n = order[t]; n < order[t + 1u]; n++) {
        s += dy[order[first + n] * p.cols + c];
    }
    out[e] = s;
}
