//! The pixels a baseline JPEG round trip gives, as libjpeg-turbo computes them.
//!
//! OFT resizes camera frames after a JPEG encode and decode (model.md §6); TensorFlow, PIL and
//! `turbojpeg` all do that through libjpeg-turbo. The pixels that come back depend only on the
//! quantised DCT coefficients, not on how they are entropy-coded, so this module follows
//! libjpeg-turbo's arithmetic from RGB to coefficients and back, and writes no JPEG stream:
//! - encoder (`jpeg_set_defaults` + `jpeg_set_quality(q, TRUE)`): RGB → YCbCr with the 16-bit
//!   fixed-point tables of `jccolor.c`; 4:2:0 chroma, each 2×2 block averaged with the
//!   alternating 1, 2 bias of `jcsample.c`; edges replicated as `jcprepct.c` and `jcsample.c`
//!   pad them; the accurate integer DCT (`jfdctint.c`); quantisation by the reciprocal
//!   multiply of `jcdctmgr.c` (16-bit `DCTELEM`, as in the SIMD builds), with the Annex K
//!   tables scaled for the quality;
//! - decoder (the defaults: `JDCT_ISLOW`, fancy upsampling): the accurate integer inverse DCT
//!   (`jidctint.c`) with its range limit, the triangle ("fancy") 2×2 upsampling of
//!   `jdsample.c` (box upsampling for a chroma plane of two columns or fewer, as there), and
//!   YCbCr → RGB with the tables of `jdcolor.c`.
//!
//! Pinned to PIL's `save(quality=95)` + `open` (libjpeg-turbo) by `tests/images.rs`.

use image::RgbImage;

const DCT: usize = 8;

/// The Annex K luminance table, in natural (row-major) order, as `jcparam.c` holds it.
const LUMA_QUANT: [u32; 64] = [
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113,
    92, 49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99,
];

/// The Annex K chrominance table.
const CHROMA_QUANT: [u32; 64] = {
    let mut t = [99u32; 64];
    let head: [[u32; 4]; 4] = [
        [17, 18, 24, 47],
        [18, 21, 26, 66],
        [24, 26, 56, 99],
        [47, 66, 99, 99],
    ];
    let mut r = 0;
    while r < 4 {
        let mut c = 0;
        while c < 4 {
            t[r * 8 + c] = head[r][c];
            c += 1;
        }
        r += 1;
    }
    t
};

/// `jpeg_quality_scaling` + `jpeg_add_quant_table(.., force_baseline = TRUE)`.
fn quant_table(base: &[u32; 64], quality: u8) -> [i32; 64] {
    let q = quality.clamp(1, 100) as u32;
    let scale = if q < 50 { 5000 / q } else { 200 - q * 2 };
    let mut t = [0i32; 64];
    for (o, &b) in t.iter_mut().zip(base) {
        *o = ((b * scale + 50) / 100).clamp(1, 255) as i32;
    }
    t
}

/// `compute_reciprocal` of `jcdctmgr.c` with a 16-bit `DCTELEM`: the reciprocal, the rounding
/// correction and the total right shift that make a multiply stand in for `(|x| + d/2) / d`.
fn reciprocal(divisor: u32) -> (u64, u64, u32) {
    if divisor == 1 {
        return (1, 0, 0);
    }
    let b = 31 - divisor.leading_zeros(); // flss(divisor) − 1
    let mut r = 16 + b;
    let mut fq = (1u64 << r) / divisor as u64;
    let fr = (1u64 << r) % divisor as u64;
    let mut c = (divisor / 2) as u64;
    if fr == 0 {
        fq >>= 1;
        r -= 1;
    } else if fr <= (divisor / 2) as u64 {
        c += 1;
    } else {
        fq += 1;
    }
    (fq, c, r)
}

// The accurate integer DCT's constants (CONST_BITS = 13), `jfdctint.c` / `jidctint.c`.
const CONST_BITS: i32 = 13;
const PASS1_BITS: i32 = 2;
const FIX_0_298631336: i64 = 2446;
const FIX_0_390180644: i64 = 3196;
const FIX_0_541196100: i64 = 4433;
const FIX_0_765366865: i64 = 6270;
const FIX_0_899976223: i64 = 7373;
const FIX_1_175875602: i64 = 9633;
const FIX_1_501321110: i64 = 12299;
const FIX_1_847759065: i64 = 15137;
const FIX_1_961570560: i64 = 16069;
const FIX_2_053119869: i64 = 16819;
const FIX_2_562915447: i64 = 20995;
const FIX_3_072711026: i64 = 25172;

fn descale(x: i64, n: i32) -> i64 {
    (x + (1i64 << (n - 1))) >> n
}

/// The odd part both 1-D transforms share (libjpeg's jfdctint and jidctint rotate the same
/// four values by the same constants): `(t0, t1, t2, t3)` → the four rotated outputs, unscaled.
fn odd_part(t0: i64, t1: i64, t2: i64, t3: i64) -> (i64, i64, i64, i64) {
    let z1 = t0 + t3;
    let z2 = t1 + t2;
    let z3 = t0 + t2;
    let z4 = t1 + t3;
    let z5 = (z3 + z4) * FIX_1_175875602;
    let z1 = -z1 * FIX_0_899976223;
    let z2 = -z2 * FIX_2_562915447;
    let z3 = -z3 * FIX_1_961570560 + z5;
    let z4 = -z4 * FIX_0_390180644 + z5;
    (
        t0 * FIX_0_298631336 + z1 + z3,
        t1 * FIX_2_053119869 + z2 + z4,
        t2 * FIX_3_072711026 + z2 + z3,
        t3 * FIX_1_501321110 + z1 + z4,
    )
}

/// The 1-D forward transform of both passes, in place on the 8 values of `d` that start at
/// `base`, `stride` apart. Pass 1 (rows) leaves its outputs scaled by 2^PASS1_BITS; pass 2
/// (columns) removes that and leaves the whole transform scaled by 8, as libjpeg's does.
fn fdct_1d(d: &mut [i64; 64], base: usize, stride: usize, pass1: bool) {
    let at = |k: usize| base + k * stride;
    let tmp0 = d[at(0)] + d[at(7)];
    let tmp7 = d[at(0)] - d[at(7)];
    let tmp1 = d[at(1)] + d[at(6)];
    let tmp6 = d[at(1)] - d[at(6)];
    let tmp2 = d[at(2)] + d[at(5)];
    let tmp5 = d[at(2)] - d[at(5)];
    let tmp3 = d[at(3)] + d[at(4)];
    let tmp4 = d[at(3)] - d[at(4)];

    let tmp10 = tmp0 + tmp3;
    let tmp13 = tmp0 - tmp3;
    let tmp11 = tmp1 + tmp2;
    let tmp12 = tmp1 - tmp2;
    let n = if pass1 {
        CONST_BITS - PASS1_BITS
    } else {
        CONST_BITS + PASS1_BITS
    };
    if pass1 {
        d[at(0)] = (tmp10 + tmp11) << PASS1_BITS;
        d[at(4)] = (tmp10 - tmp11) << PASS1_BITS;
    } else {
        d[at(0)] = descale(tmp10 + tmp11, PASS1_BITS);
        d[at(4)] = descale(tmp10 - tmp11, PASS1_BITS);
    }
    let z1 = (tmp12 + tmp13) * FIX_0_541196100;
    d[at(2)] = descale(z1 + tmp13 * FIX_0_765366865, n);
    d[at(6)] = descale(z1 - tmp12 * FIX_1_847759065, n);

    let (o7, o5, o3, o1) = odd_part(tmp4, tmp5, tmp6, tmp7);
    d[at(7)] = descale(o7, n);
    d[at(5)] = descale(o5, n);
    d[at(3)] = descale(o3, n);
    d[at(1)] = descale(o1, n);
}

/// The 1-D inverse transform: reads `d` (8 values `stride` apart), writes the 8 outputs
/// descaled by `n` into `out` (same layout).
fn idct_1d(d: &[i64; 64], out: &mut [i64; 64], base: usize, stride: usize, n: i32) {
    let at = |k: usize| base + k * stride;
    let z2 = d[at(2)];
    let z3 = d[at(6)];
    let z1 = (z2 + z3) * FIX_0_541196100;
    let tmp2 = z1 - z3 * FIX_1_847759065;
    let tmp3 = z1 + z2 * FIX_0_765366865;
    let tmp0 = (d[at(0)] + d[at(4)]) << CONST_BITS;
    let tmp1 = (d[at(0)] - d[at(4)]) << CONST_BITS;
    let tmp10 = tmp0 + tmp3;
    let tmp13 = tmp0 - tmp3;
    let tmp11 = tmp1 + tmp2;
    let tmp12 = tmp1 - tmp2;

    let (t0, t1, t2, t3) = odd_part(d[at(7)], d[at(5)], d[at(3)], d[at(1)]);

    out[at(0)] = descale(tmp10 + t3, n);
    out[at(7)] = descale(tmp10 - t3, n);
    out[at(1)] = descale(tmp11 + t2, n);
    out[at(6)] = descale(tmp11 - t2, n);
    out[at(2)] = descale(tmp12 + t1, n);
    out[at(5)] = descale(tmp12 - t1, n);
    out[at(3)] = descale(tmp13 + t0, n);
    out[at(4)] = descale(tmp13 - t0, n);
}

/// `range_limit[x & RANGE_MASK]` after the inverse DCT: `x` is the sample minus 128; values
/// past ±512 wrap as libjpeg's table does (only a corrupt stream gets there).
fn idct_range_limit(x: i64) -> u8 {
    let y = x & 1023;
    match y {
        0..=127 => (y + 128) as u8,
        128..=511 => 255,
        512..=895 => 0,
        _ => (y - 896) as u8,
    }
}

/// One component plane through DCT, quantisation and back: `plane` is `w × h` with `w` and `h`
/// multiples of 8 (already padded), samples 0..=255.
fn through_dct(plane: &mut [i32], w: usize, h: usize, quant: &[i32; 64]) {
    let recip: Vec<(u64, u64, u32)> = quant.iter().map(|&q| reciprocal((q as u32) << 3)).collect();
    let mut d = [0i64; 64];
    let mut ws = [0i64; 64];
    for by in (0..h).step_by(DCT) {
        for bx in (0..w).step_by(DCT) {
            for r in 0..DCT {
                for c in 0..DCT {
                    d[r * DCT + c] = plane[(by + r) * w + bx + c] as i64 - 128;
                }
            }
            for r in 0..DCT {
                fdct_1d(&mut d, r * DCT, 1, true);
            }
            for c in 0..DCT {
                fdct_1d(&mut d, c, DCT, false);
            }
            // Quantise (jcdctmgr.c `quantize`) and dequantise (jidctint.c `DEQUANTIZE`).
            for (i, v) in d.iter_mut().enumerate() {
                let (fq, corr, shift) = recip[i];
                let mag = ((v.unsigned_abs() + corr) * fq) >> shift;
                let coef = if *v < 0 { -(mag as i64) } else { mag as i64 };
                *v = coef * quant[i] as i64;
            }
            for c in 0..DCT {
                idct_1d(&d, &mut ws, c, DCT, CONST_BITS - PASS1_BITS);
            }
            for r in 0..DCT {
                idct_1d(&ws, &mut d, r * DCT, 1, CONST_BITS + PASS1_BITS + 3);
            }
            for r in 0..DCT {
                for c in 0..DCT {
                    plane[(by + r) * w + bx + c] = idct_range_limit(d[r * DCT + c]) as i32;
                }
            }
        }
    }
}

const SCALEBITS: i32 = 16;
const ONE_HALF: i64 = 1 << (SCALEBITS - 1);

const fn fix(x: f64) -> i64 {
    (x * (1i64 << SCALEBITS) as f64 + 0.5) as i64
}

fn round_up(n: usize, m: usize) -> usize {
    n.div_ceil(m) * m
}

/// The pixels PIL's `Image.save(format="JPEG", quality=q)` followed by `Image.open` returns
/// (libjpeg-turbo, 4:2:0, accurate integer DCT both ways, fancy upsampling).
pub fn jpeg_round_trip(img: &RgbImage, quality: u8) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return img.clone();
    }
    let px = img.as_raw();
    // Colour conversion (jccolor.c `rgb_ycc_convert`).
    let mut y = vec![0i32; w * h];
    let mut cb = vec![0i32; w * h];
    let mut cr = vec![0i32; w * h];
    let cbcr_offset = 128i64 << SCALEBITS;
    for i in 0..w * h {
        let (r, g, b) = (px[3 * i] as i64, px[3 * i + 1] as i64, px[3 * i + 2] as i64);
        y[i] = ((fix(0.29900) * r + fix(0.58700) * g + fix(0.11400) * b + ONE_HALF) >> SCALEBITS)
            as i32;
        cb[i] = ((-fix(0.16874) * r - fix(0.33126) * g + fix(0.5) * b + cbcr_offset + ONE_HALF - 1)
            >> SCALEBITS) as i32;
        cr[i] = ((fix(0.5) * r - fix(0.41869) * g - fix(0.08131) * b + cbcr_offset + ONE_HALF - 1)
            >> SCALEBITS) as i32;
    }

    // Luma: blocks of ⌈w/8⌉ × ⌈h/8⌉, the edges replicated.
    let (lw, lh) = (round_up(w, DCT), round_up(h, DCT));
    let mut luma = vec![0i32; lw * lh];
    for yy in 0..lh {
        for xx in 0..lw {
            luma[yy * lw + xx] = y[yy.min(h - 1) * w + xx.min(w - 1)];
        }
    }

    // Chroma, 4:2:0 (jcsample.c `h2v2_downsample`): the full-resolution plane padded to 16
    // columns per MCU by replicating its last column and to an even row count by replicating
    // its last row; each 2×2 block averaged with bias 1, 2, 1, 2, ... along a row; the
    // downsampled plane then padded to the iMCU's 8 rows by replicating its last row
    // (jcprepct.c `expand_bottom_edge` on the downsampled buffer).
    let cw = w.div_ceil(16) * DCT;
    let ch_real = h.div_ceil(2);
    let ch = h.div_ceil(16) * DCT;
    let downsample = |plane: &[i32]| -> Vec<i32> {
        let at = |xx: usize, yy: usize| plane[yy.min(h - 1) * w + xx.min(w - 1)];
        let mut out = vec![0i32; cw * ch];
        for oy in 0..ch {
            let sy = oy.min(ch_real - 1);
            let mut bias = 1;
            for ox in 0..cw {
                let (x0, y0) = (2 * ox, 2 * sy);
                out[oy * cw + ox] =
                    (at(x0, y0) + at(x0 + 1, y0) + at(x0, y0 + 1) + at(x0 + 1, y0 + 1) + bias) >> 2;
                bias ^= 3;
            }
        }
        out
    };
    let mut cb_d = downsample(&cb);
    let mut cr_d = downsample(&cr);

    let luma_q = quant_table(&LUMA_QUANT, quality);
    let chroma_q = quant_table(&CHROMA_QUANT, quality);
    through_dct(&mut luma, lw, lh, &luma_q);
    through_dct(&mut cb_d, cw, ch, &chroma_q);
    through_dct(&mut cr_d, cw, ch, &chroma_q);

    // Upsampling (jdsample.c). The decoder sees `⌈w/2⌉ × ⌈h/2⌉` chroma samples; rows past them
    // repeat the last (jdmainct.c `set_bottom_pointers`), the row above the first is the first.
    let dw = w.div_ceil(2);
    let upsample = |plane: &[i32]| -> Vec<i32> {
        let row = |r: isize| -> &[i32] {
            let r = r.clamp(0, ch_real as isize - 1) as usize;
            &plane[r * cw..r * cw + dw]
        };
        let mut out = vec![0i32; w * h];
        for oy in 0..h {
            let r = (oy / 2) as isize;
            if dw <= 2 {
                // h2v2_upsample: each sample fills its 2×2 block.
                let near = row(r);
                for ox in 0..w {
                    out[oy * w + ox] = near[ox / 2];
                }
                continue;
            }
            let near = row(r);
            let far = if oy % 2 == 0 { row(r - 1) } else { row(r + 1) };
            let colsum = |i: usize| near[i] * 3 + far[i];
            for ox in 0..w {
                let i = ox / 2;
                out[oy * w + ox] = if ox % 2 == 0 {
                    if i == 0 {
                        (colsum(0) * 4 + 8) >> 4
                    } else {
                        (colsum(i) * 3 + colsum(i - 1) + 8) >> 4
                    }
                } else if i == dw - 1 {
                    (colsum(i) * 4 + 7) >> 4
                } else {
                    (colsum(i) * 3 + colsum(i + 1) + 7) >> 4
                };
            }
        }
        out
    };
    let cb_u = upsample(&cb_d);
    let cr_u = upsample(&cr_d);

    // Colour conversion back (jdcolor.c `ycc_rgb_convert`).
    let clamp8 = |v: i64| v.clamp(0, 255) as u8;
    let mut out = vec![0u8; w * h * 3];
    for yy in 0..h {
        for xx in 0..w {
            let yv = luma[yy * lw + xx] as i64;
            let cbx = cb_u[yy * w + xx] as i64 - 128;
            let crx = cr_u[yy * w + xx] as i64 - 128;
            let r_off = (fix(1.40200) * crx + ONE_HALF) >> SCALEBITS;
            let b_off = (fix(1.77200) * cbx + ONE_HALF) >> SCALEBITS;
            let g_off = (-fix(0.34414) * cbx + ONE_HALF - fix(0.71414) * crx) >> SCALEBITS;
            let o = (yy * w + xx) * 3;
            out[o] = clamp8(yv + r_off);
            out[o + 1] = clamp8(yv + g_off);
            out[o + 2] = clamp8(yv + b_off);
        }
    }
    RgbImage::from_raw(w as u32, h as u32, out).expect("sized above")
}
