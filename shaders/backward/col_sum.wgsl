// Column sums over blocks of rows: out[b, c] = Σ a[row0 + r, c] (PROD: ⊙ m[row0 + r, c]) over
// the rows r of block b, walked in order (workgroup y = block, x = 256 columns). The per-channel
// gradients (bias-like sums, LayerScale, FiLM γ/β, norm weights) run it twice: blocks of rows
// into partial sums, then once more over the partial sums, so every sum has a fixed order.

struct Params {
    rows: u32,
    cols: u32,
    block: u32,
    row0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
//#if PROD
@group(0) @binding(2) var<storage, read> m: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
//#else
@group(0) @binding(2) var<storage, read_write> out: array<f32>;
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
    var s = 0.0;
    for (var r = r0; r < r1; r++) {
        let e = (p.row0 + r) * p.cols + c;
//#if PROD
        s = fma(a[e], m[e], s);
//#else
        s += a[e];
//#endif
    }
    out[b * p.cols + c] = s;
}
