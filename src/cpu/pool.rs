//! Host buffers reused from op to op, as the GPU path's buffer pool reuses device memory.
//!
//! A policy step, and a training step above all, allocates the same tensors in the same
//! order every time: the tape's saved activations, their gradients, the products' outputs.
//! Left to `malloc`, each large one is a fresh `mmap` whose pages the kernel zeroes on first
//! touch and unmaps again on free (a `small-tacfilm` training step took ~60 k page faults that
//! way). Here a [`super::CpuTensor`]'s buffer goes back to this pool when the tensor is
//! dropped, keyed by its exact length, and the next op asking for that length gets it back
//! without a system call, a fault or (where the op overwrites every value) a zeroing pass.
//!
//! Only buffers of at least [`MIN_POOLED`] values are kept (`malloc`'s bins serve small ones
//! well), and the idle buffers together never exceed the pool's limit: a buffer that would
//! pass it is freed instead. The limit is `TACFILM_CPU_POOL` (a size: `2G`, `512MiB`; `0`
//! turns the pool off), by default a quarter of the memory available when the pool is first
//! used.

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

/// Buffers shorter than this (f32 values: 64 KiB) are left to `malloc`.
pub const MIN_POOLED: usize = 16 * 1024;

/// The environment variable that sets the limit on idle pooled memory.
pub const ENV_LIMIT: &str = "TACFILM_CPU_POOL";

struct Pool {
    /// Idle buffers by length; each has `len() == ` its key.
    free: HashMap<usize, Vec<Vec<f32>>>,
    /// Bytes held in `free`.
    idle_bytes: usize,
    limit_bytes: usize,
}

static POOL: OnceLock<Mutex<Pool>> = OnceLock::new();
/// Under unit tests, every reused buffer handed out as "uninitialised" is NaN-filled, so that
/// an op that reads a value it did not write fails its check instead of passing on stale data.
const POISON: bool = cfg!(test);

fn pool() -> &'static Mutex<Pool> {
    POOL.get_or_init(|| {
        let default = || crate::memory::available().map_or(1 << 30, |b| b / 4) as usize;
        let limit_bytes = match std::env::var(ENV_LIMIT) {
            Err(_) => default(),
            Ok(v) => match crate::memory::parse_bytes(&v) {
                Ok(b) => b as usize,
                Err(e) => {
                    let d = default();
                    eprintln!("{ENV_LIMIT}: {e}; using {}", crate::memory::human(d as u64));
                    d
                }
            },
        };
        Mutex::new(Pool {
            free: HashMap::new(),
            idle_bytes: 0,
            limit_bytes,
        })
    })
}

fn lock() -> std::sync::MutexGuard<'static, Pool> {
    // A panic while the lock was held leaves the map consistent (each update is one push or
    // pop), so a poisoned lock is still usable.
    pool().lock().unwrap_or_else(|e| e.into_inner())
}

fn reuse(len: usize) -> Option<Vec<f32>> {
    if len < MIN_POOLED {
        return None;
    }
    let mut p = lock();
    let v = p.free.get_mut(&len).and_then(Vec::pop)?;
    p.idle_bytes -= len * 4;
    Some(v)
}

/// A buffer of `len` values whose contents are unspecified (an earlier tensor's values, or
/// zeros): for an op that writes every one of them before reading any.
pub fn uninit(len: usize) -> Vec<f32> {
    match reuse(len) {
        Some(mut v) => {
            if POISON {
                v.fill(f32::NAN);
            }
            v
        }
        None => vec![0.0; len],
    }
}

/// A buffer of `len` zeros.
pub fn zeroed(len: usize) -> Vec<f32> {
    match reuse(len) {
        Some(mut v) => {
            v.fill(0.0);
            v
        }
        None => vec![0.0; len],
    }
}

/// A copy of `src` in a pooled buffer.
pub fn copied(src: &[f32]) -> Vec<f32> {
    let mut v = uninit(src.len());
    v.copy_from_slice(src);
    v
}

/// Give `v` back for reuse (or free it, when it is small or the pool is full).
pub fn recycle(v: Vec<f32>) {
    let len = v.len();
    if len < MIN_POOLED {
        return;
    }
    let mut p = lock();
    if p.idle_bytes + len * 4 > p.limit_bytes {
        return;
    }
    p.idle_bytes += len * 4;
    p.free.entry(len).or_default().push(v);
}

/// Free every idle buffer (the memory goes back to `malloc`, and from there to the system).
pub fn release_idle() {
    let mut p = lock();
    p.free.clear();
    p.idle_bytes = 0;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recycled_buffer_is_handed_back_and_small_ones_are_not_kept() {
        let n = MIN_POOLED + 12_345;
        let v = vec![1.0f32; n];
        let ptr = v.as_ptr();
        recycle(v);
        let z = zeroed(n);
        assert_eq!(z.as_ptr(), ptr, "the same allocation");
        assert!(z.iter().all(|&x| x == 0.0));
        recycle(z);
        let u = uninit(n);
        assert_eq!(u.len(), n);
        assert!(u.iter().all(|x| x.is_nan()), "poisoned under test");
        recycle(vec![2.0f32; 10]);
        assert_eq!(zeroed(10), vec![0.0; 10]);
        let c = copied(&u[..n - 1]);
        assert_eq!(c.len(), n - 1);
    }
}
