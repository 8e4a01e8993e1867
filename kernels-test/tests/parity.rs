use kernels_test::{assert_all_pass, env_options, gpu_or_skip, run_quiet};
use tacfilm::dtype::DType;
use tacfilm::gpu::device::AdapterChoice;
use tacfilm::gpu::GpuOptions;
use tacfilm::ops::{Act, HostWeight, Ops};
use tacfilm::parity::{cases, Case};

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
            c.op(),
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
            list.push(Case::Linear {
                m,
                k: 100,
                n: 300,
                dtype,
                act: Act::None,
                bias: true,
            });
        }
        // Each chunk's epilogue adds its own columns of the residual.
        list.push(Case::LinearResidual {
            m: 3,
            k: 100,
            n: 300,
            dtype,
            scale: true,
        });
        // The tiled path (M > 8) with chunks narrower than one 64-column tile.
        list.push(Case::Linear {
            m: 9,
            k: 100,
            n: 110,
            dtype,
            act: Act::None,
            bias: true,
        });
        list.push(Case::Linear {
            m: 2,
            k: 33,
            n: 301,
            dtype,
            act: Act::Gelu,
            bias: true,
        });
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
            c.op(),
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
        list.retain(|c| c.op() == "attention");
        assert_all_pass(&run_quiet(&gpu, &list));
    }
}

/// Break one kernel on purpose and check that the suite fails for the right reason.
fn broken(kernel: &str, from: &str, to: &str, filter: &str) -> tacfilm::parity::Report {
    // A mutation of one linear kernel must run that kernel.
    let gpu = match gpu_or_skip(GpuOptions {
        linear_direct: Some(kernel.starts_with("linear_direct")),
        attention_direct: Some(kernel == "attention_direct"),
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
    let mut list = cases(false);
    list.retain(|c| c.op() == filter);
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

#[test]
fn an_out_of_bounds_store_is_caught_by_the_guard_bytes() {
    if !has_adapter() {
        return;
    }
    // One column too many is stored at the right edge of the output.
    let r = broken("linear", "if (gn >= p.n) {", "if (gn > p.n) {", "linear");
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
fn a_causal_mask_off_by_one_is_caught() {
    if !has_adapter() {
        return;
    }
    for kernel in ["attention", "attention_direct"] {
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
