use super::{fastmath, par, pool, CpuTensor};
use crate::ops::check::{self, Dims};
use crate::ops::{rope_table, AttnParams, RopeParams};
use anyhow::Result;
use faer::{linalg::matmul::matmul, Accum, MatMut, MatRef, Par};
use std::sync::{Arc, Mutex};

/// Query rows per task at most: a block's scores (`rows × Lk`) stay in the core's cache.
const MAX_BLOCK_ROWS: usize = 128;
/// faer hands products of at most this many multiply-adds (`m·n·k`) to a different kernel
/// (nano-gemm); a block is kept above it when the whole head is, so that splitting the
/// queries into blocks does not change which kernel sums a score.
const FAER_SMALL_MNK: usize = 16 * 16 * 16;

/// How many blocks to split `lq` query rows into, for `heads` heads of `lq × lk` scores with
/// `hd` channels: about four tasks per thread, blocks of at most [`MAX_BLOCK_ROWS`] rows, and
/// none under 2 rows (faer computes a one-row product as a matrix-vector product) nor so
/// small that its products fall under [`FAER_SMALL_MNK`] where the whole head's did not.
fn query_blocks(lq: usize, lk: usize, hd: usize, heads: usize) -> usize {
    if lq * lk * hd <= FAER_SMALL_MNK {
        return 1;
    }
    let min_rows = (FAER_SMALL_MNK / (lk * hd) + 1).max(2);
    let want = (4 * par::threads())
        .div_ceil(heads)
        .max(lq.div_ceil(MAX_BLOCK_ROWS));
    want.min(lq / min_rows).max(1)
}

/// Rows `[start, start + len)` of block `i` of `n` over `lq` rows: sizes differ by at most one.
fn block_span(lq: usize, n: usize, i: usize) -> (usize, usize) {
    let (base, extra) = (lq / n, lq % n);
    (i * base + i.min(extra), base + usize::from(i < extra))
}

/// Softmax attention with faer products and the vectorised softmax of [`fastmath`]; masked
/// keys get weight exactly zero. The work is
/// split over heads × blocks of query rows, each task on one thread (its two products are
/// faer's sequential ones: the tasks are the parallelism); each row's softmax runs in one task
/// in key order, so the result does not depend on the split.
pub fn attention(q: &CpuTensor, k: &CpuTensor, v: &CpuTensor, p: &AttnParams) -> Result<CpuTensor> {
    attention_split(q, k, v, p, None)
}

/// [`attention`] with the queries split into `blocks` blocks instead of the usual number.
pub(super) fn attention_split(
    q: &CpuTensor,
    k: &CpuTensor,
    v: &CpuTensor,
    p: &AttnParams,
    blocks: Option<usize>,
) -> Result<CpuTensor> {
    check::attention(q.dims(), k.dims(), v.dims(), p)?;
    let (lq, lk, hd) = (q.rows, k.rows, p.head_dim);
    let (heads, group) = (p.num_heads, p.num_heads / p.num_kv_heads);
    let offset = lk - lq.min(lk);
    let oc = heads * hd;
    if lq == 0 || lk == 0 {
        return Ok(CpuTensor::zeros(lq, oc));
    }
    // Every head's columns of every row are written by exactly one task below.
    let mut out = CpuTensor::uninit(lq, oc);
    let blocks = blocks
        .unwrap_or_else(|| query_blocks(lq, lk, hd, heads))
        .clamp(1, lq);
    let dst = par::SharedMut::new(&mut out.data);
    let task = |t: usize| {
        let (h, blk) = (t / blocks, t % blocks);
        let (r0, nr) = block_span(lq, blocks, blk);
        let kh = h / group;
        let qm = MatRef::from_row_major_slice_with_stride(
            &q.data[r0 * q.cols + p.q_col + h * hd..],
            nr,
            hd,
            q.cols,
        );
        let km =
            MatRef::from_row_major_slice_with_stride(&k.data[p.k_col + kh * hd..], lk, hd, k.cols);
        let vm =
            MatRef::from_row_major_slice_with_stride(&v.data[p.v_col + kh * hd..], lk, hd, v.cols);
        let mut s = pool::uninit(nr * lk);
        matmul(
            MatMut::from_row_major_slice_mut(&mut s, nr, lk),
            Accum::Replace,
            qm,
            km.transpose(),
            p.scale,
            Par::Seq,
        );
        // The product may have left the vector registers' upper halves dirty on this thread.
        par::clean_simd_state();
        for (i, row) in s.chunks_exact_mut(lk).enumerate() {
            let visible = if p.causal {
                (r0 + i + offset + 1).min(lk)
            } else {
                lk
            };
            fastmath::softmax_in_place(row, visible);
        }
        // SAFETY: rows [r0, r0 + nr) × columns [h·hd, (h+1)·hd) of `out` belong to this task
        // alone, and `out` outlives the parallel loop.
        let om = unsafe {
            MatMut::from_raw_parts_mut(dst.get().add(r0 * oc + h * hd), nr, hd, oc as isize, 1)
        };
        matmul(
            om,
            Accum::Replace,
            MatRef::from_row_major_slice(&s, nr, lk),
            vm,
            1.0f32,
            Par::Seq,
        );
        par::clean_simd_state();
        pool::recycle(s);
    };
    let tasks = heads * blocks;
    if tasks == 1 || lq * lk * heads < par::MIN_TASK_HEAVY {
        (0..tasks).for_each(task);
    } else {
        par::run(tasks, task);
    }
    Ok(out)
}

/// The last cos/sin table made, reused while theta and head dim stay the same: every layer of
/// a step asks for the same one, and a longer table's first rows are a shorter one's.
type RopeTable = (u32, usize, usize, Arc<(Vec<f32>, Vec<f32>)>);
static ROPE_TABLE: Mutex<Option<RopeTable>> = Mutex::new(None);

fn cached_rope_table(theta: f32, head_dim: usize, positions: usize) -> Arc<(Vec<f32>, Vec<f32>)> {
    let mut slot = ROPE_TABLE.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((t, hd, n, table)) = slot.as_ref() {
        if *t == theta.to_bits() && *hd == head_dim && *n >= positions {
            return table.clone();
        }
    }
    let table = Arc::new(rope_table(theta, head_dim, positions));
    *slot = Some((theta.to_bits(), head_dim, positions, table.clone()));
    table
}

/// HF `rotate_half` RoPE: `out = x·cos + rotate_half(x)·sin` per head.
pub fn rope(x: &CpuTensor, p: &RopeParams) -> Result<CpuTensor> {
    check::rope(x.dims(), p)?;
    let half = p.head_dim / 2;
    let table = cached_rope_table(p.theta, p.head_dim, p.pos_offset + x.rows);
    let (cos, sin) = (&table.0, &table.1);
    let mut out = CpuTensor::zeros(x.rows, x.cols);
    let cols = x.cols;
    par::for_rows2(
        &mut out.data,
        cols,
        &x.data,
        cols,
        par::Cost::Light,
        |r0, ob, xb| {
            for (i, (orow, xrow)) in ob
                .chunks_exact_mut(cols)
                .zip(xb.chunks_exact(cols))
                .enumerate()
            {
                let pos = p.pos_offset + r0 + i;
                let (c, s) = (&cos[pos * half..][..half], &sin[pos * half..][..half]);
                let rotated = p.num_heads * p.head_dim;
                for h in 0..p.num_heads {
                    let base = h * p.head_dim;
                    let (x1, x2) = xrow[base..base + p.head_dim].split_at(half);
                    let (o1, o2) = orow[base..base + p.head_dim].split_at_mut(half);
                    for j in 0..half {
                        o1[j] = x1[j] * c[j] - x2[j] * s[j];
                        o2[j] = x2[j] * c[j] + x1[j] * s[j];
                    }
                }
                orow[rotated..].copy_from_slice(&xrow[rotated..]);
            }
        },
    );
    Ok(out)
}
