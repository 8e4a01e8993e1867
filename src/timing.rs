//! Repeated-measurement helpers shared by the benches and `tacfilm bench`.

use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Copy, Debug, Serialize)]
pub struct Timing {
    pub median_ms: f64,
    pub p99_ms: f64,
    pub min_ms: f64,
    pub reps: usize,
}

/// Run `f` `warmup` times, then `reps` times (at least once), timing each call.
pub fn measure(warmup: usize, reps: usize, mut f: impl FnMut()) -> Timing {
    for _ in 0..warmup {
        f();
    }
    let reps = reps.max(1);
    let t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    Timing::from_ms(t)
}

impl Timing {
    /// Median, p99 and minimum of millisecond samples (at least one).
    pub fn from_ms(mut t: Vec<f64>) -> Timing {
        assert!(!t.is_empty(), "no samples");
        let reps = t.len();
        t.sort_by(f64::total_cmp);
        let p99 = t[((t.len() as f64 * 0.99).ceil() as usize).clamp(1, t.len()) - 1];
        Timing {
            median_ms: t[t.len() / 2],
            p99_ms: p99,
            min_ms: t[0],
            reps,
        }
    }
}
