//! The policy against references built with timm and transformers (tools/make_fixtures.py):
//! every fusion mode, both FiLM placements, 1 and 2 images, proprio on and off, f32 and bf16
//! weights, on the CPU reference and on the GPU.

use std::path::{Path, PathBuf};
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::{device::AdapterChoice, GpuOps, GpuOptions};
use tacfilm::load::{load_and_step, Checkpoint};
use tacfilm::model::StepInputs;
use tacfilm::preprocess;

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("expected.json").exists())
        .collect();
    v.sort();
    assert!(
        v.len() >= 8,
        "expected the fixture checkpoints under {}",
        root.display()
    );
    v
}

struct Fixture {
    name: String,
    ck: Checkpoint,
    inputs: StepInputs,
    expected: Vec<Vec<f64>>,
    expected_actions: Vec<Vec<f64>>,
    bound: f64,
}

fn load(dir: &Path) -> Fixture {
    let exp: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    let ck = Checkpoint::open(dir, &ConfigOverrides::default())
        .unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()));
    let size = ck.cfg.towers[0].img_size;
    let images = exp["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            preprocess::camera_image(
                &preprocess::load_rgb(&dir.join(f.as_str().unwrap())).unwrap(),
                size,
                false,
            )
            .unwrap()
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
    // expected.json holds the formatted prompt; the runtime formats it from the instruction.
    let prompt = exp["prompt"].as_str().unwrap();
    let instruction = prompt
        .strip_prefix("In: What action should the robot take to ")
        .and_then(|s| s.strip_suffix("?\nOut:"))
        .unwrap_or_else(|| panic!("unexpected prompt format {prompt:?}"));
    assert_eq!(preprocess::PromptTokenizer::prompt(instruction), prompt);
    let ids = ck.prompt_ids(instruction).unwrap();
    let want_ids: Vec<u32> = exp["input_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    // input_ids = P ++ placeholders ++ </s>: P is the prefix.
    assert_eq!(
        &want_ids[..ids.len()],
        &ids[..],
        "{}: prompt ids differ from the tokenizer's",
        dir.display()
    );
    let rows = |k: &str| -> Vec<Vec<f64>> {
        exp[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect()
            })
            .collect()
    };
    let bf16 = exp["weights_dtype"] == "bf16";
    Fixture {
        name: dir.file_name().unwrap().to_string_lossy().into_owned(),
        inputs: StepInputs {
            images,
            tactile,
            proprio,
            prompt_ids: ids,
        },
        expected: rows("normalized_actions"),
        expected_actions: rows("actions"),
        ck,
        // The contract's bounds: 1e-4 with f32 weights, 2e-3 with bf16 weights.
        bound: if bf16 { 2e-3 } else { 1e-4 },
    }
}

fn max_err(got: &[Vec<f32>], want: &[Vec<f64>]) -> f64 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .flatten()
        .zip(want.iter().flatten())
        .map(|(&g, &w)| (g as f64 - w).abs())
        .fold(0.0, f64::max)
}

#[test]
fn cpu_reference_matches_pytorch_on_every_fixture() {
    let cpu = CpuOps::new();
    for dir in fixtures() {
        let f = load(&dir);
        let (chunk, _) =
            load_and_step(&cpu, &f.ck, &f.inputs).unwrap_or_else(|e| panic!("{}: {e:#}", f.name));
        let e = max_err(&chunk.normalized, &f.expected);
        let ea = max_err(&chunk.actions, &f.expected_actions);
        eprintln!(
            "cpu {:<20} normalized max-abs {e:.2e}, actions {ea:.2e}",
            f.name
        );
        assert!(
            e <= f.bound,
            "{}: CPU normalized actions off by {e:e} (bound {:e})",
            f.name,
            f.bound
        );
        assert!(
            ea <= f.bound * 10.0,
            "{}: un-normalised actions off by {ea:e}",
            f.name
        );
    }
}

fn gpu() -> Option<GpuOps> {
    match tacfilm::kernel_check::tuned(&GpuOptions {
        adapter: AdapterChoice::from_flag_or_env(None),
        ..Default::default()
    }) {
        Ok(g) => Some(g),
        Err(e) => {
            assert!(
                !std::env::var("CI").is_ok_and(|v| v == "true"),
                "CI=true and no GPU adapter: {e:#}"
            );
            eprintln!("SKIPPED: no GPU adapter ({e:#})");
            None
        }
    }
}

#[test]
fn gpu_matches_pytorch_and_the_cpu_on_every_fixture() {
    let Some(gpu) = gpu() else { return };
    let cpu = CpuOps::new();
    for dir in fixtures() {
        let f = load(&dir);
        let (g, _) =
            load_and_step(&gpu, &f.ck, &f.inputs).unwrap_or_else(|e| panic!("{}: {e:#}", f.name));
        let (c, _) = load_and_step(&cpu, &f.ck, &f.inputs).unwrap();
        let e = max_err(&g.normalized, &f.expected);
        let c64: Vec<Vec<f64>> = c
            .normalized
            .iter()
            .map(|r| r.iter().map(|&v| v as f64).collect())
            .collect();
        let egc = max_err(&g.normalized, &c64);
        eprintln!(
            "gpu {:<20} normalized max-abs {e:.2e} vs PyTorch, {egc:.2e} vs CPU",
            f.name
        );
        assert!(
            e <= f.bound,
            "{}: GPU normalized actions off by {e:e} (bound {:e})",
            f.name,
            f.bound
        );
        assert!(egc <= f.bound, "{}: GPU and CPU differ by {egc:e}", f.name);
    }
}

#[test]
fn merged_lora_matches_the_unmerged_reference() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/oftplus_langfilm");
    let mut f = load(&dir);
    f.ck.merge_lora = true;
    let (chunk, _) = load_and_step(&CpuOps::new(), &f.ck, &f.inputs).unwrap();
    let e = max_err(&chunk.normalized, &f.expected);
    eprintln!("cpu oftplus --merge-lora normalized max-abs {e:.2e}");
    assert!(e <= 1e-4, "merged LoRA off by {e:e}");
}

/// A policy step on the GPU is one submit, and after the first step it creates no buffers
/// (uploads of the step's images, tactile frames and proprio included).
#[test]
fn a_gpu_step_is_one_submit_and_allocates_nothing() {
    let Some(gpu) = gpu() else { return };
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/film_pre_all");
    let f = load(&dir);
    let policy = tacfilm::model::Policy::load(&gpu, &f.ck.store, &f.ck.cfg).unwrap();
    policy.step(&gpu, &f.inputs).unwrap();
    policy.step(&gpu, &f.inputs).unwrap();
    let before = gpu.stats();
    let chunk = policy.step(&gpu, &f.inputs).unwrap();
    let after = gpu.stats();
    assert_eq!(after.submits - before.submits, 1, "submits per step");
    assert_eq!(
        after.buffers_created, before.buffers_created,
        "buffers created in a steady-state step"
    );
    assert_eq!(after.pipelines_created, before.pipelines_created);
    assert!(max_err(&chunk.normalized, &f.expected) <= f.bound);
}

/// Non-finite numbers never become an action, on either backend: a NaN or Inf in the proprio
/// or the tactile input, or statistics that turn a finite head output into an infinite action,
/// end the step with an error instead of a chunk.
fn non_finite_inputs_give_no_chunk<O: tacfilm::ops::Ops>(ops: &O, backend: &str) {
    let dir = fixtures()
        .into_iter()
        .find(|d| d.ends_with("film_pre_all"))
        .expect("the film_pre_all fixture");
    let mut f = load(&dir);
    let clean = f.inputs.clone();
    let mut cases: Vec<(&str, StepInputs)> = Vec::new();
    for v in [f32::NAN, f32::INFINITY] {
        let mut i = clean.clone();
        i.proprio.as_mut().unwrap()[0] = v;
        cases.push(("proprio", i));
        let mut i = clean.clone();
        i.tactile.as_mut().unwrap()[7] = v;
        cases.push(("tactile", i));
    }
    for (what, inputs) in &cases {
        let e = load_and_step(ops, &f.ck, inputs)
            .err()
            .unwrap_or_else(|| panic!("{backend}: a non-finite {what} gave a chunk"));
        assert!(
            format!("{e:#}").contains("non-finite"),
            "{backend} {what}: {e:#}"
        );
    }
    // Statistics that overflow when un-normalising (set in memory, past the loader's checks).
    f.ck.cfg.action_bounds.hi[0] = f32::MAX;
    f.ck.cfg.action_bounds.lo[0] = -f32::MAX;
    let e = load_and_step(ops, &f.ck, &clean)
        .err()
        .unwrap_or_else(|| panic!("{backend}: overflowing statistics gave a chunk"));
    assert!(format!("{e:#}").contains("non-finite"), "{backend}: {e:#}");
}

#[test]
fn non_finite_inputs_give_no_chunk_on_the_cpu() {
    non_finite_inputs_give_no_chunk(&CpuOps::new(), "cpu");
}

#[test]
fn non_finite_inputs_give_no_chunk_on_the_gpu() {
    let Some(gpu) = gpu() else { return };
    non_finite_inputs_give_no_chunk(&gpu, "gpu");
}
