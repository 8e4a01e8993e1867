//! Splitting the CPU backend's element-wise and per-row work over rayon's threads.
//!
//! Work is split over rows, never within a row: each row's reduction (a LayerNorm's moments, a
//! softmax's sum) runs in one thread in the same order as a serial loop, so results do not
//! depend on the thread count. Work too small to pay for a hand-over (see [`Cost`]) runs on
//! the calling thread.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

/// What one value costs, which sets the least work per task: waking a worker and waiting for
/// it costs some microseconds on an idle machine (a time slice on a loaded one).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cost {
    /// A few arithmetic operations or a copy per value: tasks of at least [`MIN_TASK`] values.
    Light,
    /// A transcendental function (`exp`, `erf`, `tanh` in f64) per value: tasks of at least
    /// [`MIN_TASK_HEAVY`] values.
    Heavy,
}

/// Values per task, for [`Cost::Light`] work, below which handing work to another thread costs
/// more than it saves.
pub const MIN_TASK: usize = 1 << 16;
/// The same for [`Cost::Heavy`] work.
pub const MIN_TASK_HEAVY: usize = 1 << 12;

impl Cost {
    fn min_task(self) -> usize {
        match self {
            Cost::Light => MIN_TASK,
            Cost::Heavy => MIN_TASK_HEAVY,
        }
    }
}

/// Clear the upper halves of the vector registers (`vzeroupper`) where the CPU has AVX.
///
/// faer's AVX-512 product kernels leave them dirty on the thread that ran them, and while they
/// are, every legacy-SSE instruction (the scalar f64 arithmetic and glibc's `exp` entry of
/// the per-row loops) pays a merge with the upper state: measured on this project's 2-core
/// CI machine (AVX-512), softmax and SiLU ran ~4× slower after a product on the same thread.
/// Every task of [`run`] and every row loop here starts and ends with it (so that neither
/// they nor the caller's code after an op run with dirty registers); it costs a cycle. A
/// tiny-tacfilm step took 15 ms without it and 3.5 ms with it.
#[inline]
pub fn clean_simd_state() {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx")]
        unsafe fn zeroupper() {
            core::arch::x86_64::_mm256_zeroupper();
        }
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU has AVX (checked just above).
            unsafe { zeroupper() }
        }
    }
}

/// The threads faer and the per-row loops run on (rayon's global pool: all cores unless
/// `RAYON_NUM_THREADS` says otherwise).
pub fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// Rows per task for `rows × cols` values: at least the least work per task of `cost`, and
/// about four tasks per thread when there is more work than that (so that a slow thread does
/// not hold up the rest).
pub fn rows_per_task(rows: usize, cols: usize, cost: Cost) -> usize {
    let total = rows * cols;
    let per = (total / (4 * threads())).max(cost.min_task());
    per.div_ceil(cols.max(1)).clamp(1, rows.max(1))
}

/// The tasks of one [`run`], shared with the helpers it hands to rayon.
struct Tasks {
    next: AtomicUsize,
    done: AtomicUsize,
    n: usize,
    panicked: AtomicBool,
    /// Dereferenced only for a task index below `n`, all of which finish before [`run`]
    /// returns: a helper that starts later sees no task left and never touches it.
    f: *const (dyn Fn(usize) + Sync),
}

// SAFETY: `f` points to a `Sync` closure and is only called while `run` waits for it.
unsafe impl Send for Tasks {}
unsafe impl Sync for Tasks {}

impl Tasks {
    fn work(&self) {
        loop {
            let i = self.next.fetch_add(1, Ordering::Relaxed);
            if i >= self.n {
                return;
            }
            // SAFETY: see `f`.
            let f = unsafe { &*self.f };
            clean_simd_state();
            if catch_unwind(AssertUnwindSafe(|| f(i))).is_err() {
                self.panicked.store(true, Ordering::Relaxed);
            }
            clean_simd_state();
            self.done.fetch_add(1, Ordering::Release);
        }
    }
}

/// `f(i)` for every `i` in `0..n`, on the calling thread and on up to `threads() - 1` helpers
/// from rayon's pool, which take tasks as they come free. The caller works rather than sleeps
/// until the helpers are done: a worker that the OS does not schedule (another process has
/// the cores) only means that the caller does its tasks, never that it waits for a wake-up.
pub fn run<F>(n: usize, f: F)
where
    F: Fn(usize) + Sync,
{
    let helpers = threads().saturating_sub(1).min(n.saturating_sub(1));
    if helpers == 0 {
        clean_simd_state();
        (0..n).for_each(f);
        clean_simd_state();
        return;
    }
    let fr: &(dyn Fn(usize) + Sync) = &f;
    // SAFETY: the lifetime is erased only for the raw pointer in `Tasks`; see `Tasks::f`.
    let fr: &'static (dyn Fn(usize) + Sync) = unsafe { std::mem::transmute(fr) };
    let tasks = Arc::new(Tasks {
        next: AtomicUsize::new(0),
        done: AtomicUsize::new(0),
        n,
        panicked: AtomicBool::new(false),
        f: fr as *const _,
    });
    for _ in 0..helpers {
        let t = tasks.clone();
        rayon::spawn(move || t.work());
    }
    tasks.work();
    let mut spins = 0u32;
    while tasks.done.load(Ordering::Acquire) < n {
        if spins < 1 << 12 {
            std::hint::spin_loop();
            spins += 1;
        } else {
            std::thread::yield_now();
        }
    }
    if tasks.panicked.load(Ordering::Relaxed) {
        panic!("a task of a CPU op panicked");
    }
}

/// A pointer into a buffer that tasks write disjoint parts of.
#[derive(Clone, Copy)]
pub struct SharedMut<T>(*mut T);

// SAFETY: users hand each task a part of the buffer no other task touches.
unsafe impl<T: Send> Send for SharedMut<T> {}
unsafe impl<T: Send> Sync for SharedMut<T> {}

impl<T> SharedMut<T> {
    pub fn new(buf: &mut [T]) -> Self {
        SharedMut(buf.as_mut_ptr())
    }

    /// The pointer (a method, so that closures capture the whole `Send` wrapper).
    pub fn get(self) -> *mut T {
        self.0
    }

    /// `len` values from `start`.
    ///
    /// # Safety
    /// The range is inside the buffer, which outlives the slice, and no other live slice or
    /// reference overlaps it.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn slice(&self, start: usize, len: usize) -> &mut [T] {
        unsafe { std::slice::from_raw_parts_mut(self.0.add(start), len) }
    }
}

/// `f(first_row, block)` over blocks of whole rows of `out` (`cols` values per row), in
/// parallel when there is enough work.
pub fn for_rows<F>(out: &mut [f32], cols: usize, cost: Cost, f: F)
where
    F: Fn(usize, &mut [f32]) + Sync + Send,
{
    for_rows2(out, cols, &[] as &[u8], 0, cost, |r0, a, _| f(r0, a));
}

/// `f(first_row, block_a, block_b)` over blocks of whole rows of two buffers of `cols_a` and
/// `cols_b` values per row, split at the same rows (`b` may be empty when `cols_b` is 0).
pub fn for_rows2<T, F>(a: &mut [f32], cols_a: usize, b: &[T], cols_b: usize, cost: Cost, f: F)
where
    T: Sync,
    F: Fn(usize, &mut [f32], &[T]) + Sync + Send,
{
    if cols_a == 0 || a.is_empty() {
        return;
    }
    let rows = a.len() / cols_a;
    assert!(a.len() == rows * cols_a && b.len() == rows * cols_b);
    let per = rows_per_task(rows, cols_a.max(cols_b), cost);
    if per >= rows {
        clean_simd_state();
        f(0, a, b);
        clean_simd_state();
        return;
    }
    let dst = SharedMut::new(a);
    run(rows.div_ceil(per), |i| {
        let (r0, r1) = (i * per, ((i + 1) * per).min(rows));
        // SAFETY: task `i` alone has rows [r0, r1) of `a`, which outlives `run`.
        let ba = unsafe { dst.slice(r0 * cols_a, (r1 - r0) * cols_a) };
        f(r0, ba, &b[r0 * cols_b..r1 * cols_b]);
    });
}

/// A copy of `src`, in parallel when it is large.
pub fn copy(src: &[f32]) -> Vec<f32> {
    if src.len() < 4 * MIN_TASK {
        return src.to_vec();
    }
    let mut out = super::pool::uninit(src.len());
    for_rows2(&mut out, 1, src, 1, Cost::Light, |_, o, s| {
        o.copy_from_slice(s)
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_cover_every_row_once() {
        for (rows, cols) in [
            (1, 1),
            (3, 5),
            (1000, 7),
            (70_000, 1),
            (257, 384),
            (5, 100_000),
        ] {
            let mut out = vec![0.0f32; rows * cols];
            for_rows(&mut out, cols, Cost::Heavy, |r0, block| {
                assert_eq!(block.len() % cols, 0);
                for (k, row) in block.chunks_exact_mut(cols).enumerate() {
                    row.fill((r0 + k) as f32 + 1.0);
                }
            });
            for (r, row) in out.chunks_exact(cols).enumerate() {
                assert!(
                    row.iter().all(|&v| v == r as f32 + 1.0),
                    "{rows}x{cols} row {r}"
                );
            }
        }
        let src: Vec<f32> = (0..300_000).map(|i| i as f32).collect();
        assert_eq!(copy(&src), src);
    }
}
