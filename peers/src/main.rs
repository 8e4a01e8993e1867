//! `cargo run --release -p peers -- [--quick] [--json]`: our `linear` and attention against
//! CubeCL's matmul and a matmul-softmax-matmul attention (burn's wgpu backend), on the same
//! adapter and shapes, and against our faer CPU path, in one process; prints the ratios
//! ours/peer and ours/faer (throughput: > 1 is faster).
//!
//! Not a default workspace member: burn takes about ten minutes to build on two cores.

use burn::tensor::{activation::softmax, Distribution, Tensor};
use tacfilm::cpu::CpuOps;
use tacfilm::dtype::DType;
use tacfilm::gpu::GpuOptions;
use tacfilm::ops::{Act, AttnParams, HostWeight, Ops};
use tacfilm::rng::SplitMix64;
use tacfilm::timing::measure;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let json = args.iter().any(|a| a == "--json");
    let ours = tacfilm::kernel_check::tuned(&GpuOptions::default()).expect("a GPU adapter");
    let cpu = CpuOps::new();
    let device: burn::tensor::Device = burn::backend::wgpu::WgpuDevice::default().into();
    let reps = if quick { 3 } else { 10 };
    let real = !ours.is_software();
    let div = if real { 1 } else { 4 };
    let mut shapes = vec![
        (256, 1024 / div, 4096 / div),
        (600, 4096 / div, 11008 / div),
        (1, 4096 / div, 4096 / div),
    ];
    if quick {
        shapes.truncate(2);
    }
    let mut rows = Vec::new();
    let mut rng = SplitMix64::new(5);
    for &(m, k, n) in &shapes {
        let flop = 2.0 * (m * k * n) as f64;
        let (xh, wh) = (rng.vec(m * k, 1.0), rng.vec(n * k, 0.05));
        let hw = HostWeight::from_f32(DType::F32, n, k, &wh);
        let x = ours.upload(&xh, m, k).unwrap();
        let w = ours.upload_weight(&hw).unwrap();
        let (xc, wc) = (
            cpu.upload(&xh, m, k).unwrap(),
            cpu.upload_weight(&hw).unwrap(),
        );
        let t_faer = measure(1, reps, || {
            std::hint::black_box(cpu.linear(&xc, &wc, None, Act::None).unwrap());
        });
        // Both sides read the whole result back: that is what forces burn's lazy graph to run
        // the full product (reading a slice of it lets burn shrink the work).
        let t_ours = measure(1, reps, || {
            let y = ours.linear(&x, &w, None, Act::None).unwrap();
            ours.download(&y).unwrap();
        });
        let a = Tensor::<2>::random([m, k], Distribution::Uniform(-1.0, 1.0), &device);
        let b = Tensor::<2>::random([k, n], Distribution::Uniform(-1.0, 1.0), &device);
        let t_peer = measure(1, reps, || {
            let v: Vec<f32> = a
                .clone()
                .matmul(b.clone())
                .into_data()
                .to_vec()
                .expect("f32 data");
            std::hint::black_box(v);
        });
        rows.push((
            "linear f32".to_string(),
            format!("{m}x{k}x{n}"),
            flop,
            t_ours.median_ms,
            t_peer.median_ms,
            t_faer.median_ms,
        ));
    }
    let (l, heads, hd) = (if real { 600 } else { 256 }, if real { 32 } else { 8 }, 64);
    let d = heads * hd;
    let qkv_host = rng.vec(l * 3 * d, 1.0);
    let qkv = ours.upload(&qkv_host, l, 3 * d).unwrap();
    let qkv_cpu = cpu.upload(&qkv_host, l, 3 * d).unwrap();
    let p = AttnParams::fused_qkv(heads, hd);
    let t_faer = measure(1, reps, || {
        std::hint::black_box(cpu.attention(&qkv_cpu, &qkv_cpu, &qkv_cpu, &p).unwrap());
    });
    let t_ours = measure(1, reps, || {
        let o = ours.attention(&qkv, &qkv, &qkv, &p).unwrap();
        ours.download(&o).unwrap();
    });
    let q = Tensor::<3>::random([heads, l, hd], Distribution::Uniform(-1.0, 1.0), &device);
    let scale = 1.0 / (hd as f32).sqrt();
    let t_peer = measure(1, reps, || {
        let s = q
            .clone()
            .matmul(q.clone().swap_dims(1, 2))
            .mul_scalar(scale);
        let o = softmax(s, 2).matmul(q.clone());
        let v: Vec<f32> = o.into_data().to_vec().expect("f32 data");
        std::hint::black_box(v);
    });
    rows.push((
        "attention".to_string(),
        format!("{l} tok x {heads} heads x {hd}"),
        4.0 * (l * l * d) as f64,
        t_ours.median_ms,
        t_peer.median_ms,
        t_faer.median_ms,
    ));

    let info = ours.info();
    if json {
        let v: Vec<_> = rows
            .iter()
            .map(|(op, shape, flop, o, pe, fa)| {
                serde_json::json!({"op": op, "shape": shape, "gflop": flop / 1e9, "ours_ms": o, "peer_ms": pe,
                    "faer_ms": fa, "ours_gflops": flop / (o * 1e6), "peer_gflops": flop / (pe * 1e6),
                    "faer_gflops": flop / (fa * 1e6), "ratio_ours_over_peer": pe / o,
                    "ratio_ours_over_faer": fa / o})
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({"adapter": info.name, "backend": format!("{:?}", info.backend), "rows": v})).unwrap());
    } else {
        println!(
            "adapter: {} ({:?}){}",
            info.name,
            info.backend,
            if real {
                ""
            } else {
                ", shapes scaled down (K, N / 4)"
            }
        );
        println!(
            "| op | shape | ours ms | ours GFLOP/s | CubeCL ms | CubeCL GFLOP/s | ours/CubeCL | faer ms | faer GFLOP/s | ours/faer |"
        );
        println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
        for (op, shape, flop, o, pe, fa) in &rows {
            println!(
                "| {op} | {shape} | {o:.2} | {:.2} | {pe:.2} | {:.2} | {:.2}× | {fa:.2} | {:.2} | {:.2}× |",
                flop / (o * 1e6),
                flop / (pe * 1e6),
                pe / o,
                flop / (fa * 1e6),
                fa / o
            );
        }
    }
}
