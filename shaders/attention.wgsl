// Multi-head softmax attention with an online (streaming) softmax in f32, so memory stays
// linear in sequence length: one invocation owns one query row of one head and walks the keys
// in tiles of BKV staged through workgroup memory. Specialised per head dimension HD (<= 128).
// q/k/v are column views (q_col, k_col, v_col) into possibly fused projections. STATS also
// writes each row's softmax statistics for the backward (`Backward::attention_with_stats`):
// stats [Lq, 2·H], column h the max of the scaled scores, column H + h the sum of exp(s − max).

//#include attention_params

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> o: array<f32>;
//#if STATS
@group(0) @binding(5) var<storage, read_write> stats: array<f32>;
//#endif

const HD: u32 = {{HD}}u;
const BQ: u32 = 32u;
const BKV: u32 = 16u;
// A finite "minus infinity": exp(NEG - x) underflows to 0 without inf - inf = NaN.
const NEG: f32 = -3.0e38;

var<workgroup> ks: array<f32, BKV * HD>;
var<workgroup> vs: array<f32, BKV * HD>;

@compute @workgroup_size(BQ, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let head = wid.y;
    let kv_head = head / p.group;
    let qi = wid.x * BQ + li;
    let valid = qi < p.lq;

    var qr: array<f32, HD>;
    var acc: array<f32, HD>;
    for (var d = 0u; d < HD; d++) {
        acc[d] = 0.0;
        qr[d] = 0.0;
    }
    if (valid) {
        let qb = qi * p.q_stride + p.q_col + head * HD;
        for (var d = 0u; d < HD; d++) {
            qr[d] = q[qb + d] * p.scale;
        }
    }
    var m = NEG;
    var l = 0.0;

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
            var s: array<f32, BKV>;
            var tile_max = NEG;
            for (var r = 0u; r < BKV; r++) {
                let j = j0 + r;
                var visible = j < p.lk;
                if (p.causal != 0u) {
                    visible = visible && j <= qi + p.causal_offset;
                }
                var dot = NEG;
                if (visible) {
                    dot = 0.0;
                    for (var d = 0u; d < HD; d++) {
                        dot = fma(qr[d], ks[r * HD + d], dot);
                    }
                    tile_max = max(tile_max, dot);
                }
                s[r] = dot;
            }
            if (tile_max > NEG) {
                let m_new = max(m, tile_max);
                let corr = exp(m - m_new);
                l *= corr;
                for (var d = 0u; d < HD; d++) {
                    acc[d] *= corr;
                }
                for (var r = 0u; r < BKV; r++) {
                    if (s[r] > NEG) {
                        let pr = exp(s[r] - m_new);
                        l += pr;
                        for (var d = 0u; d < HD; d++) {
                            acc[d] = fma(pr, vs[r * HD + d], acc[d]);
                        }
                    }
                }
                m = m_new;
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        let ob = qi * (p.num_heads * HD) + head * HD;
        let inv = 1.0 / l;
        for (var d = 0u; d < HD; d++) {
            o[ob + d] = acc[d] * inv;
        }
//#if STATS
        stats[qi * 2u * p.num_heads + head] = m;
        stats[qi * 2u * p.num_heads + p.num_heads + head] = l;
//#endif
    }
}
