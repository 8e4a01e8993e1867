//! The command stream: one open encoder that every dispatch appends to, the uniform arena
//! that holds the dispatches' parameters, the submit, staging read-back, guard checks and the
//! timestamp profiler.

use super::device::GpuDevice;
use super::pipelines::Pipeline;
use super::pool::{BindRef, BufferPool, GpuTensor, GUARD_WORD};
use anyhow::{anyhow, bail, Result};
use std::cell::{Cell, RefCell};
use std::collections::{BTreeMap, HashMap};

/// Bytes per parameter slot: the largest `min_uniform_buffer_offset_alignment` allowed.
pub(super) const PARAM_SLOT: u64 = 256;
/// Dispatches per submit before the arena wraps (a submit is forced then).
const PARAM_SLOTS: u64 = 4096;
/// Timestamp pairs per submit when profiling.
const QUERY_PAIRS: u32 = 2048;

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

/// What is recorded and not yet submitted, and what reads results back.
pub(super) struct Queue {
    batch: RefCell<Batch>,
    params_buf: wgpu::Buffer,
    staging: RefCell<HashMap<u64, Vec<wgpu::Buffer>>>,
    profiler: Option<Profiler>,
    times: RefCell<BTreeMap<&'static str, (u64, f64)>>,
    dispatches: Cell<u64>,
    submits: Cell<u64>,
}

impl Queue {
    /// `profile`: bracket every dispatch with timestamps (where the device has
    /// TIMESTAMP_QUERY).
    pub(super) fn new(dev: &GpuDevice, profile: bool) -> Queue {
        let params_buf = dev.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("kernel params"),
            size: PARAM_SLOT * PARAM_SLOTS,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let profiler = if profile && dev.features.contains(wgpu::Features::TIMESTAMP_QUERY) {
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
        Queue {
            batch: RefCell::new(Batch {
                params: vec![0; (PARAM_SLOT * PARAM_SLOTS) as usize],
                ..Default::default()
            }),
            params_buf,
            staging: RefCell::default(),
            profiler,
            times: RefCell::default(),
            dispatches: Cell::new(0),
            submits: Cell::new(0),
        }
    }

    pub(super) fn profiling(&self) -> bool {
        self.profiler.is_some()
    }

    /// Dispatches recorded and submits made so far (for `GpuStats`).
    pub(super) fn counts(&self) -> (u64, u64) {
        (self.dispatches.get(), self.submits.get())
    }

    /// Per-kernel GPU time since the last call, slowest first.
    pub(super) fn take_kernel_times(&self) -> Vec<KernelTime> {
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

    /// Append one dispatch of `pipeline` to the open encoder, its `params` in the next arena
    /// slot (submitting first when the arena or the timestamp set is full).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn dispatch(
        &self,
        dev: &GpuDevice,
        pool: &BufferPool,
        kernel: &'static str,
        pipeline: &Pipeline,
        params: &[u8],
        binds: &[BindRef<'_>],
        groups: [u32; 3],
    ) -> Result<()> {
        {
            let b = self.batch.borrow();
            let queries_full = self.profiler.is_some() && b.queries.len() as u32 >= QUERY_PAIRS;
            if b.slots >= PARAM_SLOTS || queries_full {
                drop(b);
                self.flush(dev, pool)?;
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
        let bind_group = dev.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(kernel),
            layout: &pipeline.layout,
            entries: &entries,
        });
        let query = self.profiler.as_ref().map(|p| {
            let i = b.queries.len() as u32;
            b.queries.push(kernel);
            (p, i)
        });
        pool.recording();
        let device = &dev.device;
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
        self.dispatches.set(self.dispatches.get() + 1);
        Ok(())
    }

    /// Submit everything recorded so far. Returns any error wgpu reported meanwhile.
    pub(super) fn flush(&self, dev: &GpuDevice, pool: &BufferPool) -> Result<()> {
        let mut b = self.batch.borrow_mut();
        let Some(mut enc) = b.encoder.take() else {
            return dev.errors.take();
        };
        if b.slots > 0 {
            let used = (b.slots * PARAM_SLOT) as usize;
            dev.queue
                .write_buffer(&self.params_buf, 0, &b.params[..used]);
        }
        let n_queries = b.queries.len() as u32;
        if let (Some(p), true) = (&self.profiler, n_queries > 0) {
            enc.resolve_query_set(&p.set, 0..2 * n_queries, &p.resolve, 0);
            enc.copy_buffer_to_buffer(&p.resolve, 0, &p.readback, 0, Some(16 * n_queries as u64));
        }
        dev.queue.submit([enc.finish()]);
        pool.submitted();
        b.slots = 0;
        let names = std::mem::take(&mut b.queries);
        drop(b);
        self.submits.set(self.submits.get() + 1);
        if let (Some(p), true) = (&self.profiler, n_queries > 0) {
            let raw = read_mapped(dev, &p.readback, 16 * n_queries as u64)?;
            let ticks: &[u64] = bytemuck::cast_slice(&raw);
            let mut times = self.times.borrow_mut();
            for (i, name) in names.iter().enumerate() {
                let dt = ticks[2 * i + 1].saturating_sub(ticks[2 * i]) as f64 * p.period_ns;
                let e = times.entry(name).or_insert((0, 0.0));
                e.0 += 1;
                e.1 += dt;
            }
        }
        dev.errors.take()
    }

    /// Wait for all submitted work (for timing).
    pub(super) fn sync(&self, dev: &GpuDevice, pool: &BufferPool) -> Result<()> {
        self.flush(dev, pool)?;
        dev.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| anyhow!("waiting for the GPU: {e}"))?;
        dev.errors.take()
    }

    /// Copy `size` bytes at `offset` of `src` back to the host.
    pub(super) fn read_buffer(
        &self,
        dev: &GpuDevice,
        pool: &BufferPool,
        src: &wgpu::Buffer,
        offset: u64,
        size: u64,
    ) -> Result<Vec<u8>> {
        let cap = size.next_multiple_of(256);
        let staging = self.staging.borrow_mut().get_mut(&cap).and_then(Vec::pop);
        let staging = staging.unwrap_or_else(|| {
            dev.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size: cap,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        });
        {
            let mut b = self.batch.borrow_mut();
            pool.recording();
            let device = &dev.device;
            let enc = b.encoder.get_or_insert_with(|| {
                device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("step"),
                })
            });
            enc.copy_buffer_to_buffer(src, offset, &staging, 0, Some(size.next_multiple_of(4)));
        }
        self.flush(dev, pool)?;
        let mut data = read_mapped(dev, &staging, size.next_multiple_of(4))?;
        data.truncate(size as usize);
        self.staging
            .borrow_mut()
            .entry(cap)
            .or_default()
            .push(staging);
        Ok(data)
    }

    /// Guard-mode check: the regions before and after the tensor's data are untouched.
    pub(super) fn check_guards(
        &self,
        dev: &GpuDevice,
        pool: &BufferPool,
        t: &GpuTensor,
    ) -> Result<()> {
        if t.buf.offset == 0 {
            return Ok(());
        }
        let all = self.read_buffer(dev, pool, &t.buf.buffer, 0, t.buf.cap)?;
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

/// Map `buf` (after its copy was submitted), wait, and copy its first `size` bytes out.
fn read_mapped(dev: &GpuDevice, buf: &wgpu::Buffer, size: u64) -> Result<Vec<u8>> {
    let slice = buf.slice(0..size);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    dev.device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| anyhow!("waiting for the GPU: {e}"))?;
    dev.errors.take()?;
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
