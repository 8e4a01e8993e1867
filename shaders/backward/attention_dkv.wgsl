// Attention backward, second kernel: dK and dV (flash attention's backward, parallel over
// blocks of keys, so that every sum has one owner and no atomics are needed). One invocation
// owns one key row of one kv head and walks, for each query head of its group in turn, the
// queries that see it in tiles of BT staged through workgroup memory (q pre-scaled, dO, and
// each row's m, l and D = Σ dO ⊙ O from attention_dq.wgsl). Per query the scaled score s is
// recomputed as attention_dq.wgsl does, P = exp(s − m)/l, dS = P·(dO·v − D), then
// dV += P·dO and dK += dS·(scale·q). dk and dv are [Lk, Hkv·HD].

//#include attention_params

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> dout: array<f32>;
@group(0) @binding(5) var<storage, read> stats: array<f32>;
@group(0) @binding(6) var<storage, read> delta: array<f32>;
@group(0) @binding(7) var<storage, read_write> dk: array<f32>;
@group(0) @binding(8) var<storage, read_write> dv: array<f32>;

const HD: u32 = {{HD}}u;
const BK: u32 = 32u;
// Queries per tile: the q and dO tiles together fill at most 8 KiB of workgroup memory.
const BT: u32 = min(16u, 1024u / HD);

var<workgroup> qs: array<f32, BT * HD>;
var<workgroup> dos: array<f32, BT * HD>;
var<workgroup> ms: array<f32, BT>;
var<workgroup> ls: array<f32, BT>;
var<workgroup> dds: array<f32, BT>;

@compute @workgroup_size(BK, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let kv_head = wid.y;
    let kj = wid.x * BK + li;
    let valid = kj < p.lk;
    let h_stride = 2u * p.num_heads;
    let o_stride = p.num_heads * HD;

    var kr: array<f32, HD>;
    var vr: array<f32, HD>;
    var dka: array<f32, HD>;
    var dva: array<f32, HD>;
    for (var d = 0u; d < HD; d++) {
        kr[d] = 0.0;
        vr[d] = 0.0;
        dka[d] = 0.0;
        dva[d] = 0.0;
    }
    if (valid) {
        for (var d = 0u; d < HD; d++) {
            kr[d] = k[kj * p.k_stride + p.k_col + kv_head * HD + d];
            vr[d] = v[kj * p.v_stride + p.v_col + kv_head * HD + d];
        }
    }
    // Queries before the first that sees this block's first key are never loaded
    // (workgroup-uniform bound): query i sees key j when j <= i + causal_offset.
    var i_start = 0u;
    if (p.causal != 0u) {
        i_start = max(wid.x * BK, p.causal_offset) - p.causal_offset;
    }
    for (var h = kv_head * p.group; h < (kv_head + 1u) * p.group; h++) {
        for (var i0 = i_start; i0 < p.lq; i0 += BT) {
            for (var e = li; e < BT * HD; e += BK) {
                let r = e / HD;
                let d = e % HD;
                let i = i0 + r;
                var qv = 0.0;
                var dv0 = 0.0;
                if (i < p.lq) {
                    qv = q[i * p.q_stride + p.q_col + h * HD + d] * p.scale;
                    dv0 = dout[i * o_stride + h * HD + d];
                }
                qs[e] = qv;
                dos[e] = dv0;
            }
            for (var r = li; r < BT; r += BK) {
                let i = i0 + r;
                var mv = 0.0;
                var lv = 1.0;
                var dl = 0.0;
                if (i < p.lq) {
                    mv = stats[i * h_stride + h];
                    lv = stats[i * h_stride + p.num_heads + h];
                    dl = delta[i * p.num_heads + h];
                }
                ms[r] = mv;
                ls[r] = lv;
                dds[r] = dl;
            }
            workgroupBarrier();
            if (valid) {
                for (var r = 0u; r < BT; r++) {
                    let i = i0 + r;
                    var visible = i < p.lq;
                    if (p.causal != 0u) {
                        visible = visible && kj <= i + p.causal_offset;
                    }
                    if (visible) {
                        var s = 0.0;
                        var dp = 0.0;
                        for (var d = 0u; d < HD; d++) {
                            s = fma(qs[r * HD + d], kr[d], s);
                            dp = fma(dos[r * HD + d], vr[d], dp);
                        }
                        let pr = exp(s - ms[r]) / ls[r];
                        let ds = pr * (dp - dds[r]);
                        for (var d = 0u; d < HD; d++) {
                            dva[d] = fma(pr, dos[r * HD + d], dva[d]);
                            dka[d] = fma(ds, qs[r * HD + d], dka[d]);
                        }
                    }
                }
            }
            workgroupBarrier();
        }
    }
    if (valid) {
        let kb = kj * ((p.num_heads / p.group) * HD) + kv_head * HD;
        for (var d = 0u; d < HD; d++) {
            dk[kb + d] = dka[d];
            dv[kb + d] = dva[d];
        }
    }
}
