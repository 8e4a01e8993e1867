// The per-channel gradients of a normalisation, first pass: column sums over one block of rows
// each (workgroup y = block, x = 256 columns), every column walked down its block in row order.
// col_sum.wgsl then sums the blocks of each quantity in order. The row statistics are those
// norm.wgsl wrote (mean, 1/σ per row; RMS: 0, 1/rms). Quantities, in this order in `part`
// (each `nblocks` rows of `cols`):
//   PARAMS:      dw = Σ dz ⊙ x̂, then (not RMS) db = Σ dz, with dz = dy (FILM: dy·(1 + γ));
//   FILM:        dγ = Σ dy ⊙ (x̂·w + b), dβ = Σ dy.

struct Params {
    rows: u32,
    cols: u32,
    block: u32,
    nblocks: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read> stats: array<f32>;
@group(0) @binding(4) var<storage, read_write> part: array<f32>;
//#if FILM
@group(0) @binding(5) var<storage, read> weight: array<f32>;
@group(0) @binding(6) var<storage, read> bias: array<f32>;
@group(0) @binding(7) var<storage, read> gamma: array<f32>;
//#endif

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let c = wid.x * 256u + li;
    let b = wid.y;
    if (c >= p.cols) {
        return;
    }
    let r0 = b * p.block;
    let r1 = min(r0 + p.block, p.rows);
    var dw = 0.0;
    var db = 0.0;
    var dg = 0.0;
    var dbeta = 0.0;
//#if FILM
    let w = weight[c];
    let bi = bias[c];
    let g1 = gamma[c];
//#endif
    for (var r = r0; r < r1; r++) {
        let d = dy[r * p.cols + c];
        let h = (x[r * p.cols + c] - stats[2u * r]) * stats[2u * r + 1u];
//#if FILM
        dg = fma(d, fma(h, w, bi), dg);
        dbeta += d;
        let dz = fma(d, g1, d);
//#else
        let dz = d;
//#endif
        dw = fma(dz, h, dw);
        db += dz;
    }
    var s = 0u;
//#if PARAMS
    part[(s * p.nblocks + b) * p.cols + c] = dw;
    s++;
//#if !RMS
    part[(s * p.nblocks + b) * p.cols + c] = db;
    s++;
//#endif
//#endif
//#if FILM
    part[(s * p.nblocks + b) * p.cols + c] = dg;
    s++;
    part[(s * p.nblocks + b) * p.cols + c] = dbeta;
//#endif
}
