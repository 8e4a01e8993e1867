//! Device memory: output tensors from a size-keyed pool (or guarded one-off buffers in guard
//! mode), weights split into binding-sized chunks, and the byte counts behind `GpuStats`.

use super::device::GpuDevice;
use crate::dtype::DType;
use crate::ops::HostWeight;
use anyhow::{anyhow, ensure, Result};
use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::rc::{Rc, Weak};

/// Guard region before and after every output in guard mode.
pub const GUARD_BYTES: u64 = 256;
/// Fill pattern of guard regions and of fresh outputs in guard mode: a quiet NaN, so an output
/// element a kernel forgot to write fails the finiteness check.
pub const GUARD_WORD: u32 = 0x7FC5_A5A5;

/// A device-resident f32 matrix. Cloning shares the buffer (tensors are never written after the
/// op that made them).
#[derive(Clone)]
pub struct GpuTensor {
    pub(super) buf: Rc<Buf>,
    pub rows: usize,
    pub cols: usize,
}

pub(super) struct Buf {
    pub(super) buffer: wgpu::Buffer,
    /// Where the data starts (GUARD_BYTES in guard mode).
    pub(super) offset: u64,
    /// Data bytes.
    pub(super) bytes: u64,
    /// Whole buffer size (the pool key).
    pub(super) cap: u64,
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

/// The pool's share of `GpuStats`.
pub(super) struct PoolStats {
    pub held: u64,
    pub peak: u64,
    pub created: u64,
    pub weight_bytes: u64,
}

/// Every buffer the ops allocate: pooled (or guarded) tensors and weights.
pub(super) struct BufferPool {
    pool: Rc<RefCell<Pool>>,
    /// Guard mode: `GpuOptions::guard`, or switched on for a runtime self-check
    /// ([`BufferPool::set_guard`]).
    guard: Cell<bool>,
    /// Largest storage binding: the adapter's limit or `GpuOptions::max_binding`.
    max_binding: u64,
    weight_bytes: Rc<Cell<u64>>,
    /// Bound where a kernel declares an optional input that this call does not use.
    dummy: wgpu::Buffer,
}

impl BufferPool {
    pub(super) fn new(dev: &GpuDevice, guard: bool, max_binding: u64) -> BufferPool {
        let dummy = dev.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("unused binding"),
            size: 256,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        BufferPool {
            pool: Rc::default(),
            guard: Cell::new(guard),
            max_binding,
            weight_bytes: Rc::new(Cell::new(0)),
            dummy,
        }
    }

    /// Turn guard mode on or off for the tensors allocated from now on (a tensor keeps the
    /// layout it was made with, and the guard check reads it from the tensor); returns the
    /// previous mode.
    pub(super) fn set_guard(&self, on: bool) -> bool {
        self.guard.replace(on)
    }

    pub(super) fn max_binding(&self) -> u64 {
        self.max_binding
    }

    /// A command was recorded into the open batch: buffers released from now on were
    /// touched by it.
    pub(super) fn recording(&self) {
        self.pool.borrow_mut().recording = true;
    }

    /// The open batch was submitted.
    pub(super) fn submitted(&self) {
        let mut pool = self.pool.borrow_mut();
        pool.batch += 1;
        pool.recording = false;
    }

    pub(super) fn stats(&self) -> PoolStats {
        let pool = self.pool.borrow();
        PoolStats {
            held: pool.held,
            peak: pool.peak,
            created: pool.created,
            weight_bytes: self.weight_bytes.get(),
        }
    }

    pub(super) fn dummy(&self) -> BindRef<'_> {
        BindRef {
            buffer: &self.dummy,
            offset: 0,
            size: 256,
            write: false,
        }
    }

    /// A fresh tensor: from the pool, or in guard mode a buffer bracketed by guard regions
    /// and pre-filled with a NaN pattern. `for_upload` takes only a buffer the unsubmitted
    /// batch never touched (see `Pool`).
    pub(super) fn alloc(
        &self,
        dev: &GpuDevice,
        rows: usize,
        cols: usize,
        for_upload: bool,
    ) -> Result<GpuTensor> {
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
        if self.guard.get() {
            let cap = GUARD_BYTES + bytes.next_multiple_of(4) + GUARD_BYTES;
            let buffer = dev.device.create_buffer(&wgpu::BufferDescriptor {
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
                dev.device.create_buffer(&wgpu::BufferDescriptor {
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

    /// Drop every pooled buffer not in use and start the peak count afresh.
    pub(super) fn trim(&self) {
        let mut pool = self.pool.borrow_mut();
        let freed: u64 = pool.free.iter().map(|(cap, v)| cap * v.len() as u64).sum();
        // (Stamps no longer matter for dropped buffers.)
        pool.free.clear();
        pool.held -= freed;
        pool.peak = pool.held;
    }

    /// An f32 weight `[rows, cols]` in one chunk whose values a kernel writes (a trained
    /// parameter entering the forward, `Backward::weight_from_tensor`); it starts as zeros. A
    /// tensor fits one binding, so a weight of its size does too.
    pub(super) fn alloc_f32_weight(
        &self,
        dev: &GpuDevice,
        rows: usize,
        cols: usize,
    ) -> Result<GpuWeight> {
        let bytes = (rows * cols * 4) as u64;
        ensure!(bytes > 0, "empty weight [{rows}, {cols}]");
        ensure!(
            bytes <= self.max_binding,
            "weight [{rows}, {cols}] f32 is {bytes} bytes, over the storage binding limit {}",
            self.max_binding
        );
        let buffer = dev.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("trained weight"),
            size: bytes,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.weight_bytes.set(self.weight_bytes.get() + bytes);
        Ok(GpuWeight {
            dtype: DType::F32,
            rows,
            cols,
            chunks: vec![WeightChunk {
                buffer,
                row0: 0,
                rows,
                bytes,
            }],
            _account: WeightAccount {
                total: self.weight_bytes.clone(),
                bytes,
            },
        })
    }

    pub(super) fn upload_weight(&self, dev: &GpuDevice, w: &HostWeight<'_>) -> Result<GpuWeight> {
        ensure!(
            w.rows > 0 && w.cols > 0,
            "empty weight [{}, {}]",
            w.rows,
            w.cols
        );
        let es = w.dtype.size_bytes() as u64;
        // Quantized rows are whole words (crate::quant); float rows `cols` elements.
        let row_bytes = w.dtype.row_bytes(w.cols) as u64;
        // Rows per chunk: as many as fit one binding; an even count keeps 16-bit chunks word
        // aligned (chunks are separate buffers, so only the start of each matters).
        let mut per_chunk = (self.max_binding / row_bytes) as usize;
        if !w.dtype.is_quantized() && es == 2 && per_chunk > 1 && (per_chunk * w.cols) % 2 == 1 {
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
            let buffer = dev.device.create_buffer(&wgpu::BufferDescriptor {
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
}
