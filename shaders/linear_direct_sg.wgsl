// Y = act(X·Wᵀ + b [+ s·T·Bᵀ]) [+ residual] for CPU-type adapters with a fixed subgroup size
// SG, K a multiple of 4: linear_direct.wgsl with the X loads shared across the subgroup.
//
// In linear_direct every lane of a SIMD group loads the same TM rows of X, and on a CPU
// adapter each of those loads is still a loop over the lanes. Here the workgroup is exactly
// one subgroup; lane l loads rows m0 + s·SG + l (TM / SG loads per K quad instead of TM) and
// subgroupBroadcast, a register shuffle on these adapters, hands every row to every lane.
// Each lane still owns 8 columns of W. Per output the sum runs in the same K order as in
// linear_direct, so the two kernels agree bit for bit. Same bindings as linear.wgsl.
//#include weights
//#include activations

//#include linear_io

const TM: u32 = {{TM}}u;
const SG: u32 = {{SG}}u;

//#include direct_io

@compute @workgroup_size(SG, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let n0 = (wid.x * SG + lane) * 8u;
    let m0 = wid.y * TM;
    // No early return before the loop: every lane takes part in the broadcasts. Columns and
    // rows past the edge repeat the last one: computed, never stored.
    let last = p.n - 1u;
    let c0 = min(n0, last);
    let c1 = min(n0 + 1u, last);
    let c2 = min(n0 + 2u, last);
    let c3 = min(n0 + 3u, last);
    let c4 = min(n0 + 4u, last);
    let c5 = min(n0 + 5u, last);
    let c6 = min(n0 + 6u, last);
    let c7 = min(n0 + 7u, last);
//#for s in 0..XS
    let xr_{{s}} = min(m0 + {{s}}u * SG + lane, p.m - 1u);
//#endfor
    // Row i's outputs: columns n0..n0+3 in lo[i], n0+4..n0+7 in hi[i] (constant indices only).
    var lo: array<vec4<f32>, TM>;
    var hi: array<vec4<f32>, TM>;
    let quads = p.k / 4u;
    for (var q = 0u; q < quads; q++) {
        let w0 = w_quad(c0, q);
        let w1 = w_quad(c1, q);
        let w2 = w_quad(c2, q);
        let w3 = w_quad(c3, q);
        let w4 = w_quad(c4, q);
        let w5 = w_quad(c5, q);
        let w6 = w_quad(c6, q);
        let w7 = w_quad(c7, q);
//#for s in 0..XS
        let xs_{{s}} = x_quad(xr_{{s}}, q);
//#for l in 0..SG
        {
            let xi = subgroupBroadcast(xs_{{s}}, {{l}}u);
            lo[{{s}}u * SG + {{l}}u] += dots(xi, w0, w1, w2, w3);
            hi[{{s}}u * SG + {{l}}u] += dots(xi, w4, w5, w6, w7);
        }
//#endfor
//#endfor
    }
    if (n0 >= p.n) {
        return;
    }
    for (var i = 0u; i < TM; i++) {
        let gm = m0 + i;
        if (gm >= p.m) {
            break;
        }
        for (var j = 0u; j < 8u; j++) {
            let gn = n0 + j;
            if (gn >= p.n) {
                break;
            }
            let out_col = p.n_offset + gn;
            var v = select(hi[i][j & 3u], lo[i][j & 3u], j < 4u);
            if (p.has_bias != 0u) {
                v += bias[out_col];
            }
//#if LORA
            v += lora_term(gm, out_col);
//#endif
            y[gm * p.n_total + out_col] = finish(gm, out_col, v);
        }
    }
}
