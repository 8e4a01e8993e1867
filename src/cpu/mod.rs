//! The CPU reference backend. Matrix products go through faer; everything else is plain Rust
//! written to be obviously the math in `model.md`. Each `pub fn` here is the reference for the
//! [`Ops`] method of the same name, and checks its shapes with [`crate::ops::check`] as the GPU
//! backend does.

pub mod backward;
mod attention;
mod linear;
mod norm;
mod pointwise;
pub mod profile;
mod tokens;

pub use attention::{attention, rope};
pub use linear::{linear, lora_linear, patch_embed};
pub use norm::{layernorm, layernorm_film, rmsnorm};
pub use pointwise::{activation, film, residual, silu_mul};
pub use tokens::{concat_channels, concat_tokens, gather_rows, mean_tokens, slice_tokens};

use crate::dtype::DType;
use crate::ops::check::{self, Dims, Shape};
use crate::ops::{Act, AttnParams, HostWeight, Ops, RopeParams};
use anyhow::Result;

/// A row-major f32 matrix on the host.
#[derive(Clone, Debug, PartialEq)]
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
            data: vec![0.0; rows * cols],
        }
    }

    pub fn row(&self, r: usize) -> &[f32] {
        &self.data[r * self.cols..(r + 1) * self.cols]
    }
}

impl Dims for CpuTensor {
    fn dims(&self) -> Shape {
        (self.rows, self.cols)
    }
}

/// A weight matrix in its stored dtype. Kept packed (a 7B model in bf16 would not fit in host
/// memory widened to f32); kernels widen a block of rows at a time.
#[derive(Clone, Debug)]
pub struct CpuWeight {
    pub dtype: DType,
    pub rows: usize,
    pub cols: usize,
    pub bytes: Vec<u8>,
}

impl CpuWeight {
    /// Rows `[r0, r0 + n)` widened to f32, row-major.
    pub fn rows_f32(&self, r0: usize, n: usize) -> Vec<f32> {
        let es = self.dtype.size_bytes();
        let start = r0 * self.cols * es;
        self.dtype
            .decode(&self.bytes[start..start + n * self.cols * es])
    }
}

impl Dims for CpuWeight {
    fn dims(&self) -> Shape {
        (self.rows, self.cols)
    }
}

/// The CPU backend: eager, every call computes at once.
pub struct CpuOps {
    profile: Option<profile::Profile>,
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
        }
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
        format!("cpu: faer ({} threads)", rayon_threads())
    }

    fn upload(&self, data: &[f32], rows: usize, cols: usize) -> Result<CpuTensor> {
        let _t = self.prof("upload");
        CpuTensor::new(data.to_vec(), rows, cols)
    }

    fn download(&self, t: &CpuTensor) -> Result<Vec<f32>> {
        let _t = self.prof("download");
        Ok(t.data.clone())
    }

    fn shape(&self, t: &CpuTensor) -> (usize, usize) {
        (t.rows, t.cols)
    }

    fn upload_weight(&self, w: &HostWeight<'_>) -> Result<CpuWeight> {
        let _t = self.prof("upload_weight");
        Ok(CpuWeight {
            dtype: w.dtype,
            rows: w.rows,
            cols: w.cols,
            bytes: w.bytes.to_vec(),
        })
    }

    fn weight_shape(&self, w: &CpuWeight) -> (usize, usize) {
        (w.rows, w.cols)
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
        CpuTensor::new(x.data.clone(), rows, cols)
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

fn rayon_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
