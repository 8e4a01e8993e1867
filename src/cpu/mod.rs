//! The CPU reference backend. Matrix products go through faer on all of rayon's threads;
//! everything else is plain Rust written to be obviously the math in `model.md`, split over
//! threads by blocks of rows (or heads × query blocks for attention) so that each row's
//! arithmetic, reductions included, is the same whatever the thread count. Each `pub fn` here
//! is the reference for the [`Ops`] method of the same name, and checks its shapes with
//! [`crate::ops::check`] as the GPU backend does. `TACFILM_CPU_PROFILE=1` times each op
//! ([`profile`]).

mod attention;
pub mod backward;
mod fastmath;
mod linear;
mod norm;
mod par;
mod pointwise;
pub mod pool;
pub mod profile;
#[cfg(test)]
mod tests;
mod tokens;

pub use attention::{attention, rope};
pub use linear::{linear, linear_residual, lora_linear, patch_embed};
pub use norm::{layernorm, layernorm_film, rmsnorm};
pub use pointwise::{activation, film, residual, silu_mul};
pub use tokens::{concat_channels, concat_tokens, gather_rows, mean_tokens, slice_tokens};

use crate::dtype::DType;
use crate::ops::check::{self, Dims, Shape};
use crate::ops::{Act, AttnParams, HostWeight, Ops, RopeParams};
use anyhow::Result;
use std::sync::atomic::{AtomicUsize, Ordering};

/// A row-major f32 matrix on the host. Its buffer comes from and goes back to the backend's
/// [`pool`], so a step that makes the same tensors as the last one reuses their memory.
#[derive(Debug, PartialEq)]
pub struct CpuTensor {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

impl CpuTensor {
    pub fn new(data: Vec<f32>, rows: usize, cols: usize) -> Result<Self> {
        check::values(data.len(), rows, cols)?;
        Ok(CpuTensor { rows, cols, data })
    }

    pub fn zeros(rows: usize, cols: usize) -> Self {
        CpuTensor {
            rows,
            cols,
            data: pool::zeroed(rows * cols),
        }
    }

    /// A tensor whose values are unspecified, for an op that writes every one before it reads
    /// any (under test they are NaN, so one that does not shows up in its parity check).
    pub fn uninit(rows: usize, cols: usize) -> Self {
        CpuTensor {
            rows,
            cols,
            data: pool::uninit(rows * cols),
        }
    }

    /// The values, out of the pool's reach (the buffer is not recycled).
    pub fn into_data(mut self) -> Vec<f32> {
        std::mem::take(&mut self.data)
    }

    pub fn row(&self, r: usize) -> &[f32] {
        &self.data[r * self.cols..(r + 1) * self.cols]
    }
}

impl Clone for CpuTensor {
    fn clone(&self) -> Self {
        CpuTensor {
            rows: self.rows,
            cols: self.cols,
            data: pool::copied(&self.data),
        }
    }
}

impl Drop for CpuTensor {
    fn drop(&mut self) {
        pool::recycle(std::mem::take(&mut self.data));
    }
}

impl Dims for CpuTensor {
    fn dims(&self) -> Shape {
        (self.rows, self.cols)
    }
}

/// A weight matrix whose values are those of its stored dtype (`dtype`). When host memory
/// allows, a 16-bit weight is widened to f32 once, at upload, and kept so; otherwise it stays
/// packed (a 7B model in bf16 would not fit in host memory widened to f32) and kernels widen a
/// block of rows at a time. f32 weights are always kept as f32.
#[derive(Clone, Debug)]
pub struct CpuWeight {
    pub dtype: DType,
    pub rows: usize,
    pub cols: usize,
    data: WeightData,
}

#[derive(Clone, Debug)]
enum WeightData {
    /// The values widened to f32, row-major.
    Wide(Vec<f32>),
    /// Little-endian values of `dtype`, row-major.
    Packed(Vec<u8>),
}

impl Drop for CpuWeight {
    fn drop(&mut self) {
        // A trained matrix's weight is rebuilt after every optimiser step: its widened buffer
        // is the next one's.
        if let WeightData::Wide(v) = &mut self.data {
            pool::recycle(std::mem::take(v));
        }
    }
}

impl CpuWeight {
    /// The weight with its values widened to f32 (exact) when `widen`, else kept packed.
    pub fn new(w: &HostWeight<'_>, widen: bool) -> CpuWeight {
        let data = if widen || w.dtype == DType::F32 {
            WeightData::Wide(decode_par(w.dtype, &w.bytes, w.cols))
        } else {
            WeightData::Packed(w.bytes.to_vec())
        };
        CpuWeight {
            dtype: w.dtype,
            rows: w.rows,
            cols: w.cols,
            data,
        }
    }

    /// All values as f32, row-major, when the weight is kept widened.
    pub fn wide(&self) -> Option<&[f32]> {
        match &self.data {
            WeightData::Wide(v) => Some(v),
            WeightData::Packed(_) => None,
        }
    }

    /// Rows `[r0, r0 + out.len() / cols)` as f32, row-major, into `out`.
    pub fn rows_f32_into(&self, r0: usize, out: &mut [f32]) {
        let start = r0 * self.cols;
        match &self.data {
            WeightData::Wide(v) => out.copy_from_slice(&v[start..start + out.len()]),
            WeightData::Packed(_) if out.is_empty() => {}
            WeightData::Packed(b) => {
                let (c, rb) = (self.cols, self.dtype.row_bytes(self.cols));
                let bytes = &b[r0 * rb..(r0 + out.len() / c) * rb];
                par::for_rows2(out, c, bytes, rb, par::Cost::Light, |_, o, b| {
                    self.dtype.decode_rows_into(b, c, o)
                });
            }
        }
    }

    /// Rows `[r0, r0 + n)` widened to f32, row-major.
    pub fn rows_f32(&self, r0: usize, n: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; n * self.cols];
        self.rows_f32_into(r0, &mut out);
        out
    }
}

/// Rows of `cols` values of `dtype` decoded to f32, in parallel for large tensors.
fn decode_par(dtype: DType, bytes: &[u8], cols: usize) -> Vec<f32> {
    if cols == 0 {
        return Vec::new();
    }
    let rb = dtype.row_bytes(cols);
    // Every value is decoded below.
    let mut out = pool::uninit(bytes.len() / rb * cols);
    par::for_rows2(&mut out, cols, bytes, rb, par::Cost::Light, |_, o, b| {
        dtype.decode_rows_into(b, cols, o)
    });
    out
}

/// Bytes of host memory the backend may spend on widened copies of 16-bit weights: half of
/// what the kernel reports available when the backend is made (4 GiB where it does not say).
fn widen_budget() -> usize {
    crate::memory::available().map_or(4 << 30, |b| (b / 2) as usize)
}

impl Dims for CpuWeight {
    fn dims(&self) -> Shape {
        (self.rows, self.cols)
    }
}

/// The CPU backend: eager, every call computes at once.
pub struct CpuOps {
    profile: Option<profile::Profile>,
    /// Bytes still available for widening 16-bit weights at upload ([`widen_budget`]).
    widen_left: AtomicUsize,
}

impl Default for CpuOps {
    fn default() -> Self {
        Self::new()
    }
}

impl CpuOps {
    /// Profiled when `TACFILM_CPU_PROFILE` is set (see [`profile`]).
    pub fn new() -> Self {
        Self::with_profile(profile::enabled_by_env())
    }

    pub fn with_profile(on: bool) -> Self {
        CpuOps {
            profile: on.then(profile::Profile::default),
            widen_left: AtomicUsize::new(widen_budget()),
        }
    }

    /// At most `bytes` of widened copies of 16-bit weights; later ones stay packed.
    pub fn with_widen_budget(mut self, bytes: usize) -> Self {
        self.widen_left = AtomicUsize::new(bytes);
        self
    }

    /// Take `bytes` from the widening budget if that much is left.
    fn take_widen(&self, bytes: usize) -> bool {
        self.widen_left
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |left| {
                left.checked_sub(bytes)
            })
            .is_ok()
    }

    /// The per-op table (see [`profile::Profile::report`]) when profiling is on.
    pub fn profile_report(&self, steps: usize) -> Option<String> {
        self.profile.as_ref().map(|p| p.report(steps))
    }

    pub fn profile(&self) -> Option<&profile::Profile> {
        self.profile.as_ref()
    }

    fn prof(&self, op: &'static str) -> Option<profile::Guard<'_>> {
        self.profile.as_ref().map(|p| p.time(op))
    }
}

impl Ops for CpuOps {
    type Tensor = CpuTensor;
    type Weight = CpuWeight;

    fn describe(&self) -> String {
        format!("cpu: faer ({} threads)", par::threads())
    }

    fn upload(&self, data: &[f32], rows: usize, cols: usize) -> Result<CpuTensor> {
        let _t = self.prof("upload");
        CpuTensor::new(pool::copied(data), rows, cols)
    }

    fn download(&self, t: &CpuTensor) -> Result<Vec<f32>> {
        let _t = self.prof("download");
        Ok(par::copy(&t.data))
    }

    fn shape(&self, t: &CpuTensor) -> (usize, usize) {
        (t.rows, t.cols)
    }

    fn upload_weight(&self, w: &HostWeight<'_>) -> Result<CpuWeight> {
        let _t = self.prof("upload_weight");
        let wide = w.dtype == DType::F32 || self.take_widen(w.rows * w.cols * 4);
        Ok(CpuWeight::new(w, wide))
    }

    fn weight_shape(&self, w: &CpuWeight) -> (usize, usize) {
        (w.rows, w.cols)
    }
    fn weights_in_host_memory(&self) -> bool {
        true
    }

    fn linear(
        &self,
        x: &CpuTensor,
        w: &CpuWeight,
        b: Option<&CpuTensor>,
        act: Act,
    ) -> Result<CpuTensor> {
        let _t = self.prof("linear");
        linear(x, w, b, act)
    }

    fn linear_residual(
        &self,
        x: &CpuTensor,
        w: &CpuWeight,
        b: Option<&CpuTensor>,
        res: &CpuTensor,
        scale: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        let _t = self.prof("linear_residual");
        linear_residual(x, w, b, res, scale)
    }

    fn lora_linear(
        &self,
        x: &CpuTensor,
        w: &CpuWeight,
        b: Option<&CpuTensor>,
        a: &CpuWeight,
        bm: &CpuWeight,
        scale: f32,
    ) -> Result<CpuTensor> {
        let _t = self.prof("lora_linear");
        lora_linear(x, w, b, a, bm, scale)
    }

    fn patch_embed(
        &self,
        img: &CpuTensor,
        height: usize,
        width: usize,
        patch: usize,
        w: &CpuWeight,
        b: &CpuTensor,
    ) -> Result<CpuTensor> {
        let _t = self.prof("patch_embed");
        patch_embed(img, height, width, patch, w, b)
    }

    fn layernorm(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: &CpuTensor,
        eps: f32,
    ) -> Result<CpuTensor> {
        let _t = self.prof("layernorm");
        layernorm(x, w, b, eps)
    }

    fn layernorm_film(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: &CpuTensor,
        g: &CpuTensor,
        be: &CpuTensor,
        eps: f32,
    ) -> Result<CpuTensor> {
        let _t = self.prof("layernorm_film");
        layernorm_film(x, w, b, g, be, eps)
    }

    fn rmsnorm(&self, x: &CpuTensor, w: &CpuTensor, eps: f32) -> Result<CpuTensor> {
        let _t = self.prof("rmsnorm");
        rmsnorm(x, w, eps)
    }

    fn attention(
        &self,
        q: &CpuTensor,
        k: &CpuTensor,
        v: &CpuTensor,
        p: &AttnParams,
    ) -> Result<CpuTensor> {
        let _t = self.prof("attention");
        attention(q, k, v, p)
    }

    fn rope(&self, x: &CpuTensor, p: &RopeParams) -> Result<CpuTensor> {
        let _t = self.prof("rope");
        rope(x, p)
    }

    fn activation(&self, x: &CpuTensor, act: Act) -> Result<CpuTensor> {
        let _t = self.prof("activation");
        activation(x, act)
    }

    fn silu_mul(&self, gu: &CpuTensor) -> Result<CpuTensor> {
        let _t = self.prof("silu_mul");
        silu_mul(gu)
    }

    fn residual(&self, x: &CpuTensor, y: &CpuTensor, s: Option<&CpuTensor>) -> Result<CpuTensor> {
        let _t = self.prof("residual");
        residual(x, y, s)
    }

    fn film(&self, x: &CpuTensor, g: &CpuTensor, b: &CpuTensor) -> Result<CpuTensor> {
        let _t = self.prof("film");
        film(x, g, b)
    }

    fn mean_tokens(&self, x: &CpuTensor) -> Result<CpuTensor> {
        let _t = self.prof("mean_tokens");
        mean_tokens(x)
    }

    fn concat_tokens(&self, parts: &[&CpuTensor]) -> Result<CpuTensor> {
        let _t = self.prof("concat_tokens");
        concat_tokens(parts)
    }

    fn concat_channels(&self, parts: &[&CpuTensor]) -> Result<CpuTensor> {
        let _t = self.prof("concat_channels");
        concat_channels(parts)
    }

    fn reshape(&self, x: &CpuTensor, rows: usize, cols: usize) -> Result<CpuTensor> {
        let _t = self.prof("reshape");
        check::reshape(x.dims(), rows, cols)?;
        CpuTensor::new(par::copy(&x.data), rows, cols)
    }

    fn slice_tokens(&self, x: &CpuTensor, start: usize, len: usize) -> Result<CpuTensor> {
        let _t = self.prof("slice_tokens");
        slice_tokens(x, start, len)
    }

    fn gather_rows(&self, table: &CpuWeight, ids: &[u32]) -> Result<CpuTensor> {
        let _t = self.prof("gather_rows");
        gather_rows(table, ids)
    }
}
