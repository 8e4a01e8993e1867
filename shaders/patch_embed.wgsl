// The gather half of Conv2d with kernel = stride = patch: image planes [C, H·W] -> one row per
// patch [C·p·p] in PyTorch's [C, p, p] weight order. The product with the weight runs through
// `linear`, so patch embedding inherits its tiling and dtype paths.
//#include grid

struct Params {
    channels: u32,
    height: u32,
    width: u32,
    patch_size: u32,
    grid_w: u32,
    row_len: u32,   // C·p·p
    total: u32,     // patches · row_len
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> img: array<f32>;
@group(0) @binding(2) var<storage, read_write> cols: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e >= p.total) {
        return;
    }
    let patch_idx = e / p.row_len;
    let kidx = e % p.row_len;
    let pp = p.patch_size * p.patch_size;
    let ch = kidx / pp;
    let dy = (kidx % pp) / p.patch_size;
    let dx = kidx % p.patch_size;
    let py = patch_idx / p.grid_w;
    let px = patch_idx % p.grid_w;
    cols[e] = img[ch * p.height * p.width + (py * p.patch_size + dy) * p.width + px * p.patch_size + dx];
}
