//! The wgpu backend: device layer, buffer and pipeline pools, batching, timings.
//!
//! Every op appends a dispatch to one open command encoder; nothing is submitted until a
//! result is read back (or an upload needs the queue), so a policy step is one submit. Kernel
//! parameters go into slots of one uniform arena written once per submit. Buffers come from a
//! size-keyed pool and go back to it when their tensor drops, so a steady-state step allocates
//! nothing; pipelines are compiled once per kernel and specialisation.

pub mod device;
pub mod kernels;
mod params;
pub mod shader;
pub mod tune;

pub use tune::{LinearTuning, TiledShape, TuningSource, DIRECT_ROWS, TILED_SHAPES};

use crate::dtype::DType;
use crate::ops::HostWeight;
use anyhow::{anyhow, bail, ensure, Context, Result};
use device::{AdapterChoice, GpuDevice};
use std::cell::{Cell, RefCell};
use std::collections::{BTreeMap, HashMap};
use std::rc::{Rc, Weak};

/// Bytes per parameter slot: the largest `min_uniform_buffer_offset_alignment` allowed.
const PARAM_SLOT: u64 = 256;
/// Dispatches per submit before the arena wraps (a submit is forced then).
const PARAM_SLOTS: u64 = 4096;
/// Timestamp pairs per submit when profiling.
const QUERY_PAIRS: u32 = 2048;
/// Guard region before and after every output in guard mode.
pub const GUARD_BYTES: u64 = 256;
/// Fill pattern of guard regions and of fresh outputs in guard mode: a quiet NaN, so an output
/// element a kernel forgot to write fails the finiteness check.
pub const GUARD_WORD: u32 = 0x7FC5_A5A5;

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
    /// Rows of Y per invocation in the barrier-free kernel (one of `DIRECT_ROWS`); `None`
    /// uses the per-adapter tuning (see `tune`).
    pub linear_direct_rows: Option<u32>,
    /// The tiled kernel's workgroup shape (one of `TILED_SHAPES`); `None` as above.
    pub linear_tiled: Option<TiledShape>,
    /// Measure the blockings at the first run on an adapter and cache them (`tune`); off in
    /// guard mode and with `TACFILM_AUTOTUNE=0`, which use the defaults.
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
            linear_direct_rows: None,
            linear_tiled: None,
            autotune: std::env::var("TACFILM_AUTOTUNE").map_or(true, |v| v != "0"),
        }
    }
}

/// A device-resident f32 matrix. Cloning shares the buffer (tensors are never written after the
/// op that made them).
#[derive(Clone)]
pub struct GpuTensor {
    buf: Rc<Buf>,
    pub rows: usize,
    pub cols: usize,
}

struct Buf {
    buffer: wgpu::Buffer,
    /// Where the data starts (GUARD_BYTES in guard mode).
    offset: u64,
    /// Data bytes.
    bytes: u64,
    /// Whole buffer size (the pool key).
    cap: u64,
    pool: Option<Weak<RefCell<Pool>>>,
}

impl Drop for Buf {
    fn drop(&mut self) {
        if let Some(pool) = self.pool.as_ref().and_then(Weak::upgrade) {
            pool.borrow_mut().release(self.cap, self.buffer.clone());
        }
    }
}

impl GpuTensor {
    pub fn bytes(&self) -> u64 {
        self.buf.bytes
    }
}

/// One binding-sized piece of a weight: rows `[row0, row0 + rows)`.
pub struct WeightChunk {
    pub buffer: wgpu::Buffer,
    pub row0: usize,
    pub rows: usize,
    pub bytes: u64,
}

/// A weight matrix in its stored dtype, split by rows into chunks that each fit one storage
/// binding (`max_storage_buffer_binding_size`).
pub struct GpuWeight {
    pub dtype: DType,
    pub rows: usize,
    pub cols: usize,
    pub chunks: Vec<WeightChunk>,
    /// Keeps the device's weight-byte count right when the weight is dropped.
    _account: WeightAccount,
}

struct WeightAccount {
    total: Rc<Cell<u64>>,
    bytes: u64,
}

impl Drop for WeightAccount {
    fn drop(&mut self) {
        self.total.set(self.total.get().saturating_sub(self.bytes));
    }
}

/// The stamp of a buffer released while no command was pending.
const CLEAN: u64 = u64::MAX;

/// Free buffers by size, each stamped with the batch (submit) in which it was last released.
///
/// Any free buffer can take a dispatch's output: the GPU runs a batch's commands in order.
/// An upload is different: a queue write lands before *all* of the next submit's commands, so
/// its buffer must not be one that the still-unsubmitted batch touched; only buffers released
/// in an earlier batch qualify. That keeps uploads from forcing a submit.
#[derive(Default)]
struct Pool {
    free: HashMap<u64, Vec<(wgpu::Buffer, u64)>>,
    /// The batch being recorded (incremented by every submit).
    batch: u64,
    /// Whether the current batch has recorded any command yet: a buffer released while
    /// nothing is pending is untouched by it.
    recording: bool,
    /// Bytes held by buffers the pool created (in use or free).
    held: u64,
    peak: u64,
    created: u64,
}

impl Pool {
    fn release(&mut self, cap: u64, buffer: wgpu::Buffer) {
        // Released with nothing pending: usable by an upload right away (stamp 0 < batch is
        // not enough on the very first batch, hence the explicit "clean" value).
        let stamp = if self.recording { self.batch } else { CLEAN };
        self.free.entry(cap).or_default().push((buffer, stamp));
    }

    fn take(&mut self, cap: u64, for_upload: bool) -> Option<wgpu::Buffer> {
        let list = self.free.get_mut(&cap)?;
        let batch = self.batch;
        let i = if for_upload {
            list.iter()
                .position(|(_, stamp)| *stamp == CLEAN || *stamp < batch)?
        } else {
            list.len().checked_sub(1)?
        };
        Some(list.swap_remove(i).0)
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

pub(crate) struct Pipeline {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

#[derive(Default)]
struct Batch {
    encoder: Option<wgpu::CommandEncoder>,
    params: Vec<u8>,
    slots: u64,
    /// Kernel name per timestamp pair.
    queries: Vec<&'static str>,
}

struct Profiler {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    period_ns: f64,
}

/// Per-kernel GPU time accumulated from timestamp queries.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct KernelTime {
    pub name: String,
    pub calls: u64,
    pub total_ms: f64,
}

/// A buffer range bound to a kernel; `write` selects a read-write storage binding.
pub(crate) struct BindRef<'a> {
    pub buffer: &'a wgpu::Buffer,
    pub offset: u64,
    pub size: u64,
    pub write: bool,
}

impl GpuTensor {
    pub(crate) fn read(&self) -> BindRef<'_> {
        // In guard mode the trailing guard region is part of the binding: drivers with robust
        // buffer access silently drop stores past a binding's end, which would hide an overrun
        // from the guard check; inside the binding it lands in the guard and is reported.
        let size = if self.buf.offset > 0 {
            self.buf.cap - self.buf.offset
        } else {
            self.buf.bytes
        };
        BindRef {
            buffer: &self.buf.buffer,
            offset: self.buf.offset,
            size,
            write: false,
        }
    }
    pub(crate) fn write(&self) -> BindRef<'_> {
        BindRef {
            write: true,
            ..self.read()
        }
    }
}

impl WeightChunk {
    pub(crate) fn read(&self) -> BindRef<'_> {
        BindRef {
            buffer: &self.buffer,
            offset: 0,
            size: self.bytes,
            write: false,
        }
    }
}

pub struct GpuOps {
    dev: GpuDevice,
    linear_direct: Option<bool>,
    attention_direct: Option<bool>,
    tuning: Cell<LinearTuning>,
    tuning_source: RefCell<TuningSource>,
    guard: bool,
    checked_shaders: bool,
    max_binding: u64,
    pipelines: RefCell<HashMap<String, Rc<Pipeline>>>,
    pool: Rc<RefCell<Pool>>,
    staging: RefCell<HashMap<u64, Vec<wgpu::Buffer>>>,
    batch: RefCell<Batch>,
    params_buf: wgpu::Buffer,
    /// Bound where a kernel declares an optional input that this call does not use.
    dummy: wgpu::Buffer,
    profiler: Option<Profiler>,
    times: RefCell<BTreeMap<&'static str, (u64, f64)>>,
    overrides: RefCell<HashMap<String, String>>,
    pub(crate) rope_tables: RefCell<HashMap<(u32, usize), (GpuTensor, GpuTensor, usize)>>,
    stats: RefCell<GpuStats>,
    weight_bytes: Rc<Cell<u64>>,
}

impl GpuOps {
    pub fn new(opts: &GpuOptions) -> Result<GpuOps> {
        let adapter = device::select(&opts.adapter, opts.backends)?;
        Self::with_adapter(adapter, opts)
    }

    /// Tuning first (cached or measured), then whatever the options fix explicitly.
    fn apply_tuning_options(&self, opts: &GpuOptions) {
        if opts.autotune && !opts.guard {
            match tune::load_or_measure(self, None) {
                Ok((t, source)) => {
                    self.tuning.set(t);
                    *self.tuning_source.borrow_mut() = source;
                }
                Err(e) => eprintln!("warning: linear tuning failed, using defaults: {e:#}"),
            }
        }
        let mut t = self.tuning.get();
        if let Some(r) = opts.linear_direct_rows {
            t.direct_rows = r;
        }
        if let Some(s) = opts.linear_tiled {
            t.tiled = s;
        }
        if opts.linear_direct_rows.is_some() || opts.linear_tiled.is_some() {
            self.tuning.set(t);
            *self.tuning_source.borrow_mut() = TuningSource::Options;
        }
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
        let params_buf = dev.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("kernel params"),
            size: PARAM_SLOT * PARAM_SLOTS,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let dummy = dev.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("unused binding"),
            size: 256,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let profiler = if opts.profile && dev.features.contains(wgpu::Features::TIMESTAMP_QUERY) {
            let n = 2 * QUERY_PAIRS;
            Some(Profiler {
                set: dev.device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("kernel timestamps"),
                    ty: wgpu::QueryType::Timestamp,
                    count: n,
                }),
                resolve: dev.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("timestamp resolve"),
                    size: 8 * n as u64,
                    usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                }),
                readback: dev.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("timestamp readback"),
                    size: 8 * n as u64,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }),
                period_ns: dev.queue.get_timestamp_period() as f64,
            })
        } else {
            None
        };
        let ops = GpuOps {
            dev,
            linear_direct: opts.linear_direct,
            attention_direct: opts.attention_direct,
            tuning: Cell::new(LinearTuning::default()),
            tuning_source: RefCell::new(TuningSource::Default),
            guard: opts.guard,
            checked_shaders: opts.checked_shaders,
            max_binding,
            pipelines: RefCell::default(),
            pool: Rc::default(),
            staging: RefCell::default(),
            batch: RefCell::new(Batch {
                params: vec![0; (PARAM_SLOT * PARAM_SLOTS) as usize],
                ..Default::default()
            }),
            params_buf,
            dummy,
            profiler,
            times: RefCell::default(),
            overrides: RefCell::default(),
            rope_tables: RefCell::default(),
            stats: RefCell::default(),
            weight_bytes: Rc::new(Cell::new(0)),
        };
        ops.apply_tuning_options(opts);
        Ok(ops)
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

    pub fn has(&self, f: wgpu::Features) -> bool {
        self.dev.features.contains(f)
    }

    pub fn max_binding(&self) -> u64 {
        self.max_binding
    }

    pub fn is_software(&self) -> bool {
        device::is_software(&self.dev.info)
    }

    /// Whether `attention` uses the barrier-free kernel (where the head dim allows).
    pub fn attention_direct(&self) -> bool {
        self.attention_direct.unwrap_or_else(|| self.is_software())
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
        self.tuning.get().direct_rows
    }

    /// The blockings `linear` uses now, and where they came from.
    pub fn tuning(&self) -> LinearTuning {
        self.tuning.get()
    }

    pub fn tuning_source(&self) -> TuningSource {
        self.tuning_source.borrow().clone()
    }

    /// Switch blockings (the tuner, benches). Only `DIRECT_ROWS` / `TILED_SHAPES` values are
    /// parity-checked.
    pub fn set_tuning(&self, t: LinearTuning) {
        self.tuning.set(t);
    }

    pub fn stats(&self) -> GpuStats {
        let pool = self.pool.borrow();
        GpuStats {
            pool_bytes: pool.held,
            pool_peak_bytes: pool.peak,
            weight_bytes: self.weight_bytes.get(),
            buffers_created: pool.created,
            ..self.stats.borrow().clone()
        }
    }

    /// Per-kernel GPU time since the last call, slowest first (needs `profile` and
    /// TIMESTAMP_QUERY; empty otherwise).
    pub fn take_kernel_times(&self) -> Vec<KernelTime> {
        let mut v: Vec<KernelTime> = std::mem::take(&mut *self.times.borrow_mut())
            .into_iter()
            .map(|(name, (calls, ns))| KernelTime {
                name: name.to_string(),
                calls,
                total_ms: ns / 1e6,
            })
            .collect();
        v.sort_by(|a, b| b.total_ms.total_cmp(&a.total_ms));
        v
    }

    pub fn profiling(&self) -> bool {
        self.profiler.is_some()
    }

    /// Replace a shader's source (a kernel or `common/...` snippet) for pipelines compiled from
    /// now on. The parity suite uses it to check that a broken kernel is caught.
    pub fn override_shader(&self, name: &str, source: String) {
        self.overrides.borrow_mut().insert(name.to_string(), source);
        self.pipelines.borrow_mut().clear();
    }

    // ---- buffers ---------------------------------------------------------------------------

    /// A fresh output tensor. In guard mode it is bracketed by guard regions and pre-filled
    /// with a NaN pattern.
    pub(crate) fn alloc(&self, rows: usize, cols: usize) -> Result<GpuTensor> {
        self.alloc_for(rows, cols, false)
    }

    fn alloc_for(&self, rows: usize, cols: usize, for_upload: bool) -> Result<GpuTensor> {
        let bytes = (rows * cols * 4) as u64;
        ensure!(bytes > 0, "empty tensor [{rows}, {cols}]");
        ensure!(
            bytes <= self.max_binding,
            "tensor [{rows}, {cols}] is {bytes} bytes, over this adapter's storage binding limit of {}",
            self.max_binding
        );
        let usage = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST;
        if self.guard {
            let cap = GUARD_BYTES + bytes.next_multiple_of(4) + GUARD_BYTES;
            let buffer = self.dev.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("guarded tensor"),
                size: cap,
                usage,
                mapped_at_creation: true,
            });
            {
                let mut view = buffer
                    .slice(..)
                    .get_mapped_range_mut()
                    .map_err(|e| anyhow!("mapping a new buffer: {e:?}"))?;
                let fill: Vec<u32> = vec![GUARD_WORD; (cap / 4) as usize];
                view.copy_from_slice(bytemuck::cast_slice(&fill));
            }
            buffer.unmap();
            let buf = Buf {
                buffer,
                offset: GUARD_BYTES,
                bytes,
                cap,
                pool: None,
            };
            return Ok(GpuTensor {
                buf: Rc::new(buf),
                rows,
                cols,
            });
        }
        let cap = bytes.next_multiple_of(256);
        let mut pool = self.pool.borrow_mut();
        let buffer = match pool.take(cap, for_upload) {
            Some(b) => b,
            None => {
                pool.created += 1;
                pool.held += cap;
                pool.peak = pool.peak.max(pool.held);
                self.dev.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("tensor"),
                    size: cap,
                    usage,
                    mapped_at_creation: false,
                })
            }
        };
        let buf = Buf {
            buffer,
            offset: 0,
            bytes,
            cap,
            pool: Some(Rc::downgrade(&self.pool)),
        };
        Ok(GpuTensor {
            buf: Rc::new(buf),
            rows,
            cols,
        })
    }

    /// Drop every pooled buffer not in use (after loading, or between model sizes) and start
    /// the peak count afresh.
    pub fn trim_pool(&self) {
        let mut pool = self.pool.borrow_mut();
        let freed: u64 = pool.free.iter().map(|(cap, v)| cap * v.len() as u64).sum();
        // (Stamps no longer matter for dropped buffers.)
        pool.free.clear();
        pool.held -= freed;
        pool.peak = pool.held;
    }

    pub(crate) fn dummy(&self) -> BindRef<'_> {
        BindRef {
            buffer: &self.dummy,
            offset: 0,
            size: 256,
            write: false,
        }
    }

    pub(crate) fn upload_bytes(&self, bytes: &[u8], rows: usize, cols: usize) -> Result<GpuTensor> {
        // A buffer the unsubmitted batch never touched (see `Pool`), so no submit is needed.
        let t = self.alloc_for(rows, cols, true)?;
        self.dev
            .queue
            .write_buffer(&t.buf.buffer, t.buf.offset, bytes);
        Ok(t)
    }

    pub(crate) fn upload_weight_impl(&self, w: &HostWeight<'_>) -> Result<GpuWeight> {
        ensure!(
            w.rows > 0 && w.cols > 0,
            "empty weight [{}, {}]",
            w.rows,
            w.cols
        );
        let es = w.dtype.size_bytes() as u64;
        let row_bytes = w.cols as u64 * es;
        // Rows per chunk: as many as fit one binding; an even count keeps 16-bit chunks word
        // aligned (chunks are separate buffers, so only the start of each matters).
        let mut per_chunk = (self.max_binding / row_bytes) as usize;
        if es == 2 && per_chunk > 1 && (per_chunk * w.cols) % 2 == 1 {
            per_chunk -= 1;
        }
        ensure!(
            per_chunk > 0,
            "one row of weight [{}, {}] {} ({row_bytes} bytes) exceeds the storage binding limit {}",
            w.rows,
            w.cols,
            w.dtype,
            self.max_binding
        );
        let mut chunks = Vec::new();
        let mut total = 0;
        let mut row0 = 0;
        while row0 < w.rows {
            let rows = per_chunk.min(w.rows - row0);
            let start = (row0 as u64 * row_bytes) as usize;
            let data = &w.bytes[start..start + (rows as u64 * row_bytes) as usize];
            let size = (data.len() as u64).next_multiple_of(4);
            let buffer = self.dev.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("weight"),
                size,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: true,
            });
            {
                let mut view = buffer
                    .slice(..)
                    .get_mapped_range_mut()
                    .map_err(|e| anyhow!("mapping a new weight buffer: {e:?}"))?;
                view.slice(..data.len()).copy_from_slice(data);
            }
            buffer.unmap();
            total += size;
            chunks.push(WeightChunk {
                buffer,
                row0,
                rows,
                bytes: size,
            });
            row0 += rows;
        }
        self.weight_bytes.set(self.weight_bytes.get() + total);
        let account = WeightAccount {
            total: self.weight_bytes.clone(),
            bytes: total,
        };
        Ok(GpuWeight {
            dtype: w.dtype,
            rows: w.rows,
            cols: w.cols,
            chunks,
            _account: account,
        })
    }

    // ---- pipelines and dispatch -----------------------------------------------------------

    fn source_of(&self, name: &str) -> Result<String> {
        if let Some(s) = self.overrides.borrow().get(name) {
            return Ok(s.clone());
        }
        shader::source(name)
            .map(str::to_string)
            .ok_or_else(|| anyhow!("no shader named {name}"))
    }

    pub(crate) fn pipeline(
        &self,
        kernel: &'static str,
        defines: &[(&str, String)],
        writes: &[bool],
    ) -> Result<Rc<Pipeline>> {
        let mut key = String::from(kernel);
        for (k, v) in defines {
            key.push_str(&format!("|{k}={v}"));
        }
        key.push_str(&format!("|{writes:?}"));
        if let Some(p) = self.pipelines.borrow().get(&key) {
            return Ok(p.clone());
        }
        let src = self.source_of(kernel)?;
        let overrides = self.overrides.borrow();
        let text = shader::preprocess(&src, defines, &|n| overrides.get(n).cloned())
            .with_context(|| format!("preprocessing kernel {kernel}"))?;
        drop(overrides);
        let device = &self.dev.device;
        let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
        let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let desc = wgpu::ShaderModuleDescriptor {
            label: Some(kernel),
            source: wgpu::ShaderSource::Wgsl(text.into()),
        };
        let module = if self.checked_shaders {
            device.create_shader_module(desc)
        } else {
            // SAFETY: bounds checks are removed only from our own kernels, each of which the
            // parity suite runs over odd shapes with guard bytes around every output.
            unsafe {
                device.create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked())
            }
        };
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for (i, &w) in writes.iter().enumerate() {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: i as u32 + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: !w },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(kernel),
            entries: &entries,
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(kernel),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(kernel),
            layout: Some(&pl),
            module: &module,
            entry_point: Some("main"),
            // Every kernel writes its workgroup memory before reading it. The zero-fill wgpu
            // would insert is a large array constructor that GL drivers compile very slowly
            // (minutes per kernel on llvmpipe).
            compilation_options: wgpu::PipelineCompilationOptions {
                zero_initialize_workgroup_memory: false,
                ..Default::default()
            },
            cache: None,
        });
        let v = pollster::block_on(validation.pop());
        let i = pollster::block_on(internal.pop());
        if let Some(e) = v.or(i) {
            bail!("compiling kernel {kernel} {defines:?}: {e}");
        }
        self.stats.borrow_mut().pipelines_created += 1;
        let p = Rc::new(Pipeline { pipeline, layout });
        self.pipelines.borrow_mut().insert(key, p.clone());
        Ok(p)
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
        {
            let b = self.batch.borrow();
            let queries_full = self.profiler.is_some() && b.queries.len() as u32 >= QUERY_PAIRS;
            if b.slots >= PARAM_SLOTS || queries_full {
                drop(b);
                self.flush()?;
            }
        }
        let mut b = self.batch.borrow_mut();
        let slot = b.slots;
        b.slots += 1;
        let off = (slot * PARAM_SLOT) as usize;
        b.params[off..off + params.len()].copy_from_slice(params);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &self.params_buf,
                offset: slot * PARAM_SLOT,
                size: wgpu::BufferSize::new(PARAM_SLOT),
            }),
        }];
        for (i, r) in binds.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: r.buffer,
                    offset: r.offset,
                    size: wgpu::BufferSize::new(r.size.next_multiple_of(4)),
                }),
            });
        }
        let bind_group = self
            .dev
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(kernel),
                layout: &pipeline.layout,
                entries: &entries,
            });
        let query = self.profiler.as_ref().map(|p| {
            let i = b.queries.len() as u32;
            b.queries.push(kernel);
            (p, i)
        });
        self.pool.borrow_mut().recording = true;
        let device = &self.dev.device;
        let enc = b.encoder.get_or_insert_with(|| {
            device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("step"),
            })
        });
        let timestamp_writes = query.map(|(p, i)| wgpu::ComputePassTimestampWrites {
            query_set: &p.set,
            beginning_of_pass_write_index: Some(2 * i),
            end_of_pass_write_index: Some(2 * i + 1),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(kernel),
                timestamp_writes,
            });
            pass.set_pipeline(&pipeline.pipeline);
            pass.set_bind_group(0, &bind_group, &[]);
            pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        }
        self.stats.borrow_mut().dispatches += 1;
        Ok(())
    }

    /// Submit everything recorded so far. Returns any error wgpu reported meanwhile.
    pub fn flush(&self) -> Result<()> {
        let mut b = self.batch.borrow_mut();
        let Some(mut enc) = b.encoder.take() else {
            return self.dev.errors.take();
        };
        if b.slots > 0 {
            let used = (b.slots * PARAM_SLOT) as usize;
            self.dev
                .queue
                .write_buffer(&self.params_buf, 0, &b.params[..used]);
        }
        let n_queries = b.queries.len() as u32;
        if let (Some(p), true) = (&self.profiler, n_queries > 0) {
            enc.resolve_query_set(&p.set, 0..2 * n_queries, &p.resolve, 0);
            enc.copy_buffer_to_buffer(&p.resolve, 0, &p.readback, 0, Some(16 * n_queries as u64));
        }
        self.dev.queue.submit([enc.finish()]);
        {
            let mut pool = self.pool.borrow_mut();
            pool.batch += 1;
            pool.recording = false;
        }
        b.slots = 0;
        let names = std::mem::take(&mut b.queries);
        drop(b);
        self.stats.borrow_mut().submits += 1;
        if let (Some(p), true) = (&self.profiler, n_queries > 0) {
            let raw = self.read_mapped(&p.readback, 16 * n_queries as u64)?;
            let ticks: &[u64] = bytemuck::cast_slice(&raw);
            let mut times = self.times.borrow_mut();
            for (i, name) in names.iter().enumerate() {
                let dt = ticks[2 * i + 1].saturating_sub(ticks[2 * i]) as f64 * p.period_ns;
                let e = times.entry(name).or_insert((0, 0.0));
                e.0 += 1;
                e.1 += dt;
            }
        }
        self.dev.errors.take()
    }

    /// Wait for all submitted work (for timing).
    pub fn sync(&self) -> Result<()> {
        self.flush()?;
        self.dev
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| anyhow!("waiting for the GPU: {e}"))?;
        self.dev.errors.take()
    }

    fn read_mapped(&self, buf: &wgpu::Buffer, size: u64) -> Result<Vec<u8>> {
        let slice = buf.slice(0..size);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.dev
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| anyhow!("waiting for the GPU: {e}"))?;
        self.dev.errors.take()?;
        rx.recv()
            .map_err(|_| anyhow!("GPU readback never completed"))?
            .map_err(|e| anyhow!("mapping a readback buffer: {e}"))?;
        let data = slice
            .get_mapped_range()
            .map_err(|e| anyhow!("reading a mapped buffer: {e:?}"))?
            .to_vec();
        buf.unmap();
        Ok(data)
    }

    /// Copy `size` bytes at `offset` of `src` back to the host.
    pub(crate) fn read_buffer(
        &self,
        src: &wgpu::Buffer,
        offset: u64,
        size: u64,
    ) -> Result<Vec<u8>> {
        let cap = size.next_multiple_of(256);
        let staging = self.staging.borrow_mut().get_mut(&cap).and_then(Vec::pop);
        let staging = staging.unwrap_or_else(|| {
            self.dev.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size: cap,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        });
        {
            let mut b = self.batch.borrow_mut();
            self.pool.borrow_mut().recording = true;
            let device = &self.dev.device;
            let enc = b.encoder.get_or_insert_with(|| {
                device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("step"),
                })
            });
            enc.copy_buffer_to_buffer(src, offset, &staging, 0, Some(size.next_multiple_of(4)));
        }
        self.flush()?;
        let mut data = self.read_mapped(&staging, size.next_multiple_of(4))?;
        data.truncate(size as usize);
        self.staging
            .borrow_mut()
            .entry(cap)
            .or_default()
            .push(staging);
        Ok(data)
    }

    /// Guard-mode check: the regions before and after the tensor's data are untouched.
    pub fn check_guards(&self, t: &GpuTensor) -> Result<()> {
        if t.buf.offset == 0 {
            return Ok(());
        }
        let all = self.read_buffer(&t.buf.buffer, 0, t.buf.cap)?;
        let words: &[u32] = bytemuck::cast_slice(&all);
        let data_start = (t.buf.offset / 4) as usize;
        let data_end = data_start + (t.buf.bytes.next_multiple_of(4) / 4) as usize;
        for (i, &w) in words.iter().enumerate() {
            if (i < data_start || i >= data_end) && w != GUARD_WORD {
                let rel = i as i64 - data_start as i64;
                bail!(
                    "out-of-bounds write: guard word at element {rel} relative to the output start \
                     (output has {} elements) was overwritten with {w:#010x}",
                    t.rows * t.cols
                );
            }
        }
        Ok(())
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
