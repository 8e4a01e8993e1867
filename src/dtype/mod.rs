//! Storage dtypes for weights. Activations are always f32; weights keep the dtype they were
//! published in (bf16 checkpoints stay bf16 in memory) and are widened to f32 inside kernels.
//! Two block-quantized formats (`q8_0`, `q4_0`, made by `tacfilm quantize`) are laid out per
//! row as described in [`crate::quant`]; their sizes come from [`DType::row_bytes`].

use half::{bf16, f16};
use serde::Serialize;

pub mod quant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F32,
    F16,
    BF16,
    /// Symmetric 8-bit, one f16 scale per block of 32 along K ([`crate::quant`]).
    #[serde(rename = "q8_0")]
    Q8_0,
    /// Symmetric 4-bit, one f16 scale per block of 32 along K ([`crate::quant`]).
    #[serde(rename = "q4_0")]
    Q4_0,
}

impl DType {
    /// The float dtypes (what checkpoints are published in; each element stands alone).
    pub const ALL: [DType; 3] = [DType::F32, DType::F16, DType::BF16];
    /// The block-quantized dtypes.
    pub const QUANT: [DType; 2] = [DType::Q8_0, DType::Q4_0];

    /// Bytes per element of a float dtype. For a block-quantized one, the data byte per element
    /// rounded up (1), scales not counted: exact sizes come from [`DType::row_bytes`].
    pub fn size_bytes(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 | DType::BF16 => 2,
            DType::Q8_0 | DType::Q4_0 => 1,
        }
    }

    pub fn is_quantized(self) -> bool {
        matches!(self, DType::Q8_0 | DType::Q4_0)
    }

    /// Bytes of one row of `cols` values (a multiple of 4 for the quantized formats).
    pub fn row_bytes(self, cols: usize) -> usize {
        match self {
            DType::Q8_0 | DType::Q4_0 => crate::quant::row_bytes(self, cols),
            _ => cols * self.size_bytes(),
        }
    }

    /// Bytes of a `[rows, cols]` matrix.
    pub fn bytes_for(self, rows: usize, cols: usize) -> usize {
        rows * self.row_bytes(cols)
    }

    /// Encode a row-major `[values.len() / cols, cols]` matrix (quantized row by row).
    pub fn encode_rows(self, values: &[f32], cols: usize) -> Vec<u8> {
        if self.is_quantized() {
            crate::quant::quantize(self, values, cols)
        } else {
            self.encode(values)
        }
    }

    /// Decode a row-major matrix of `cols` columns into `out` (exact: dequantization is one
    /// product of a small integer and an f16 scale).
    pub fn decode_rows_into(self, bytes: &[u8], cols: usize, out: &mut [f32]) {
        if self.is_quantized() {
            crate::quant::dequantize_into(self, bytes, cols, out)
        } else {
            self.decode_into(bytes, out)
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::BF16 => "bf16",
            DType::Q8_0 => "q8_0",
            DType::Q4_0 => "q4_0",
        }
    }

    pub fn parse(s: &str) -> Option<DType> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "float32" => Some(DType::F32),
            "f16" | "float16" | "half" => Some(DType::F16),
            "bf16" | "bfloat16" => Some(DType::BF16),
            "q8" | "q8_0" => Some(DType::Q8_0),
            "q4" | "q4_0" => Some(DType::Q4_0),
            _ => None,
        }
    }

    /// Round an f32 value to this dtype and back, so a reference can be computed from exactly
    /// the values a kernel will see. Block-quantized values depend on their block: those go
    /// through [`DType::encode_rows`] and [`DType::decode_rows_into`], and are kept here as
    /// they are.
    pub fn round_trip(self, v: f32) -> f32 {
        match self {
            DType::F32 | DType::Q8_0 | DType::Q4_0 => v,
            DType::F16 => f16::from_f32(v).to_f32(),
            DType::BF16 => bf16::from_f32(v).to_f32(),
        }
    }

    /// Encode f32 values as little-endian bytes of this dtype (round to nearest even). A
    /// block-quantized dtype needs the row length: [`DType::encode_rows`].
    pub fn encode(self, values: &[f32]) -> Vec<u8> {
        assert!(!self.is_quantized(), "encode: {self} needs encode_rows");
        // Model-sized tensors (random weights of a 7B config) are converted in parallel.
        const PAR: usize = 1 << 22;
        if values.len() > PAR && self != DType::F32 {
            use rayon::prelude::*;
            let es = self.size_bytes();
            let mut out = vec![0u8; values.len() * es];
            out.par_chunks_mut(PAR * es)
                .zip(values.par_chunks(PAR))
                .for_each(|(o, v)| o.copy_from_slice(&self.encode(v)));
            return out;
        }
        match self {
            DType::F32 => bytemuck::cast_slice(values).to_vec(),
            DType::F16 => values
                .iter()
                .flat_map(|&v| f16::from_f32(v).to_bits().to_le_bytes())
                .collect(),
            DType::BF16 => values
                .iter()
                .flat_map(|&v| bf16::from_f32(v).to_bits().to_le_bytes())
                .collect(),
            DType::Q8_0 | DType::Q4_0 => unreachable!(),
        }
    }

    /// Decode little-endian bytes of this dtype into f32 (exact: every f16/bf16 is an f32).
    /// A block-quantized dtype needs the row length: [`DType::decode_rows_into`].
    pub fn decode_into(self, bytes: &[u8], out: &mut [f32]) {
        assert!(
            !self.is_quantized(),
            "decode_into: {self} needs decode_rows_into"
        );
        let n = out.len();
        assert_eq!(
            bytes.len(),
            n * self.size_bytes(),
            "decode: byte length mismatch"
        );
        match self {
            DType::F32 => {
                for (o, c) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                    *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                }
            }
            DType::F16 => {
                for (o, c) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                    *o = f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32();
                }
            }
            DType::BF16 => {
                for (o, c) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                    // bf16 is the top half of an f32: widening is a shift.
                    *o = f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16);
                }
            }
            DType::Q8_0 | DType::Q4_0 => unreachable!(),
        }
    }

    /// Index of the first NaN or ±Inf among little-endian values of this dtype, if any.
    /// Only the exponent bits are looked at (all ones means NaN or Inf in all three formats),
    /// in blocks that compile to vector code, and large tensors are scanned in parallel: a
    /// multi-gigabyte checkpoint is checked at memory bandwidth. Block-quantized tensors hold
    /// integers and f16 scales: their scales are checked when the store assembles them, so
    /// they report `None` here.
    pub fn first_non_finite(self, bytes: &[u8]) -> Option<usize> {
        if self.is_quantized() {
            return None;
        }
        let es = self.size_bytes();
        // Elements per parallel task, and per vectorised block inside a task.
        const TASK: usize = 1 << 20;
        const BLOCK: usize = 1 << 10;
        let any_in = |b: &[u8]| -> bool {
            match self {
                // Aligned words where possible (mapped tensors usually are), bytes otherwise.
                DType::F32 => {
                    let m = 0x7f80_0000u32;
                    match bytemuck::try_cast_slice::<u8, u32>(b) {
                        Ok(w) => w.iter().fold(false, |a, &x| a | (u32::from_le(x) & m == m)),
                        Err(_) => b
                            .chunks_exact(4)
                            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                            .fold(false, |a, x| a | (x & m == m)),
                    }
                }
                DType::F16 | DType::BF16 => {
                    let m = if self == DType::F16 {
                        0x7c00u16
                    } else {
                        0x7f80u16
                    };
                    match bytemuck::try_cast_slice::<u8, u16>(b) {
                        Ok(w) => w.iter().fold(false, |a, &x| a | (u16::from_le(x) & m == m)),
                        Err(_) => b
                            .chunks_exact(2)
                            .map(|c| u16::from_le_bytes([c[0], c[1]]))
                            .fold(false, |a, x| a | (x & m == m)),
                    }
                }
                DType::Q8_0 | DType::Q4_0 => false,
            }
        };
        let scan = |b: &[u8]| -> Option<usize> {
            let block = b.chunks(BLOCK * es).position(any_in)?;
            let start = block * BLOCK * es;
            let end = (start + BLOCK * es).min(b.len());
            let at = b[start..end].chunks_exact(es).position(&any_in)?;
            Some(block * BLOCK + at)
        };
        if bytes.len() <= TASK * es {
            return scan(bytes);
        }
        use rayon::prelude::*;
        bytes
            .par_chunks(TASK * es)
            .enumerate()
            .find_map_first(|(i, c)| scan(c).map(|j| i * TASK + j))
    }

    pub fn decode(self, bytes: &[u8]) -> Vec<f32> {
        assert!(
            !self.is_quantized(),
            "decode: {self} needs decode_rows_into"
        );
        let mut out = vec![0.0; bytes.len() / self.size_bytes()];
        self.decode_into(bytes, &mut out);
        out
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
