// Y = act(X·Wᵀ + b) [+ s·T·Bᵀ for LoRA], for M > 8.
// X [M, K] f32, W [N, K] in its stored dtype, Y [M, n_total] f32; this dispatch writes columns
// [n_offset, n_offset + N) so that a weight split across bindings fills one output.
// Register-blocked: a workgroup of WG_X×WG_Y threads computes a BM×BN tile, each thread TM×TN
// outputs strided by the workgroup size (coalesced stores, conflict-free shared reads).
//#include weights
//#include activations

struct Params {
    m: u32,
    n: u32,
    k: u32,
    n_total: u32,
    n_offset: u32,
    act: u32,
    has_bias: u32,
    lora_rank: u32,
    lora_scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<WWord>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
//#if LORA
// T = X·Aᵀ [M, r] (computed by a preceding dispatch) and B [n_total, r].
@group(0) @binding(5) var<storage, read> lora_t: array<f32>;
@group(0) @binding(6) var<storage, read> lora_b: array<WWord>;
//#endif

const TM: u32 = {{TM}}u;
const TN: u32 = {{TN}}u;
const WG_X: u32 = {{WG_X}}u;
const WG_Y: u32 = {{WG_Y}}u;
const BM: u32 = TM * WG_Y;
const BN: u32 = TN * WG_X;
const BK: u32 = {{BK}}u;
const THREADS: u32 = WG_X * WG_Y;

var<workgroup> xs: array<f32, BK * BM>;   // [BK][BM]
var<workgroup> ws: array<f32, BK * BN>;   // [BK][BN]

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let row0 = wid.y * BM;
    let col0 = wid.x * BN;
    var acc: array<f32, TM * TN>;
    for (var i = 0u; i < TM * TN; i++) {
        acc[i] = 0.0;
    }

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
                let idx = gn * p.k + gk;
                v = w_decode(w[idx / W_PER_WORD], idx % W_PER_WORD);
            }
            ws[c * BN + r] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            var a: array<f32, TM>;
            var b: array<f32, TN>;
            for (var i = 0u; i < TM; i++) {
                a[i] = xs[kk * BM + lid.y + i * WG_Y];
            }
            for (var j = 0u; j < TN; j++) {
                b[j] = ws[kk * BN + lid.x + j * WG_X];
            }
            for (var i = 0u; i < TM; i++) {
                for (var j = 0u; j < TN; j++) {
                    acc[i * TN + j] = fma(a[i], b[j], acc[i * TN + j]);
                }
            }
        }
        workgroupBarrier();
    }

    for (var i = 0u; i < TM; i++) {
        let gm = row0 + lid.y + i * WG_Y;
        if (gm >= p.m) {
            continue;
        }
        for (var j = 0u; j < TN; j++) {
            let gn = col0 + lid.x + j * WG_X;
            if (gn >= p.n) {
                continue;
            }
            let out_col = p.n_offset + gn;
            var v = acc[i * TN + j];
            if (p.has_bias != 0u) {
                v += bias[out_col];
            }
//#if LORA
            var l = 0.0;
            for (var r = 0u; r < p.lora_rank; r++) {
                let bi = out_col * p.lora_rank + r;
                l = fma(lora_t[gm * p.lora_rank + r], w_decode(lora_b[bi / W_PER_WORD], bi % W_PER_WORD), l);
            }
            v = fma(p.lora_scale, l, v);
//#endif
            y[gm * p.n_total + out_col] = apply_act(p.act, v);
        }
    }
}
