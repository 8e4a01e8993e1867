//! Kernel variants that check themselves on the user's adapter before they are used.
//!
//! CI runs the parity suite on a software adapter only, so a kernel variant that a real
//! driver miscompiles (or a variant no CI adapter can run at all) would otherwise reach users
//! unchecked. So the first `GpuOps::autotune` on an adapter runs each variant the selection
//! can reach there through a few small parity cases against the CPU reference, with the
//! parity suite's tolerances (one exception: the f16-product kernel, [`F16_PRODUCTS`]), and
//! caches the verdict beside the tuning cache, keyed by adapter, driver, this crate's and
//! wgpu's versions, and the variant's shader source (includes and overrides followed), so a
//! driver update or a changed kernel is checked afresh and nothing else is. A variant that
//! fails is disabled for the process with one warning line, and the selection moves on to the
//! next candidate (`kernels::linear::select`, `GpuOps::attention_*`). `GpuOps::new` does none
//! of this: it neither times nor touches the disk; without `autotune` (guard mode,
//! `TACFILM_AUTOTUNE=0`) only the long-standing defaults run, which the CI suite checks.
//!
//! `TACFILM_DISABLE_KERNELS` (or `GpuOptions::disable_kernels`) names variants never to run,
//! by full name or by family (the part before the first `/`, e.g. `linear_reg_f16`).
//! `tacfilm info` lists every variant with its cached verdict; `tacfilm parity` runs them all.
//!
//! The runtime check runs in guard mode whatever the options say (see [`forced`]): every
//! output it makes is bracketed by guard regions and NaN-filled, so a variant that writes past
//! its output or leaves an element unwritten fails here too, not only in the CI suite and
//! `tacfilm parity`. The model's own buffers stay pooled and unguarded.
//!
//! The checks themselves (which parity cases, which tolerance) are `crate::kernel_check`'s,
//! passed in as a [`VariantCheck`]: this backend does not depend on the parity harness.
//!
//! A new kernel variant joins by adding its entries to [`registry`] (name, shader, whether the
//! adapter supports it, whether the selection can reach it), a [`Force`] arm that makes the
//! runtime run it, and its cases in `crate::kernel_check::cases_for`.

use super::kernels::LinearKernel;
use super::tune::{self, RegKernel, DIRECT_ROWS, REG_SHAPES, TILED_SHAPES};
use super::{AttentionKernel, GpuOps, GpuOptions};
use crate::parity::tolerance::Tolerance;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The f16-product `linear` (`linear_reg.wgsl` with F16_MATH): X and W are rounded to f16
/// (relative error ≤ 2⁻¹¹ each) and so is each product (≤ 2⁻¹¹), while the sum stays f32. Three
/// independent roundings give each term a relative RMS error of about 2⁻¹¹ (≈ 4.9e-4); over K
/// terms of random sign the output's NMSE is about its square, 2.4e-7. 1e-5 leaves 40× margin,
/// while a dropped K slice or a wrong tile edge shows up at NMSE ≥ 1e-3. The absolute error is
/// that RMS times √K times a term's size, a few 1e-3 at the suite's O(1) outputs; 2e-2 bounds
/// the worst element. Values beyond f16's range (65504) overflow, which the runtime check
/// would catch as Inf on a model that has them.
pub const F16_PRODUCTS: Tolerance = Tolerance {
    nmse: 1e-5,
    max_abs: 2e-2,
};

/// How the runtime is made to run one variant for its check.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Force {
    Linear(LinearKernel),
    Attention(AttentionKernel),
}

/// One kernel variant the runtime can pick.
#[derive(Clone, Debug)]
pub struct Variant {
    /// `linear_reg/8x8/16x16/bk=8`, `attention_tiled/32`, ...
    pub name: String,
    /// The op it computes.
    pub op: &'static str,
    /// Its WGSL kernel (the verdict is keyed by its source and its includes).
    pub shader: &'static str,
    pub force: Force,
    /// Why this adapter cannot run it, if it cannot.
    pub unsupported: Option<String>,
    /// Whether the selection on this `GpuOps` can reach it (what the first-run check covers);
    /// `false` where there is no `GpuOps` (`tacfilm info`).
    pub reachable: bool,
}

/// What is known of a variant on an adapter.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "verdict", rename_all = "snake_case")]
pub enum Verdict {
    Passed {
        cases: usize,
        worst_nmse: f64,
        worst_max_abs: f64,
    },
    Failed {
        why: String,
    },
    NotChecked,
    Unsupported {
        why: String,
    },
    /// Named by `TACFILM_DISABLE_KERNELS` / `GpuOptions::disable_kernels`.
    DisabledByUser,
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Verdict::Passed {
                cases,
                worst_nmse,
                worst_max_abs,
            } => write!(
                f,
                "passed ({cases} cases, worst nmse {worst_nmse:.1e}, max_abs {worst_max_abs:.1e})"
            ),
            Verdict::Failed { why } => write!(f, "failed: {why}"),
            Verdict::NotChecked => write!(f, "not checked"),
            Verdict::Unsupported { why } => write!(f, "unsupported here: {why}"),
            Verdict::DisabledByUser => write!(f, "disabled (TACFILM_DISABLE_KERNELS)"),
        }
    }
}

/// A variant's verdict, and whether it came from the cache.
#[derive(Clone, Debug, Serialize)]
pub struct VariantStatus {
    pub name: String,
    pub op: &'static str,
    #[serde(flatten)]
    pub verdict: Verdict,
    pub cached: bool,
}

/// `TACFILM_DISABLE_KERNELS`, split at commas.
pub fn disabled_from_env() -> Vec<String> {
    std::env::var("TACFILM_DISABLE_KERNELS")
        .map(|v| {
            v.split(',')
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(String::from)
                .collect()
        })
        .unwrap_or_default()
}

/// Whether `name` is named by `list`, in full or by its family.
fn named_in(list: &[String], name: &str) -> bool {
    let family = name.split('/').next().unwrap_or(name);
    list.iter().any(|d| d == name || d == family)
}

/// Per-`GpuOps` state: the variant forced for a check, and what is disabled.
pub(super) struct VerifyState {
    forced_linear: Cell<Option<LinearKernel>>,
    forced_attention: Cell<Option<AttentionKernel>>,
    disabled_by_user: Vec<String>,
    /// Variants that failed on this adapter, with why.
    failed: RefCell<BTreeMap<String, String>>,
    warnings: RefCell<Vec<String>>,
    statuses: RefCell<Vec<VariantStatus>>,
    /// Checks actually run (not read from the cache), for the tests.
    checks_run: Cell<usize>,
}

impl VerifyState {
    pub(super) fn new(opts: &GpuOptions) -> VerifyState {
        VerifyState {
            forced_linear: Cell::new(None),
            forced_attention: Cell::new(None),
            disabled_by_user: opts.disable_kernels.clone(),
            failed: RefCell::default(),
            warnings: RefCell::default(),
            statuses: RefCell::default(),
            checks_run: Cell::new(0),
        }
    }

    pub(super) fn forced_linear(&self) -> Option<LinearKernel> {
        self.forced_linear.get()
    }

    pub(super) fn forced_attention(&self) -> Option<AttentionKernel> {
        self.forced_attention.get()
    }

    pub(super) fn enabled(&self, name: &str) -> bool {
        !named_in(&self.disabled_by_user, name) && !self.failed.borrow().contains_key(name)
    }
}

impl GpuOps {
    /// The warning lines the checks printed (one per disabled variant).
    pub fn verification_warnings(&self) -> Vec<String> {
        self.verify.warnings.borrow().clone()
    }

    /// The verdicts of the last `autotune`'s checks (`first_run_checks`) or `verify_all`.
    pub fn verification(&self) -> Vec<VariantStatus> {
        self.verify.statuses.borrow().clone()
    }

    /// Checks run by this `GpuOps` rather than read from the cache.
    pub fn verification_checks_run(&self) -> usize {
        self.verify.checks_run.get()
    }

    /// The `linear` kernel an M×K product runs now.
    pub fn linear_kernel(&self, m: usize, k: usize) -> Result<LinearKernel> {
        super::kernels::select_linear(self, m, k)
    }
}

/// Subgroups of one fixed size, as `GpuOps::fixed_subgroup_size` decides from the adapter.
fn fixed_subgroup(info: &wgpu::AdapterInfo, features: wgpu::Features) -> Option<u32> {
    let (lo, hi) = (info.subgroup_min_size, info.subgroup_max_size);
    (features.contains(wgpu::Features::SUBGROUP) && lo == hi && (4..=128).contains(&lo))
        .then_some(lo)
}

/// Every `linear` variant, in the order `tacfilm info` lists them.
pub fn linear_variants() -> Vec<LinearKernel> {
    let mut v: Vec<LinearKernel> = Vec::new();
    v.extend(DIRECT_ROWS.map(|rows| LinearKernel::DirectShared { rows }));
    v.extend(DIRECT_ROWS.map(|rows| LinearKernel::Direct { rows }));
    v.push(LinearKernel::Matvec);
    v.extend(TILED_SHAPES.map(LinearKernel::Tiled));
    for f16 in [false, true] {
        v.extend(REG_SHAPES.map(|shape| LinearKernel::Reg(RegKernel { shape, f16 })));
    }
    v
}

/// Every variant the runtime can pick, for an adapter with these features and limits;
/// `ops` (when given) decides which the selection can reach.
pub fn registry(
    info: &wgpu::AdapterInfo,
    features: wgpu::Features,
    limits: &wgpu::Limits,
    ops: Option<&GpuOps>,
) -> Vec<Variant> {
    let sg = fixed_subgroup(info, features);
    let mut out = Vec::new();
    for kern in linear_variants() {
        let reachable = ops.is_some_and(|ops| {
            let t = ops.tuning();
            if ops.linear_direct() {
                // The barrier-free kernels, then the fallbacks after them.
                matches!(
                    kern,
                    LinearKernel::Direct { .. }
                        | LinearKernel::DirectShared { .. }
                        | LinearKernel::Matvec
                ) || kern == LinearKernel::Tiled(t.tiled)
                    // A tuned register-tiled kernel, and the blockings it falls back to.
                    || (t.reg.is_some() && matches!(kern, LinearKernel::Reg(_)))
            } else {
                !matches!(
                    kern,
                    LinearKernel::Direct { .. } | LinearKernel::DirectShared { .. }
                )
            }
        });
        out.push(Variant {
            name: kern.name(),
            op: "linear",
            shader: kern.shader(),
            force: Force::Linear(kern),
            unsupported: kern.unsupported(features, limits, sg),
            reachable,
        });
    }
    // The cooperative-matrix kernel in the one configuration the adapter runs it in, or, where
    // it has none, listed as unsupported under its family name.
    let coop = ops.and_then(super::kernels::coop::coop_supported);
    let kern = LinearKernel::Coop(coop.unwrap_or(super::kernels::coop::Config {
        size: 16,
        input: super::kernels::coop::CoopInput::F16,
        subgroup: 32,
    }));
    out.push(Variant {
        name: if coop.is_some() {
            kern.name()
        } else {
            "linear_coop".into()
        },
        op: "linear",
        shader: kern.shader(),
        force: Force::Linear(kern),
        unsupported: coop.is_none().then(|| {
            "no square cooperative-matrix configuration with f32 accumulation \
             (EXPERIMENTAL_COOPERATIVE_MATRIX)"
                .into()
        }),
        reachable: coop.is_some() && ops.is_some_and(|ops| !ops.linear_direct()),
    });
    for kern in AttentionKernel::variants() {
        let reachable = ops.is_some_and(|ops| match kern {
            AttentionKernel::Tiled { .. } => ops.attention_tiled(),
            AttentionKernel::Direct => ops.attention_direct(),
            AttentionKernel::RowPerThread => true,
        });
        out.push(Variant {
            name: kern.name(),
            op: "attention",
            shader: kern.shader(),
            force: Force::Attention(kern),
            unsupported: None,
            reachable,
        });
    }
    out
}

/// Runs `f` with `v`'s kernel forced on `ops`: every `linear` (or `attention`) call inside
/// runs that variant, and every tensor made inside is guarded (bracketed by guard regions and
/// NaN-filled, as in the parity suite's guard mode), so the check sees a stray write or an
/// element never written, not only wrong values. The selection and the guard mode are restored
/// when `f` returns or unwinds.
pub fn forced<R>(ops: &GpuOps, v: &Variant, f: impl FnOnce() -> R) -> R {
    let _forced = Forced::new(ops, v.force);
    f()
}

/// Runs `v`'s kernel on `ops` (forced, see [`forced`]) through its check cases against the
/// CPU reference and says whether it may be used. The checks live above this module
/// (`crate::kernel_check` holds the parity cases), so the backend does not depend on the
/// test harness.
pub type VariantCheck<'a> = &'a dyn Fn(&GpuOps, &Variant) -> Verdict;

/// Runs the variant's forced kernel, with guarded outputs, while alive; restores the
/// selection and the guard mode when dropped.
struct Forced<'a> {
    ops: &'a GpuOps,
    guard_before: bool,
}

impl<'a> Forced<'a> {
    fn new(ops: &'a GpuOps, force: Force) -> Forced<'a> {
        match force {
            Force::Linear(k) => ops.verify.forced_linear.set(Some(k)),
            Force::Attention(k) => ops.verify.forced_attention.set(Some(k)),
        }
        let guard_before = ops.buffers.set_guard(true);
        Forced { ops, guard_before }
    }
}

impl Drop for Forced<'_> {
    fn drop(&mut self) {
        self.ops.verify.forced_linear.set(None);
        self.ops.verify.forced_attention.set(None);
        self.ops.buffers.set_guard(self.guard_before);
    }
}

/// FNV-1a of a shader's source and every snippet it includes (recursively), as `get` gives
/// them (the runtime's overrides, or the embedded sources).
/// Bumped when the runtime check changes what it checks (2: outputs guarded).
const CHECK_VERSION: &str = "check-v2-guarded";

pub fn source_hash(shader: &str, get: &dyn Fn(&str) -> Option<String>) -> String {
    let mut parts = Vec::new();
    let mut todo = vec![shader.to_string()];
    while let Some(name) = todo.pop() {
        if parts.iter().any(|(n, _): &(String, String)| *n == name) {
            continue;
        }
        let src = get(&name).unwrap_or_default();
        for line in src.lines() {
            if let Some(inc) = line.trim().strip_prefix("//#include ") {
                todo.push(format!("common/{}", inc.trim()));
            }
        }
        parts.push((name, src));
    }
    parts.sort();
    // How the check itself runs is part of what a verdict vouches for: a verdict cached by an
    // older check (before its outputs were guarded) is checked afresh.
    let flat: Vec<&str> = std::iter::once(CHECK_VERSION)
        .chain(parts.iter().flat_map(|(n, s)| [n.as_str(), s.as_str()]))
        .collect();
    format!("{:016x}", tune::fnv1a_str(&flat))
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct CacheEntry {
    variant: String,
    source: String,
    passed: bool,
    detail: String,
    worst_nmse: f64,
    worst_max_abs: f64,
    cases: usize,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct CacheFile {
    adapter: String,
    backend: String,
    driver: String,
    wgpu: String,
    entries: Vec<CacheEntry>,
}

impl CacheEntry {
    fn verdict(&self) -> Verdict {
        if self.passed {
            Verdict::Passed {
                cases: self.cases,
                worst_nmse: self.worst_nmse,
                worst_max_abs: self.worst_max_abs,
            }
        } else {
            Verdict::Failed {
                why: self.detail.clone(),
            }
        }
    }
}

/// The verdict cache of an adapter in `dir`: one JSON file beside the tuning cache.
pub fn cache_path(dir: &Path, info: &wgpu::AdapterInfo) -> PathBuf {
    dir.join(format!("verify-{:016x}.json", tune::adapter_hash(info)))
}

fn load(path: &Path) -> CacheFile {
    std::fs::read(path)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default()
}

fn record(file: &mut CacheFile, name: &str, source: &str, verdict: &Verdict) {
    file.entries.retain(|e| e.variant != name);
    let (passed, detail, cases, worst_nmse, worst_max_abs) = match verdict {
        Verdict::Passed {
            cases,
            worst_nmse,
            worst_max_abs,
        } => (true, String::new(), *cases, *worst_nmse, *worst_max_abs),
        Verdict::Failed { why } => (false, why.clone(), 0, 0.0, 0.0),
        _ => return,
    };
    file.entries.push(CacheEntry {
        variant: name.to_string(),
        source: source.to_string(),
        passed,
        detail,
        worst_nmse,
        worst_max_abs,
        cases,
    });
}

fn save(path: &Path, info: &wgpu::AdapterInfo, mut file: CacheFile) -> Result<()> {
    file.adapter = info.name.clone();
    file.backend = format!("{:?}", info.backend);
    file.driver = format!("{} {}", info.driver, info.driver_info);
    file.wgpu = tune::WGPU_VERSION.to_string();
    let text = serde_json::to_vec_pretty(&file).context("encoding the verdict cache")?;
    crate::files::write_atomic(path, &text)
}

/// Disable `v` on `ops` with one warning line.
fn disable(ops: &GpuOps, v: &Variant, why: &str, cached: bool) {
    let line = format!(
        "warning: kernel variant {} failed its check on {}{} and is disabled, the next candidate runs instead: {why}",
        v.name,
        ops.info().name,
        if cached { " (cached verdict)" } else { "" }
    );
    eprintln!("{line}");
    ops.verify.warnings.borrow_mut().push(line);
    ops.verify
        .failed
        .borrow_mut()
        .insert(v.name.clone(), why.to_string());
}

/// The first-run check (`GpuOps::autotune` calls it): every variant the selection can reach
/// on `ops` gets its cached verdict, or is checked now by `check` and the verdict cached;
/// failures are disabled. Variants the user disabled or the adapter cannot run are skipped.
pub fn first_run_checks(ops: &GpuOps, check: VariantCheck<'_>) {
    let dir = tune::cache_dir();
    run_checks(ops, dir.as_deref(), None, check);
}

/// Every supported variant that `keep` keeps, checked now by `check`, cache or not
/// (`tacfilm parity`); the verdicts are cached for later runs.
pub fn verify_all(
    ops: &GpuOps,
    keep: &dyn Fn(&Variant) -> bool,
    check: VariantCheck<'_>,
) -> Vec<VariantStatus> {
    let dir = tune::cache_dir();
    run_checks(ops, dir.as_deref(), Some(keep), check)
}

/// `all`: check every variant it keeps afresh; `None`: the first-run rule (reachable ones,
/// cached verdicts honoured).
fn run_checks(
    ops: &GpuOps,
    dir: Option<&Path>,
    all: Option<&dyn Fn(&Variant) -> bool>,
    check: VariantCheck<'_>,
) -> Vec<VariantStatus> {
    let info = ops.info();
    let path = dir.map(|d| cache_path(d, info));
    let mut file = path.as_deref().map(load).unwrap_or_default();
    let mut changed = false;
    let mut statuses = Vec::new();
    let get = |n: &str| ops.shader_source(n).ok();
    for v in registry(info, ops.features(), ops.limits(), Some(ops)) {
        if all.is_some_and(|keep| !keep(&v)) {
            continue;
        }
        let status = |verdict: Verdict, cached: bool| VariantStatus {
            name: v.name.clone(),
            op: v.op,
            verdict,
            cached,
        };
        if let Some(why) = &v.unsupported {
            statuses.push(status(Verdict::Unsupported { why: why.clone() }, false));
            continue;
        }
        if named_in(&ops.verify.disabled_by_user, &v.name) {
            statuses.push(status(Verdict::DisabledByUser, false));
            continue;
        }
        if all.is_none() && !v.reachable {
            statuses.push(status(Verdict::NotChecked, false));
            continue;
        }
        let source = source_hash(v.shader, &get);
        let cached = file
            .entries
            .iter()
            .find(|e| e.variant == v.name && e.source == source)
            .filter(|_| all.is_none())
            .map(CacheEntry::verdict);
        let (verdict, from_cache) = match cached {
            Some(verdict) => (verdict, true),
            None => {
                let verdict = forced(ops, &v, || check(ops, &v));
                ops.verify.checks_run.set(ops.verify.checks_run.get() + 1);
                record(&mut file, &v.name, &source, &verdict);
                changed = true;
                (verdict, false)
            }
        };
        if let Verdict::Failed { why } = &verdict {
            disable(ops, &v, why, from_cache);
        } else {
            ops.verify.failed.borrow_mut().remove(&v.name);
        }
        statuses.push(status(verdict, from_cache));
    }
    if let (true, Some(path)) = (changed, &path) {
        if let Err(e) = save(path, info, file) {
            eprintln!("warning: kernel verdicts not cached: {e:#}");
        }
    }
    *ops.verify.statuses.borrow_mut() = statuses.clone();
    statuses
}

/// What is known of every variant on an adapter without opening it (`tacfilm info`): the
/// cached verdicts from `dir`, "not checked" where there is none.
pub fn cached_statuses(
    adapter: &wgpu::Adapter,
    dir: Option<&Path>,
    disabled_by_user: &[String],
) -> Vec<VariantStatus> {
    let info = adapter.get_info();
    let file = dir.map(|d| load(&cache_path(d, &info))).unwrap_or_default();
    let get = |n: &str| super::shader::source(n).map(str::to_string);
    registry(&info, adapter.features(), &adapter.limits(), None)
        .into_iter()
        .map(|v| {
            let source = source_hash(v.shader, &get);
            let verdict = if let Some(why) = v.unsupported.clone() {
                Verdict::Unsupported { why }
            } else if named_in(disabled_by_user, &v.name) {
                Verdict::DisabledByUser
            } else {
                file.entries
                    .iter()
                    .find(|e| e.variant == v.name && e.source == source)
                    .map_or(Verdict::NotChecked, CacheEntry::verdict)
            };
            let cached = matches!(verdict, Verdict::Passed { .. } | Verdict::Failed { .. });
            VariantStatus {
                name: v.name,
                op: v.op,
                verdict,
                cached,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_families_disable_what_they_name() {
        let list = vec![
            "linear_reg_f16".to_string(),
            "linear_tiled/16x8/bk=16".into(),
        ];
        assert!(named_in(&list, "linear_reg_f16/8x8/16x16/bk=8"));
        assert!(!named_in(&list, "linear_reg/8x8/16x16/bk=8"));
        assert!(named_in(&list, "linear_tiled/16x8/bk=16"));
        assert!(!named_in(&list, "linear_tiled/16x16/bk=16"));
    }

    #[test]
    fn variant_names_are_unique() {
        let mut names: Vec<String> = linear_variants().iter().map(|k| k.name()).collect();
        names.extend(AttentionKernel::variants().iter().map(|k| k.name()));
        let n = names.len();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), n);
    }

    #[test]
    fn the_source_hash_follows_includes() {
        let base = |n: &str| crate::gpu::shader::source(n).map(str::to_string);
        let a = source_hash("linear_reg", &base);
        let changed = |n: &str| {
            let s = base(n)?;
            Some(if n == "common/weights" {
                s + "\n// changed"
            } else {
                s
            })
        };
        assert_ne!(a, source_hash("linear_reg", &changed));
        assert_eq!(a, source_hash("linear_reg", &base));
    }
}
