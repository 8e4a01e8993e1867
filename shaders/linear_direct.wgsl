// Y = act(X·Wᵀ + b [+ s·T·Bᵀ]) for CPU-type adapters (lavapipe, SwiftShader, WARP): no
// workgroup memory and no barriers. Each invocation computes a TM × 8 block of Y straight from
// the rows of X and W.
//
// Why this shape: a CPU adapter runs the invocations of a workgroup as SIMD lanes, and a
// storage-buffer load whose address differs per lane becomes a loop over the lanes. What costs
// is the number of loads, not the bytes, so
// - with K a multiple of 4 (QUAD_IO) X and W are bound as arrays of 4-element quads and every
//   load fetches four K values; otherwise the same loop assembles quads from scalars and a
//   scalar tail handles the last K % 4 values;
// - each quad of W is reused for TM rows and each quad of X for 8 columns.
// Barriers are worse still on these adapters (each one suspends and resumes every invocation),
// which is why the tiled kernel loses here. Same bindings and output convention as linear.wgsl.
//#include weights
//#include activations

//#include linear_io

const TM: u32 = {{TM}}u;

//#include direct_io

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n0 = gid.x * 8u;
    let m0 = gid.y * TM;
    if (n0 >= p.n || m0 >= p.m) {
        return;
    }
    // Rows and columns past the edge repeat the last one: computed, never stored.
    var rows: array<u32, TM>;
    for (var i = 0u; i < TM; i++) {
        rows[i] = min(m0 + i, p.m - 1u);
    }
    let last = p.n - 1u;
    let c0 = n0;
    let c1 = min(n0 + 1u, last);
    let c2 = min(n0 + 2u, last);
    let c3 = min(n0 + 3u, last);
    let c4 = min(n0 + 4u, last);
    let c5 = min(n0 + 5u, last);
    let c6 = min(n0 + 6u, last);
    let c7 = min(n0 + 7u, last);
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
        for (var i = 0u; i < TM; i++) {
            let xi = x_quad(rows[i], q);
            lo[i] += dots(xi, w0, w1, w2, w3);
            hi[i] += dots(xi, w4, w5, w6, w7);
        }
    }
//#if !QUAD_IO
    for (var k = 4u * quads; k < p.k; k++) {
        let wa = vec4<f32>(wv(c0, k), wv(c1, k), wv(c2, k), wv(c3, k));
        let wb = vec4<f32>(wv(c4, k), wv(c5, k), wv(c6, k), wv(c7, k));
        for (var i = 0u; i < TM; i++) {
            let xk = x[rows[i] * p.k + k];
            lo[i] += xk * wa;
            hi[i] += xk * wb;
        }
    }
//#endif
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
