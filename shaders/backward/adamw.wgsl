// One AdamW step of torch.optim.AdamW (no amsgrad) in f32, in place on the parameter and both
// moments: m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², p ← p·(1 − lr·wd) − lr/(1−β₁ᵗ) · m / (√v/√(1−β₂ᵗ) + ε).
// The step's scalars (the decay factor, the step size, √(1−β₂ᵗ)) are computed on the host in f64
// and rounded once, as Python floats reach torch's kernels.

struct Params {
    count: u32,
    beta1: f32,
    beta2: f32,
    one_minus_beta1: f32,
    one_minus_beta2: f32,
    eps: f32,
    decay: f32,
    step_size: f32,
    bc2_sqrt: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> grad: array<f32>;
@group(0) @binding(2) var<storage, read_write> param: array<f32>;
@group(0) @binding(3) var<storage, read_write> m1: array<f32>;
@group(0) @binding(4) var<storage, read_write> m2: array<f32>;

//#include grid

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let e = flat_group(wid, nwg) * 256u + li;
    if (e >= p.count) {
        return;
    }
    let g = grad[e];
    let m = fma(p.beta1, m1[e], p.one_minus_beta1 * g);
    let v = fma(p.beta2, m2[e], p.one_minus_beta2 * g * g);
    m1[e] = m;
    m2[e] = v;
    let denom = sqrt(v) / p.bc2_sqrt + p.eps;
    param[e] = fma(param[e], p.decay, -(p.step_size * m / denom));
}
