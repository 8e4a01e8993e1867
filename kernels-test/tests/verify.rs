//! The first-run self-check (`tacfilm::gpu::verify`): a deliberately wrong kernel variant is
//! caught on the adapter, disabled with one warning line, its verdict cached, and the selection
//! moves on to the next candidate with right results; a cached "failed" verdict is honoured
//! without running the check again. The GPU selection order is forced on CPU adapters
//! (`linear_direct: Some(false)`) so that lavapipe runs it. (Its own test binary: it sets
//! `TACFILM_CACHE_DIR`.)

use kernels_test::{assert_all_pass, env_options, run_quiet};
use std::path::PathBuf;
use std::sync::Mutex;
use tacfilm::dtype::DType;
use tacfilm::gpu::{
    verify, AttentionKernel, GpuOps, GpuOptions, LinearKernel, RegKernel, REG_SHAPES, TILED_SHAPES,
};
use tacfilm::ops::Act;
use tacfilm::parity::Case;

/// The tests share the process's `TACFILM_CACHE_DIR`.
static CACHE_DIR: Mutex<()> = Mutex::new(());

const REG: RegKernel = RegKernel {
    shape: REG_SHAPES[0],
    f16: false,
};

/// A fresh cache directory, set as `TACFILM_CACHE_DIR`.
fn fresh_cache(tag: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("tacfilm-verify-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::env::set_var("TACFILM_CACHE_DIR", &dir);
    dir
}

/// The GPU order on any adapter, the register-tiled kernel preferred for M > 8, and every
/// variant but three disabled by name so that the checks stay few: the matrix-vector kernel,
/// the default tiled shape (the next candidate) and `REG`.
fn options() -> GpuOptions {
    let keep = [
        LinearKernel::Matvec.name(),
        LinearKernel::Tiled(TILED_SHAPES[0]).name(),
        LinearKernel::Reg(REG).name(),
    ];
    let mut disable: Vec<String> = verify::linear_variants()
        .iter()
        .map(|k| k.name())
        .filter(|n| !keep.contains(n))
        .collect();
    disable.extend(AttentionKernel::variants().iter().map(|k| k.name()));
    GpuOptions {
        linear_direct: Some(false),
        linear_reg: Some(REG),
        autotune: true,
        guard: false,
        disable_kernels: disable,
        ..env_options()
    }
}

/// A `GpuOps` without guard mode (which would turn tuning and its checks off); under `CI=true`
/// a missing adapter fails.
fn open(opts: &GpuOptions) -> Option<GpuOps> {
    match GpuOps::new(opts) {
        Ok(g) => Some(g),
        Err(e) => {
            assert!(
                !std::env::var("CI").is_ok_and(|v| v == "true"),
                "CI=true and no GPU adapter: {e:#}"
            );
            eprintln!("SKIPPED (no adapter, and CI is not set): {e:#}");
            None
        }
    }
}

/// Products on the M > 8 path, every epilogue and weight dtype.
fn product_cases() -> Vec<Case> {
    vec![
        Case::linear(65, 100, 130, DType::F32, Act::Gelu, true),
        Case::linear_residual(70, 64, 130, DType::BF16, true),
        Case::lora(33, 70, 45, 16, DType::F16),
        Case::linear(40, 129, 70, DType::Q4_0, Act::None, true),
    ]
}

/// `REG`'s entry in the adapter's variant registry.
fn reg_variant(gpu: &GpuOps) -> verify::Variant {
    verify::registry(gpu.info(), gpu.features(), gpu.limits(), Some(gpu))
        .into_iter()
        .find(|v| v.name == LinearKernel::Reg(REG).name())
        .expect("the register-tiled variant is registered")
}

fn status<'a>(gpu: &'a GpuOps, name: &str) -> verify::VariantStatus {
    gpu.verification()
        .into_iter()
        .find(|s| s.name == name)
        .unwrap_or_else(|| panic!("no verdict for {name}: {:?}", gpu.verification()))
}

/// The cache file's entry for `name`.
fn cached_entry(dir: &std::path::Path, gpu: &GpuOps, name: &str) -> serde_json::Value {
    let path = verify::cache_path(dir, gpu.info());
    let file: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).expect("verdict cache written")).unwrap();
    file["entries"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["variant"] == name)
        .unwrap_or_else(|| panic!("{name} not in {file}"))
        .clone()
}

#[test]
fn a_wrong_variant_is_caught_disabled_and_replaced() {
    let _lock = CACHE_DIR.lock().unwrap_or_else(|e| e.into_inner());
    let dir = fresh_cache("wrong");
    let opts = options();
    let Some(gpu) = open(&opts) else { return };
    let reg = LinearKernel::Reg(REG).name();
    let tiled = LinearKernel::Tiled(TILED_SHAPES[0]);
    // Before tuning the options' choice runs: the register-tiled kernel.
    assert_eq!(gpu.linear_kernel(65, 64).unwrap(), LinearKernel::Reg(REG));
    // Every output of the register-tiled kernel off by 1e-2.
    let src = tacfilm::gpu::shader::source("linear_reg").unwrap();
    let from = "var v = acc[c];";
    assert!(src.contains(from), "mutation target not in linear_reg.wgsl");
    let mutated = src.replacen(from, "var v = acc[c] + 0.01;", 1);
    gpu.override_shader("linear_reg", mutated.clone());
    tacfilm::kernel_check::autotune(&gpu);

    let warnings = gpu.verification_warnings();
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(
        warnings[0].starts_with("warning: ") && warnings[0].contains(&reg),
        "{warnings:?}"
    );
    assert!(!warnings[0].contains('\n'));
    assert!(!gpu.kernel_enabled(&reg));
    let s = status(&gpu, &reg);
    assert!(
        matches!(&s.verdict, verify::Verdict::Failed { why } if why.contains("over tolerance")),
        "{s:?}"
    );
    assert!(!s.cached);
    assert!(matches!(
        status(&gpu, &tiled.name()).verdict,
        verify::Verdict::Passed { .. }
    ));
    let entry = cached_entry(&dir, &gpu, &reg);
    assert_eq!(entry["passed"], false, "{entry}");

    // The options still ask for the register-tiled kernel; the selection runs the next
    // candidate, and the results are right.
    assert_eq!(gpu.tuning().reg, Some(REG));
    assert_eq!(gpu.linear_kernel(65, 64).unwrap(), tiled);
    assert_all_pass(&run_quiet(&gpu, &product_cases()));

    // A later process with the same (wrong) kernel reads the verdicts instead of checking.
    let again = open(&opts).unwrap();
    again.override_shader("linear_reg", mutated);
    tacfilm::kernel_check::autotune(&again);
    assert_eq!(again.verification_checks_run(), 0);
    let warnings = again.verification_warnings();
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(warnings[0].contains("(cached verdict)"), "{warnings:?}");
    assert_eq!(again.linear_kernel(65, 64).unwrap(), tiled);

    // The fixed kernel is a different source: checked afresh, passes, and runs again.
    let fixed = open(&opts).unwrap();
    tacfilm::kernel_check::autotune(&fixed);
    assert!(fixed.verification_warnings().is_empty());
    assert_eq!(fixed.verification_checks_run(), 1);
    assert_eq!(fixed.linear_kernel(65, 64).unwrap(), LinearKernel::Reg(REG));
    assert_all_pass(&run_quiet(&fixed, &product_cases()));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_cached_failed_verdict_is_honoured_without_checking_again() {
    let _lock = CACHE_DIR.lock().unwrap_or_else(|e| e.into_inner());
    let dir = fresh_cache("cached");
    let opts = options();
    let Some(first) = open(&opts) else { return };
    tacfilm::kernel_check::autotune(&first);
    assert_eq!(first.verification_checks_run(), 3);
    assert!(first.verification_warnings().is_empty());
    let reg = LinearKernel::Reg(REG);
    assert_eq!(first.linear_kernel(65, 64).unwrap(), reg);

    // Mark the (correct) register-tiled kernel failed in the cache: had the check run again,
    // it would have passed.
    let path = verify::cache_path(&dir, first.info());
    let mut file: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let entry = file["entries"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .find(|e| e["variant"] == reg.name())
        .expect("the register-tiled verdict cached");
    assert_eq!(entry["passed"], true);
    entry["passed"] = false.into();
    entry["detail"] = "recorded as failed by the test".into();
    std::fs::write(&path, serde_json::to_vec(&file).unwrap()).unwrap();

    let second = open(&opts).unwrap();
    tacfilm::kernel_check::autotune(&second);
    assert_eq!(second.verification_checks_run(), 0);
    let warnings = second.verification_warnings();
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(
        warnings[0].contains(&reg.name())
            && warnings[0].contains("recorded as failed by the test")
            && warnings[0].contains("(cached verdict)"),
        "{warnings:?}"
    );
    let s = status(&second, &reg.name());
    assert!(s.cached && matches!(s.verdict, verify::Verdict::Failed { .. }));
    assert_eq!(
        second.linear_kernel(65, 64).unwrap(),
        LinearKernel::Tiled(TILED_SHAPES[0])
    );
    assert_all_pass(&run_quiet(&second, &product_cases()));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A K slice dropped at the tile edge of the register-tiled kernel fails its cases (the check
/// compares values, so it sees the wrong sums, not only stray writes).
#[test]
fn a_dropped_k_quad_in_the_register_tiled_kernel_is_caught() {
    let Some(gpu) = open(&GpuOptions {
        linear_direct: Some(false),
        linear_reg: Some(REG),
        autotune: false,
        ..env_options()
    }) else {
        return;
    };
    let src = tacfilm::gpu::shader::source("linear_reg").unwrap();
    let from = "if (e >= WQ || gn >= p.n || gk >= p.k) {";
    assert!(src.contains(from));
    gpu.override_shader(
        "linear_reg",
        src.replacen(from, "if (e >= WQ || gn >= p.n || gk + 4u >= p.k) {", 1),
    );
    let v = reg_variant(&gpu);
    let (verdict, results) = tacfilm::kernel_check::check(&gpu, &v);
    assert!(
        matches!(verdict, verify::Verdict::Failed { .. }),
        "{verdict:?}"
    );
    assert!(results.iter().any(|r| !r.pass));
}

/// A register-tiled blocking that is disabled (by name here; a failed check disables it the
/// same way) hands over to the next register-tiled blocking, not to the slower tiled kernel;
/// with the whole family disabled the tiled kernel runs. Results are right either way.
#[test]
fn a_disabled_register_tiled_blocking_falls_back_to_the_next_one() {
    let next = LinearKernel::Reg(RegKernel {
        shape: REG_SHAPES[1],
        f16: false,
    });
    for (disabled, expect) in [
        (LinearKernel::Reg(REG).name(), next),
        (
            "linear_reg".to_string(),
            LinearKernel::Tiled(TILED_SHAPES[0]),
        ),
    ] {
        let Some(gpu) = open(&GpuOptions {
            linear_direct: Some(false),
            linear_reg: Some(REG),
            autotune: false,
            disable_kernels: vec![disabled.clone()],
            ..env_options()
        }) else {
            return;
        };
        assert!(!gpu.kernel_enabled(&LinearKernel::Reg(REG).name()));
        assert_eq!(gpu.linear_kernel(65, 64).unwrap(), expect, "{disabled}");
        assert_all_pass(&run_quiet(&gpu, &product_cases()));
    }
}

/// The runtime check runs with guard regions around its outputs: a register-tiled kernel that
/// also stores the row past the last one (every value inside the output still right) fails
/// it, while the same kernel on the runtime's unguarded buffers gives right results.
#[test]
fn a_write_past_the_output_is_caught_by_the_runtime_check() {
    let Some(gpu) = open(&GpuOptions {
        linear_direct: Some(false),
        linear_reg: Some(REG),
        autotune: false,
        guard: false,
        ..env_options()
    }) else {
        return;
    };
    let src = tacfilm::gpu::shader::source("linear_reg").unwrap();
    let from = "if (gm >= p.m) {";
    assert!(src.contains(from), "mutation target not in linear_reg.wgsl");
    gpu.override_shader("linear_reg", src.replacen(from, "if (gm > p.m) {", 1));
    assert_eq!(gpu.linear_kernel(65, 64).unwrap(), LinearKernel::Reg(REG));
    // Unguarded, the stray row lands where no one reads: the values compare right.
    assert_all_pass(&run_quiet(&gpu, &product_cases()));
    let v = reg_variant(&gpu);
    let (verdict, results) = tacfilm::kernel_check::check(&gpu, &v);
    assert!(
        matches!(&verdict, verify::Verdict::Failed { why } if why.contains("out-of-bounds write")),
        "{verdict:?}"
    );
    assert!(results.iter().any(|r| !r.pass));
    // The check leaves the runtime's buffers as they were: unguarded, pooled.
    assert_all_pass(&run_quiet(&gpu, &product_cases()));
}
