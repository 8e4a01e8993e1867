// How a weight element is read, per stored dtype. Kernels declare weight buffers as
// `array<WWord>` and read element `i` as `w_decode(buf[i / W_PER_WORD], i % W_PER_WORD)`.
// Every path widens exactly: bf16 is the top half of an f32, f16 -> f32 is exact.
// `WQuad` holds four consecutive elements and `w_decode4` widens them at once: kernels that
// read whole quads (K a multiple of 4) issue one load per four weights.

//#if W_F32
alias WWord = u32;
const W_PER_WORD: u32 = 1u;
fn w_decode(word: WWord, lane: u32) -> f32 {
    return bitcast<f32>(word);
}
alias WQuad = vec4<u32>;
fn w_decode4(q: WQuad) -> vec4<f32> {
    return bitcast<vec4<f32>>(q);
}
//#endif

//#if W_BF16
alias WWord = u32;
const W_PER_WORD: u32 = 2u;
fn w_decode(word: WWord, lane: u32) -> f32 {
    // Element 2i is the low half of word i (little-endian packing).
    return bitcast<f32>(select(word << 16u, word & 0xffff0000u, lane == 1u));
}
alias WQuad = vec2<u32>;
fn w_decode4(q: WQuad) -> vec4<f32> {
    return bitcast<vec4<f32>>(vec4<u32>(q.x << 16u, q.x & 0xffff0000u, q.y << 16u, q.y & 0xffff0000u));
}
//#endif

//#if W_F16
//#if NATIVE_F16
// SHADER_F16 present: the buffer is read as f16 pairs directly.
alias WWord = vec2<f16>;
const W_PER_WORD: u32 = 2u;
fn w_decode(word: WWord, lane: u32) -> f32 {
    return f32(word[lane]);
}
alias WQuad = vec4<f16>;
fn w_decode4(q: WQuad) -> vec4<f32> {
    return vec4<f32>(q);
}
//#else
// Without SHADER_F16: unpack the pair from a u32 (core WGSL, exact).
alias WWord = u32;
const W_PER_WORD: u32 = 2u;
fn w_decode(word: WWord, lane: u32) -> f32 {
    return unpack2x16float(word)[lane];
}
alias WQuad = vec2<u32>;
fn w_decode4(q: WQuad) -> vec4<f32> {
    return vec4<f32>(unpack2x16float(q.x), unpack2x16float(q.y));
}
//#endif
//#endif
