//! `cargo bench --bench kernels [-- --quick] [-- --real]`: `linear` for the shapes the models
//! use in every weight dtype, and `attention`, on the GPU backend next to the faer CPU path on
//! the same shapes, with GFLOP/s, GB/s and the ratio GPU/CPU.
//!
//! On the software adapter the model shapes are scaled down (K and N divided by 4, 8 attention
//! heads instead of 32) so the run takes a minute; `--real` forces the full shapes, which are the
//! default on a hardware GPU. The table says which were used.
//!
//! A plain harness rather than criterion: every row needs FLOP and byte counts and the two
//! backends side by side from one run, which is what this prints.

use tacfilm::cpu::CpuOps;
use tacfilm::dtype::DType;
use tacfilm::gpu::{device::AdapterChoice, GpuOptions};
use tacfilm::ops::{Act, AttnParams, HostWeight, Ops};
use tacfilm::rng::SplitMix64;
use tacfilm::timing::{measure, Timing};

struct Row {
    name: String,
    dtype: &'static str,
    flop: f64,
    bytes: f64,
    gpu: Timing,
    cpu: Option<Timing>,
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let opts = GpuOptions {
        adapter: AdapterChoice::from_flag_or_env(None),
        ..Default::default()
    };
    let gpu = match tacfilm::kernel_check::tuned(&opts) {
        Ok(g) => g,
        Err(e) => {
            eprintln!("no GPU adapter: {e:#}");
            std::process::exit(if std::env::var("CI").is_ok_and(|v| v == "true") {
                1
            } else {
                0
            });
        }
    };
    let real = args.iter().any(|a| a == "--real") || !gpu.is_software();
    let cpu = CpuOps::new();
    let (div, heads) = if real { (1, 32) } else { (4, 8) };
    let reps = if quick { 2 } else { 5 };
    let shapes = [
        ("ViT-L fc1", 256, 1024, 4096),
        ("SigLIP fc1", 256, 1152, 4304),
        ("Llama mlp", 600, 4096, 11008),
        ("Llama decode", 1, 4096, 4096),
    ];
    let mut rows = Vec::new();
    let mut rng = SplitMix64::new(1);
    for &(label, m, k, n) in &shapes {
        let (k, n) = (k / div, n / div);
        let x_host = rng.vec(m * k, 1.0);
        let w_host = rng.vec(n * k, 1.0 / (k as f32).sqrt());
        let xg = gpu.upload(&x_host, m, k).unwrap();
        let xc = cpu.upload(&x_host, m, k).unwrap();
        for dtype in DType::ALL.into_iter().chain(DType::QUANT) {
            let hw = HostWeight::from_f32(dtype, n, k, &w_host);
            let wg = gpu.upload_weight(&hw).unwrap();
            let wc = cpu.upload_weight(&hw).unwrap();
            let g = measure(1, reps, || {
                let y = gpu.linear(&xg, &wg, None, Act::None).unwrap();
                gpu.sync().unwrap();
                drop(y);
            });
            let c = measure(1, reps, || {
                cpu.linear(&xc, &wc, None, Act::None).unwrap();
            });
            rows.push(Row {
                name: format!("linear {label} {m}x{k}x{n}"),
                dtype: dtype.name(),
                flop: 2.0 * (m * k * n) as f64,
                bytes: (4 * m * k + dtype.bytes_for(n, k) + 4 * m * n) as f64,
                gpu: g,
                cpu: Some(c),
            });
        }
    }
    let (l, hd) = (600, 64);
    let d = heads * hd;
    let qkv = rng.vec(l * 3 * d, 1.0);
    let qg = gpu.upload(&qkv, l, 3 * d).unwrap();
    let qc = cpu.upload(&qkv, l, 3 * d).unwrap();
    let p = AttnParams::fused_qkv(heads, hd);
    let g = measure(1, reps, || {
        let y = gpu.attention(&qg, &qg, &qg, &p).unwrap();
        gpu.sync().unwrap();
        drop(y);
    });
    let c = measure(1, reps, || {
        cpu.attention(&qc, &qc, &qc, &p).unwrap();
    });
    rows.push(Row {
        name: format!("attention {l} tok x {heads} heads x {hd}"),
        dtype: "f32",
        flop: 4.0 * (l * l * d) as f64,
        bytes: (4 * l * 3 * d + 4 * l * d) as f64,
        gpu: g,
        cpu: Some(c),
    });

    let info = gpu.info();
    println!(
        "adapter: {} ({:?}, {}), shapes: {}",
        info.name,
        info.backend,
        info.driver_info,
        if real {
            "full model shapes"
        } else {
            "scaled down (K, N / 4; 8 heads) for the software adapter"
        }
    );
    println!(
        "| op | weights | GPU ms | GPU GFLOP/s | GPU GB/s | faer ms | faer GFLOP/s | GPU/faer |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|");
    let mut json = Vec::new();
    for r in &rows {
        let gf = r.flop / (r.gpu.median_ms * 1e6);
        let gb = r.bytes / (r.gpu.median_ms * 1e6);
        let (cms, cgf) = r.cpu.map_or((f64::NAN, f64::NAN), |c| {
            (c.median_ms, r.flop / (c.median_ms * 1e6))
        });
        println!(
            "| {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2}x |",
            r.name,
            r.dtype,
            r.gpu.median_ms,
            gf,
            gb,
            cms,
            cgf,
            gf / cgf
        );
        json.push(serde_json::json!({
            "op": r.name, "dtype": r.dtype, "flop": r.flop, "bytes": r.bytes,
            "gpu": r.gpu, "gpu_gflops": gf, "gpu_gbs": gb, "cpu": r.cpu, "cpu_gflops": cgf,
        }));
    }
    let s = gpu.stats();
    println!(
        "GPU memory: weights {:.1} MiB, activation pool peak {:.1} MiB",
        s.weight_bytes as f64 / 1048576.0,
        s.pool_peak_bytes as f64 / 1048576.0
    );
    if let Ok(path) = std::env::var("TACFILM_BENCH_JSON") {
        let doc = serde_json::json!({ "adapter": gpu.report(), "real_shapes": real, "rows": json });
        std::fs::write(&path, serde_json::to_string_pretty(&doc).unwrap()).unwrap();
        println!("wrote {path}");
    }
}
