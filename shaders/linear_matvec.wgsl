// Y = act(X·Wᵀ + b) [+ s·T·Bᵀ] for M <= 8 (one action-head row, a decode step): memory-bound
// on W, so one workgroup streams one weight row once and serves every row of X from cache.
// Same bindings and output convention as linear.wgsl.
//#include weights
//#include activations
//#include grid

//#include linear_io

const WG: u32 = 64u;
const MAX_M: u32 = 8u;

var<workgroup> red: array<f32, MAX_M * WG>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
//#if SUBGROUPS
    @builtin(subgroup_invocation_id) lane: u32,
//#endif
) {
    let n = flat_group(wid, nwg);
    // No early return: every invocation must reach the barriers below.
    let live = n < p.n;
    var acc: array<f32, MAX_M>;
    for (var m = 0u; m < MAX_M; m++) {
        acc[m] = 0.0;
    }
    if (live) {
        for (var k = li; k < p.k; k += WG) {
            let wv = w_at(n, k);
            for (var m = 0u; m < p.m; m++) {
                acc[m] = fma(x[m * p.k + k], wv, acc[m]);
            }
        }
    }
//#if SUBGROUPS
    // Sum within each subgroup, then let lane 0 of every subgroup publish its total. The final
    // sum below reads every slot, so no assumption is made about how lanes map to subgroups.
    for (var m = 0u; m < MAX_M; m++) {
        let s = subgroupAdd(acc[m]);
        red[m * WG + li] = select(0.0, s, lane == 0u);
    }
    workgroupBarrier();
    if (li < p.m && live) {
        var total = 0.0;
        for (var i = 0u; i < WG; i++) {
            total += red[li * WG + i];
        }
        red[li * WG] = total;
    }
    workgroupBarrier();
//#else
    for (var m = 0u; m < MAX_M; m++) {
        red[m * WG + li] = acc[m];
    }
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (li < s) {
            for (var m = 0u; m < MAX_M; m++) {
                red[m * WG + li] += red[m * WG + li + s];
            }
        }
        workgroupBarrier();
    }
//#endif
    if (live && li < p.m) {
        let m = li;
        let out_col = p.n_offset + n;
        var v = red[m * WG];
        if (p.has_bias != 0u) {
            v += bias[out_col];
        }
//#if LORA
        v += lora_term(m, out_col);
//#endif
        y[m * p.n_total + out_col] = finish(m, out_col, v);
    }
}
