//! Block-quantized weights (q8_0, q4_0) through every `linear` path on the software adapter:
//! the barrier-free kernel (plain and subgroup-shared X), the tiled kernel and the
//! matrix-vector kernel (forced), GL without f16 and subgroups, weights split across bindings,
//! and the backward's dx over a quantized base. Parity is against the CPU's exact
//! dequantization; a kernel that reads one scale off is shown to fail.

use kernels_test::{assert_all_pass, env_options, gpu_or_skip, run_quiet};
use tacfilm::dtype::DType;
use tacfilm::gpu::device::AdapterChoice;
use tacfilm::gpu::GpuOptions;
use tacfilm::ops::{HostWeight, Ops};
use tacfilm::parity::{quantized_cases, Case};

#[test]
fn quantized_products_match_on_every_path() {
    for linear_direct in [None, Some(false)] {
        let opts = GpuOptions {
            linear_direct,
            ..env_options()
        };
        let Some(gpu) = gpu_or_skip(opts) else { return };
        let report = run_quiet(&gpu, &quantized_cases());
        eprintln!(
            "linear_direct {linear_direct:?}: {} cases",
            report.cases.len()
        );
        assert_all_pass(&report);
    }
}

#[test]
fn quantized_products_match_on_gl_without_f16_and_subgroups() {
    let opts = GpuOptions {
        adapter: AdapterChoice::Auto,
        backends: Some(wgpu::Backends::GL),
        ..Default::default()
    };
    if let Some(gpu) = gpu_or_skip(opts) {
        assert_all_pass(&run_quiet(&gpu, &quantized_cases()));
    }
    let opts = GpuOptions {
        disable_features: wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP,
        linear_direct: Some(false),
        ..env_options()
    };
    if let Some(gpu) = gpu_or_skip(opts) {
        assert_all_pass(&run_quiet(&gpu, &quantized_cases()));
    }
}

#[test]
fn quantized_weights_split_across_bindings() {
    let opts = GpuOptions {
        max_binding: Some(4096),
        ..env_options()
    };
    let Some(gpu) = gpu_or_skip(opts) else { return };
    for dtype in DType::QUANT {
        let w = gpu
            .upload_weight(&HostWeight::from_f32(dtype, 300, 100, &vec![0.5; 30_000]))
            .unwrap();
        assert!(w.chunks.len() >= 5, "{dtype}: {} chunks", w.chunks.len());
    }
    let mut list = Vec::new();
    // Activations stay under the cap: M ≤ 3 at N = 300; the tiled path (M > 8) at N = 110.
    for dtype in DType::QUANT {
        for (m, n) in [(1, 300), (3, 300), (9, 110)] {
            list.push(Case::linear(
                m,
                100,
                n,
                dtype,
                tacfilm::ops::Act::None,
                true,
            ));
        }
    }
    assert_all_pass(&run_quiet(&gpu, &list));
}

/// The backward over a quantized base (LoRA training on a q8/q4 checkpoint): `dx = dy·W` reads
/// W block-quantized in `backward/matmul.wgsl`, against the CPU's dequantized product; the
/// products' tolerance of `backward_matrix.rs` (NMSE ≤ 1e-9, max-abs ≤ 1e-4).
#[test]
fn backward_dx_over_a_quantized_base_matches() {
    use tacfilm::ops::backward::{Backward, LinearWants};
    let Some(gpu) = gpu_or_skip(GpuOptions {
        max_binding: Some(1 << 16),
        ..env_options()
    }) else {
        return;
    };
    let cpu = tacfilm::cpu::CpuOps::new();
    let mut rng = tacfilm::rng::SplitMix64::new(0x0B5C);
    let want = LinearWants {
        dx: true,
        dw: false,
        db: false,
    };
    for dtype in DType::QUANT {
        // Off the 64-tile grid, K off the 32-value block grid, a weight split by rows.
        for &(m, k, n) in &[(7, 33, 19), (1, 5, 3), (40, 100, 300), (9, 129, 1000)] {
            let x = rng.vec(m * k, 1.0);
            let dy = rng.vec(m * n, 1.0);
            let w = HostWeight::from_f32(dtype, n, k, &rng.vec(n * k, 0.5));
            let (wg, wc) = (
                gpu.upload_weight(&w).unwrap(),
                cpu.upload_weight(&w).unwrap(),
            );
            let (xg, xc) = (gpu.upload(&x, m, k).unwrap(), cpu.upload(&x, m, k).unwrap());
            let (dg, dc) = (
                gpu.upload(&dy, m, n).unwrap(),
                cpu.upload(&dy, m, n).unwrap(),
            );
            let g = gpu
                .linear_backward(&xg, &wg, &dg, want)
                .unwrap()
                .dx
                .unwrap();
            let c = cpu
                .linear_backward(&xc, &wc, &dc, want)
                .unwrap()
                .dx
                .unwrap();
            gpu.check_output(&g).unwrap();
            let (nmse, max_abs, finite) =
                tacfilm::parity::compare(&gpu.download(&g).unwrap(), &c.data);
            eprintln!(
                "dx {dtype} {m}x{k}x{n} ({} chunks): nmse {nmse:.2e} max_abs {max_abs:.2e}",
                wg.chunks.len()
            );
            assert!(
                finite && nmse <= 1e-9 && max_abs <= 1e-4,
                "dx {dtype} {m}x{k}x{n}"
            );
        }
    }
}
