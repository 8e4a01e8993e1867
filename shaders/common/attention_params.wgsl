// The parameters both attention kernels take (attention.wgsl, attention_direct.wgsl),
// matching `AttnKernelParams` in src/gpu/params.rs (the layout test there checks both).

struct Params {
    lq: u32,
    lk: u32,
    num_heads: u32,
    group: u32,          // query heads per kv head
    q_stride: u32,
    k_stride: u32,
    v_stride: u32,
    q_col: u32,
    k_col: u32,
    v_col: u32,
    causal: u32,
    causal_offset: u32,  // key j visible to query i when j <= i + causal_offset
    scale: f32,
}
