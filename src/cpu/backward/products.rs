//! The matrix products and column sums the backward ops are built from: faer products over
//! row-major f32 buffers, column sums accumulated in f64 down the rows in order.

use super::ROW_BLOCK;
use crate::cpu::CpuWeight;
use faer::{linalg::matmul::matmul, Accum, MatMut, MatRef, Par};

/// `dx (+)= dy · W`: `dy [M, N]`, `W [N, K]`; one product when the weight is kept widened,
/// else widened one block of [`ROW_BLOCK`] rows at a time into a scratch buffer.
pub(super) fn dy_times_w(dy: &[f32], m: usize, w: &CpuWeight, dx: &mut [f32], add: bool) {
    let (n, k) = (w.rows, w.cols);
    let dym = MatRef::from_row_major_slice(dy, m, n);
    let mut dxm = MatMut::from_row_major_slice_mut(dx, m, k);
    if n == 0 && !add {
        dxm.fill(0.0);
    }
    if n == 0 {
        return;
    }
    if let Some(wide) = w.wide() {
        let wm = MatRef::from_row_major_slice(wide, n, k);
        matmul(dxm, acc_mode(add), dym, wm, 1.0f32, Par::rayon(0));
        return;
    }
    let mut scratch = crate::cpu::pool::uninit(ROW_BLOCK.min(n) * k);
    let mut n0 = 0;
    let mut first = !add;
    while n0 < n {
        let nb = ROW_BLOCK.min(n - n0);
        let block = &mut scratch[..nb * k];
        w.rows_f32_into(n0, block);
        let wb = MatRef::from_row_major_slice(block, nb, k);
        matmul(
            dxm.as_mut(),
            acc_mode(!first),
            dym.submatrix(0, n0, m, nb),
            wb,
            1.0f32,
            Par::rayon(0),
        );
        first = false;
        n0 += nb;
    }
    crate::cpu::pool::recycle(scratch);
}

/// `alpha · aᵀ · b`: `a [M, N]`, `b [M, K]` → `[N, K]` (a weight gradient).
pub(super) fn at_b(a: &[f32], b: &[f32], m: usize, n: usize, k: usize, alpha: f32) -> Vec<f32> {
    let mut out = crate::cpu::pool::uninit(n * k);
    if m == 0 {
        // An empty sum; the reused buffer's values must not stay.
        out.fill(0.0);
        return out;
    }
    let am = MatRef::from_row_major_slice(a, m, n);
    let bm = MatRef::from_row_major_slice(b, m, k);
    matmul(
        MatMut::from_row_major_slice_mut(&mut out, n, k),
        Accum::Replace,
        am.transpose(),
        bm,
        alpha,
        Par::rayon(0),
    );
    out
}

/// `out (+)= alpha · a · bᵀ`: `a [M, K]`, `b [N, K]` → `[M, N]`.
#[allow(clippy::too_many_arguments)]
pub(super) fn a_bt(
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    out: &mut [f32],
    add: bool,
) {
    if k == 0 && !add {
        out.fill(0.0);
        return;
    }
    let am = MatRef::from_row_major_slice(a, m, k);
    let bm = MatRef::from_row_major_slice(b, n, k);
    matmul(
        MatMut::from_row_major_slice_mut(out, m, n),
        acc_mode(add),
        am,
        bm.transpose(),
        alpha,
        Par::rayon(0),
    );
}

/// `out (+)= alpha · a · b`: `a [M, K]`, `b [K, N]` → `[M, N]`.
#[allow(clippy::too_many_arguments)]
pub(super) fn a_b(
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    out: &mut [f32],
    add: bool,
) {
    if k == 0 && !add {
        out.fill(0.0);
        return;
    }
    let am = MatRef::from_row_major_slice(a, m, k);
    let bm = MatRef::from_row_major_slice(b, k, n);
    matmul(
        MatMut::from_row_major_slice_mut(out, m, n),
        acc_mode(add),
        am,
        bm,
        alpha,
        Par::rayon(0),
    );
}

/// `Σ_rows t` over a row-major `[rows, cols]` buffer: `[1, cols]`, each column summed in f64
/// down the rows in order.
pub(super) fn col_sums(t: &[f32], cols: usize) -> Vec<f32> {
    let mut acc = vec![0.0f64; cols];
    for row in t.chunks_exact(cols.max(1)) {
        for (a, &v) in acc.iter_mut().zip(row) {
            *a += v as f64;
        }
    }
    acc.into_iter().map(|a| a as f32).collect()
}

/// `Σ_rows a ⊙ b`, as [`col_sums`].
pub(super) fn col_sums_prod(a: &[f32], b: &[f32], cols: usize) -> Vec<f32> {
    let mut acc = vec![0.0f64; cols];
    for (ra, rb) in a.chunks_exact(cols.max(1)).zip(b.chunks_exact(cols.max(1))) {
        for ((s, &x), &y) in acc.iter_mut().zip(ra).zip(rb) {
            *s += x as f64 * y as f64;
        }
    }
    acc.into_iter().map(|a| a as f32).collect()
}

pub(super) fn acc_mode(add: bool) -> Accum {
    if add {
        Accum::Add
    } else {
        Accum::Replace
    }
}
