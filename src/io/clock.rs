//! The one time base of a run: devices stamp their frames with it and the log records it.

use std::sync::Arc;

/// Nanoseconds on the run's clock, shared by the loop, the devices and the log.
pub type Clock = Arc<dyn Fn() -> u64 + Send + Sync>;

/// UNIX time in ns at the start, advanced by the monotonic clock: Foxglove shows wall-clock
/// times, and a clock adjustment during the run never reorders its steps.
pub fn run_clock() -> Clock {
    let start = std::time::Instant::now();
    let unix0 = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    Arc::new(move || unix0 + start.elapsed().as_nanos() as u64)
}
