//! Per-adapter tuning of `linear`'s blocking: measured once, at the first `GpuOps::autotune`
//! on an adapter, and cached on disk by adapter and kernel source. Tuning is always an explicit
//! step (`GpuOps::autotune`, or `crate::kernel_check::tuned` = `new` + `autotune` with the parity cases as the variants' check): `GpuOps::new` does no
//! timing and no disk I/O, so the parity suite, guard mode and tests that want the defaults
//! never pay for it.
//!
//! What is tuned is the one kernel the adapter runs for most of a step: on CPU adapters the
//! barrier-free kernel's rows per invocation (`DIRECT_ROWS`), on GPUs the tiled kernel's
//! workgroup shape and K step (`TILED_SHAPES`) and whether the register-tiled kernel
//! (`REG_SHAPES`, f32 or f16 products) beats it. Every candidate is in the parity suite, and
//! `autotune` first runs each reachable variant's own check on the adapter (`gpu::verify`), so
//! the tuner only ever times variants that passed there. Each output's sum runs in the same
//! order whatever the blocking, so the choice changes speed, not results, except for the
//! f16-product kernel, whose products are rounded to f16 (its tolerance: `verify`).
//!
//! The cache lives in `$TACFILM_CACHE_DIR`, else `$XDG_CACHE_HOME/tacfilm`, else
//! `~/.cache/tacfilm`, one small JSON file per adapter. `TACFILM_AUTOTUNE=0` skips tuning and
//! uses the defaults; a cache that cannot be written costs a warning and a re-measure next time.

use super::kernels::select_linear as select;
use super::{GpuOps, GpuOptions, LinearKernel};
use crate::dtype::DType;
use crate::ops::{Act, HostWeight, Ops};
use crate::rng::SplitMix64;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::cell::{Cell, RefCell};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Rows of Y per invocation of the barrier-free kernel. 32 rows would be ~13 % faster again
/// on lavapipe with shared X loads, but each such pipeline takes seconds longer to compile,
/// which every first run on a machine would pay.
pub const DIRECT_ROWS: [u32; 3] = [4, 8, 16];

/// Workgroup shape and K step of the tiled kernel (each thread keeps 4×4 outputs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TiledShape {
    pub wg_x: u32,
    pub wg_y: u32,
    pub bk: u32,
}

pub const TILED_SHAPES: [TiledShape; 4] = [
    TiledShape {
        wg_x: 16,
        wg_y: 16,
        bk: 16,
    },
    TiledShape {
        wg_x: 16,
        wg_y: 16,
        bk: 32,
    },
    TiledShape {
        wg_x: 16,
        wg_y: 8,
        bk: 16,
    },
    TiledShape {
        wg_x: 8,
        wg_y: 8,
        bk: 32,
    },
];

/// Workgroup shape, outputs per thread (TM rows × TN columns, multiples of 4) and K step of
/// the register-tiled kernel (`linear_reg.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegShape {
    pub wg_x: u32,
    pub wg_y: u32,
    pub tm: u32,
    pub tn: u32,
    pub bk: u32,
}

/// 128×128, 64×128 and 128×64 output tiles per workgroup of 256 or 128 threads, and 64×64 for
/// adapters with little workgroup memory or small products; 16-24 KiB of f32 tiles (double
/// buffered), half that with f16 tiles.
pub const REG_SHAPES: [RegShape; 4] = [
    RegShape {
        wg_x: 16,
        wg_y: 16,
        tm: 8,
        tn: 8,
        bk: 8,
    },
    RegShape {
        wg_x: 16,
        wg_y: 8,
        tm: 8,
        tn: 8,
        bk: 16,
    },
    RegShape {
        wg_x: 16,
        wg_y: 16,
        tm: 8,
        tn: 4,
        bk: 16,
    },
    RegShape {
        wg_x: 8,
        wg_y: 8,
        tm: 8,
        tn: 8,
        bk: 16,
    },
];

/// The register-tiled kernel in one blocking, with f32 or f16 products.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegKernel {
    pub shape: RegShape,
    pub f16: bool,
}

/// The blockings `linear` uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LinearTuning {
    pub direct_rows: u32,
    pub tiled: TiledShape,
    /// On GPUs, for M > 8: the register-tiled kernel where the tuner found it faster than the
    /// best tiled shape (`None`: the tiled kernel at `tiled`).
    #[serde(default)]
    pub reg: Option<RegKernel>,
    /// On GPUs with a cooperative-matrix configuration, for M > 8: the tensor-core kernel goes
    /// first, because the tuner timed it faster than the register-tiled or tiled choice above.
    /// Untimed (the defaults, a cache from before it was timed): `false`.
    #[serde(default)]
    pub coop: bool,
}

impl Default for LinearTuning {
    fn default() -> Self {
        LinearTuning {
            direct_rows: 8,
            tiled: TILED_SHAPES[0],
            reg: None,
            coop: false,
        }
    }
}

/// Where the tuning came from, for `tacfilm info` and the bench header.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub enum TuningSource {
    Default,
    /// Set through `GpuOptions`.
    Options,
    Cached(PathBuf),
    Measured(PathBuf),
    /// Measured, but the cache file could not be written.
    MeasuredUncached,
}

/// The blockings a `GpuOps` uses now, where they came from, and what its options fix.
pub(super) struct TuningState {
    current: Cell<LinearTuning>,
    source: RefCell<TuningSource>,
    /// Whether `autotune` may read the cache or measure: `GpuOptions::autotune`, never in
    /// guard mode.
    enabled: bool,
    /// `GpuOptions::linear_direct_rows` / `linear_tiled` / `linear_reg`: win over any tuning.
    direct_rows: Option<u32>,
    tiled: Option<TiledShape>,
    reg: Option<RegKernel>,
}

impl TuningState {
    /// The defaults, with what the options fix on top.
    pub(super) fn new(opts: &GpuOptions) -> TuningState {
        let state = TuningState {
            current: Cell::new(LinearTuning::default()),
            source: RefCell::new(TuningSource::Default),
            enabled: opts.autotune && !opts.guard,
            direct_rows: opts.linear_direct_rows,
            tiled: opts.linear_tiled,
            reg: opts.linear_reg,
        };
        state.apply(LinearTuning::default(), TuningSource::Default);
        state
    }

    /// Use `t` (from `source`) with the fixed blockings on top; a fixed one makes the source
    /// `Options`.
    fn apply(&self, mut t: LinearTuning, source: TuningSource) {
        if let Some(r) = self.direct_rows {
            t.direct_rows = r;
        }
        if let Some(s) = self.tiled {
            t.tiled = s;
        }
        if let Some(r) = self.reg {
            t.reg = Some(r);
        }
        let fixed = self.direct_rows.is_some() || self.tiled.is_some() || self.reg.is_some();
        self.current.set(t);
        *self.source.borrow_mut() = if fixed { TuningSource::Options } else { source };
    }

    pub(super) fn get(&self) -> LinearTuning {
        self.current.get()
    }

    pub(super) fn set(&self, t: LinearTuning) {
        self.current.set(t);
    }

    pub(super) fn source(&self) -> TuningSource {
        self.source.borrow().clone()
    }
}

impl GpuOps {
    /// Tune `linear`'s blocking for this adapter: the cached choice, else measured now (about
    /// a second on a CPU adapter) and cached. Does nothing when `GpuOptions::autotune` is off
    /// or in guard mode; blockings the options fix stay as fixed. A failure costs a warning
    /// and leaves the defaults. Returns where the blockings in use came from.
    ///
    /// `check` is each variant's check (`crate::kernel_check::autotune` passes the parity
    /// cases'), run with the variant forced.
    pub fn autotune(&self, check: super::verify::VariantCheck<'_>) -> TuningSource {
        if self.tuning.enabled {
            // Every variant the selection may reach is checked on this adapter first (or its
            // cached verdict read), so timing only ever picks between passing kernels.
            super::verify::first_run_checks(self, check);
            match load_or_measure(self, None) {
                Ok((t, source)) => self.tuning.apply(t, source),
                Err(e) => eprintln!("warning: linear tuning failed, using defaults: {e:#}"),
            }
        }
        self.tuning_source()
    }
}

#[derive(Serialize, Deserialize)]
struct CacheFile {
    adapter: String,
    backend: String,
    driver: String,
    key: String,
    tuning: LinearTuning,
    /// Candidate label and its median milliseconds on the tuning shape.
    timings_ms: Vec<(String, f64)>,
    shape_mkn: [usize; 3],
}

/// M, K, N of the product timed per candidate on CPU adapters: a ViT-sized product small
/// enough that the whole tuning takes about a second there.
const SHAPE: [usize; 3] = [256, 512, 1024];
/// On GPUs: large enough (4.3 GFLOP) that the kernel, not the submit, is timed.
const SHAPE_GPU: [usize; 3] = [512, 2048, 2048];

pub fn cache_dir() -> Option<PathBuf> {
    let env = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    env("TACFILM_CACHE_DIR")
        .or_else(|| env("XDG_CACHE_HOME").map(|d| d.join("tacfilm")))
        .or_else(|| env("HOME").map(|h| h.join(".cache").join("tacfilm")))
}

fn fnv1a(bytes: &[u8], mut h: u64) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

/// The wgpu release this build links (checked against Cargo.lock by a test): part of every
/// cache key, since a new wgpu changes the shader translation.
pub const WGPU_VERSION: &str = "30.0.2";

pub(crate) fn fnv1a_str(parts: &[&str]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325;
    for part in parts {
        h = fnv1a(part.as_bytes(), h);
        h = fnv1a(&[0], h);
    }
    h
}

/// The adapter part of the cache keys: the adapter, its driver, this crate's and wgpu's
/// versions.
pub(crate) fn adapter_hash(info: &wgpu::AdapterInfo) -> u64 {
    fnv1a_str(&[
        info.name.as_str(),
        &format!("{:?}", info.backend),
        &format!("{}:{}", info.vendor, info.device),
        info.driver.as_str(),
        info.driver_info.as_str(),
        env!("CARGO_PKG_VERSION"),
        WGPU_VERSION,
    ])
}

/// The cache key: the adapter part and the kernel sources, so a driver update or a changed
/// kernel is measured afresh.
pub fn cache_key(info: &wgpu::AdapterInfo) -> String {
    let mut h = adapter_hash(info);
    for name in [
        "linear",
        "linear_direct",
        "linear_direct_sg",
        "linear_reg",
        "linear_coop",
        "common/linear_io",
        "common/direct_io",
        "common/weights",
    ] {
        h = fnv1a(super::shader::source(name).unwrap_or("").as_bytes(), h);
    }
    format!("{h:016x}")
}

pub fn cache_path(dir: &Path, info: &wgpu::AdapterInfo) -> PathBuf {
    dir.join(format!("linear-{}.json", cache_key(info)))
}

/// The cached tuning for an adapter in `dir`, if any (no measuring). A file that does not
/// parse, or names a candidate this build does not have, counts as absent.
pub fn cached(dir: &Path, info: &wgpu::AdapterInfo) -> Option<(LinearTuning, PathBuf)> {
    let path = cache_path(dir, info);
    let file: CacheFile = serde_json::from_slice(&std::fs::read(&path).ok()?).ok()?;
    (file.key == cache_key(info) && valid(&file.tuning)).then_some((file.tuning, path))
}

fn valid(t: &LinearTuning) -> bool {
    DIRECT_ROWS.contains(&t.direct_rows)
        && TILED_SHAPES.contains(&t.tiled)
        && t.reg.is_none_or(|r| REG_SHAPES.contains(&r.shape))
}

/// The cached tuning from `dir` (the default cache directory if `None`), or measure it now
/// and cache it there.
pub fn load_or_measure(ops: &GpuOps, dir: Option<&Path>) -> Result<(LinearTuning, TuningSource)> {
    let dir = dir.map(Path::to_path_buf).or_else(cache_dir);
    if let Some((t, path)) = dir.as_deref().and_then(|d| cached(d, ops.info())) {
        return Ok((t, TuningSource::Cached(path)));
    }
    let (tuning, timings, shape) = measure(ops)?;
    let info = ops.info();
    let file = CacheFile {
        adapter: info.name.clone(),
        backend: format!("{:?}", info.backend),
        driver: format!("{} {}", info.driver, info.driver_info),
        key: cache_key(info),
        tuning,
        timings_ms: timings,
        shape_mkn: shape,
    };
    let source = match dir.map(|d| cache_path(&d, info)) {
        Some(path) => match crate::files::write_atomic(&path, &serde_json::to_vec_pretty(&file)?) {
            Ok(()) => TuningSource::Measured(path),
            Err(e) => {
                eprintln!("warning: linear tuning not cached: {e:#}");
                TuningSource::MeasuredUncached
            }
        },
        None => TuningSource::MeasuredUncached,
    };
    Ok((tuning, source))
}

/// Time every enabled candidate of the kernels this adapter runs (f32 weights; one warm-up,
/// the median of three) and keep the fastest. CPU adapters: the barrier-free kernel's row
/// blockings. GPUs: the tiled shapes and the register-tiled variants (the best tiled shape is
/// kept either way, as the fallback should the register-tiled one be disabled later), then the
/// cooperative-matrix kernel, which goes first only if it beat them (`LinearTuning::coop`).
fn measure(ops: &GpuOps) -> Result<(LinearTuning, Vec<(String, f64)>, [usize; 3])> {
    let shape = if ops.is_software() { SHAPE } else { SHAPE_GPU };
    let [m, k, n] = shape;
    let mut rng = SplitMix64::new(7);
    let x = ops.upload(&rng.vec(m * k, 1.0), m, k)?;
    let w = ops.upload_weight(&HostWeight::from_f32(
        DType::F32,
        n,
        k,
        &rng.vec(n * k, 0.05),
    ))?;
    let saved = ops.tuning();
    // The median time of `t`, or `None` where the selection would not run `wanted` with it
    // (the variant is disabled or does not apply).
    let time = |t: LinearTuning, wanted: &dyn Fn(LinearKernel) -> bool| -> Result<Option<f64>> {
        ops.set_tuning(t);
        if !wanted(select(ops, m, k)?) {
            return Ok(None);
        }
        let mut ms = Vec::new();
        for rep in 0..4 {
            let start = Instant::now();
            let y = ops.linear(&x, &w, None, Act::None)?;
            ops.sync()?;
            drop(y);
            if rep > 0 {
                ms.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
        ms.sort_by(f64::total_cmp);
        Ok(Some(ms[ms.len() / 2]))
    };
    let mut timings = Vec::new();
    let result = (|| {
        if ops.linear_direct() {
            let mut best = (f64::INFINITY, saved);
            for &rows in &DIRECT_ROWS {
                let t = LinearTuning {
                    direct_rows: rows,
                    ..saved
                };
                let mut label = String::new();
                let is_rows = |kern: LinearKernel| match kern {
                    LinearKernel::Direct { rows: r } | LinearKernel::DirectShared { rows: r } => {
                        r == rows
                    }
                    _ => false,
                };
                if let Some(ms) = time(t, &is_rows)? {
                    label.push_str(&select(ops, m, k)?.name());
                    timings.push((label, ms));
                    if ms < best.0 {
                        best = (ms, t);
                    }
                }
            }
            return Ok(best.1);
        }
        // Tiled and register-tiled first, with the tensor-core kernel out of the way.
        let saved = LinearTuning {
            coop: false,
            ..saved
        };
        let mut best_tiled = (f64::INFINITY, saved.tiled);
        for &shape in &TILED_SHAPES {
            let kern = LinearKernel::Tiled(shape);
            let t = LinearTuning {
                tiled: shape,
                reg: None,
                ..saved
            };
            if let Some(ms) = time(t, &|c| c == kern)? {
                timings.push((kern.name(), ms));
                if ms < best_tiled.0 {
                    best_tiled = (ms, shape);
                }
            }
        }
        let mut best_reg: (f64, Option<RegKernel>) = (best_tiled.0, None);
        for f16 in [false, true] {
            for &shape in &REG_SHAPES {
                let r = RegKernel { shape, f16 };
                let kern = LinearKernel::Reg(r);
                let t = LinearTuning {
                    tiled: best_tiled.1,
                    reg: Some(r),
                    ..saved
                };
                if let Some(ms) = time(t, &|c| c == kern)? {
                    timings.push((kern.name(), ms));
                    if ms < best_reg.0 {
                        best_reg = (ms, Some(r));
                    }
                }
            }
        }
        let chosen = LinearTuning {
            tiled: best_tiled.1,
            reg: best_reg.1,
            ..saved
        };
        // Then the cooperative-matrix kernel against that choice: first only where faster.
        let coop = LinearTuning {
            coop: true,
            ..chosen
        };
        let coop_ms = time(coop, &|c| matches!(c, LinearKernel::Coop(_)))?;
        if let (Some(ms), Some(kern)) = (coop_ms, super::kernels::coop::coop_supported(ops)) {
            timings.push((LinearKernel::Coop(kern).name(), ms));
        }
        Ok::<_, anyhow::Error>(LinearTuning {
            coop: coop_first(coop_ms, best_reg.0),
            ..chosen
        })
    })();
    ops.set_tuning(saved);
    let best = result.context("timing the linear candidates")?;
    Ok((best, timings, shape))
}

/// Whether the tensor-core kernel goes first: it ran (supported, passed its check, enabled)
/// and beat the best register-tiled or tiled time.
fn coop_first(coop_ms: Option<f64>, best_other_ms: f64) -> bool {
    coop_ms.is_some_and(|ms| ms < best_other_ms)
}

#[cfg(test)]
mod tests {
    use super::{coop_first, LinearTuning};

    #[test]
    fn the_tensor_core_kernel_goes_first_only_when_timed_faster() {
        assert!(coop_first(Some(1.0), 2.0));
        assert!(!coop_first(Some(2.0), 2.0));
        assert!(!coop_first(Some(3.0), 2.0));
        // Not run (unsupported, disabled or failed its check): never first.
        assert!(!coop_first(None, f64::INFINITY));
        assert!(!LinearTuning::default().coop);
        // A cache written before the kernel was timed reads as untimed.
        let old = r#"{"direct_rows": 8, "tiled": {"wg_x": 16, "wg_y": 16, "bk": 16}}"#;
        assert!(!serde_json::from_str::<LinearTuning>(old).unwrap().coop);
    }

    #[test]
    fn the_wgpu_version_in_the_cache_key_is_the_linked_one() {
        let lock = include_str!("../../Cargo.lock");
        let entry = lock
            .split("[[package]]")
            .find(|p| p.contains("\nname = \"wgpu\"\n"))
            .expect("wgpu in Cargo.lock");
        assert!(
            entry.contains(&format!("\nversion = \"{}\"\n", super::WGPU_VERSION)),
            "tune::WGPU_VERSION is stale: {entry}"
        );
    }
}
