// Y = act(X·Wᵀ + b) [+ s·T·Bᵀ for LoRA], for M > 8 (bindings and layout: common/linear_io).
// Register-blocked: a workgroup of WG_X×WG_Y threads computes a BM×BN tile staged through
// workgroup memory in steps of BK, each thread 4×4 outputs strided by the workgroup size
// (coalesced stores, conflict-free shared reads).
//#include weights
//#include activations

//#include linear_io

// Each thread owns a 4×4 block of outputs held in four vec4 accumulators (rows
// lid.y + i·WG_Y, columns lid.x + j·WG_X): fixed-size vectors instead of an indexed array keep
// every access static, which some shader compilers (GL on llvmpipe) otherwise lower into long
// select chains.
const TM: u32 = 4u;
const TN: u32 = 4u;
const WG_X: u32 = {{WG_X}}u;
const WG_Y: u32 = {{WG_Y}}u;
const BM: u32 = TM * WG_Y;
const BN: u32 = TN * WG_X;
const BK: u32 = {{BK}}u;
const THREADS: u32 = WG_X * WG_Y;

var<workgroup> xs: array<f32, BK * BM>;   // [BK][BM]
var<workgroup> ws: array<f32, BK * BN>;   // [BK][BN]

fn store(gm: u32, col: u32, acc: vec4<f32>) {
    if (gm >= p.m) {
        return;
    }
    for (var j = 0u; j < TN; j++) {
        let gn = col + j * WG_X;
        if (gn >= p.n) {
            continue;
        }
        let out_col = p.n_offset + gn;
        var v = acc[j];
        if (p.has_bias != 0u) {
            v += bias[out_col];
        }
//#if LORA
        v += lora_term(gm, out_col);
//#endif
        y[gm * p.n_total + out_col] = finish(gm, out_col, v);
    }
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let row0 = wid.y * BM;
    let col0 = wid.x * BN;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);

    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        for (var e = li; e < BM * BK; e += THREADS) {
            let r = e / BK;
            let c = e % BK;
            let gm = row0 + r;
            let gk = k0 + c;
            var v = 0.0;
            if (gm < p.m && gk < p.k) {
                v = x[gm * p.k + gk];
            }
            xs[c * BM + r] = v;
        }
        for (var e = li; e < BN * BK; e += THREADS) {
            let r = e / BK;
            let c = e % BK;
            let gn = col0 + r;
            let gk = k0 + c;
            var v = 0.0;
            if (gn < p.n && gk < p.k) {
                v = w_at(gn, gk);
            }
            ws[c * BN + r] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let xb = kk * BM + lid.y;
            let wb = kk * BN + lid.x;
            let b = vec4<f32>(ws[wb], ws[wb + WG_X], ws[wb + 2u * WG_X], ws[wb + 3u * WG_X]);
            acc0 = fma(vec4<f32>(xs[xb]), b, acc0);
            acc1 = fma(vec4<f32>(xs[xb + WG_Y]), b, acc1);
            acc2 = fma(vec4<f32>(xs[xb + 2u * WG_Y]), b, acc2);
            acc3 = fma(vec4<f32>(xs[xb + 3u * WG_Y]), b, acc3);
        }
        workgroupBarrier();
    }

    let col = col0 + lid.x;
    let gm = row0 + lid.y;
    store(gm, col, acc0);
    store(gm + WG_Y, col, acc1);
    store(gm + 2u * WG_Y, col, acc2);
    store(gm + 3u * WG_Y, col, acc3);
}
