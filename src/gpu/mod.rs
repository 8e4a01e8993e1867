//! The wgpu backend: `GpuOps`, the facade that the model and the kernel wrappers talk to, over
//! parts that each own one concern:
//! - `device`: adapter choice, the device opened with the adapter's own limits, error capture;
//! - `pool`: tensors and weights, buffers from a size-keyed pool (guarded ones in guard mode);
//! - `queue`: one open command encoder, the uniform parameter arena, submit, read-back, guard
//!   checks and the timestamp profiler;
//! - `pipelines`: pipeline compilation and the cache, shader overrides;
//! - `shader`: the embedded WGSL sources and their preprocessor; `params`: the kernels'
//!   parameter structs (checked against the shaders);
//! - `tune`: the per-adapter blocking of `linear`, run only by an explicit `GpuOps::autotune`
//!   (`GpuOps::new` does no timing and no disk I/O);
//! - `verify`: every kernel variant the runtime can pick, checked on the adapter by its own
//!   parity cases before its first use (in `autotune`), the verdict cached with the tuning;
//! - `kernels`: one thin wrapper per WGSL kernel, and `impl Ops for GpuOps`.
//!
//! Every op appends a dispatch to one open command encoder; nothing is submitted until a
//! result is read back (or an upload needs the queue), so a policy step is one submit. Kernel
//! parameters go into slots of one uniform arena written once per submit. Buffers come from a
//! size-keyed pool and go back to it when their tensor drops, so a steady-state step allocates
//! nothing; pipelines are compiled once per kernel and specialisation.

mod backward;
pub mod device;
pub mod kernels;
mod params;
mod pipelines;
mod pool;
mod queue;
pub mod shader;
pub mod tune;
pub mod verify;

pub use kernels::LinearKernel;
pub use kernels::{AttentionKernel, ATTENTION_TILED_ROWS};
pub(crate) use pipelines::Pipeline;
pub(crate) use pool::BindRef;
pub use pool::{GpuTensor, GpuWeight, WeightChunk, GUARD_BYTES, GUARD_WORD};
pub use queue::KernelTime;
pub use tune::{
    LinearTuning, RegKernel, RegShape, TiledShape, TuningSource, DIRECT_ROWS, REG_SHAPES,
    TILED_SHAPES,
};

use crate::ops::HostWeight;
use anyhow::{ensure, Result};
use device::{AdapterChoice, GpuDevice};
use pipelines::Pipelines;
use pool::BufferPool;
use queue::{Queue, PARAM_SLOT};
use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

#[derive(Clone, Debug)]
pub struct GpuOptions {
    pub adapter: AdapterChoice,
    /// `None`: every backend wgpu was built with (or `WGPU_BACKEND`).
    pub backends: Option<wgpu::Backends>,
    /// Per-kernel GPU timings from timestamp queries (adds a sync per submit).
    pub profile: bool,
    /// Guard bytes around, and NaN fill of, every output buffer (the parity suite's mode).
    pub guard: bool,
    /// Cap on one storage binding below the adapter's limit (to exercise weight splitting).
    pub max_binding: Option<u64>,
    /// Optional features to leave off, to exercise the fallback paths on an adapter that has them.
    pub disable_features: wgpu::Features,
    /// Keep wgpu's bounds checks in the shaders (slower; off by default because the parity
    /// suite, with guard bytes, is what guards the kernels).
    pub checked_shaders: bool,
    /// `linear`: `Some(true)` the barrier-free kernel for every M, `Some(false)` the tiled one
    /// (matrix-vector for M <= 8), `None` by adapter (barrier-free on CPU adapters, where it
    /// is 3-5× faster).
    pub linear_direct: Option<bool>,
    /// `attention`: `Some(true)` the barrier-free kernel (head dims that are multiples of 4),
    /// `Some(false)` the workgroup-tiled one, `None` by adapter as for `linear_direct`.
    pub attention_direct: Option<bool>,
    /// `attention`: `Some(true)` the query-block kernel (`attention_tiled.wgsl`) wherever its
    /// tiles fit workgroup memory, `Some(false)` never, `None` on hardware GPUs unless
    /// `attention_direct` names a kernel. `AttentionKernel::force` sets both.
    pub attention_tiled: Option<bool>,
    /// Its query rows per workgroup (one of `ATTENTION_TILED_ROWS`); `None` the most that fit.
    pub attention_tiled_rows: Option<u32>,
    /// Rows of Y per invocation in the barrier-free kernel (one of `DIRECT_ROWS`); `None`
    /// uses the per-adapter tuning (see `tune`).
    pub linear_direct_rows: Option<u32>,
    /// The tiled kernel's workgroup shape (one of `TILED_SHAPES`); `None` as above.
    pub linear_tiled: Option<TiledShape>,
    /// The register-tiled kernel (a shape of `REG_SHAPES`, f32 or f16 products) for M > 8 on
    /// GPUs (with `linear_direct: Some(false)` on CPU adapters too); `None` as above.
    pub linear_reg: Option<RegKernel>,
    /// Kernel variants never to run, by name or family (`linear_reg_f16`,
    /// `linear_tiled/16x8/bk=16`; see `verify`): from `TACFILM_DISABLE_KERNELS`, a
    /// comma-separated list.
    pub disable_kernels: Vec<String>,
    /// Let `GpuOps::autotune` read the cached blockings or measure them at the first run on an
    /// adapter (`tune`); off in guard mode and with `TACFILM_AUTOTUNE=0`, which use the
    /// defaults. `GpuOps::new` never tunes; `crate::kernel_check::tuned` is `new` then `autotune`.
    pub autotune: bool,
}

impl Default for GpuOptions {
    fn default() -> Self {
        GpuOptions {
            adapter: AdapterChoice::Auto,
            backends: None,
            profile: false,
            guard: false,
            max_binding: None,
            disable_features: wgpu::Features::empty(),
            checked_shaders: std::env::var("TACFILM_SHADER_CHECKS").is_ok_and(|v| v == "1"),
            linear_direct: None,
            attention_direct: None,
            attention_tiled: None,
            attention_tiled_rows: None,
            linear_direct_rows: None,
            linear_tiled: None,
            linear_reg: None,
            disable_kernels: verify::disabled_from_env(),
            autotune: std::env::var("TACFILM_AUTOTUNE").map_or(true, |v| v != "0"),
        }
    }
}

/// Memory and activity counters, for benches and for checking the hot path stays clean.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct GpuStats {
    pub pool_bytes: u64,
    pub pool_peak_bytes: u64,
    pub weight_bytes: u64,
    pub buffers_created: u64,
    pub pipelines_created: u64,
    pub dispatches: u64,
    pub submits: u64,
}

pub struct GpuOps {
    dev: GpuDevice,
    linear_direct: Option<bool>,
    attention_direct: Option<bool>,
    attention_tiled: Option<bool>,
    attention_tiled_rows: Option<u32>,
    tuning: tune::TuningState,
    verify: verify::VerifyState,
    buffers: BufferPool,
    queue: Queue,
    pipelines: Pipelines,
    pub(crate) rope_tables: RefCell<HashMap<(u32, usize), (GpuTensor, GpuTensor, usize)>>,
}

impl GpuOps {
    /// Open the adapter the options choose. No tuning happens here (see `autotune`).
    pub fn new(opts: &GpuOptions) -> Result<GpuOps> {
        let adapter = device::select(&opts.adapter, opts.backends)?;
        Self::with_adapter(adapter, opts)
    }

    pub fn with_adapter(adapter: wgpu::Adapter, opts: &GpuOptions) -> Result<GpuOps> {
        let mut disabled = opts.disable_features;
        if !opts.profile {
            disabled |= wgpu::Features::TIMESTAMP_QUERY;
        }
        let dev = GpuDevice::open(adapter, disabled)?;
        let limit = dev
            .limits
            .max_storage_buffer_binding_size
            .min(dev.limits.max_buffer_size);
        let max_binding = opts.max_binding.map_or(limit, |m| m.min(limit)) & !3;
        Ok(GpuOps {
            linear_direct: opts.linear_direct,
            attention_direct: opts.attention_direct,
            attention_tiled: opts.attention_tiled,
            attention_tiled_rows: opts.attention_tiled_rows,
            tuning: tune::TuningState::new(opts),
            verify: verify::VerifyState::new(opts),
            buffers: BufferPool::new(&dev, opts.guard, max_binding),
            queue: Queue::new(&dev, opts.profile),
            pipelines: Pipelines::new(opts.checked_shaders),
            rope_tables: RefCell::default(),
            dev,
        })
    }

    pub fn info(&self) -> &wgpu::AdapterInfo {
        &self.dev.info
    }

    pub fn report(&self) -> device::AdapterReport {
        device::report_parts(&self.dev.info, self.dev.features, &self.dev.limits)
    }

    pub fn features(&self) -> wgpu::Features {
        self.dev.features
    }

    pub fn limits(&self) -> &wgpu::Limits {
        &self.dev.limits
    }

    pub fn has(&self, f: wgpu::Features) -> bool {
        self.dev.features.contains(f)
    }

    pub fn max_binding(&self) -> u64 {
        self.buffers.max_binding()
    }

    pub fn is_software(&self) -> bool {
        device::is_software(&self.dev.info)
    }

    /// Whether `attention` uses the barrier-free kernel (where the head dim allows): as the
    /// options say, unless `verify` forces a kernel or has disabled this one.
    pub fn attention_direct(&self) -> bool {
        if let Some(k) = self.verify.forced_attention() {
            return k == AttentionKernel::Direct;
        }
        self.attention_direct.unwrap_or_else(|| self.is_software())
            && self.kernel_enabled(&AttentionKernel::Direct.name())
    }

    /// Whether `attention` uses the query-block kernel (where its tiles fit workgroup memory).
    pub fn attention_tiled(&self) -> bool {
        if let Some(k) = self.verify.forced_attention() {
            return matches!(k, AttentionKernel::Tiled { .. });
        }
        self.attention_tiled
            .unwrap_or_else(|| self.attention_direct.is_none() && !self.is_software())
            && ATTENTION_TILED_ROWS
                .iter()
                .any(|&rows| self.kernel_enabled(&AttentionKernel::Tiled { rows }.name()))
    }

    /// The query-block kernel's rows per workgroup when forced (`GpuOptions`, `verify`); else
    /// the first enabled blocking when `verify` has disabled another.
    pub fn attention_tiled_rows(&self) -> Option<u32> {
        if let Some(AttentionKernel::Tiled { rows }) = self.verify.forced_attention() {
            return Some(rows);
        }
        let enabled = |rows: u32| self.kernel_enabled(&AttentionKernel::Tiled { rows }.name());
        match self.attention_tiled_rows {
            Some(rows) if enabled(rows) => Some(rows),
            _ if ATTENTION_TILED_ROWS.iter().all(|&r| enabled(r)) => self.attention_tiled_rows,
            _ => ATTENTION_TILED_ROWS.into_iter().find(|&r| enabled(r)),
        }
    }

    /// The `attention` kernel a call at head dim `head_dim` runs, for column views whose
    /// strides and offsets are multiples of 4 (otherwise `Direct` runs as `RowPerThread`).
    pub fn attention_kernel(&self, head_dim: usize) -> AttentionKernel {
        kernels::choose_attention(self, head_dim, head_dim % 4 == 0)
    }

    /// The `linear` variant `verify` has forced for the cases it runs, if any.
    pub(crate) fn forced_linear(&self) -> Option<LinearKernel> {
        self.verify.forced_linear()
    }

    /// Whether the kernel variant `name` may run: neither disabled by name or family
    /// (`GpuOptions::disable_kernels`) nor failed its check on this adapter (`verify`).
    pub fn kernel_enabled(&self, name: &str) -> bool {
        self.verify.enabled(name)
    }

    /// Whether `linear` uses the barrier-free kernel.
    pub fn linear_direct(&self) -> bool {
        self.linear_direct.unwrap_or_else(|| self.is_software())
    }

    /// The subgroup size when the adapter has subgroups of one fixed size (lavapipe 8 with
    /// 256-bit vectors, NVIDIA 32), so that a workgroup of that size is exactly one subgroup.
    pub fn fixed_subgroup_size(&self) -> Option<u32> {
        let (lo, hi) = (
            self.dev.info.subgroup_min_size,
            self.dev.info.subgroup_max_size,
        );
        (self.has(wgpu::Features::SUBGROUP) && lo == hi && (4..=128).contains(&lo)).then_some(lo)
    }

    /// Rows of Y per invocation of the barrier-free `linear` kernel.
    pub fn linear_direct_rows(&self) -> u32 {
        self.tuning().direct_rows
    }

    /// The blockings `linear` uses now, and where they came from.
    pub fn tuning(&self) -> LinearTuning {
        self.tuning.get()
    }

    pub fn tuning_source(&self) -> TuningSource {
        self.tuning.source()
    }

    /// Switch blockings (the tuner, benches). Only `DIRECT_ROWS` / `TILED_SHAPES` values are
    /// parity-checked.
    pub fn set_tuning(&self, t: LinearTuning) {
        self.tuning.set(t);
    }

    pub fn stats(&self) -> GpuStats {
        let pool = self.buffers.stats();
        let (dispatches, submits) = self.queue.counts();
        GpuStats {
            pool_bytes: pool.held,
            pool_peak_bytes: pool.peak,
            weight_bytes: pool.weight_bytes,
            buffers_created: pool.created,
            pipelines_created: self.pipelines.created(),
            dispatches,
            submits,
        }
    }

    /// Per-kernel GPU time since the last call, slowest first (needs `profile` and
    /// TIMESTAMP_QUERY; empty otherwise).
    pub fn take_kernel_times(&self) -> Vec<KernelTime> {
        self.queue.take_kernel_times()
    }

    pub fn profiling(&self) -> bool {
        self.queue.profiling()
    }

    /// Replace a shader's source (a kernel or `common/...` snippet) for pipelines compiled from
    /// now on. The parity suite uses it to check that a broken kernel is caught.
    pub fn override_shader(&self, name: &str, source: String) {
        self.pipelines.override_shader(name, source);
    }

    /// A shader's source as pipelines are compiled from it now (overrides included).
    pub fn shader_source(&self, name: &str) -> Result<String> {
        self.pipelines.source_of(name)
    }

    // ---- buffers (`pool`) -------------------------------------------------------------------

    /// A fresh output tensor. In guard mode it is bracketed by guard regions and pre-filled
    /// with a NaN pattern.
    pub(crate) fn alloc(&self, rows: usize, cols: usize) -> Result<GpuTensor> {
        self.buffers.alloc(&self.dev, rows, cols, false)
    }

    /// Drop every pooled buffer not in use (after loading, or between model sizes) and start
    /// the peak count afresh.
    pub fn trim_pool(&self) {
        self.buffers.trim();
    }

    pub(crate) fn dummy(&self) -> BindRef<'_> {
        self.buffers.dummy()
    }

    pub(crate) fn upload_bytes(&self, bytes: &[u8], rows: usize, cols: usize) -> Result<GpuTensor> {
        // A buffer the unsubmitted batch never touched (see `pool::Pool`), so no submit is
        // needed.
        let t = self.buffers.alloc(&self.dev, rows, cols, true)?;
        self.dev
            .queue
            .write_buffer(&t.buf.buffer, t.buf.offset, bytes);
        Ok(t)
    }

    pub(crate) fn upload_weight_impl(&self, w: &HostWeight<'_>) -> Result<GpuWeight> {
        self.buffers.upload_weight(&self.dev, w)
    }

    // ---- pipelines and dispatch (`pipelines`, `queue`) ----------------------------------------

    pub(crate) fn pipeline(
        &self,
        kernel: &'static str,
        defines: &[(&str, String)],
        writes: &[bool],
    ) -> Result<Rc<Pipeline>> {
        self.pipelines.get(&self.dev, kernel, defines, writes)
    }

    /// Append one dispatch to the open encoder.
    pub(crate) fn dispatch(
        &self,
        kernel: &'static str,
        defines: &[(&str, String)],
        params: &[u8],
        binds: &[BindRef<'_>],
        groups: [u32; 3],
    ) -> Result<()> {
        ensure!(
            params.len() as u64 <= PARAM_SLOT,
            "{kernel}: params exceed one slot"
        );
        let max = self.dev.limits.max_compute_workgroups_per_dimension;
        ensure!(
            groups.iter().all(|&g| g <= max),
            "{kernel}: dispatch {groups:?} exceeds {max} workgroups per dimension"
        );
        if groups.contains(&0) {
            return Ok(());
        }
        let writes: Vec<bool> = binds.iter().map(|b| b.write).collect();
        let pipeline = self.pipeline(kernel, defines, &writes)?;
        self.queue.dispatch(
            &self.dev,
            &self.buffers,
            kernel,
            &pipeline,
            params,
            binds,
            groups,
        )
    }

    /// Submit everything recorded so far. Returns any error wgpu reported meanwhile.
    pub fn flush(&self) -> Result<()> {
        self.queue.flush(&self.dev, &self.buffers)
    }

    /// Wait for all submitted work (for timing).
    pub fn sync(&self) -> Result<()> {
        self.queue.sync(&self.dev, &self.buffers)
    }

    /// Copy `size` bytes at `offset` of `src` back to the host.
    pub(crate) fn read_buffer(
        &self,
        src: &wgpu::Buffer,
        offset: u64,
        size: u64,
    ) -> Result<Vec<u8>> {
        self.queue
            .read_buffer(&self.dev, &self.buffers, src, offset, size)
    }

    /// Guard-mode check: the regions before and after the tensor's data are untouched.
    pub fn check_guards(&self, t: &GpuTensor) -> Result<()> {
        self.queue.check_guards(&self.dev, &self.buffers, t)
    }
}

/// Workgroup counts for `n` groups laid out in 2D under the 65535-per-dimension limit
/// (shaders recover the index with `flat_group`).
pub(crate) fn grid(n: u64) -> [u32; 3] {
    const MAX: u64 = 65535;
    if n <= MAX {
        [n as u32, 1, 1]
    } else {
        [MAX as u32, n.div_ceil(MAX) as u32, 1]
    }
}
