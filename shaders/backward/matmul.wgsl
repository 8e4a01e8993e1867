// C = alpha · A·B (+ C): every product of the matrix ops' backward (dx = dy·W, dW = dyᵀ·x, the
// LoRA terms u = dy·B, dA = s·uᵀ·x, dB = s·dyᵀ·t, dx += s·u·A, patch_embed's dW = dyᵀ·cols).
// - A [M, R] is read through strides, A(i, r) = a[a_off + i·a_si + r·a_sr], so dy and dyᵀ are
//   both an A without a transposed copy; scale_mode multiplies each element by a per-channel
//   factor first (LayerScale's s ⊙ dy, rounded as the reference rounds it): 1 by s[s_off + i],
//   2 by s[s_off + r].
// - B [R, N] row-major in its stored dtype (common/weights: a weight chunk read in place, never
//   widened into a copy; an f32 tensor as W_F32). A weight split across bindings is a block of
//   R per dispatch, the dispatches after the first adding to C (accumulate), in chunk order.
// - C [M, N] f32.
// Register-blocked as the forward linear.wgsl: a 16×16 workgroup computes a 64×64 tile of C
// staged through workgroup memory in steps of 16 along R, each invocation 4×4 outputs strided
// by the workgroup size (coalesced stores, conflict-free shared reads). Tiles are loaded along
// whichever axis the operand is contiguous in.
//#include weights

struct Params {
    m: u32,
    n: u32,
    r: u32,
    a_off: u32,
    a_si: u32,
    a_sr: u32,
    accumulate: u32,
    alpha: f32,
    scale_mode: u32,
    s_off: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<WWord>;
@group(0) @binding(3) var<storage, read> a_scale: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

const TM: u32 = 4u;
const TN: u32 = 4u;
const WG_X: u32 = 16u;
const WG_Y: u32 = 16u;
const BM: u32 = TM * WG_Y;
const BN: u32 = TN * WG_X;
const BK: u32 = 16u;
const THREADS: u32 = WG_X * WG_Y;
// A's tile rows are padded by one: its loads along R store 16 consecutive invocations a row
// apart, which without the pad would all hit one bank of workgroup memory.
const BMP: u32 = BM + 1u;

var<workgroup> ta: array<f32, BK * BMP>;  // [BK][BMP]
var<workgroup> tb: array<f32, BK * BN>;   // [BK][BN]

fn a_at(i: u32, r: u32) -> f32 {
    var v = a[p.a_off + i * p.a_si + r * p.a_sr];
    if (p.scale_mode == 1u) {
        v = v * a_scale[p.s_off + i];
    } else if (p.scale_mode == 2u) {
        v = v * a_scale[p.s_off + r];
    }
    return v;
}

fn store(gi: u32, col: u32, acc: vec4<f32>) {
    if (gi >= p.m) {
        return;
    }
    for (var j = 0u; j < TN; j++) {
        let gj = col + j * WG_X;
        if (gj >= p.n) {
            continue;
        }
        let o = gi * p.n + gj;
        var v = p.alpha * acc[j];
        if (p.accumulate != 0u) {
            v = c[o] + v;
        }
        c[o] = v;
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
    // A contiguous along i (dyᵀ, uᵀ): consecutive invocations take consecutive rows of the
    // tile; contiguous along r (dy, u): consecutive reduction indices.
    let a_by_rows = p.a_si == 1u;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);

    for (var k0 = 0u; k0 < p.r; k0 += BK) {
        for (var e = li; e < BM * BK; e += THREADS) {
            var i = e / BK;
            var kk = e % BK;
            if (a_by_rows) {
                i = e % BM;
                kk = e / BM;
            }
            let gi = row0 + i;
            let gk = k0 + kk;
            var v = 0.0;
            if (gi < p.m && gk < p.r) {
                v = a_at(gi, gk);
            }
            ta[kk * BMP + i] = v;
        }
        for (var e = li; e < BN * BK; e += THREADS) {
            let j = e % BN;
            let kk = e / BN;
            let gj = col0 + j;
            let gk = k0 + kk;
            var v = 0.0;
            if (gj < p.n && gk < p.r) {
//#if W_QUANT
                // B [r, n] block-quantized along n (a quantized base weight's rows).
                v = wq_value(b[wq_data_index(gk, gj, p.n)], gj, wq_scale(b[wq_scale_index(gk, gj, p.n)], gj));
//#else
                let idx = gk * p.n + gj;
                v = w_decode(b[idx / W_PER_WORD], idx % W_PER_WORD);
//#endif
            }
            tb[kk * BN + j] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let ab = kk * BMP + lid.y;
            let bb = kk * BN + lid.x;
            let bv = vec4<f32>(tb[bb], tb[bb + WG_X], tb[bb + 2u * WG_X], tb[bb + 3u * WG_X]);
            acc0 = fma(vec4<f32>(ta[ab]), bv, acc0);
            acc1 = fma(vec4<f32>(ta[ab + WG_Y]), bv, acc1);
            acc2 = fma(vec4<f32>(ta[ab + 2u * WG_Y]), bv, acc2);
            acc3 = fma(vec4<f32>(ta[ab + 3u * WG_Y]), bv, acc3);
        }
        workgroupBarrier();
    }

    let col = col0 + lid.x;
    let gi = row0 + lid.y;
    store(gi, col, acc0);
    store(gi + WG_Y, col, acc1);
    store(gi + 2u * WG_Y, col, acc2);
    store(gi + 3u * WG_Y, col, acc3);
}
