// Attention backward, first kernel: dQ and D (flash attention's backward, parallel over blocks
// of queries). One invocation owns one query row of one head and walks the keys it sees in
// tiles of BKV staged through workgroup memory, as attention.wgsl: per key the scaled score s
// is recomputed, P = exp(s − m)/l from the forward's statistics, dP = dO·v, dS = P·(dP − D),
// dQ += dS·k; dQ is scaled once at the end. No score exists beyond the key in hand.
// D = Σ dO ⊙ O of each (row, head) is written to `delta [Lq, H]` for attention_dkv.wgsl.
// Parameters as the forward's (common/attention_params): out, dout and dq are [Lq, H·HD],
// stats [Lq, 2·H] (row max in column h, row sum in H + h).

//#include attention_params

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> o: array<f32>;
@group(0) @binding(5) var<storage, read> dout: array<f32>;
@group(0) @binding(6) var<storage, read> stats: array<f32>;
@group(0) @binding(7) var<storage, read_write> dq: array<f32>;
@group(0) @binding(8) var<storage, read_write> delta: array<f32>;

const HD: u32 = {{HD}}u;
const BQ: u32 = 32u;
// Keys per tile: the K and V tiles together fill at most 16 KiB of workgroup memory.
const BKV: u32 = min(16u, 2048u / HD);

var<workgroup> ks: array<f32, BKV * HD>;
var<workgroup> vs: array<f32, BKV * HD>;

@compute @workgroup_size(BQ, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let head = wid.y;
    let kv_head = head / p.group;
    let qi = wid.x * BQ + li;
    let valid = qi < p.lq;
    let ob = qi * (p.num_heads * HD) + head * HD;

    var qr: array<f32, HD>;
    var dor: array<f32, HD>;
    var acc: array<f32, HD>;
    var dd = 0.0;
    var m = 0.0;
    var l = 1.0;
    for (var d = 0u; d < HD; d++) {
        qr[d] = 0.0;
        dor[d] = 0.0;
        acc[d] = 0.0;
    }
    if (valid) {
        let qb = qi * p.q_stride + p.q_col + head * HD;
        for (var d = 0u; d < HD; d++) {
            qr[d] = q[qb + d] * p.scale;
            dor[d] = dout[ob + d];
            dd = fma(dor[d], o[ob + d], dd);
        }
        m = stats[qi * 2u * p.num_heads + head];
        l = stats[qi * 2u * p.num_heads + p.num_heads + head];
        delta[qi * p.num_heads + head] = dd;
    }

    // Keys past the last visible one for this block are never loaded (workgroup-uniform bound).
    var kv_end = p.lk;
    if (p.causal != 0u) {
        kv_end = min(p.lk, min(wid.x * BQ + BQ, p.lq) + p.causal_offset);
    }
    for (var j0 = 0u; j0 < kv_end; j0 += BKV) {
        for (var e = li; e < BKV * HD; e += BQ) {
            let r = e / HD;
            let d = e % HD;
            let j = j0 + r;
            var kv = 0.0;
            var vv = 0.0;
            if (j < p.lk) {
                kv = k[j * p.k_stride + p.k_col + kv_head * HD + d];
                vv = v[j * p.v_stride + p.v_col + kv_head * HD + d];
            }
            ks[e] = kv;
            vs[e] = vv;
        }
        workgroupBarrier();
        if (valid) {
            for (var r = 0u; r < BKV; r++) {
                let j = j0 + r;
                var visible = j < p.lk;
                if (p.causal != 0u) {
                    visible = visible && j <= qi + p.causal_offset;
                }
                if (visible) {
                    var s = 0.0;
                    var dp = 0.0;
                    for (var d = 0u; d < HD; d++) {
                        s = fma(qr[d], ks[r * HD + d], s);
                        dp = fma(dor[d], vs[r * HD + d], dp);
                    }
                    let ds = exp(s - m) / l * (dp - dd);
                    for (var d = 0u; d < HD; d++) {
                        acc[d] = fma(ds, ks[r * HD + d], acc[d]);
                    }
                }
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        for (var d = 0u; d < HD; d++) {
            dq[ob + d] = acc[d] * p.scale;
        }
    }
}
