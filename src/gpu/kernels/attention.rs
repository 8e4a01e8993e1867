//! `attention` in three kernels, one chosen per adapter and call ([`AttentionKernel`]):
//! - `attention_tiled.wgsl`, for hardware GPUs: a block of query rows per workgroup, K/V tiles
//!   and the scores in workgroup memory, online softmax (flash attention's forward);
//! - `attention_direct.wgsl`, for CPU adapters: no workgroup memory and no barriers, several
//!   query rows per invocation (head dims, strides and column offsets in quads);
//! - `attention.wgsl`: one query row per invocation, for everything else (and the fallback).
//!
//! Plus RoPE, whose cos/sin tables the backward shares.

use crate::gpu::params::{AttnKernelParams, RopeKernelParams};
use crate::gpu::{grid, GpuOps, GpuOptions, GpuTensor};
use crate::ops::check::{self, Dims};
use crate::ops::{rope_table, AttnParams, RopeParams};
use anyhow::Result;

/// Queries per workgroup in `attention.wgsl`.
const BQ: usize = 32;

/// Query rows per workgroup that `attention_tiled.wgsl` is parity-checked with, largest first:
/// the default is the first whose tiles fit the adapter's workgroup memory (32 rows at head
/// dim 128 take 35 KiB, which 48 KiB adapters hold; 32 KiB ones take 16 rows there).
pub const ATTENTION_TILED_ROWS: [u32; 2] = [32, 16];
/// Keys per tile and rows of invocations in `attention_tiled.wgsl` (`BC`, `TR`): a workgroup
/// is `TR × BC` = 128 invocations, each scoring `rows / TR` query rows against one key.
const TILED_KEYS: usize = 16;
const TILED_ROW_GROUPS: usize = 8;

/// Bytes of workgroup memory `attention_tiled.wgsl` takes with `rows` query rows at head dim
/// `hd` (Q and K rows padded by one word, V, the scores, two per-row values).
fn tiled_workgroup_bytes(rows: usize, hd: usize) -> usize {
    let words = rows * (hd + 1)
        + TILED_KEYS * (hd + 1)
        + TILED_KEYS * hd
        + rows * (TILED_KEYS + 1)
        + 2 * rows;
    4 * words
}

/// The `attention` kernels, for forcing one (the parity suite, a per-adapter self-check) and
/// for asking which one runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionKernel {
    /// `attention_tiled.wgsl` with `rows` (one of [`ATTENTION_TILED_ROWS`]) query rows per
    /// workgroup.
    Tiled { rows: u32 },
    /// `attention_direct.wgsl`; calls whose head dim, strides or column offsets are not
    /// multiples of 4 run [`AttentionKernel::RowPerThread`].
    Direct,
    /// `attention.wgsl`.
    RowPerThread,
}

impl AttentionKernel {
    /// Every variant the parity suite checks.
    pub fn variants() -> Vec<AttentionKernel> {
        let tiled = ATTENTION_TILED_ROWS.map(|rows| AttentionKernel::Tiled { rows });
        tiled
            .into_iter()
            .chain([AttentionKernel::Direct, AttentionKernel::RowPerThread])
            .collect()
    }

    /// The shader's name (what `GpuOps::override_shader` and the profiler call it).
    pub fn shader(self) -> &'static str {
        match self {
            AttentionKernel::Tiled { .. } => "attention_tiled",
            AttentionKernel::Direct => "attention_direct",
            AttentionKernel::RowPerThread => "attention",
        }
    }

    /// A name with the blocking, e.g. `attention_tiled/32`.
    pub fn name(self) -> String {
        match self {
            AttentionKernel::Tiled { rows } => format!("attention_tiled/{rows}"),
            other => other.shader().to_string(),
        }
    }

    /// `opts` with this kernel forced for every call it supports.
    pub fn force(self, opts: GpuOptions) -> GpuOptions {
        let (tiled, direct, rows) = match self {
            AttentionKernel::Tiled { rows } => (true, false, Some(rows)),
            AttentionKernel::Direct => (false, true, None),
            AttentionKernel::RowPerThread => (false, false, None),
        };
        GpuOptions {
            attention_tiled: Some(tiled),
            attention_direct: Some(direct),
            attention_tiled_rows: rows,
            ..opts
        }
    }
}

/// The kernel `ops` runs for head dim `hd` when `aligned` (head dim, strides and column
/// offsets all multiples of 4). The tiled kernel takes the requested rows where they fit the
/// adapter's workgroup memory, else the largest of [`ATTENTION_TILED_ROWS`] that fits; where
/// none does, the choice falls through as if it were off.
pub(crate) fn choose(ops: &GpuOps, hd: usize, aligned: bool) -> AttentionKernel {
    if ops.attention_tiled() {
        let limit = ops.dev.limits.max_compute_workgroup_storage_size as usize;
        let fits = |rows: u32| tiled_workgroup_bytes(rows as usize, hd) <= limit;
        let rows = ops
            .attention_tiled_rows()
            .filter(|&r| fits(r))
            .or_else(|| ATTENTION_TILED_ROWS.into_iter().find(|&r| fits(r)));
        if let Some(rows) = rows {
            return AttentionKernel::Tiled { rows };
        }
    }
    if ops.attention_direct() && aligned {
        AttentionKernel::Direct
    } else {
        AttentionKernel::RowPerThread
    }
}
/// Query rows per invocation of the barrier-free kernel: each K/V load serves this many, but
/// every row keeps 2·HD/4 vec4 registers live, and past ~32 per invocation the CPU adapters'
/// compilers take many seconds (hd 128 at 4 rows: 16 s on lavapipe; at 2 rows: 6 s).
fn direct_rows(head_dim: usize) -> usize {
    if head_dim <= 64 {
        4
    } else {
        2
    }
}

/// The defines of `attention_tiled.wgsl` for `rows` query rows per workgroup at head dim
/// `hd`, with or without the softmax statistics.
pub(crate) fn tiled_defines(hd: usize, rows: usize, stats: bool) -> [(&'static str, String); 5] {
    [
        ("HD", hd.to_string()),
        ("BR", rows.to_string()),
        ("RI", (rows / TILED_ROW_GROUPS).to_string()),
        ("NJ", hd.div_ceil(TILED_KEYS).to_string()),
        ("STATS", if stats { "1" } else { "0" }.to_string()),
    ]
}

pub fn attention(
    ops: &GpuOps,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    p: &AttnParams,
) -> Result<GpuTensor> {
    check::attention(q.dims(), k.dims(), v.dims(), p)?;
    let out = ops.alloc(q.rows, p.num_heads * p.head_dim)?;
    let params = AttnKernelParams::of(q.dims(), k.dims(), v.dims(), p);
    let binds = [q.read(), k.read(), v.read(), out.write()];
    // The barrier-free kernel reads whole quads: head dim, strides and column offsets must
    // all be multiples of 4.
    let aligned = [
        p.head_dim as u32,
        params.q_stride,
        params.k_stride,
        params.v_stride,
        params.q_col,
        params.k_col,
        params.v_col,
    ]
    .iter()
    .all(|v| v % 4 == 0);
    let hd = p.head_dim;
    match choose(ops, hd, aligned) {
        AttentionKernel::Tiled { rows } => {
            let rows = rows as usize;
            let defines = tiled_defines(hd, rows, false);
            ops.dispatch(
                "attention_tiled",
                &defines,
                bytemuck::bytes_of(&params),
                &binds,
                [q.rows.div_ceil(rows) as u32, p.num_heads as u32, 1],
            )?;
        }
        AttentionKernel::Direct => {
            let qb = direct_rows(hd);
            let defines = [
                ("HD", hd.to_string()),
                ("HQ", (hd / 4).to_string()),
                ("QB", qb.to_string()),
            ];
            ops.dispatch(
                "attention_direct",
                &defines,
                bytemuck::bytes_of(&params),
                &binds,
                [q.rows.div_ceil(8 * qb) as u32, p.num_heads as u32, 1],
            )?;
        }
        AttentionKernel::RowPerThread => {
            let defines = [("HD", hd.to_string())];
            ops.dispatch(
                "attention",
                &defines,
                bytemuck::bytes_of(&params),
                &binds,
                [q.rows.div_ceil(BQ) as u32, p.num_heads as u32, 1],
            )?;
        }
    }
    Ok(out)
}

pub fn rope(ops: &GpuOps, x: &GpuTensor, p: &RopeParams) -> Result<GpuTensor> {
    check::rope(x.dims(), p)?;
    let (cos, sin) = rope_tables(ops, p, x.rows)?;
    let y = ops.alloc(x.rows, x.cols)?;
    let params = RopeKernelParams {
        rows: x.rows as u32,
        cols: x.cols as u32,
        num_heads: p.num_heads as u32,
        head_dim: p.head_dim as u32,
        pos_offset: p.pos_offset as u32,
    };
    // Rotated pairs, then the pass-through columns.
    let count = x.rows * (p.num_heads * p.head_dim / 2 + (x.cols - p.num_heads * p.head_dim));
    ops.dispatch(
        "rope",
        &[],
        bytemuck::bytes_of(&params),
        &[x.read(), cos.read(), sin.read(), y.write()],
        grid(count.div_ceil(256) as u64),
    )?;
    Ok(y)
}

/// The cos/sin tables of `p` covering `rows` positions from `p.pos_offset`, shared by the
/// forward and the backward: uploaded once per (theta, head dim) and regrown only when a longer
/// sequence arrives, so steady-state steps upload nothing.
pub(crate) fn rope_tables(
    ops: &GpuOps,
    p: &RopeParams,
    rows: usize,
) -> Result<(GpuTensor, GpuTensor)> {
    let needed = p.pos_offset + rows;
    let key = (p.theta.to_bits(), p.head_dim);
    let have = ops.rope_tables.borrow().get(&key).map(|e| e.2).unwrap_or(0);
    if have < needed {
        let positions = needed.next_power_of_two().max(1024);
        let (cos, sin) = rope_table(p.theta, p.head_dim, positions);
        let half = p.head_dim / 2;
        let c = ops.upload_bytes(bytemuck::cast_slice(&cos), positions, half)?;
        let s = ops.upload_bytes(bytemuck::cast_slice(&sin), positions, half)?;
        ops.rope_tables.borrow_mut().insert(key, (c, s, positions));
    }
    let tables = ops.rope_tables.borrow();
    let (cos, sin, _) = &tables[&key];
    Ok((cos.clone(), sin.clone()))
}
