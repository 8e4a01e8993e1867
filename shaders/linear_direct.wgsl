// Y = act(X·Wᵀ + b) for CPU-type adapters (lavapipe, SwiftShader, WARP): no workgroup memory
// and no barriers. Each invocation computes a 4×4 block straight from X and W rows, reading
// four consecutive K values at a time. Same bindings and output convention as linear.wgsl
// (no LoRA: lora_linear keeps the tiled kernel).
//#include weights
//#include activations

//#include linear_io

const WG: u32 = 8u;

fn wv(row: u32, k: u32) -> f32 {
    let idx = row * p.k + k;
    return w_decode(w[idx / W_PER_WORD], idx % W_PER_WORD);
}

@compute @workgroup_size(WG, WG, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n0 = gid.x * 4u;
    let m0 = gid.y * 4u;
    if (n0 >= p.n || m0 >= p.m) {
        return;
    }
    // Rows and columns past the edge repeat the last one: computed, never stored.
    let r = vec4<u32>(m0, min(m0 + 1u, p.m - 1u), min(m0 + 2u, p.m - 1u), min(m0 + 3u, p.m - 1u));
    let c = vec4<u32>(n0, min(n0 + 1u, p.n - 1u), min(n0 + 2u, p.n - 1u), min(n0 + 3u, p.n - 1u));
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    var k = 0u;
    for (; k + 4u <= p.k; k += 4u) {
        let x0 = vec4<f32>(x[r.x * p.k + k], x[r.x * p.k + k + 1u], x[r.x * p.k + k + 2u], x[r.x * p.k + k + 3u]);
        let x1 = vec4<f32>(x[r.y * p.k + k], x[r.y * p.k + k + 1u], x[r.y * p.k + k + 2u], x[r.y * p.k + k + 3u]);
        let x2 = vec4<f32>(x[r.z * p.k + k], x[r.z * p.k + k + 1u], x[r.z * p.k + k + 2u], x[r.z * p.k + k + 3u]);
        let x3 = vec4<f32>(x[r.w * p.k + k], x[r.w * p.k + k + 1u], x[r.w * p.k + k + 2u], x[r.w * p.k + k + 3u]);
        let w0 = vec4<f32>(wv(c.x, k), wv(c.x, k + 1u), wv(c.x, k + 2u), wv(c.x, k + 3u));
        let w1 = vec4<f32>(wv(c.y, k), wv(c.y, k + 1u), wv(c.y, k + 2u), wv(c.y, k + 3u));
        let w2 = vec4<f32>(wv(c.z, k), wv(c.z, k + 1u), wv(c.z, k + 2u), wv(c.z, k + 3u));
        let w3 = vec4<f32>(wv(c.w, k), wv(c.w, k + 1u), wv(c.w, k + 2u), wv(c.w, k + 3u));
        acc0 += vec4<f32>(dot(x0, w0), dot(x0, w1), dot(x0, w2), dot(x0, w3));
        acc1 += vec4<f32>(dot(x1, w0), dot(x1, w1), dot(x1, w2), dot(x1, w3));
        acc2 += vec4<f32>(dot(x2, w0), dot(x2, w1), dot(x2, w2), dot(x2, w3));
        acc3 += vec4<f32>(dot(x3, w0), dot(x3, w1), dot(x3, w2), dot(x3, w3));
    }
    for (; k < p.k; k++) {
        let wk = vec4<f32>(wv(c.x, k), wv(c.y, k), wv(c.z, k), wv(c.w, k));
        acc0 += x[r.x * p.k + k] * wk;
        acc1 += x[r.y * p.k + k] * wk;
        acc2 += x[r.z * p.k + k] * wk;
        acc3 += x[r.w * p.k + k] * wk;
    }
    let accs = array<vec4<f32>, 4>(acc0, acc1, acc2, acc3);
    for (var i = 0u; i < 4u; i++) {
        let gm = m0 + i;
        if (gm >= p.m) {
            break;
        }
        for (var j = 0u; j < 4u; j++) {
            let gn = n0 + j;
            if (gn >= p.n) {
                break;
            }
            let out_col = p.n_offset + gn;
            var v = accs[i][j];
            if (p.has_bias != 0u) {
                v += bias[out_col];
            }
            y[gm * p.n_total + out_col] = apply_act(p.act, v);
        }
    }
}
