// Activation functions shared by `linear`'s epilogue and the stand-alone `activation` kernel.
// Codes match `Act::code` in src/ops.rs.

// erf from the Chebyshev fit of erfc in Numerical Recipes (fractional error < 1.2e-7):
// WGSL has no erf, and exact GELU is what timm and PyTorch use by default.
fn erf_f32(x: f32) -> f32 {
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418
        + t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587
        + t * (-0.82215223 + t * 0.17087277))))))));
    let erfc = t * exp(poly);
    return select(erfc - 1.0, 1.0 - erfc, x >= 0.0);
}

fn gelu_erf(x: f32) -> f32 {
    return 0.5 * x * (1.0 + erf_f32(x * 0.70710678118654752));
}

fn gelu_tanh(x: f32) -> f32 {
    // Clamped so that tanh never sees an argument whose exp() overflows on some drivers.
    let u = clamp(0.7978845608028654 * (x + 0.044715 * x * x * x), -15.0, 15.0);
    return 0.5 * x * (1.0 + tanh(u));
}

fn silu(x: f32) -> f32 {
    return x / (1.0 + exp(-x));
}

fn apply_act(code: u32, x: f32) -> f32 {
    switch code {
        case 1u: { return gelu_erf(x); }
        case 2u: { return gelu_tanh(x); }
        case 3u: { return max(x, 0.0); }
        case 4u: { return silu(x); }
        default: { return x; }
    }
}
