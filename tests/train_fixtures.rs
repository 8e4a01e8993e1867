//! The training step against PyTorch autograd: for every fusion mode's fixture
//! (`tests/fixtures/train/<case>/`, built by `tools/make_fixtures.py --train` in float64), the
//! loss, every trainable parameter's gradient (named as `--dump-grads` names them) and the
//! parameters after three AdamW steps on the same batch, on the CPU reference and on the GPU
//! (the software adapter in CI).
//!
//! Tolerances: gradients within 1e-4 of each tensor's largest entry with f32 base
//! weights, 2e-3 with bf16; the parameters after three steps likewise. AdamW moves an element
//! whose gradient is ~0 by up to the learning rate in either direction, so f32 cannot follow
//! float64 there (f32 PyTorch itself lands 8e-5 away on the cross-attention key biases, whose
//! exact gradient is 0): those elements (|grad| ≤ 1e-6) are left out of the after-3 check.

use safetensors::SafeTensors;
use std::collections::BTreeMap;
use std::path::Path;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::load::Checkpoint;
use tacfilm::ops::backward::Backward;
use tacfilm::train::data::Stats;
use tacfilm::train::{Batch, TrainOptions, Trainer};

const CASES: [&str; 7] = [
    "none",
    "film_pre",
    "film_hidden",
    "concat_pooled",
    "concat_patches",
    "cross_attn",
    "film_pre_bf16",
];

fn f32s(st: &SafeTensors, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = st.tensor(name).unwrap_or_else(|_| panic!("no {name}"));
    assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
    (t.shape().to_vec(), bytemuck::pod_collect_to_vec(t.data()))
}

fn stats(v: &serde_json::Value) -> Stats {
    let arr = |k: &str| -> Vec<f32> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    Stats {
        mean: arr("mean"),
        std: arr("std"),
        max: arr("max"),
        min: arr("min"),
        q01: arr("q01"),
        q99: arr("q99"),
        mask: v["mask"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_bool().unwrap())
            .collect(),
    }
}

/// The fixture's batch as the trainer takes it (proprio normalised with the checkpoint's
/// statistics, training.md §2's formula).
fn batch(st: &SafeTensors, ck: &Checkpoint, proprio: &Stats) -> Batch {
    let cfg = &ck.cfg;
    let img = st.tensor("batch.images").unwrap();
    let sh = img.shape().to_vec();
    let (b, n) = (sh[0], sh[1]);
    let per = sh[2] * sh[3] * sh[4];
    let bytes = img.data();
    let images = (0..b)
        .map(|i| {
            (0..n)
                .map(|j| bytes[(i * n + j) * per..(i * n + j + 1) * per].to_vec())
                .collect()
        })
        .collect();
    let tactile = match st.tensor("batch.tactile") {
        Ok(_) => {
            let (s, v) = f32s(st, "batch.tactile");
            let per = s[1..].iter().product::<usize>();
            (0..b)
                .map(|i| Some(v[i * per..(i + 1) * per].to_vec()))
                .collect()
        }
        Err(_) => vec![None; b],
    };
    let (_, p) = f32s(st, "batch.proprio");
    let pd = cfg.proprio_dim;
    let proprio_raw: Vec<Vec<f32>> = (0..b).map(|i| p[i * pd..(i + 1) * pd].to_vec()).collect();
    let (_, t) = f32s(st, "batch.targets");
    let ka = cfg.chunk * cfg.action_dim;
    let ids = st.tensor("batch.prompt_ids").unwrap();
    let l = ids.shape()[1];
    let idv: Vec<i64> = bytemuck::pod_collect_to_vec(ids.data());
    Batch {
        images,
        tactile,
        proprio: proprio_raw.iter().map(|r| proprio.normalize(r)).collect(),
        proprio_raw,
        targets: (0..b).map(|i| t[i * ka..(i + 1) * ka].to_vec()).collect(),
        prompt_ids: (0..b)
            .map(|i| {
                idv[i * l..(i + 1) * l]
                    .iter()
                    .filter(|&&x| x >= 0)
                    .map(|&x| x as u32)
                    .collect()
            })
            .collect(),
    }
}

/// Worst `max|got − want| / max|want|` over the tensors, with the tensor's name. A tensor
/// whose exact gradient is zero (the cross-attention key biases: softmax is shift-invariant)
/// is measured against 1e-3 instead of its float64 rounding noise. `only_moved`: compare only
/// elements whose fixture gradient exceeds 1e-6 (AdamW's step on a ~0 gradient is its sign
/// noise times the learning rate).
fn worst(
    got: &BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    st: &SafeTensors,
    prefix: &str,
    only_moved: bool,
) -> (f64, String) {
    let mut names: Vec<String> = st
        .names()
        .into_iter()
        .filter_map(|n| n.strip_prefix(prefix).map(str::to_string))
        .collect();
    names.sort();
    let mut w = (0.0, String::new());
    let expected: std::collections::BTreeSet<&String> = names.iter().collect();
    let have: std::collections::BTreeSet<&String> = got.keys().collect();
    assert_eq!(
        expected, have,
        "the trainable parameters differ from the fixture's ({prefix})"
    );
    for n in &names {
        let (shape, want) = f32s(st, &format!("{prefix}{n}"));
        let (gs, g) = &got[n];
        assert_eq!(&shape, gs, "{n}: shape");
        let scale = want
            .iter()
            .fold(0f64, |m, &x| m.max((x as f64).abs()))
            .max(1e-3);
        let moved = if only_moved {
            f32s(st, &format!("grad.{n}")).1
        } else {
            vec![1.0; want.len()]
        };
        let err = g
            .iter()
            .zip(&want)
            .zip(&moved)
            .filter(|(_, &m)| (m as f64).abs() > 1e-6)
            .map(|((&a, &b), _)| (a as f64 - b as f64).abs())
            .fold(0f64, f64::max)
            / scale;
        assert!(g.iter().all(|x| x.is_finite()), "{n}: non-finite");
        if err > w.0 {
            w = (err, n.clone());
        }
    }
    w
}

fn check_case<B: Backward>(b: &B, case: &str)
where
    B::Tensor: Clone,
{
    let dir = Path::new("tests/fixtures/train").join(case);
    let mut ck = Checkpoint::open(&dir, &ConfigOverrides::default()).unwrap();
    let bytes = std::fs::read(dir.join("train.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let ds: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("dataset_statistics.json")).unwrap(),
    )
    .unwrap();
    let entry = ds.as_object().unwrap().values().next().unwrap().clone();
    let action = stats(&entry["action"]);
    let proprio = stats(&entry["proprio"]);
    let opts = TrainOptions {
        batch: 2,
        image_aug: false,
        shuffle: false,
        lora_rank: 4,
        ..TrainOptions::default()
    };
    let tr = Trainer::with_stats(b, &mut ck, &opts, action, Some(proprio.clone())).unwrap();
    let bt = batch(&st, &ck, &proprio);
    let n = bt.images.len() as f32;
    let tol = if case.ends_with("bf16") { 2e-3 } else { 1e-4 };

    tr.tape.zero_grads();
    let loss = tr.micro_step(&bt, 1.0 / n).unwrap();
    let (_, want_loss) = f32s(&st, "loss");
    let rel = (loss - want_loss[0] as f64).abs() / (want_loss[0] as f64).abs();
    assert!(
        rel <= tol,
        "{case}: loss {loss} vs {} (rel {rel:e})",
        want_loss[0]
    );
    let grads: BTreeMap<String, (Vec<usize>, Vec<f32>)> = tr
        .named_values(true)
        .unwrap()
        .into_iter()
        .map(|(k, s, v)| (k, (s, v)))
        .collect();
    let (err, name) = worst(&grads, &st, "grad.", false);
    eprintln!(
        "{case} on {}: loss rel {rel:.1e}, worst gradient {err:.2e} ({name})",
        b.describe()
    );
    assert!(
        err <= tol,
        "{case}: gradient of {name} off by {err:e} (tolerance {tol:e})"
    );

    tr.optimizer_step(1, opts.lr).unwrap();
    for s in 2..=3 {
        tr.tape.zero_grads();
        tr.micro_step(&bt, 1.0 / n).unwrap();
        tr.optimizer_step(s, opts.lr).unwrap();
    }
    let after: BTreeMap<String, (Vec<usize>, Vec<f32>)> = tr
        .named_values(false)
        .unwrap()
        .into_iter()
        .map(|(k, s, v)| (k, (s, v)))
        .collect();
    let (err, name) = worst(&after, &st, "after3.", true);
    eprintln!("{case}: worst parameter after 3 AdamW steps {err:.2e} ({name})");
    assert!(err <= tol, "{case}: {name} after 3 steps off by {err:e}");
}

/// Activation checkpointing recomputes each block bit for bit: the gradients are identical.
#[test]
fn checkpointing_gives_the_same_gradients() {
    let cpu = CpuOps::new();
    for case in CASES {
        let dir = Path::new("tests/fixtures/train").join(case);
        let bytes = std::fs::read(dir.join("train.safetensors")).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let ds: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("dataset_statistics.json")).unwrap(),
        )
        .unwrap();
        let entry = ds.as_object().unwrap().values().next().unwrap().clone();
        let proprio = stats(&entry["proprio"]);
        let grads = |ckpt: bool| {
            let mut ck = Checkpoint::open(&dir, &ConfigOverrides::default()).unwrap();
            let opts = TrainOptions {
                batch: 2,
                lora_rank: 4,
                checkpointing: ckpt,
                ..TrainOptions::default()
            };
            let tr = Trainer::with_stats(
                &cpu,
                &mut ck,
                &opts,
                stats(&entry["action"]),
                Some(proprio.clone()),
            )
            .unwrap();
            let bt = batch(&st, &ck, &proprio);
            tr.tape.zero_grads();
            let loss = tr.micro_step(&bt, 0.5).unwrap();
            (loss, tr.named_values(true).unwrap())
        };
        let (plain, ckpt) = (grads(false), grads(true));
        assert_eq!(plain.0, ckpt.0, "{case}: loss");
        assert_eq!(plain.1.len(), ckpt.1.len());
        for ((n, _, a), (_, _, b)) in plain.1.iter().zip(&ckpt.1) {
            assert!(a == b, "{case}: {n} differs with checkpointing");
        }
    }
}

#[test]
fn cpu_gradients_match_pytorch_autograd() {
    let cpu = CpuOps::new();
    for case in CASES {
        check_case(&cpu, case);
    }
}

#[test]
fn gpu_gradients_match_pytorch_autograd() {
    let Some(gpu) = kernels_gpu() else { return };
    for case in CASES {
        check_case(&gpu, case);
    }
}

/// The software adapter (or any adapter `TACFILM_ADAPTER` picks); under `CI=true` a missing
/// adapter fails the test rather than skipping it.
fn kernels_gpu() -> Option<tacfilm::gpu::GpuOps> {
    match tacfilm::gpu::GpuOps::new(&tacfilm::gpu::GpuOptions::default()) {
        Ok(g) => Some(g),
        Err(e) => {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "no GPU adapter under CI=true: {e}"
            );
            eprintln!("skipping the GPU fixtures: {e}");
            None
        }
    }
}

/// The CPU side of the PyTorch peer comparison (`benches/torch_train_peer.py` on the same
/// fixture directories and batch): median wall time of one optimiser step (forward, backward,
/// AdamW) per case, printed as JSON lines. A benchmark, not a test: `cargo test --release
/// --test train_fixtures -- --ignored --nocapture time_cpu_steps`.
#[test]
#[ignore]
fn time_cpu_steps() {
    let cpu = CpuOps::new();
    for case in CASES {
        let dir = Path::new("tests/fixtures/train").join(case);
        let mut ck = Checkpoint::open(&dir, &ConfigOverrides::default()).unwrap();
        let bytes = std::fs::read(dir.join("train.safetensors")).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let ds: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("dataset_statistics.json")).unwrap(),
        )
        .unwrap();
        let entry = ds.as_object().unwrap().values().next().unwrap().clone();
        let proprio = stats(&entry["proprio"]);
        let opts = TrainOptions {
            batch: 2,
            image_aug: false,
            shuffle: false,
            lora_rank: 4,
            ..TrainOptions::default()
        };
        let tr = Trainer::with_stats(
            &cpu,
            &mut ck,
            &opts,
            stats(&entry["action"]),
            Some(proprio.clone()),
        )
        .unwrap();
        let bt = batch(&st, &ck, &proprio);
        let mut times = Vec::new();
        for s in 0..12u64 {
            let t = std::time::Instant::now();
            tr.tape.zero_grads();
            tr.micro_step(&bt, 0.5).unwrap();
            tr.optimizer_step(s + 1, opts.lr).unwrap();
            if s >= 2 {
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        times.sort_by(|a, b| a.total_cmp(b));
        println!(
            "{{\"case\": \"{case}\", \"median_ms\": {:.3}, \"samples_per_s\": {:.1}}}",
            times[times.len() / 2],
            2.0 / (times[times.len() / 2] / 1e3)
        );
    }
}
