//! The backward kernels' parity suite: every `Backward` op on the GPU against the CPU reference
//! (see `tacfilm::parity_backward`) on the software adapter, through wgpu's GL backend, without
//! the optional features, with weights split across bindings, and with deliberately broken
//! kernels to show that the suite catches them. Without an adapter the suite fails under
//! `CI=true` (see `kernels_test::gpu_or_skip`).

use kernels_test::{env_options, gpu_or_skip};
use tacfilm::dtype::DType;
use tacfilm::gpu::device::AdapterChoice;
use tacfilm::gpu::{GpuOps, GpuOptions};
use tacfilm::ops::backward::LinearWants;
use tacfilm::parity::backward::{self as parity_backward, cases};
use tacfilm::parity::Report;
use tacfilm::parity::{Case, Mode};

fn run_quiet(gpu: &GpuOps, cases: &[Case]) -> Report {
    parity_backward::run(gpu, cases, |_| {})
}

/// Print the worst error per op and every failing case, and panic if any failed.
fn assert_all_pass(report: &Report) {
    let mut worst = std::collections::BTreeMap::<String, (f64, f64)>::new();
    for c in report.cases.iter().filter(|c| c.pass) {
        let e = worst.entry(c.op.clone()).or_insert((0.0, 0.0));
        e.0 = e.0.max(c.nmse);
        e.1 = e.1.max(c.max_abs);
    }
    for (op, (nmse, max_abs)) in &worst {
        eprintln!("worst {op:<26} nmse {nmse:.2e} max_abs {max_abs:.2e}");
    }
    let failed: Vec<_> = report.cases.iter().filter(|c| !c.pass).collect();
    for c in &failed {
        eprintln!(
            "FAIL {} {} {}: nmse {:e} max_abs {:e} {:?}",
            c.op, c.dtype, c.shape, c.nmse, c.max_abs, c.error
        );
    }
    let mut failed_ops: Vec<&str> = failed.iter().map(|c| c.op.as_str()).collect();
    failed_ops.dedup();
    assert!(
        failed.is_empty(),
        "{} of {} backward parity cases failed on {} (ops: {failed_ops:?})",
        failed.len(),
        report.cases.len(),
        report.backend
    );
    assert!(report.passed);
}

/// The whole suite on the default adapter (the software Vulkan adapter in CI).
#[test]
fn every_backward_op_matches_the_cpu_reference() {
    let Some(gpu) = gpu_or_skip(env_options()) else {
        return;
    };
    let t0 = std::time::Instant::now();
    let report = run_quiet(&gpu, &cases(!gpu.is_software()));
    eprintln!(
        "{} backward cases in {:.1} s",
        report.cases.len(),
        t0.elapsed().as_secs_f64()
    );
    assert!(report.cases.len() > 150);
    assert_all_pass(&report);
}

/// The whole suite through wgpu's GL backend: on llvmpipe it has neither SHADER_F16 nor
/// subgroups, so the fallback paths run.
#[test]
fn every_backward_op_matches_on_the_gl_backend() {
    let opts = GpuOptions {
        adapter: AdapterChoice::Auto,
        backends: Some(wgpu::Backends::GL),
        ..Default::default()
    };
    let Some(gpu) = gpu_or_skip(opts) else { return };
    assert_all_pass(&run_quiet(&gpu, &cases(false)));
}

/// The ops that read a weight in its stored dtype, with SHADER_F16 and SUBGROUP switched off.
#[test]
fn weight_reading_backward_ops_match_without_f16_and_subgroups() {
    let opts = GpuOptions {
        disable_features: wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP,
        ..env_options()
    };
    let Some(gpu) = gpu_or_skip(opts) else { return };
    assert!(!gpu.has(wgpu::Features::SHADER_F16) && !gpu.has(wgpu::Features::SUBGROUP));
    let mut list = cases(false);
    list.retain(|c| {
        matches!(
            c.op(Mode::Backward).unwrap_or_default(),
            "linear_backward"
                | "lora_linear_backward"
                | "linear_residual_backward"
                | "weight_from_tensor"
        )
    });
    assert_all_pass(&run_quiet(&gpu, &list));
}

/// A frozen base weight split by rows across bindings (4 KiB each, so tens of chunks): dx sums
/// over every chunk's rows. Only what fits a 4 KiB binding is asked for (dx, the LoRA factors
/// of rank 2, LayerScale), as no tensor may exceed one binding either.
#[test]
fn backward_reads_weights_split_across_bindings() {
    let opts = GpuOptions {
        max_binding: Some(4096),
        ..env_options()
    };
    let Some(gpu) = gpu_or_skip(opts) else { return };
    let mut list = Vec::new();
    for dtype in DType::ALL {
        for m in [1, 3] {
            list.push(Case::Linear {
                m,
                k: 100,
                n: 300,
                dtype,
                act: tacfilm::ops::Act::None,
                bias: false,
                want: LinearWants::DX,
            });
        }
        list.push(Case::Lora {
            m: 3,
            k: 100,
            n: 300,
            r: 2,
            dtype,
            want_dx: true,
            want_dbias: true,
        });
        list.push(Case::LinearResidual {
            m: 3,
            k: 100,
            n: 300,
            dtype,
            bias: true,
            scale: true,
            want: LinearWants::DX,
            want_dscale: true,
        });
    }
    assert_all_pass(&run_quiet(&gpu, &list));
}

// ---- mutations: a deliberately broken backward kernel must fail the suite ------------------

fn has_adapter() -> bool {
    gpu_or_skip(env_options()).is_some()
}

/// Replace `from` by `to` in `kernel` (`shaders/<kernel>.wgsl`) and run the cases of `ops`.
fn broken(kernel: &str, from: &str, to: &str, ops: &[&str]) -> Report {
    broken_on(kernel, from, to, &|c| {
        ops.contains(&c.op(Mode::Backward).unwrap_or_default())
    })
}

/// [`broken`] on the cases `keep` keeps.
fn broken_on(kernel: &str, from: &str, to: &str, keep: &dyn Fn(&Case) -> bool) -> Report {
    let gpu = gpu_or_skip(env_options()).expect("mutation tests need an adapter");
    let src = tacfilm::gpu::shader::source(kernel)
        .unwrap_or_else(|| panic!("no shader {kernel} (renamed? update the mutation)"));
    assert!(
        src.contains(from),
        "mutation target {from:?} not found in {kernel}.wgsl"
    );
    gpu.override_shader(kernel, src.replacen(from, to, 1));
    let mut list = cases(false);
    list.retain(|c| keep(c));
    assert!(!list.is_empty());
    run_quiet(&gpu, &list)
}

/// The attention backward cases of head dims 16 and 64 (every kernel is compiled per head dim,
/// slowly on CPU adapters): causal, cross, grouped-query and fused cases, one to five blocks.
fn some_attention(c: &Case) -> bool {
    matches!(c, Case::Attention(s) if s.hd == 16 || s.hd == 64)
}

fn errors(r: &Report) -> Vec<(String, String)> {
    r.cases
        .iter()
        .filter(|c| !c.pass)
        .map(|c| (c.shape.clone(), c.error.clone().unwrap_or_default()))
        .collect()
}

#[test]
fn a_weight_gradient_without_the_last_row_of_its_reduction_is_caught() {
    if !has_adapter() {
        return;
    }
    // The products whose A is read down its columns (dW = dyᵀ·x, dA, dB, patch_embed's dW)
    // drop reduction index R − 1: the last row of dy.
    let r = broken(
        "backward/matmul",
        "if (gi < p.m && gk < p.r) {",
        "if (gi < p.m && gk < p.r && !(a_by_rows && gk + 1u == p.r)) {",
        &[
            "linear_backward",
            "lora_linear_backward",
            "patch_embed_backward",
        ],
    );
    for c in &r.cases {
        let e = c.error.as_deref().unwrap_or("");
        let wants_dw = c.op != "linear_backward" || c.shape.contains("dw");
        assert_eq!(!c.pass, wants_dw, "{} {}: {e}", c.op, c.shape);
        if wants_dw {
            let grad = match c.op.as_str() {
                "lora_linear_backward" => "da: over tolerance",
                _ => "dw: over tolerance",
            };
            assert!(e.contains(grad), "{} {}: {e}", c.op, c.shape);
        }
    }
}

#[test]
fn an_out_of_bounds_store_of_a_backward_product_is_caught_by_the_guard_bytes() {
    if !has_adapter() {
        return;
    }
    // One row too many is stored at the bottom edge of every product.
    let r = broken(
        "backward/matmul",
        "if (gi >= p.m) {",
        "if (gi > p.m) {",
        &["linear_backward"],
    );
    let hits = errors(&r)
        .iter()
        .filter(|(_, e)| e.contains("out-of-bounds write"))
        .count();
    assert!(hits > 0, "no guard violation: {:?}", errors(&r));
}

#[test]
fn an_attention_dk_dv_without_its_last_key_block_is_caught() {
    if !has_adapter() {
        return;
    }
    // The last workgroup of keys computes nothing: its dK and dV rows are never written.
    let r = broken_on(
        "backward/attention_dkv",
        "let valid = kj < p.lk;",
        "let valid = kj < p.lk && (wid.x + 1u) * BK < p.lk;",
        &some_attention,
    );
    for c in &r.cases {
        let e = c.error.as_deref().unwrap_or("");
        assert!(!c.pass && e.contains("dk: NaN"), "{}: {e}", c.shape);
        assert!(
            !e.contains("dq:"),
            "{}: dq should be unaffected: {e}",
            c.shape
        );
    }
}

#[test]
fn an_attention_dk_dv_without_its_last_query_tile_is_caught() {
    if !has_adapter() {
        return;
    }
    // dK and dV sum over every query that sees the key; the last tile of queries is skipped.
    let r = broken_on(
        "backward/attention_dkv",
        "for (var i0 = i_start; i0 < p.lq; i0 += BT) {",
        "for (var i0 = i_start; i0 + BT < p.lq; i0 += BT) {",
        &some_attention,
    );
    for c in &r.cases {
        let e = c.error.as_deref().unwrap_or("");
        assert!(
            !c.pass && e.contains("dv: over tolerance"),
            "{}: {e}",
            c.shape
        );
        assert!(
            !e.contains("dq:"),
            "{}: dq should be unaffected: {e}",
            c.shape
        );
    }
}

#[test]
fn an_attention_dq_without_its_last_key_tile_is_caught() {
    if !has_adapter() {
        return;
    }
    let r = broken_on(
        "backward/attention_dq",
        "for (var j0 = 0u; j0 < kv_end; j0 += BKV) {",
        "for (var j0 = 0u; j0 + BKV < kv_end; j0 += BKV) {",
        &some_attention,
    );
    for c in &r.cases {
        let e = c.error.as_deref().unwrap_or("");
        assert!(
            !c.pass && e.contains("dq: over tolerance"),
            "{}: {e}",
            c.shape
        );
        assert!(!e.contains("dk:") && !e.contains("dv:"), "{}: {e}", c.shape);
    }
}

#[test]
fn adamw_without_bias_correction_is_caught() {
    if !has_adapter() {
        return;
    }
    // The second moment's correction √(1 − β₂ᵗ) dropped.
    let r = broken(
        "backward/adamw",
        "let denom = sqrt(v) / p.bc2_sqrt + p.eps;",
        "let denom = sqrt(v) + p.eps;",
        &["adamw"],
    );
    for c in &r.cases {
        let e = c.error.as_deref().unwrap_or("");
        assert!(
            !c.pass && e.contains("p: over tolerance"),
            "{}: {e}",
            c.shape
        );
    }
}

#[test]
fn a_scatter_add_that_overwrites_repeated_ids_is_caught() {
    if !has_adapter() {
        return;
    }
    let r = broken(
        "backward/scatter_rows",
        "s += dy[",
        "s = dy[",
        &["gather_rows_backward"],
    );
    for c in &r.cases {
        let e = c.error.as_deref().unwrap_or("");
        assert!(
            !c.pass && e.contains("dtable: over tolerance"),
            "{}: {e}",
            c.shape
        );
    }
}

#[test]
fn an_unwritten_backward_output_is_caught_as_nan() {
    if !has_adapter() {
        return;
    }
    // mean_tokens' broadcast skips the last element.
    let r = broken(
        "backward/broadcast_row",
        "if (e < p.rows * p.cols) {",
        "if (e + 1u < p.rows * p.cols) {",
        &["mean_tokens_backward"],
    );
    for c in &r.cases {
        let e = c.error.as_deref().unwrap_or("");
        assert!(!c.pass && e.contains("dx: NaN"), "{}: {e}", c.shape);
    }
}

#[test]
fn a_column_sum_missing_half_its_partial_sums_is_caught() {
    if !has_adapter() {
        return;
    }
    // The tree starts at 4 instead of 8: rows 8..15 (mod 16) of every column are lost.
    let r = broken(
        "backward/linear_db",
        "for (var h = 8u; h > 0u; h >>= 1u) {",
        "for (var h = 4u; h > 0u; h >>= 1u) {",
        &["linear_backward"],
    );
    for c in &r.cases {
        let e = c.error.as_deref().unwrap_or("");
        let m: usize = c.shape["m=".len()..]
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        let loses_rows = c.shape.contains("db") && m > 8;
        assert_eq!(!c.pass, loses_rows, "{}: {e}", c.shape);
        if loses_rows {
            assert!(e.contains("db: over tolerance"), "{}: {e}", c.shape);
        }
    }
}

#[test]
fn softmax_statistics_off_by_a_thousandth_are_caught() {
    if !has_adapter() {
        return;
    }
    // The row sum l saved for the backward is 0.1% too large; the output is untouched.
    let r = broken_on(
        "attention",
        "stats[qi * 2u * p.num_heads + p.num_heads + head] = l;",
        "stats[qi * 2u * p.num_heads + p.num_heads + head] = l * 1.001;",
        &|c| matches!(c, Case::AttentionStats(s) if s.hd == 16 || s.hd == 64),
    );
    for c in &r.cases {
        let e = c.error.as_deref().unwrap_or("");
        assert!(
            !c.pass && e.contains("stats: over tolerance"),
            "{}: {e}",
            c.shape
        );
        assert!(!e.contains("out:"), "{}: {e}", c.shape);
    }
}

/// The training forward on the tiled flash-attention kernel (forced on this adapter, in both
/// row blockings), its output and softmax statistics against the CPU reference; and a sum off
/// by a thousandth in that kernel's statistics is caught.
#[test]
fn the_tiled_attention_writes_the_statistics_too() {
    let stats_cases = || {
        let mut list = cases(false);
        // Head dims 16 and 64: every kernel is compiled per head dim, slowly on CPU adapters.
        list.retain(|c| matches!(c, Case::AttentionStats(s) if s.hd == 16 || s.hd == 64));
        assert!(!list.is_empty());
        list
    };
    for rows in tacfilm::gpu::ATTENTION_TILED_ROWS {
        let Some(gpu) = gpu_or_skip(GpuOptions {
            attention_tiled: Some(true),
            attention_tiled_rows: Some(rows),
            ..env_options()
        }) else {
            return;
        };
        assert_eq!(
            gpu.attention_kernel(64),
            tacfilm::gpu::AttentionKernel::Tiled { rows }
        );
        assert_all_pass(&run_quiet(&gpu, &stats_cases()));
        let src = tacfilm::gpu::shader::source("attention_tiled").unwrap();
        let from = "stats[qi * 2u * p.num_heads + p.num_heads + head] = l;";
        assert!(
            src.contains(from),
            "mutation target not found in attention_tiled.wgsl"
        );
        gpu.override_shader(
            "attention_tiled",
            src.replace(
                from,
                "stats[qi * 2u * p.num_heads + p.num_heads + head] = l * 1.001;",
            ),
        );
        let r = run_quiet(&gpu, &stats_cases());
        assert!(
            r.cases.iter().all(|c| !c.pass
                && c.error
                    .as_deref()
                    .unwrap_or("")
                    .contains("stats: over tolerance")),
            "a broken sum in the tiled kernel's statistics went unnoticed"
        );
    }
}
