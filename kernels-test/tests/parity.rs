use kernels_test::{assert_all_pass, env_options, gpu_or_skip, run_quiet};
use tacfilm::dtype::DType;
use tacfilm::gpu::device::AdapterChoice;
use tacfilm::gpu::{AttentionKernel, GpuOptions, ATTENTION_TILED_ROWS};
use tacfilm::ops::{Act, HostWeight, Ops};
use tacfilm::parity::{cases, AttnShape, Case, Mode};

/// The whole suite on the default adapter (the software Vulkan adapter in CI).
#[test]
fn every_kernel_matches_the_cpu_reference() {
    let Some(gpu) = gpu_or_skip(env_options()) else {
        return;
    };
    let report = run_quiet(&gpu, &cases(!gpu.is_software()));
    assert!(report.cases.len() > 90);
    assert_all_pass(&report);
}

/// The whole suite through wgpu's GL backend: on llvmpipe it has neither SHADER_F16 nor
/// subgroups, so the fallback paths run.
#[test]
fn every_kernel_matches_on_the_gl_backend() {
    let opts = GpuOptions {
        adapter: AdapterChoice::Auto,
        backends: Some(wgpu::Backends::GL),
        ..Default::default()
    };
    let Some(gpu) = gpu_or_skip(opts) else { return };
    assert!(
        !gpu.has(wgpu::Features::SHADER_F16) || !gpu.is_software(),
        "GL on llvmpipe was expected without SHADER_F16"
    );
    let report = run_quiet(&gpu, &cases(false));
    assert_all_pass(&report);
}

/// The same adapter with SHADER_F16 and SUBGROUP switched off, for the weight-reading and
/// matrix-vector kernels whose code differs without them.
#[test]
fn fallback_paths_match_without_f16_and_subgroups() {
    let opts = GpuOptions {
        disable_features: wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP,
        ..env_options()
    };
    let Some(gpu) = gpu_or_skip(opts) else { return };
    assert!(!gpu.has(wgpu::Features::SHADER_F16) && !gpu.has(wgpu::Features::SUBGROUP));
    let mut list = cases(false);
    list.retain(|c| {
        matches!(
            c.op(Mode::Forward).unwrap_or_default(),
            "linear" | "lora_linear" | "gather_rows" | "patch_embed"
        )
    });
    assert_all_pass(&run_quiet(&gpu, &list));
}

/// Weights larger than one storage binding are split by rows into chunks; with a 4 KiB cap
/// the suite's weights span tens of chunks, chunk edges included.
#[test]
fn weights_split_across_bindings() {
    let opts = GpuOptions {
        max_binding: Some(4096),
        ..env_options()
    };
    let Some(gpu) = gpu_or_skip(opts) else { return };
    let w = gpu
        .upload_weight(&HostWeight::from_f32(
            DType::BF16,
            300,
            100,
            &vec![0.5; 30_000],
        ))
        .unwrap();
    assert!(
        w.chunks.len() >= 10,
        "expected a split weight, got {} chunks",
        w.chunks.len()
    );
    let mut list = Vec::new();
    for dtype in DType::ALL {
        for m in [1, 3] {
            list.push(Case::linear(m, 100, 300, dtype, Act::None, true));
        }
        // Each chunk's epilogue adds its own columns of the residual.
        list.push(Case::linear_residual(3, 100, 300, dtype, true));
        // The tiled path (M > 8) with chunks narrower than one 64-column tile.
        list.push(Case::linear(9, 100, 110, dtype, Act::None, true));
        list.push(Case::linear(2, 33, 301, dtype, Act::Gelu, true));
        list.push(Case::GatherRows {
            vocab: 301,
            cols: 33,
            ids: 9,
            dtype,
        });
    }
    assert_all_pass(&run_quiet(&gpu, &list));
}

/// Every case that runs one of the `linear` kernels.
fn product_cases() -> Vec<Case> {
    let mut list = cases(false);
    list.retain(|c| {
        matches!(
            c.op(Mode::Forward).unwrap_or_default(),
            "linear" | "lora_linear" | "linear_residual" | "patch_embed"
        )
    });
    list
}

/// The tiled `linear` (what hardware GPUs run) on this adapter too, in every workgroup shape
/// the tuner may choose: on CPU adapters the default is the barrier-free kernel, so the tiled
/// one is forced here.
#[test]
fn the_tiled_linear_matches_as_well() {
    for shape in tacfilm::gpu::TILED_SHAPES {
        let Some(gpu) = gpu_or_skip(GpuOptions {
            linear_direct: Some(false),
            linear_tiled: Some(shape),
            ..env_options()
        }) else {
            return;
        };
        assert!(!gpu.linear_direct());
        assert_eq!(gpu.tuning().tiled, shape);
        assert_all_pass(&run_quiet(&gpu, &product_cases()));
    }
}

/// And the barrier-free one on adapters that would not pick it, in every row blocking the
/// tuner may choose.
#[test]
fn the_direct_linear_matches_as_well() {
    // With subgroups the quad-K cases run the shared-X kernel (linear_direct_sg) on adapters
    // with a fixed subgroup size; without, every case runs linear_direct.
    let rows = tacfilm::gpu::DIRECT_ROWS;
    for (rows, disable) in rows
        .iter()
        .map(|&r| (r, wgpu::Features::empty()))
        .chain(rows.iter().map(|&r| (r, wgpu::Features::SUBGROUP)))
    {
        let Some(gpu) = gpu_or_skip(GpuOptions {
            linear_direct: Some(true),
            linear_direct_rows: Some(rows),
            disable_features: disable,
            ..env_options()
        }) else {
            return;
        };
        assert_eq!(gpu.linear_direct_rows(), rows);
        assert_all_pass(&run_quiet(&gpu, &product_cases()));
    }
}

/// The register-tiled `linear` (8×8 or 8×4 outputs per thread, vec4 loads, double-buffered
/// tiles; a tuning candidate for M > 8 on GPUs) in every blocking, forced on this adapter.
#[test]
fn the_register_tiled_linear_matches_as_well() {
    for shape in tacfilm::gpu::REG_SHAPES {
        let reg = tacfilm::gpu::RegKernel { shape, f16: false };
        let Some(gpu) = gpu_or_skip(GpuOptions {
            linear_direct: Some(false),
            linear_reg: Some(reg),
            ..env_options()
        }) else {
            return;
        };
        assert_eq!(
            gpu.linear_kernel(65, 64).unwrap(),
            tacfilm::gpu::LinearKernel::Reg(reg)
        );
        assert_all_pass(&run_quiet(&gpu, &product_cases()));
    }
}

/// Its f16-product variant (SHADER_F16 adapters only; lavapipe has it) within its own
/// tolerance (`verify::F16_PRODUCTS`, with the reason there), in every blocking.
#[test]
fn the_f16_product_linear_matches_within_its_tolerance() {
    use tacfilm::gpu::{verify, LinearKernel, RegKernel, REG_SHAPES};
    for shape in REG_SHAPES {
        let reg = RegKernel { shape, f16: true };
        let Some(gpu) = gpu_or_skip(GpuOptions {
            linear_direct: Some(false),
            linear_reg: Some(reg),
            ..env_options()
        }) else {
            return;
        };
        if !gpu.has(wgpu::Features::SHADER_F16) {
            // Selection falls back to the f32 kernels; `params_structs_match_the_shaders` and
            // the naga validation still parse the F16_MATH source.
            eprintln!("SKIPPED f16 products: the adapter has no SHADER_F16");
            assert_ne!(gpu.linear_kernel(65, 64).unwrap(), LinearKernel::Reg(reg));
            return;
        }
        assert_eq!(gpu.linear_kernel(65, 64).unwrap(), LinearKernel::Reg(reg));
        let cpu = tacfilm::cpu::CpuOps::new();
        let tol = verify::F16_PRODUCTS;
        let (mut nmse, mut max_abs) = (0.0f64, 0.0f64);
        let mut failed = Vec::new();
        for (i, case) in product_cases().iter().enumerate() {
            let r = tacfilm::kernel_check::judge(&gpu, &cpu, case, 0x7AC_F11A + i as u64, tol);
            if r.pass {
                nmse = nmse.max(r.nmse);
                max_abs = max_abs.max(r.max_abs);
            } else {
                failed.push(format!("{} {} {}: {:?}", r.op, r.dtype, r.shape, r.error));
            }
        }
        eprintln!(
            "{}: worst nmse {nmse:.2e} max_abs {max_abs:.2e}",
            LinearKernel::Reg(reg).name()
        );
        assert!(failed.is_empty(), "{failed:#?}");
        // Rounding to f16 is visible: the kernel does compute in f16.
        assert!(
            nmse > 1e-12,
            "f16 products as exact as f32 ones: nmse {nmse:e}"
        );
    }
}

/// Both attention kernels on every adapter: CPU adapters default to the barrier-free one.
#[test]
fn both_attention_kernels_match() {
    for direct in [false, true] {
        let Some(gpu) = gpu_or_skip(GpuOptions {
            attention_direct: Some(direct),
            ..env_options()
        }) else {
            return;
        };
        assert_eq!(gpu.attention_direct(), direct);
        let mut list = cases(false);
        list.retain(|c| c.op(Mode::Forward).unwrap_or_default() == "attention");
        assert_all_pass(&run_quiet(&gpu, &list));
    }
}

/// The query-block attention kernel (what hardware GPUs run) over the head dims of every
/// config (tiny's 12, 16 and 32; the towers', Sparsh's and small-tacfilm's 64; SigLIP's 72;
/// Llama-7B's 128; and 6, 8, 96 off the 16-column groups), lengths off its 16-key tiles and
/// 16/32-row blocks (1, 7, 257, 590), keys of another length (cross-attention, longer and
/// shorter than the queries), grouped-query heads, causal masks with an offset and fused QKV
/// views. Tolerance: attention's own (`parity::tolerance`), unchanged: the kernel computes the
/// same f32 online softmax as the other two, only the key tile (16) and the order of each
/// dot product's terms differ.
fn tiled_attention_cases() -> Vec<Case> {
    let mut list = cases(false);
    list.retain(|c| c.op(Mode::Forward).unwrap_or_default() == "attention");
    for &(lq, lk, heads, kv_heads, hd, causal, fused) in &[
        (1, 1, 2, 1, 64, false, false),
        (1, 7, 1, 1, 72, false, false),
        (7, 7, 2, 2, 72, true, true),
        (257, 257, 2, 2, 64, false, true),
        (257, 257, 2, 2, 72, false, true),
        (590, 590, 2, 2, 128, false, true),
        (590, 590, 2, 1, 64, true, false),
        (7, 590, 2, 2, 128, false, false),
        (590, 7, 2, 2, 72, false, false),
        (33, 257, 4, 2, 128, true, false),
        (21, 21, 4, 4, 16, false, true),
        (17, 17, 4, 4, 12, false, true),
        (9, 40, 4, 4, 32, false, false),
    ] {
        list.push(Case::Attention(AttnShape::new(
            lq, lk, heads, kv_heads, hd, causal, fused,
        )));
    }
    list
}

/// The query-block kernel forced on this adapter in each of its row blockings, through Vulkan
/// (or `TACFILM_BACKEND`) and through GL.
#[test]
fn the_tiled_attention_matches() {
    let list = tiled_attention_cases();
    for rows in ATTENTION_TILED_ROWS {
        let kernel = AttentionKernel::Tiled { rows };
        let gl = GpuOptions {
            backends: Some(wgpu::Backends::GL),
            ..GpuOptions::default()
        };
        for opts in [env_options(), gl] {
            // Without CI, a missing backend skips to the next one.
            let Some(gpu) = gpu_or_skip(kernel.force(opts)) else {
                continue;
            };
            // 32 rows at head dim 128 take 35 KiB of workgroup memory, over the 32 KiB that
            // lavapipe and GL on llvmpipe offer: there the calls run 16 rows.
            for hd in [6, 12, 64, 72, 96, 128] {
                let chosen = gpu.attention_kernel(hd);
                if rows == 16 || hd <= 72 {
                    assert_eq!(chosen, kernel, "head dim {hd}");
                }
                assert!(
                    matches!(chosen, AttentionKernel::Tiled { .. }),
                    "head dim {hd}"
                );
            }
            assert_all_pass(&run_quiet(&gpu, &list));
        }
    }
}

/// Break one kernel on purpose and check that the suite fails for the right reason.
fn broken(kernel: &str, from: &str, to: &str, filter: &str) -> tacfilm::parity::Report {
    // A mutation of one linear kernel must run that kernel.
    let gpu = match gpu_or_skip(GpuOptions {
        linear_direct: Some(kernel.starts_with("linear_direct")),
        attention_direct: Some(kernel == "attention_direct"),
        attention_tiled: Some(kernel == "attention_tiled"),
        ..env_options()
    }) {
        Some(g) => g,
        None => panic!("mutation tests need an adapter"),
    };
    let src = tacfilm::gpu::shader::source(kernel).unwrap();
    assert!(
        src.contains(from),
        "mutation target {from:?} not found in {kernel}.wgsl"
    );
    gpu.override_shader(kernel, src.replacen(from, to, 1));
    let mut list = if kernel == "attention_tiled" {
        tiled_attention_cases()
    } else {
        cases(false)
    };
    list.retain(|c| c.op(Mode::Forward).unwrap_or_default() == filter);
    run_quiet(&gpu, &list)
}

fn has_adapter() -> bool {
    gpu_or_skip(env_options()).is_some()
}

#[test]
fn an_off_by_one_at_a_tile_edge_is_caught() {
    if !has_adapter() {
        return;
    }
    // The last K element of a partial BK tile is dropped.
    let r = broken(
        "linear",
        "if (gm < p.m && gk < p.k) {",
        "if (gm < p.m && gk + 1u < p.k) {",
        "linear",
    );
    let failed: Vec<_> = r.cases.iter().filter(|c| !c.pass).collect();
    assert!(!failed.is_empty(), "a broken tiled linear passed the suite");
    assert!(failed
        .iter()
        .all(|c| c.error.as_deref().unwrap_or("").contains("over tolerance")));
}

/// At least one case of `r` failed on the guard bytes after an output (an out-of-bounds store).
fn assert_some_guard_hit(r: &tacfilm::parity::Report) {
    let guard_hits = r
        .cases
        .iter()
        .filter(|c| {
            c.error
                .as_deref()
                .unwrap_or("")
                .contains("out-of-bounds write")
        })
        .count();
    assert!(
        guard_hits > 0,
        "no case reported a guard violation: {:?}",
        r.cases.iter().map(|c| &c.error).collect::<Vec<_>>()
    );
}

#[test]
fn an_out_of_bounds_store_is_caught_by_the_guard_bytes() {
    if !has_adapter() {
        return;
    }
    // One column too many is stored at the right edge of the output.
    let r = broken("linear", "if (gn >= p.n) {", "if (gn > p.n) {", "linear");
    assert_some_guard_hit(&r);
}

#[test]
fn a_causal_mask_off_by_one_is_caught() {
    if !has_adapter() {
        return;
    }
    for kernel in ["attention", "attention_direct", "attention_tiled"] {
        let r = broken(
            kernel,
            "j <= qi + p.causal_offset",
            "j < qi + p.causal_offset + 2u",
            "attention",
        );
        let failed: Vec<_> = r
            .cases
            .iter()
            .filter(|c| !c.pass)
            .map(|c| c.shape.clone())
            .collect();
        assert!(
            !failed.is_empty(),
            "a broken causal mask passed in {kernel}"
        );
        assert!(
            failed.iter().all(|s| s.contains("causal=true")),
            "{kernel}: non-causal cases should be unaffected: {failed:?}"
        );
    }
}

#[test]
fn an_unwritten_output_is_caught_as_nan() {
    if !has_adapter() {
        return;
    }
    // The residual kernel skips the last element.
    let r = broken(
        "residual",
        "if (e >= p.count) {",
        "if (e + 1u >= p.count) {",
        "residual",
    );
    assert!(r
        .cases
        .iter()
        .all(|c| !c.pass && c.error.as_deref().unwrap_or("").contains("NaN")));
}

#[test]
fn an_edge_overrun_in_the_direct_linear_is_caught() {
    if !has_adapter() {
        return;
    }
    // One row too many is stored at the bottom edge. The shared-X kernel runs only where a
    // fixed subgroup fits the default 8 rows per invocation (lavapipe, SwiftShader).
    let probe = gpu_or_skip(env_options()).unwrap();
    let sg_runs = probe.fixed_subgroup_size().is_some_and(|s| s <= 8);
    drop(probe);
    let kernels: &[&str] = if sg_runs {
        &["linear_direct", "linear_direct_sg"]
    } else {
        &["linear_direct"]
    };
    for &kernel in kernels {
        let r = broken(kernel, "if (gm >= p.m) {", "if (gm > p.m) {", "linear");
        assert!(
            r.cases.iter().any(|c| !c.pass),
            "a broken {kernel} passed: {:?}",
            r.cases.iter().map(|c| &c.error).collect::<Vec<_>>()
        );
    }
}

#[test]
fn a_tiled_attention_without_the_online_rescale_is_caught() {
    if !has_adapter() {
        return;
    }
    // What was accumulated is no longer rescaled when a later key tile raises the row max.
    let r = broken(
        "attention_tiled",
        "acc_{{i}}_{{j}} *= corr;",
        "acc_{{i}}_{{j}} *= 1.0;",
        "attention",
    );
    let failed: Vec<_> = r.cases.iter().filter(|c| !c.pass).collect();
    assert!(
        !failed.is_empty(),
        "a tiled attention without the rescale passed"
    );
    assert!(failed
        .iter()
        .all(|c| c.error.as_deref().unwrap_or("").contains("over tolerance")));
    // One tile of keys (at most 16) never needs the rescale.
    assert!(failed.iter().all(|c| !c.shape.starts_with("lq=1 lk=1 ")));
}

#[test]
fn a_tiled_attention_storing_past_the_last_query_is_caught() {
    if !has_adapter() {
        return;
    }
    // The block holding the last query stores its next (zero) row too.
    let r = broken(
        "attention_tiled",
        "if (qi < p.lq) {\n            let ob",
        "if (qi <= p.lq) {\n            let ob",
        "attention",
    );
    assert_some_guard_hit(&r);
}
