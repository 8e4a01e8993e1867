// Activation backward, element-wise: dx = dy · act'(x) with x the activation's input (codes as
// Act::code; the forward's definitions in common/activations). ReLU's derivative at 0 is 0.
//#include activations
//#include grid

struct Params {
    count: u32,
    act: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;

fn gelu_erf_grad(x: f32) -> f32 {
    let cdf = 0.5 * (1.0 + erf_f32(x * 0.70710678118654752));
    let pdf = exp(-0.5 * x * x) * 0.3989422804014327;
    return fma(x, pdf, cdf);
}

fn gelu_tanh_grad(x: f32) -> f32 {
    let c = 0.7978845608028654;
    // Clamped as the forward: tanh is ±1 to f32 precision well before |u| = 15.
    let t = tanh(clamp(c * (x + 0.044715 * x * x * x), -15.0, 15.0));
    return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * x * x);
}

fn silu_grad(x: f32) -> f32 {
    let s = 1.0 / (1.0 + exp(-x));
    return s * (1.0 + x * (1.0 - s));
}

fn act_grad(code: u32, x: f32) -> f32 {
    switch code {
        case 1u: { return gelu_erf_grad(x); }
        case 2u: { return gelu_tanh_grad(x); }
        case 3u: { return select(0.0, 1.0, x > 0.0); }
        case 4u: { return silu_grad(x); }
        default: { return 1.0; }
    }
}

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e < p.count) {
        dx[e] = dy[e] * act_grad(p.act, x[e]);
    }
}
