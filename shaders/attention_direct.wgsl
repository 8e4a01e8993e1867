// Multi-head softmax attention for CPU-type adapters: the same math and parameters as
// attention.wgsl (online softmax in f32, causal masks, GQA, column views into fused QKV), but
// no workgroup memory and no barriers. Each invocation owns QB query rows of one head and
// walks the keys in blocks of BKV straight from the K and V buffers.
//
// Why this shape (see linear_direct.wgsl): on a CPU adapter each storage load is a loop over
// the SIMD lanes, so the count of loads is the cost. Heads are read as 4-element quads and
// each K or V quad serves QB queries. Requires HD, every row stride and every column offset to
// be multiples of 4 (the wrapper runs attention.wgsl otherwise).

//#include attention_params

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> v: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> o: array<vec4<f32>>;

const HD: u32 = {{HD}}u;
const HQ: u32 = {{HQ}}u;   // HD / 4
const QB: u32 = {{QB}}u;
const WG: u32 = 8u;
// A finite "minus infinity": exp(NEG - x) underflows to 0 without inf - inf = NaN.
const NEG: f32 = -3.0e38;

// Element offsets of quad `d` of a head row.
fn q_at(row: u32, head: u32, d: u32) -> u32 {
    return row * p.q_stride + p.q_col + head * HD + 4u * d;
}
fn k_at(row: u32, head: u32, d: u32) -> u32 {
    return row * p.k_stride + p.k_col + head * HD + 4u * d;
}
fn v_at(row: u32, head: u32, d: u32) -> u32 {
    return row * p.v_stride + p.v_col + head * HD + 4u * d;
}

fn q_quad(row: u32, head: u32, d: u32) -> vec4<f32> {
    return q[q_at(row, head, d) / 4u];
}
fn k_quad(row: u32, head: u32, d: u32) -> vec4<f32> {
    return k[k_at(row, head, d) / 4u];
}
fn v_quad(row: u32, head: u32, d: u32) -> vec4<f32> {
    return v[v_at(row, head, d) / 4u];
}

fn visible(j: u32, qi: u32) -> bool {
    return j < p.lk && (p.causal == 0u || j <= qi + p.causal_offset);
}

// Every per-query value is a named variable unrolled with //#for (q_A_D: quad D of query A,
// acc_A_D its output accumulator, s_A_R the score against key R of the block): the CPU
// adapters' compilers keep these in registers, where loop-indexed arrays compile to slow code.
@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let head = wid.y;
    let kv_head = head / p.group;
    let q0 = (wid.x * WG + li) * QB;
    if (q0 >= p.lq) {
        return;
    }
    // Query rows past the end repeat the last one: computed, never stored.
//#for a in 0..QB
    let qi_{{a}} = min(q0 + {{a}}u, p.lq - 1u);
//#for d in 0..HQ
    let q_{{a}}_{{d}} = q_quad(qi_{{a}}, head, {{d}}u) * p.scale;
    var acc_{{a}}_{{d}} = vec4<f32>(0.0);
//#endfor
    var m_{{a}} = NEG;
    var l_{{a}} = 0.0;
    var corr_{{a}} = 1.0;
//#endfor
    // Keys past the last one visible to this invocation's last query are never loaded.
    var kv_end = p.lk;
    if (p.causal != 0u) {
        kv_end = min(p.lk, min(q0 + QB, p.lq) + p.causal_offset);
    }
    for (var j0 = 0u; j0 < kv_end; j0 += 4u) {
        // Scores of QB queries × 4 keys; keys past the end are clamped here, masked below.
//#for r in 0..4
        let j_{{r}} = min(j0 + {{r}}u, p.lk - 1u);
//#for a in 0..QB
        var s_{{a}}_{{r}} = 0.0;
//#endfor
//#for d in 0..HQ
        {
            let kq = k_quad(j_{{r}}, kv_head, {{d}}u);
//#for a in 0..QB
            s_{{a}}_{{r}} += dot(q_{{a}}_{{d}}, kq);
//#endfor
        }
//#endfor
//#endfor
        // Online softmax: rescale what was accumulated by exp(m_old - m_new).
//#for a in 0..QB
        {
//#for r in 0..4
            if (!visible(j0 + {{r}}u, q0 + {{a}}u)) {
                s_{{a}}_{{r}} = NEG;
            }
//#endfor
            let m_new = max(m_{{a}}, max(max(s_{{a}}_0, s_{{a}}_1), max(s_{{a}}_2, s_{{a}}_3)));
            corr_{{a}} = exp(m_{{a}} - m_new);
//#for r in 0..4
            s_{{a}}_{{r}} = select(0.0, exp(s_{{a}}_{{r}} - m_new), s_{{a}}_{{r}} > NEG);
//#endfor
            l_{{a}} = l_{{a}} * corr_{{a}} + ((s_{{a}}_0 + s_{{a}}_1) + (s_{{a}}_2 + s_{{a}}_3));
            m_{{a}} = m_new;
        }
//#endfor
//#for d in 0..HQ
        {
            let v0 = v_quad(j_0, kv_head, {{d}}u);
            let v1 = v_quad(j_1, kv_head, {{d}}u);
            let v2 = v_quad(j_2, kv_head, {{d}}u);
            let v3 = v_quad(j_3, kv_head, {{d}}u);
//#for a in 0..QB
            acc_{{a}}_{{d}} = acc_{{a}}_{{d}} * corr_{{a}} + s_{{a}}_0 * v0 + s_{{a}}_1 * v1 + s_{{a}}_2 * v2 + s_{{a}}_3 * v3;
//#endfor
        }
//#endfor
    }
//#for a in 0..QB
    if (q0 + {{a}}u < p.lq) {
        let ob = ((q0 + {{a}}u) * p.num_heads + head) * HQ;
        let inv = 1.0 / l_{{a}};
//#for d in 0..HQ
        o[ob + {{d}}u] = acc_{{a}}_{{d}} * inv;
//#endfor
    }
//#endfor
}
