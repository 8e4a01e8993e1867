//! Quantized checkpoints end to end: `tacfilm quantize` of every fixture to q8_0 and q4_0, each
//! loaded by the same code as the float checkpoint, the CPU and GPU steps of the quantized
//! policy agreeing with each other (parity against the dequantized weights), and the action
//! error of each format against the float policy measured.

use std::path::{Path, PathBuf};
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::{device::AdapterChoice, GpuOps, GpuOptions};
use tacfilm::load::{load_and_step, Checkpoint};
use tacfilm::model::{ActionChunk, StepInputs};
use tacfilm::preprocess;
use tacfilm::DType;

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("expected.json").exists())
        .collect();
    v.sort();
    assert!(v.len() >= 8);
    v
}

/// The fixture's observation, as `tests/fixtures.rs` builds it.
fn inputs(dir: &Path, ck: &Checkpoint) -> StepInputs {
    let exp: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    let size = ck.cfg.towers[0].img_size;
    let images = exp["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let img = preprocess::load_rgb(&dir.join(f.as_str().unwrap())).unwrap();
            preprocess::camera_image(&img, size, false).unwrap()
        })
        .collect();
    let tactile = ck.cfg.tactile.as_ref().map(|t| {
        let cur = preprocess::load_rgb(&dir.join(exp["tactile"].as_str().unwrap())).unwrap();
        let prev = preprocess::load_rgb(&dir.join(exp["tactile_prev"].as_str().unwrap())).unwrap();
        preprocess::tactile_input(&cur, &prev, None, t.img_size).unwrap()
    });
    let proprio = exp["proprio"]
        .as_array()
        .map(|a| a.iter().map(|v| v.as_f64().unwrap() as f32).collect());
    let prompt = exp["prompt"].as_str().unwrap();
    let instruction = prompt
        .strip_prefix("In: What action should the robot take to ")
        .and_then(|s| s.strip_suffix("?\nOut:"))
        .unwrap();
    StepInputs {
        images,
        tactile,
        proprio,
        prompt_ids: ck.prompt_ids(instruction).unwrap(),
    }
}

/// Max-abs and RMS of the difference of two normalised chunks, and the RMS of `b`.
fn diff(a: &ActionChunk, b: &ActionChunk) -> (f64, f64, f64) {
    let (mut max, mut sq, mut ref_sq, mut n) = (0f64, 0f64, 0f64, 0usize);
    for (x, y) in a
        .normalized
        .iter()
        .flatten()
        .zip(b.normalized.iter().flatten())
    {
        let d = (*x as f64 - *y as f64).abs();
        max = max.max(d);
        sq += d * d;
        ref_sq += (*y as f64).powi(2);
        n += 1;
    }
    (max, (sq / n as f64).sqrt(), (ref_sq / n as f64).sqrt())
}

fn gpu() -> Option<GpuOps> {
    match GpuOps::new(&GpuOptions {
        adapter: AdapterChoice::from_flag_or_env(None),
        ..Default::default()
    }) {
        Ok(g) => Some(g),
        Err(e) => {
            assert!(
                !std::env::var("CI").is_ok_and(|v| v == "true"),
                "CI=true and no GPU: {e:#}"
            );
            eprintln!("SKIPPED the GPU half: no adapter ({e:#})");
            None
        }
    }
}

#[test]
fn quantized_fixtures_load_run_and_match_across_backends() {
    let tmp = std::env::temp_dir().join(format!("tacfilm-quant-{}", std::process::id()));
    let cpu = CpuOps::new();
    let gpu = gpu();
    let mut worst = [(0f64, 0f64); 2];
    for dir in fixtures() {
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        let float = Checkpoint::open(&dir, &ConfigOverrides::default()).unwrap();
        let inp = inputs(&dir, &float);
        let (want, _) = load_and_step(&cpu, &float, &inp).unwrap();
        for (qi, dtype) in DType::QUANT.into_iter().enumerate() {
            let out = tmp.join(format!("{name}-{dtype}"));
            let reports = tacfilm::checkpoint::quantize::quantize_checkpoint(&dir, &out, dtype)
                .unwrap_or_else(|e| panic!("{name} {dtype}: {e:#}"));
            assert!(
                reports.iter().any(|r| r.quantized > 0),
                "{name}: nothing quantized"
            );
            let ck = Checkpoint::open(&out, &ConfigOverrides::default())
                .unwrap_or_else(|e| panic!("{name} {dtype}: {e:#}"));
            // Every quantized component is smaller, the others unchanged.
            for (comp, prefix) in tacfilm::model::names::COMPONENTS {
                let (b0, p0) = float.store.totals(prefix);
                let (b1, p1) = ck.store.totals(prefix);
                assert_eq!(p0, p1, "{name} {comp}: parameter count changed");
                let q = tacfilm::checkpoint::quantize::COMPONENTS
                    .iter()
                    .any(|c| prefix.starts_with(c));
                if !q {
                    assert_eq!(b0, b1, "{name} {comp}: bytes changed");
                }
                assert!(b1 <= b0, "{name} {comp}: {b1} > {b0} bytes");
            }
            let (got, _) = load_and_step(&cpu, &ck, &inp).unwrap();
            let (max, rms, ref_rms) = diff(&got, &want);
            eprintln!(
                "{name:<20} {dtype}: normalised actions vs float, CPU: max-abs {max:.2e}, \
                 rms {rms:.2e} (actions rms {ref_rms:.2e})"
            );
            worst[qi].0 = worst[qi].0.max(max);
            worst[qi].1 = worst[qi].1.max(rms / ref_rms.max(1e-12));
            if let Some(g) = &gpu {
                let (gq, _) = load_and_step(g, &ck, &inp).unwrap();
                let (gmax, _, _) = diff(&gq, &got);
                eprintln!("{name:<20} {dtype}: GPU vs CPU of the quantized policy: {gmax:.2e}");
                // The float fixtures' GPU-vs-CPU contract (f32 weights 1e-4, bf16 2e-3):
                // both dequantize to the same values, so only f32 rounding order differs.
                assert!(
                    gmax <= 2e-3,
                    "{name} {dtype}: GPU and CPU differ by {gmax:e}"
                );
            }
        }
    }
    eprintln!(
        "worst over the fixtures: q8_0 max-abs {:.2e} (rms/rms {:.2e}), q4_0 max-abs {:.2e} (rms/rms {:.2e})",
        worst[0].0, worst[0].1, worst[1].0, worst[1].1
    );
    // Regression guards on the tiny random fixtures (measured: q8_0 2.2e-2, q4_0 2.4e-1):
    // not a quality claim, a check that a broken scale or nibble order cannot pass.
    assert!(worst[0].0 < 0.05, "q8_0 action error {:e}", worst[0].0);
    assert!(worst[1].0 < 0.5, "q4_0 action error {:e}", worst[1].0);
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn quantizing_twice_and_overwriting_are_refused() {
    let dir = fixtures().into_iter().next().unwrap();
    let tmp = std::env::temp_dir().join(format!("tacfilm-quant2-{}", std::process::id()));
    let q8 = tmp.join("q8");
    tacfilm::checkpoint::quantize::quantize_checkpoint(&dir, &q8, DType::Q8_0).unwrap();
    let again =
        tacfilm::checkpoint::quantize::quantize_checkpoint(&q8, &tmp.join("q8q4"), DType::Q4_0);
    assert!(again.unwrap_err().to_string().contains("already quantized"));
    let over = tacfilm::checkpoint::quantize::quantize_checkpoint(&dir, &q8, DType::Q4_0);
    assert!(over
        .unwrap_err()
        .to_string()
        .contains("not an empty directory"));
    let _ = std::fs::remove_dir_all(&tmp);
}
