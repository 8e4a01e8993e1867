//! 8-bit and 4-bit block-quantized weights (`q8_0`, `q4_0`): symmetric, one f16 scale per
//! block of 32 consecutive values along K (a `Linear`'s input dimension), the scheme of
//! llama.cpp's Q8_0 and Q4_0.
//!
//! # Values
//! - `q8_0`: `d = f16(max|x| / 127)`, `q = clamp(round(x / d), −127, 127)`, value `q·d`.
//! - `q4_0`: `m` = the block's value of largest magnitude (the first if tied),
//!   `d = f16(m / −8)`, `q = clamp(round(x / d) + 8, 0, 15)`, value `(q − 8)·d` (so `m` itself
//!   is `q = 0`, exact up to the f16 rounding of `d`).
//!
//! `d` is rounded to f16 before the `q` are chosen, so every `q` is the nearest for the scale
//! that is stored. An all-zero block has `d = 0` and every `q` zero. Dequantization is one f32
//! product of a small integer and an f16 value, which is exact: the CPU reference, every kernel
//! and any reader of the file get the same values bit for bit, so parity is checked against
//! the dequantized weights with the float tolerances.
//!
//! # Padding (K not a multiple of 32)
//! The last block of a row holds `K mod 32` values; its scale is taken over those alone and the
//! rest of the block is zeros (`q = 0` in q8, nibble 8 in q4). Kernels never read past K, so
//! the padding only fixes the layout.
//!
//! # In memory
//! A row of `nb = ⌈K/32⌉` blocks is, in bytes:
//! `[data][scales][pad]` with
//! - data: `32·nb` bytes of i8 (q8), or `16·nb` bytes of nibbles (q4: element `k` in byte `k/2`,
//!   the low nibble for even `k`),
//! - scales: `nb` little-endian f16 (block `j` covers elements `32j .. 32j+31`),
//! - pad: two zero bytes when `nb` is odd,
//!
//! so a row is a whole number of 32-bit words ([`row_bytes`]), a matrix can be sliced and
//! stacked by rows as any dtype's, and a kernel finds element `k` of row `n` in word
//! `n·row_words + k/4` (q8) or `k/8` (q4) and its scale in word `n·row_words + data_words + j/2`.
//! This is what [`crate::ops::HostWeight`] holds and what the GPU buffers hold.
//!
//! How checkpoints are written and read with these weights: [`crate::checkpoint::quantize`].

use crate::dtype::DType;
use half::f16;

/// Values per block (one scale each).
pub const BLOCK: usize = 32;

/// Blocks in a row of `cols` values.
pub fn blocks(cols: usize) -> usize {
    cols.div_ceil(BLOCK)
}

/// Data bytes per block.
fn block_data_bytes(dtype: DType) -> usize {
    match dtype {
        DType::Q8_0 => BLOCK,
        DType::Q4_0 => BLOCK / 2,
        _ => panic!("{dtype} is not block-quantized"),
    }
}

/// Data bytes of one row (before the scales).
pub fn data_bytes(dtype: DType, cols: usize) -> usize {
    blocks(cols) * block_data_bytes(dtype)
}

/// Bytes of one row: data, scales, padding to a whole word.
pub fn row_bytes(dtype: DType, cols: usize) -> usize {
    let nb = blocks(cols);
    nb * block_data_bytes(dtype) + (2 * nb).next_multiple_of(4)
}

/// The scale and quantized values of one block (`x.len() <= 32`; the padding is the caller's).
fn quantize_block(dtype: DType, x: &[f32], q: &mut [i8; BLOCK]) -> f16 {
    *q = [0; BLOCK];
    match dtype {
        DType::Q8_0 => {
            let amax = x.iter().fold(0f32, |a, v| a.max(v.abs()));
            let d = f16::from_f32(amax / 127.0);
            let df = d.to_f32();
            if df != 0.0 {
                for (o, &v) in q.iter_mut().zip(x) {
                    *o = (v / df).round().clamp(-127.0, 127.0) as i8;
                }
            }
            d
        }
        DType::Q4_0 => {
            let m = x
                .iter()
                .fold(0f32, |a, &v| if v.abs() > a.abs() { v } else { a });
            let d = f16::from_f32(m / -8.0);
            let df = d.to_f32();
            if df != 0.0 {
                for (o, &v) in q.iter_mut().zip(x) {
                    *o = ((v / df).round() + 8.0).clamp(0.0, 15.0) as i8 - 8;
                }
            }
            d
        }
        _ => unreachable!(),
    }
}

/// One row of `cols` values quantized into `out` (`row_bytes` long).
fn quantize_row(dtype: DType, x: &[f32], out: &mut [u8]) {
    let cols = x.len();
    let nb = blocks(cols);
    let db = data_bytes(dtype, cols);
    out.fill(0);
    let mut q = [0i8; BLOCK];
    for j in 0..nb {
        let xs = &x[j * BLOCK..((j + 1) * BLOCK).min(cols)];
        let d = quantize_block(dtype, xs, &mut q);
        out[db + 2 * j..db + 2 * j + 2].copy_from_slice(&d.to_bits().to_le_bytes());
        match dtype {
            DType::Q8_0 => {
                for (o, &v) in out[j * BLOCK..(j + 1) * BLOCK].iter_mut().zip(&q) {
                    *o = v as u8;
                }
            }
            _ => {
                // Stored as q + 8 ∈ [0, 15]; the padding's zeros become nibble 8.
                let dst = &mut out[j * BLOCK / 2..(j + 1) * BLOCK / 2];
                for (i, o) in dst.iter_mut().enumerate() {
                    let lo = (q[2 * i] + 8) as u8;
                    let hi = (q[2 * i + 1] + 8) as u8;
                    *o = lo | (hi << 4);
                }
            }
        }
    }
}

/// A row-major `[values.len() / cols, cols]` matrix in `dtype`'s in-memory layout.
pub fn quantize(dtype: DType, values: &[f32], cols: usize) -> Vec<u8> {
    assert!(dtype.is_quantized() && cols > 0 && values.len() % cols == 0);
    let rows = values.len() / cols;
    let rb = row_bytes(dtype, cols);
    let mut out = vec![0u8; rows * rb];
    use rayon::prelude::*;
    out.par_chunks_mut(rb)
        .zip(values.par_chunks(cols))
        .for_each(|(o, x)| quantize_row(dtype, x, o));
    out
}

/// Rows of `cols` values in `dtype`'s in-memory layout dequantized into `out` (exact).
pub fn dequantize_into(dtype: DType, bytes: &[u8], cols: usize, out: &mut [f32]) {
    assert!(dtype.is_quantized() && cols > 0 && out.len() % cols == 0);
    let rb = row_bytes(dtype, cols);
    let db = data_bytes(dtype, cols);
    assert_eq!(
        bytes.len(),
        out.len() / cols * rb,
        "dequantize: byte length mismatch"
    );
    for (row, o) in bytes.chunks_exact(rb).zip(out.chunks_exact_mut(cols)) {
        for (j, ob) in o.chunks_mut(BLOCK).enumerate() {
            let d =
                f16::from_bits(u16::from_le_bytes([row[db + 2 * j], row[db + 2 * j + 1]])).to_f32();
            match dtype {
                DType::Q8_0 => {
                    for (v, &q) in ob.iter_mut().zip(&row[j * BLOCK..]) {
                        *v = (q as i8) as f32 * d;
                    }
                }
                _ => {
                    let data = &row[j * BLOCK / 2..(j + 1) * BLOCK / 2];
                    for (i, v) in ob.iter_mut().enumerate() {
                        let q = (data[i / 2] >> (4 * (i % 2))) & 0xf;
                        *v = (q as i32 - 8) as f32 * d;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn roundtrip(dtype: DType, x: &[f32], cols: usize) -> Vec<f32> {
        let b = quantize(dtype, x, cols);
        assert_eq!(b.len(), x.len() / cols * row_bytes(dtype, cols));
        assert_eq!(row_bytes(dtype, cols) % 4, 0);
        let mut out = vec![0.0; x.len()];
        dequantize_into(dtype, &b, cols, &mut out);
        out
    }

    #[test]
    fn sizes_are_whole_words() {
        assert_eq!(row_bytes(DType::Q8_0, 32), 36);
        assert_eq!(row_bytes(DType::Q8_0, 64), 68);
        assert_eq!(row_bytes(DType::Q8_0, 4096), 128 * 34);
        assert_eq!(row_bytes(DType::Q4_0, 4096), 128 * 18);
        assert_eq!(row_bytes(DType::Q4_0, 1), 20);
        assert_eq!(row_bytes(DType::Q4_0, 33), 2 * 16 + 4);
    }

    #[test]
    fn error_is_within_half_a_step_and_padding_is_zero() {
        for dtype in DType::QUANT {
            for cols in [1, 5, 31, 32, 33, 64, 100] {
                let x = SplitMix64::new(cols as u64).vec(3 * cols, 1.0);
                let y = roundtrip(dtype, &x, cols);
                for r in 0..3 {
                    for j in 0..blocks(cols) {
                        let lo = r * cols + j * BLOCK;
                        let hi = (r * cols + (j + 1) * BLOCK).min((r + 1) * cols);
                        let amax = x[lo..hi].iter().fold(0f32, |a, v| a.max(v.abs()));
                        // Half a step of the f16-rounded scale, plus the scale's rounding
                        // stretched over the largest level. q4_0 has 8 levels on the side of
                        // the block's extreme and 7 on the other: values beyond 7 steps there
                        // clip, by up to a whole step.
                        let (levels, steps) = if dtype == DType::Q8_0 {
                            (127.0, 0.5)
                        } else {
                            (8.0, 1.0)
                        };
                        let step = amax / levels * (1.0 + 1e-3);
                        for i in lo..hi {
                            assert!(
                                (x[i] - y[i]).abs() <= steps * step + amax * 1e-3,
                                "{dtype} cols {cols} at {i}: {} vs {}",
                                x[i],
                                y[i]
                            );
                        }
                    }
                }
                // The padding of the last block dequantizes to zeros.
                let b = quantize(dtype, &x, cols);
                let nbk = blocks(cols) * BLOCK;
                if cols % BLOCK != 0 {
                    let db = data_bytes(dtype, cols);
                    let rb = row_bytes(dtype, cols);
                    for r in 0..3 {
                        let row = &b[r * rb..r * rb + db];
                        for k in cols..nbk {
                            let q = match dtype {
                                DType::Q8_0 => row[k] as i8 as i32,
                                _ => ((row[k / 2] >> (4 * (k % 2))) & 0xf) as i32 - 8,
                            };
                            assert_eq!(q, 0, "{dtype} cols {cols}: padding at {k}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn extremes_and_zeros_are_exact() {
        // The block maximum is level ±127 (q8) or −8 (q4) of a scale rounded to f16; zeros
        // stay zeros.
        let mut x = vec![0.0f32; 64];
        x[3] = -0.75;
        x[10] = 0.5;
        x[40] = 2.0;
        for dtype in DType::QUANT {
            let y = roundtrip(dtype, &x, 64);
            if dtype == DType::Q4_0 {
                // d = m / −8 is exact in f16 here, and m is level 0.
                assert_eq!(y[3], -0.75);
                assert_eq!(y[40], 2.0);
            } else {
                // ±127·f16(amax / 127): off by the scale's rounding only.
                assert!((y[3] + 0.75).abs() <= 0.75 * 1e-3 && (y[40] - 2.0).abs() <= 2e-3);
            }
            assert!(y
                .iter()
                .enumerate()
                .all(|(i, &v)| v == 0.0 || [3, 10, 40].contains(&i)));
        }
        let z = roundtrip(DType::Q4_0, &[0.0; 40], 40);
        assert!(z.iter().all(|&v| v == 0.0));
    }
}
