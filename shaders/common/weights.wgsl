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

//#if W_QUANT
// Block-quantized weights (q8_0, q4_0; layout in src/quant.rs): a row of K values is
// nb = ⌈K/32⌉ blocks, stored as nb·WQ_BLOCK_WORDS data words, then nb f16 scales packed two per
// word (block j in the low half of word j/2 when j is even), padded to a whole word. The
// buffer is read as u32 words; kernels find element k of row n with the index functions below
// and dequantize in registers: value = q · scale, one exact f32 product.
alias WWord = u32;
alias WQuad = u32;
//#if W_Q8
const WQ_BLOCK_WORDS: u32 = 8u;
const WQ_PER_WORD: u32 = 4u;
//#else
const WQ_BLOCK_WORDS: u32 = 4u;
const WQ_PER_WORD: u32 = 8u;
//#endif
fn wq_blocks(kdim: u32) -> u32 {
    return (kdim + 31u) / 32u;
}
fn wq_row_words(kdim: u32) -> u32 {
    let nb = wq_blocks(kdim);
    return nb * WQ_BLOCK_WORDS + (nb + 1u) / 2u;
}
// Word holding element k of row n (rows of kdim values).
fn wq_data_index(n: u32, k: u32, kdim: u32) -> u32 {
    return n * wq_row_words(kdim) + k / WQ_PER_WORD;
}
// Word holding the scale of element k's block.
fn wq_scale_index(n: u32, k: u32, kdim: u32) -> u32 {
    return n * wq_row_words(kdim) + wq_blocks(kdim) * WQ_BLOCK_WORDS + k / 64u;
}
// f16 bits to f32 by integer ops: exact for every finite value, subnormals included (no
// dependence on how a driver's unpack2x16float treats them).
fn wq_f16(h: u32) -> f32 {
    let e = (h >> 10u) & 0x1fu;
    let m = h & 0x3ffu;
    let normal = bitcast<f32>(((e + 112u) << 23u) | (m << 13u));
    // m · 2⁻²⁴: a product by a power of two, exact.
    let sub = f32(m) * bitcast<f32>(0x33800000u);
    let v = select(normal, sub, e == 0u);
    return select(v, -v, (h & 0x8000u) != 0u);
}
// The scale of element k's block from its word.
fn wq_scale(word: u32, k: u32) -> f32 {
    return wq_f16((word >> (16u * ((k / 32u) % 2u))) & 0xffffu);
}
// Element k from its data word.
fn wq_value(word: u32, k: u32, scale: f32) -> f32 {
//#if W_Q8
    return f32(extractBits(bitcast<i32>(word), (k % 4u) * 8u, 8u)) * scale;
//#else
    return f32(i32(extractBits(word, (k % 8u) * 4u, 4u)) - 8) * scale;
//#endif
}
// Elements 4q .. 4q+3 (never across a block: 32 is a multiple of 4) from their data word.
fn wq_quad(word: u32, q: u32, scale: f32) -> vec4<f32> {
//#if W_Q8
    let s = bitcast<i32>(word);
    let v = vec4<i32>(extractBits(s, 0u, 8u), extractBits(s, 8u, 8u), extractBits(s, 16u, 8u), extractBits(s, 24u, 8u));
    return vec4<f32>(v) * scale;
//#else
    let h = word >> (16u * (q % 2u));
    let v = vec4<u32>(h & 0xfu, (h >> 4u) & 0xfu, (h >> 8u) & 0xfu, (h >> 12u) & 0xfu);
    return (vec4<f32>(v) - 8.0) * scale;
//#endif
}
//#endif
