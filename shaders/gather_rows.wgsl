// Embedding lookup: out[i] = table[ids[i]], widened from the stored dtype. A table split across
// bindings is gathered chunk by chunk: this dispatch serves ids in [row0, row0 + chunk_rows).
//#include weights
//#include grid

struct Params {
    n_ids: u32,
    cols: u32,
    row0: u32,
    chunk_rows: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> ids: array<u32>;
@group(0) @binding(2) var<storage, read> table: array<WWord>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e >= p.n_ids * p.cols) {
        return;
    }
    let i = e / p.cols;
    let c = e % p.cols;
    let id = ids[i];
    if (id < p.row0 || id >= p.row0 + p.chunk_rows) {
        return;
    }
    let idx = (id - p.row0) * p.cols + c;
    out[e] = w_decode(table[idx / W_PER_WORD], idx % W_PER_WORD);
}
