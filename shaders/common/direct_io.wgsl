// Shared by the barrier-free linear kernels (linear_direct, linear_direct_sg): reading X and W
// a quad of four K values at a time and the 1×4 dot block. The including kernel includes
// linear_io first. The store of the TM × 8 block stays in each kernel: passing the
// accumulator arrays to a function keeps them in memory through the K loop on lavapipe
// (1.7× slower, measured).

//#if QUAD_IO
fn x_quad(row: u32, q: u32) -> vec4<f32> {
    return x[row * (p.k / 4u) + q];
}
//#if !W_QUANT
fn w_quad(row: u32, q: u32) -> vec4<f32> {
    return w_decode4(w[row * (p.k / 4u) + q]);
}
//#endif
//#else
fn x_quad(row: u32, q: u32) -> vec4<f32> {
    let b = row * p.k + 4u * q;
    return vec4<f32>(x[b], x[b + 1u], x[b + 2u], x[b + 3u]);
}
fn wv(row: u32, k: u32) -> f32 {
    return w_at(row, k);
}
//#if !W_QUANT
fn w_quad(row: u32, q: u32) -> vec4<f32> {
    let k = 4u * q;
    return vec4<f32>(wv(row, k), wv(row, k + 1u), wv(row, k + 2u), wv(row, k + 3u));
}
//#endif
//#endif
//#if W_QUANT
// A quad of a quantized row: one data word and one scale word.
fn w_quad(row: u32, q: u32) -> vec4<f32> {
    let k = 4u * q;
    return wq_quad(w[wq_data_index(row, k, p.k)], q, wq_scale(w[wq_scale_index(row, k, p.k)], k));
}
//#endif

// One X quad against four W quads: four outputs of one row.
fn dots(xi: vec4<f32>, a: vec4<f32>, b: vec4<f32>, c: vec4<f32>, d: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(dot(xi, a), dot(xi, b), dot(xi, c), dot(xi, d));
}
