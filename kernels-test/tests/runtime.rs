//! The device layer's promises: errors are `Result`s, the steady state allocates nothing,
//! timestamps give per-kernel times.

use kernels_test::{env_options, gpu_or_skip};
use tacfilm::dtype::DType;
use tacfilm::gpu::{tune, GpuOps, GpuOptions, LinearTuning, TuningSource};
use tacfilm::ops::{Act, AttnParams, HostWeight, Ops};

fn plain_gpu(opts: GpuOptions) -> Option<GpuOps> {
    // gpu_or_skip turns on guard mode; these tests want the pooled, unguarded path.
    let g = gpu_or_skip(opts.clone())?;
    drop(g);
    Some(
        GpuOps::new(&GpuOptions {
            guard: false,
            autotune: false,
            ..opts
        })
        .expect("adapter seen a moment ago"),
    )
}

/// A small block: layernorm → fused QKV → attention → projection → residual.
fn block(
    gpu: &GpuOps,
    x: &<GpuOps as Ops>::Tensor,
    ws: &[<GpuOps as Ops>::Weight],
    v: &[<GpuOps as Ops>::Tensor],
) -> Vec<f32> {
    let h = gpu.layernorm(x, &v[0], &v[1], 1e-6).unwrap();
    let qkv = gpu.linear(&h, &ws[0], None, Act::None).unwrap();
    let a = gpu
        .attention(&qkv, &qkv, &qkv, &AttnParams::fused_qkv(2, 16))
        .unwrap();
    let o = gpu.linear(&a, &ws[1], Some(&v[1]), Act::Gelu).unwrap();
    // An upload in the middle of recorded work (as a policy step uploads each image between
    // the towers' dispatches) must neither force a submit nor disturb what is pending.
    let (rows, cols) = gpu.shape(&o);
    let scale = gpu.upload(&vec![0.5; cols], 1, cols).unwrap();
    let y = gpu.residual(x, &o, Some(&scale)).unwrap();
    let _ = rows;
    gpu.download(&y).unwrap()
}

/// The same block on the CPU reference.
fn block_cpu(x: &[f32], d: usize) -> Vec<f32> {
    use tacfilm::cpu::CpuOps;
    let cpu = CpuOps::new();
    let x = cpu.upload(x, x.len() / d, d).unwrap();
    let ws = [
        cpu.upload_weight(&HostWeight::from_f32(
            DType::BF16,
            3 * d,
            d,
            &vec![0.01; 3 * d * d],
        ))
        .unwrap(),
        cpu.upload_weight(&HostWeight::from_f32(DType::F16, d, d, &vec![0.02; d * d]))
            .unwrap(),
    ];
    let v = [
        cpu.upload(&vec![1.0; d], 1, d).unwrap(),
        cpu.upload(&vec![0.0; d], 1, d).unwrap(),
    ];
    let h = cpu.layernorm(&x, &v[0], &v[1], 1e-6).unwrap();
    let qkv = cpu.linear(&h, &ws[0], None, Act::None).unwrap();
    let a = cpu
        .attention(&qkv, &qkv, &qkv, &AttnParams::fused_qkv(2, 16))
        .unwrap();
    let o = cpu.linear(&a, &ws[1], Some(&v[1]), Act::Gelu).unwrap();
    let scale = cpu.upload(&vec![0.5; d], 1, d).unwrap();
    cpu.download(&cpu.residual(&x, &o, Some(&scale)).unwrap())
        .unwrap()
}

#[test]
fn steady_state_creates_no_buffers_or_pipelines() {
    let Some(gpu) = plain_gpu(env_options()) else {
        return;
    };
    let d = 32;
    let x = gpu.upload(&vec![0.1; 20 * d], 20, d).unwrap();
    let ws = [
        gpu.upload_weight(&HostWeight::from_f32(
            DType::BF16,
            3 * d,
            d,
            &vec![0.01; 3 * d * d],
        ))
        .unwrap(),
        gpu.upload_weight(&HostWeight::from_f32(DType::F16, d, d, &vec![0.02; d * d]))
            .unwrap(),
    ];
    let v = [
        gpu.upload(&vec![1.0; d], 1, d).unwrap(),
        gpu.upload(&vec![0.0; d], 1, d).unwrap(),
    ];
    let first = block(&gpu, &x, &ws, &v);
    let want = block_cpu(&vec![0.1; 20 * d], d);
    let err = first
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(err < 1e-5, "GPU block differs from the CPU by {err}");
    let warm = gpu.stats();
    for _ in 0..5 {
        assert_eq!(
            block(&gpu, &x, &ws, &v),
            first,
            "repeated steps must be deterministic"
        );
    }
    let after = gpu.stats();
    assert_eq!(
        after.buffers_created, warm.buffers_created,
        "buffers created in the steady state"
    );
    assert_eq!(
        after.pipelines_created, warm.pipelines_created,
        "pipelines created in the steady state"
    );
    assert!(after.dispatches > warm.dispatches);
    // One submit per step (the readback), the mid-step upload included.
    assert_eq!(after.submits - warm.submits, 5);
}

#[test]
fn a_shader_error_is_a_result_not_a_panic() {
    let Some(gpu) = plain_gpu(env_options()) else {
        return;
    };
    gpu.override_shader("film", "this is not wgsl".into());
    let x = gpu.upload(&[1.0, 2.0], 1, 2).unwrap();
    let err = gpu
        .film(&x, &x, &x)
        .err()
        .expect("a broken shader must fail");
    assert!(
        format!("{err:#}").contains("compiling kernel film"),
        "{err:#}"
    );
    // The device is still usable afterwards.
    let y = gpu.residual(&x, &x, None).unwrap();
    assert_eq!(gpu.download(&y).unwrap(), vec![2.0, 4.0]);
}

#[test]
fn shape_errors_name_the_op() {
    let Some(gpu) = plain_gpu(env_options()) else {
        return;
    };
    let x = gpu.upload(&[0.0; 6], 2, 3).unwrap();
    let w = gpu
        .upload_weight(&HostWeight::from_f32(DType::F32, 4, 5, &[0.0; 20]))
        .unwrap();
    let e = gpu.linear(&x, &w, None, Act::None).err().unwrap();
    assert!(
        e.to_string()
            .contains("linear: x is [2, 3] but W is [4, 5]"),
        "{e}"
    );
    let e = gpu.gather_rows(&w, &[4]).err().unwrap();
    assert!(
        e.to_string().contains("id 4 outside a table of 4 rows"),
        "{e}"
    );
}

#[test]
fn timestamps_give_per_kernel_times() {
    let Some(gpu) = plain_gpu(GpuOptions {
        profile: true,
        ..env_options()
    }) else {
        return;
    };
    if !gpu.has(wgpu::Features::TIMESTAMP_QUERY) {
        eprintln!("adapter has no TIMESTAMP_QUERY: per-kernel times are unavailable on it");
        assert!(gpu.take_kernel_times().is_empty());
        return;
    }
    let x = gpu.upload(&vec![0.5; 64 * 64], 64, 64).unwrap();
    let w = gpu
        .upload_weight(&HostWeight::from_f32(
            DType::F32,
            64,
            64,
            &vec![0.5; 64 * 64],
        ))
        .unwrap();
    let y = gpu.linear(&x, &w, None, Act::Relu).unwrap();
    let z = gpu.activation(&y, Act::Silu).unwrap();
    gpu.download(&z).unwrap();
    let times = gpu.take_kernel_times();
    let names: Vec<_> = times.iter().map(|t| t.name.as_str()).collect();
    assert!(
        names.iter().any(|n| n.starts_with("linear")) && names.contains(&"activation"),
        "{names:?}"
    );
    assert!(times.iter().all(|t| t.calls == 1 && t.total_ms >= 0.0));
}

#[test]
fn tuning_is_measured_once_then_read_from_the_cache() {
    let Some(gpu) = plain_gpu(env_options()) else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("tacfilm-tune-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (first, source) = tune::load_or_measure(&gpu, Some(&dir)).unwrap();
    let path = match source {
        TuningSource::Measured(p) => p,
        other => panic!("expected a measurement, got {other:?}"),
    };
    assert!(path.starts_with(&dir) && path.exists());
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("timings_ms"), "{text}");
    let (again, source) = tune::load_or_measure(&gpu, Some(&dir)).unwrap();
    assert_eq!(again, first);
    assert_eq!(source, TuningSource::Cached(path.clone()));
    // A damaged cache is measured afresh, not trusted.
    std::fs::write(&path, b"{ not json").unwrap();
    let (_, source) = tune::load_or_measure(&gpu, Some(&dir)).unwrap();
    assert!(matches!(source, TuningSource::Measured(_)), "{source:?}");
    // Tuning leaves the ops as it found them.
    assert_eq!(gpu.tuning(), LinearTuning::default());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Each output's sum runs in the same K order in every blocking of a kernel, so the tuner's
/// choice can change speed but never a single bit of a result.
#[test]
fn every_blocking_gives_bitwise_identical_outputs() {
    for direct in [true, false] {
        let Some(gpu) = plain_gpu(GpuOptions {
            linear_direct: Some(direct),
            ..env_options()
        }) else {
            return;
        };
        let mut rng = tacfilm::rng::SplitMix64::new(3);
        for (m, k, n) in [(37, 100, 70), (130, 33, 65)] {
            let x = gpu.upload(&rng.vec(m * k, 1.0), m, k).unwrap();
            let w = gpu
                .upload_weight(&HostWeight::from_f32(
                    DType::BF16,
                    n,
                    k,
                    &rng.vec(n * k, 0.1),
                ))
                .unwrap();
            let run = |t: LinearTuning| {
                gpu.set_tuning(t);
                let y = gpu.linear(&x, &w, None, Act::None).unwrap();
                gpu.download(&y).unwrap()
            };
            let base = run(LinearTuning::default());
            let variants: Vec<LinearTuning> = if direct {
                tacfilm::gpu::DIRECT_ROWS
                    .iter()
                    .map(|&direct_rows| LinearTuning {
                        direct_rows,
                        ..LinearTuning::default()
                    })
                    .collect()
            } else {
                tacfilm::gpu::TILED_SHAPES
                    .iter()
                    .map(|&tiled| LinearTuning {
                        tiled,
                        ..LinearTuning::default()
                    })
                    .collect()
            };
            for t in variants {
                assert!(run(t) == base, "{t:?} differs at {m}x{k}x{n}");
            }
        }
    }
}

/// The fused residual epilogue uses residual.wgsl's fma, so fusing changes no bit.
#[test]
fn the_fused_residual_equals_linear_then_residual_bit_for_bit() {
    for direct in [true, false] {
        let Some(gpu) = plain_gpu(GpuOptions {
            linear_direct: Some(direct),
            ..env_options()
        }) else {
            return;
        };
        let mut rng = tacfilm::rng::SplitMix64::new(11);
        for (m, k, n) in [(1, 48, 40), (33, 64, 70), (20, 37, 19)] {
            let x = gpu.upload(&rng.vec(m * k, 1.0), m, k).unwrap();
            let w = gpu
                .upload_weight(&HostWeight::from_f32(
                    DType::F16,
                    n,
                    k,
                    &rng.vec(n * k, 0.1),
                ))
                .unwrap();
            let b = gpu.upload(&rng.vec(n, 0.5), 1, n).unwrap();
            let res = gpu.upload(&rng.vec(m * n, 1.0), m, n).unwrap();
            let s = gpu.upload(&rng.vec(n, 0.2), 1, n).unwrap();
            for scale in [None, Some(&s)] {
                let fused = gpu.linear_residual(&x, &w, Some(&b), &res, scale).unwrap();
                let y = gpu.linear(&x, &w, Some(&b), Act::None).unwrap();
                let split = gpu.residual(&res, &y, scale).unwrap();
                assert!(
                    gpu.download(&fused).unwrap() == gpu.download(&split).unwrap(),
                    "direct={direct} {m}x{k}x{n} scale={}",
                    scale.is_some()
                );
            }
        }
    }
}
