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
        eprintln!("linear_direct {linear_direct:?}: {} cases", report.cases.len());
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
            list.push(Case::Linear {
                m,
                k: 100,
                n,
                dtype,
                act: tacfilm::ops::Act::None,
                bias: true,
            });
        }
    }
    assert_all_pass(&run_quiet(&gpu, &list));
}
