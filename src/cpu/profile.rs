//! Per-op timing of the CPU backend, switched on with `TACFILM_CPU_PROFILE=1`.
//!
//! Each [`crate::ops::Ops`] call of a profiled [`super::CpuOps`] adds its wall time and the
//! process's CPU time (user + system, all threads: `CLOCK_PROCESS_CPUTIME_ID`) to its op's
//! entry. Ops run one after the other on the calling thread and the rayon workers only run
//! work an op hands them, so CPU time over wall time within an op is the number of cores that
//! op kept busy (spinning workers waiting for work count as busy, as they do for any profiler
//! reading the kernel's accounting).

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The environment variable that turns profiling on (any value but `0` or empty).
pub const ENV: &str = "TACFILM_CPU_PROFILE";

pub fn enabled_by_env() -> bool {
    std::env::var_os(ENV).is_some_and(|v| !v.is_empty() && v != "0")
}

/// CPU time used by the whole process so far (all threads).
pub fn process_cpu() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; the clock id is a constant Linux and macOS know.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return Duration::ZERO;
    }
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// Minor page faults of the whole process so far (a fresh page the kernel zeroes on first
/// touch: what each newly allocated large buffer costs).
pub fn process_faults() -> u64 {
    process_usage().minor_faults
}

/// What `getrusage` says of the whole process so far (zeros where the call fails).
#[derive(Clone, Copy, Debug, Default)]
pub struct ProcessUsage {
    pub minor_faults: u64,
    pub major_faults: u64,
    /// The peak resident set, bytes (Linux reports KiB).
    pub peak_rss_bytes: u64,
}

pub fn process_usage() -> ProcessUsage {
    // SAFETY: `ru` is a valid out-pointer for `getrusage`.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) } != 0 {
        return ProcessUsage::default();
    }
    ProcessUsage {
        minor_faults: ru.ru_minflt as u64,
        major_faults: ru.ru_majflt as u64,
        peak_rss_bytes: ru.ru_maxrss as u64 * 1024,
    }
}

/// Reset the kernel's peak resident set mark (`VmHWM`) to the current resident set, so that
/// [`peak_rss`] says what was reached after this call (Linux 4.0 and later: `clear_refs` 5;
/// false where that cannot be done). `getrusage`'s `ru_maxrss` is not reset by it.
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// `VmHWM` of `/proc/self/status`: the peak resident set since the process started or since
/// [`reset_peak_rss`], bytes (Linux).
pub fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

#[derive(Clone, Copy, Default, Debug)]
pub struct Entry {
    pub calls: u64,
    pub wall: Duration,
    pub cpu: Duration,
    pub faults: u64,
}

/// Time per op name since the profile was made.
#[derive(Debug)]
pub struct Profile {
    start: Instant,
    cpu0: Duration,
    entries: Mutex<BTreeMap<&'static str, Entry>>,
}

impl Default for Profile {
    fn default() -> Self {
        Profile {
            start: Instant::now(),
            cpu0: process_cpu(),
            entries: Mutex::new(BTreeMap::new()),
        }
    }
}

/// Ops that are part of loading, not of a step: reported apart from the step's ops.
const LOAD_OPS: [&str; 1] = ["upload_weight"];

/// Parts of an op ([`part`]) are named with this prefix and left out of the totals.
pub const PART: &str = "· ";

std::thread_local! {
    /// The profile of the op running on this thread, for [`part`].
    static CURRENT: std::cell::Cell<*const Profile> = const { std::cell::Cell::new(std::ptr::null()) };
}

/// Times a part of the op running on this thread (named `· name` in the table) when that op
/// is being profiled.
pub fn part(name: &'static str) -> Option<Guard<'static>> {
    let p = CURRENT.with(|c| c.get());
    // SAFETY: `CURRENT` is set only while a `Guard` of that profile is alive on this thread,
    // and parts end within their op.
    (!p.is_null()).then(|| unsafe { &*p }.time_inner(name, false))
}

/// Adds the time from its creation to its drop to `op`'s entry.
pub struct Guard<'a> {
    profile: &'a Profile,
    op: &'static str,
    /// The guard of an op (not a part): clears `CURRENT` when it ends.
    top: bool,
    wall0: Instant,
    cpu0: Duration,
    faults0: u64,
}

impl Drop for Guard<'_> {
    fn drop(&mut self) {
        let wall = self.wall0.elapsed();
        let cpu = process_cpu().saturating_sub(self.cpu0);
        let faults = process_faults().saturating_sub(self.faults0);
        let mut e = self
            .profile
            .entries
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let en = e.entry(self.op).or_default();
        en.calls += 1;
        en.wall += wall;
        en.cpu += cpu;
        en.faults += faults;
        drop(e);
        if self.top {
            CURRENT.with(|c| c.set(std::ptr::null()));
        }
    }
}

impl Profile {
    pub fn time(&self, op: &'static str) -> Guard<'_> {
        // An op inside another (the default `linear_residual` calls `linear`) is timed as a
        // part would be in its own row; the outer one owns `CURRENT`.
        let top = CURRENT.with(|c| {
            let free = c.get().is_null();
            if free {
                c.set(self as *const Profile);
            }
            free
        });
        self.time_inner(op, top)
    }

    fn time_inner<'a>(&'a self, op: &'static str, top: bool) -> Guard<'a> {
        Guard {
            profile: self,
            op,
            top,
            faults0: process_faults(),
            wall0: Instant::now(),
            cpu0: process_cpu(),
        }
    }

    pub fn entries(&self) -> BTreeMap<&'static str, Entry> {
        self.entries
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// A markdown table of the step ops, slowest first, with calls and milliseconds divided by
    /// `steps` (the number of policy steps the profile covers), each op's share of the ops'
    /// total and the cores it kept busy; then the load ops and the whole process since the
    /// profile began.
    pub fn report(&self, steps: usize) -> String {
        let steps = steps.max(1) as f64;
        let entries = self.entries();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let busy = |e: &Entry| {
            if e.wall.is_zero() {
                0.0
            } else {
                e.cpu.as_secs_f64() / e.wall.as_secs_f64()
            }
        };
        let mut step: Vec<(&str, Entry)> = entries
            .iter()
            .filter(|(k, _)| !LOAD_OPS.contains(k) && !k.starts_with(PART))
            .map(|(k, v)| (*k, *v))
            .collect();
        step.sort_by_key(|(_, e)| std::cmp::Reverse(e.wall));
        let total = step.iter().fold(Entry::default(), |mut t, (_, e)| {
            t.calls += e.calls;
            t.wall += e.wall;
            t.cpu += e.cpu;
            t.faults += e.faults;
            t
        });
        let mut s = format!(
            "cpu profile: per step, mean of {steps} steps\n\
             | op | calls | ms | share | cores busy | page faults |\n|---|---:|---:|---:|---:|---:|\n"
        );
        for (name, e) in &step {
            s += &format!(
                "| {name} | {:.0} | {:.1} | {:.1}% | {:.2} | {:.0} |\n",
                e.calls as f64 / steps,
                ms(e.wall) / steps,
                100.0 * e.wall.as_secs_f64() / total.wall.as_secs_f64().max(1e-12),
                busy(e),
                e.faults as f64 / steps
            );
        }
        s += &format!(
            "| **total** | {:.0} | {:.1} | 100% | {:.2} | {:.0} |\n",
            total.calls as f64 / steps,
            ms(total.wall) / steps,
            busy(&total),
            total.faults as f64 / steps
        );
        let mut parts: Vec<(&str, Entry)> = entries
            .iter()
            .filter(|(k, _)| k.starts_with(PART))
            .map(|(k, v)| (*k, *v))
            .collect();
        parts.sort_by_key(|(_, e)| std::cmp::Reverse(e.wall));
        for (name, e) in &parts {
            s += &format!(
                "| {name} | {:.0} | {:.1} | {:.1}% | {:.2} | {:.0} |\n",
                e.calls as f64 / steps,
                ms(e.wall) / steps,
                100.0 * e.wall.as_secs_f64() / total.wall.as_secs_f64().max(1e-12),
                busy(e),
                e.faults as f64 / steps
            );
        }
        for name in LOAD_OPS {
            if let Some(e) = entries.get(name) {
                s += &format!(
                    "load: {name} {} calls, {:.1} ms, {:.2} cores busy\n",
                    e.calls,
                    ms(e.wall),
                    busy(e)
                );
            }
        }
        let wall = self.start.elapsed();
        let cpu = process_cpu().saturating_sub(self.cpu0);
        s += &format!(
            "process since the backend was made: wall {:.1} ms, cpu {:.1} ms, {:.2} cores busy \
             ({} threads)\n",
            ms(wall),
            ms(cpu),
            cpu.as_secs_f64() / wall.as_secs_f64().max(1e-12),
            rayon::current_num_threads()
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_calls_and_time() {
        let p = Profile::default();
        for _ in 0..3 {
            let _g = p.time("rope");
            std::thread::sleep(Duration::from_millis(1));
        }
        let e = p.entries()["rope"];
        assert_eq!(e.calls, 3);
        assert!(e.wall >= Duration::from_millis(3));
        let r = p.report(1);
        assert!(r.contains("| rope | 3 |"), "{r}");
        let _ = process_faults();
    }
}
