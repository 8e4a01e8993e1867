//! `tacfilm train` end to end: a recorded episode in, a checkpoint out that the runtime loads
//! and that reproduces the demonstration; bad datasets refused before anything is loaded.

use std::path::{Path, PathBuf};
use std::process::Command;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::load::Checkpoint;
use tacfilm::log::EpisodeLog;
use tacfilm::log::{ActionRecord, EpisodeMeta, Label, ObservationRecord};
use tacfilm::model::{Policy, StepInputs};

const FIXTURE: &str = "tests/fixtures/film_pre_all";
const STEP_NS: u64 = 100_000_000;

fn png(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb(f(x, y)));
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

/// A short demonstration at 10 Hz in the layout `record` writes: both cameras, touch and its
/// background, observations and 3-dim actions (the fixture's action space), one step held.
fn write_episode(path: &Path, steps: u64, label: Option<Label>, actions: bool) {
    let meta = EpisodeMeta {
        task: "peg_insertion".into(),
        method: "teleop".into(),
        prompt: "insert the peg".into(),
        robot: "sim".into(),
        hz: 10.0,
        ..Default::default()
    };
    let mut log = EpisodeLog::create(path, &meta).unwrap();
    log.image(
        "/tactile/background",
        0,
        "digit",
        "png",
        &png(32, 32, |_, _| [40, 40, 40]),
    )
    .unwrap();
    for s in 0..steps {
        let t = 1_000 + s * STEP_NS;
        let k = s as u8;
        log.image(
            "/camera/third_person",
            t,
            "cam",
            "png",
            &png(28, 28, |x, y| {
                [
                    (x as u8 * 9).wrapping_add(k * 20),
                    (y as u8 * 9) ^ k,
                    128 - k * 5,
                ]
            }),
        )
        .unwrap();
        log.image(
            "/camera/wrist",
            t,
            "wrist",
            "png",
            &png(28, 28, |x, _| [k * 10, x as u8 * 5, 60]),
        )
        .unwrap();
        log.image(
            "/tactile",
            t,
            "digit",
            "png",
            &png(32, 32, |x, y| [40 + k * 8, 40 + (x as u8 ^ y as u8), 40]),
        )
        .unwrap();
        let ang = 0.05 * s as f64;
        let (c, si) = (ang.cos(), ang.sin());
        // A rotation about (1, 1, 0)/√2 by `ang`, column-major, translation moving.
        let (x, y) = (
            std::f64::consts::FRAC_1_SQRT_2,
            std::f64::consts::FRAC_1_SQRT_2,
        );
        let r = |i: usize, j: usize| -> f64 {
            let a = [x, y, 0.0];
            let id = if i == j { 1.0 } else { 0.0 };
            let cross = match (i, j) {
                (0, 2) => a[1],
                (2, 0) => -a[1],
                (1, 2) => -a[0],
                (2, 1) => a[0],
                _ => 0.0,
            };
            c * id + si * cross + (1.0 - c) * a[i] * a[j]
        };
        let mut pose = [0.0; 16];
        for col in 0..3 {
            for row in 0..3 {
                pose[col * 4 + row] = r(row, col);
            }
        }
        pose[12] = 0.4 + 0.01 * s as f64;
        pose[13] = -0.02 * s as f64;
        pose[14] = 0.3 + 0.005 * s as f64;
        pose[15] = 1.0;
        log.observation(
            t,
            &ObservationRecord {
                step: s,
                q: [0.1; 7],
                dq: [0.0; 7],
                ee_pose: pose,
                wrench: [0.5, 0.0, 1.0, 0.0, 0.0, 0.0],
                gripper_width: 0.08 - 0.004 * s as f64,
                gripper_closed: false,
            },
        )
        .unwrap();
        if actions {
            let a = vec![
                (s as f64 * 0.7).sin() * 0.01,
                (s as f64 * 0.3).cos() * 0.02,
                if s > steps / 2 { 1.0 } else { 0.0 },
            ];
            log.action(
                t + 1_000,
                &ActionRecord {
                    step: s,
                    chunk: s / 4,
                    index_in_chunk: (s % 4) as u32,
                    action: a,
                    target_pose: pose,
                    gripper: 0.0,
                    held: s == 3,
                },
            )
            .unwrap();
        }
    }
    if let Some(l) = label {
        log.label(1_000 + steps * STEP_NS, &l).unwrap();
    }
    log.finish().unwrap();
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tacfilm-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tacfilm(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(args)
        .output()
        .expect("run tacfilm")
}

/// Train on one short episode until the loss has fallen 10×; the output then loads as a
/// checkpoint and its chunk at the first observation is the demonstration's, within 0.05.
/// `episode_steps` recorded (one of them held, so one sample fewer), all in every batch.
fn learns(device: &str, episode_steps: u64, steps: u64, decay_after: u64) {
    let dir = tmp(&format!("learn-{device}"));
    let ep = dir.join("demo.mcap");
    write_episode(&ep, episode_steps, None, true);
    let (steps_s, batch_s, decay_s) = (
        steps.to_string(),
        (episode_steps - 1).to_string(),
        decay_after.to_string(),
    );
    let out = dir.join("out");
    let o = tacfilm(&[
        "train",
        FIXTURE,
        "--data",
        ep.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--device",
        device,
        "--steps",
        &steps_s,
        "--batch",
        &batch_s,
        "--lr",
        "3e-3",
        "--decay-after",
        &decay_s,
        "--lora-rank",
        "4",
        "--no-shuffle",
        "--no-image-aug",
        "--json",
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "train failed: {stderr}");
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let (first, last) = (
        s["first_loss"].as_f64().unwrap(),
        s["final_loss"].as_f64().unwrap(),
    );
    assert_eq!(
        s["samples"],
        episode_steps - 1,
        "the held step is dropped: {s}"
    );
    assert!(last * 10.0 <= first, "loss {first} → {last}: not 10× lower");
    let mut files: Vec<String> = [
        "adapter_model.safetensors",
        "adapter_config.json",
        "fusion.safetensors",
        "dataset_statistics.json",
        "tacfilm.json",
        "training_state.safetensors",
        "train_log.csv",
        "config.json",
        "tokenizer.json",
    ]
    .map(String::from)
    .to_vec();
    files.push(format!("action_head--{steps}_checkpoint.safetensors"));
    files.push(format!("proprio_projector--{steps}_checkpoint.safetensors"));
    for f in &files {
        assert!(out.join(f).exists(), "{f} missing from the output");
    }
    // peft reads the adapters with this config: its r must be the factors' rank (it scales by
    // lora_alpha / r) and its targets whole module paths (a leaf name would match more modules).
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("adapter_config.json")).unwrap()).unwrap();
    assert_eq!(cfg["r"], 4, "{cfg}");
    assert_eq!(cfg["lora_alpha"], 4, "{cfg}");
    let targets = cfg["target_modules"].as_array().unwrap();
    assert!(
        targets.iter().all(|t| t.as_str().unwrap().contains('.')),
        "leaf names in target_modules: {cfg}"
    );

    // The output as a checkpoint, on the CPU reference: the first observation's chunk.
    let ck = Checkpoint::open(&out, &ConfigOverrides::default()).unwrap();
    assert!(!ck.cfg.image_aug);
    let ds = tacfilm::train::read_dataset(&[ep.clone()], &ck.cfg, false).unwrap();
    let ops = CpuOps::new();
    let policy = Policy::load(&ops, &ck.store, &ck.cfg).unwrap();
    let e = &ds.episodes[0];
    let chunk = policy
        .step(
            &ops,
            &StepInputs {
                images: e.images[0].iter().map(|i| i.as_ref().clone()).collect(),
                tactile: e.tactile[0].clone(),
                proprio: Some(e.proprio[0].clone()),
                prompt_ids: ck.prompt_ids(&e.prompt).unwrap(),
            },
        )
        .unwrap();
    let (stats, _) = tacfilm::train::data::statistics(&ds, ck.cfg.proprio_dim).unwrap();
    let last_t = e.actions.len() - 1;
    for (j, row) in chunk.normalized.iter().enumerate() {
        let want = stats.normalize(&e.actions[j.min(last_t)]);
        for (d, (&got, &w)) in row.iter().zip(&want).enumerate() {
            assert!(
                (got - w).abs() <= 0.05,
                "chunk[{j}][{d}] = {got}, the demonstration's {w}"
            );
        }
    }
}

#[test]
fn training_on_the_cpu_learns_the_demonstration() {
    learns("cpu", 12, 300, 200);
}

/// The same on the GPU backend (the software adapter in CI; under `CI=true` a missing adapter
/// fails, as everywhere).
#[test]
fn training_on_the_gpu_learns_the_demonstration() {
    if tacfilm::gpu::GpuOps::new(&tacfilm::gpu::GpuOptions::default()).is_err() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "no GPU adapter under CI=true"
        );
        eprintln!("skipping: no GPU adapter");
        return;
    }
    // Fewer samples and steps: the software adapter is slow at backward passes.
    learns("gpu", 6, 120, 80);
}

#[test]
fn a_bad_dataset_is_one_line_naming_the_file() {
    let dir = tmp("bad");
    let out = dir.join("out");
    let run = |data: &Path| {
        let o = tacfilm(&[
            "train",
            FIXTURE,
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--device",
            "cpu",
            "--steps",
            "1",
        ]);
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
        assert_eq!(e.lines().count(), 1, "one line: {e}");
        assert!(!out.exists(), "nothing written for a bad dataset");
        e
    };
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert!(run(&empty).contains("no episodes"));
    let no_actions = dir.join("no_actions.mcap");
    write_episode(&no_actions, 4, None, false);
    let e = run(&no_actions);
    assert!(
        e.contains("no_actions.mcap") && e.contains("without actions"),
        "{e}"
    );
    let failed = dir.join("failed.mcap");
    write_episode(
        &failed,
        4,
        Some(Label {
            success: false,
            direct: false,
            note: String::new(),
        }),
        true,
    );
    assert!(run(&failed).contains("failures"));
    // Episodes whose prepared frames pass the memory budget: refused at the episode that
    // crosses it, before any weight is read and with nothing written.
    let long = dir.join("long.mcap");
    write_episode(&long, 40, None, true);
    let o = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .env("TACFILM_MEMORY_BUDGET", "200k")
        .args(["train", FIXTURE, "--data", long.to_str().unwrap()])
        .args([
            "--out",
            out.to_str().unwrap(),
            "--device",
            "cpu",
            "--steps",
            "1",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert!(!o.status.success() && e.lines().count() == 1, "{e}");
    assert!(
        e.contains("long.mcap")
            && e.contains("holding the training episodes' prepared frames (1 of 1 episodes")
            && e.contains("the memory budget is 200 KiB"),
        "{e}"
    );
    assert!(
        !out.exists(),
        "nothing written for a dataset over the budget"
    );
}

fn train_args<'a>(base: &'a str, ep: &'a str, out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec![
        "train",
        base,
        "--data",
        ep,
        "--out",
        out,
        "--device",
        "cpu",
        "--no-shuffle",
        "--no-image-aug",
        "--lora-rank",
        "4",
        "--batch",
        "3",
    ];
    v.extend_from_slice(extra);
    v
}

/// `--dump-grads` names every trainable parameter as the PyTorch fixture of the same base
/// does, and `--dump-batch` writes training.md §4's tensors.
#[test]
fn dumps_name_what_the_recipe_trains() {
    let dir = tmp("dump");
    let ep = dir.join("demo.mcap");
    write_episode(&ep, 6, None, true);
    let base = "tests/fixtures/train/film_pre";
    let (grads, batch) = (dir.join("grads.safetensors"), dir.join("batch.safetensors"));
    let out = dir.join("out");
    let o = tacfilm(&train_args(
        base,
        ep.to_str().unwrap(),
        out.to_str().unwrap(),
        &[
            "--steps",
            "1",
            "--dump-grads",
            grads.to_str().unwrap(),
            "--dump-batch",
            batch.to_str().unwrap(),
            "--checkpointing",
        ],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let g = std::fs::read(&grads).unwrap();
    let g = safetensors::SafeTensors::deserialize(&g).unwrap();
    let f = std::fs::read(Path::new(base).join("train.safetensors")).unwrap();
    let f = safetensors::SafeTensors::deserialize(&f).unwrap();
    let mut want: Vec<String> = f
        .names()
        .into_iter()
        .filter_map(|n| n.strip_prefix("grad.").map(str::to_string))
        .collect();
    let mut got: Vec<String> = g.names().into_iter().map(str::to_string).collect();
    want.sort();
    got.sort();
    assert_eq!(got, want);
    let b = std::fs::read(&batch).unwrap();
    let b = safetensors::SafeTensors::deserialize(&b).unwrap();
    let shape = |n: &str| b.tensor(n).unwrap().shape().to_vec();
    assert_eq!(shape("images"), vec![3, 2, 14, 14, 3]);
    assert_eq!(b.tensor("images").unwrap().dtype(), safetensors::Dtype::U8);
    assert_eq!(shape("tactile"), vec![3, 6, 16, 16]);
    assert_eq!(shape("proprio"), vec![3, 5]);
    assert_eq!(shape("targets"), vec![3, 4, 3]);
    assert_eq!(
        b.tensor("prompt_ids").unwrap().dtype(),
        safetensors::Dtype::I64
    );
}

/// Two steps, then `--resume` to four, equal four steps in one go; `--merge` writes full
/// shards that give the unmerged output's actions.
#[test]
fn resume_continues_exactly_and_merge_folds_the_adapters() {
    let dir = tmp("resume");
    let ep = dir.join("demo.mcap");
    write_episode(&ep, 6, None, true);
    let (e, base) = (ep.to_str().unwrap(), FIXTURE);
    let (a, b, m) = (dir.join("a"), dir.join("b"), dir.join("m"));
    let ok = |o: std::process::Output| {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    ok(tacfilm(&train_args(
        base,
        e,
        a.to_str().unwrap(),
        &["--steps", "4"],
    )));
    ok(tacfilm(&train_args(
        base,
        e,
        b.to_str().unwrap(),
        &["--steps", "2"],
    )));
    ok(tacfilm(&train_args(
        base,
        e,
        b.to_str().unwrap(),
        &["--steps", "4", "--resume"],
    )));
    for f in ["adapter_model.safetensors", "fusion.safetensors"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}: resumed run differs"
        );
    }
    let refused = tacfilm(&train_args(base, e, a.to_str().unwrap(), &["--steps", "4"]));
    assert!(
        !refused.status.success(),
        "an existing --out is not overwritten"
    );
    ok(tacfilm(&train_args(
        base,
        e,
        m.to_str().unwrap(),
        &["--steps", "4", "--merge"],
    )));
    assert!(!m.join("adapter_model.safetensors").exists());
    let chunk = |d: &Path| {
        let ck = Checkpoint::open(d, &ConfigOverrides::default()).unwrap();
        let ds = tacfilm::train::read_dataset(&[ep.clone()], &ck.cfg, false).unwrap();
        let ops = CpuOps::new();
        let policy = Policy::load(&ops, &ck.store, &ck.cfg).unwrap();
        let e = &ds.episodes[0];
        policy
            .step(
                &ops,
                &StepInputs {
                    images: e.images[0].iter().map(|i| i.as_ref().clone()).collect(),
                    tactile: e.tactile[0].clone(),
                    proprio: Some(e.proprio[0].clone()),
                    prompt_ids: ck.prompt_ids(&e.prompt).unwrap(),
                },
            )
            .unwrap()
            .normalized
    };
    let (x, y) = (chunk(&a), chunk(&m));
    for (r, s) in x.iter().zip(&y) {
        for (p, q) in r.iter().zip(s) {
            assert!((p - q).abs() < 1e-4, "merged {q} vs unmerged {p}");
        }
    }
}

/// `kill -9` during a run that saves every step: every file the run left in `--out` reads whole
/// (no half-written safetensors under the real names), the killed writer's temporaries are
/// ignored and then removed, a second `train` into the folder while the first runs is refused
/// naming the holder, and `--resume` finishes with the weights of an uninterrupted run, bit
/// for bit. SIGINT stops the run with a checkpoint that resumes the same way.
#[test]
fn a_killed_run_leaves_whole_files_and_resumes_exactly() {
    use std::os::unix::process::ExitStatusExt;
    use std::time::{Duration, Instant};
    let dir = tmp("kill");
    let ep = dir.join("demo.mcap");
    write_episode(&ep, 6, None, true);
    let (e, base) = (ep.to_str().unwrap(), FIXTURE);
    let steps = "120";
    let whole = dir.join("whole");
    let o = tacfilm(&train_args(
        base,
        e,
        whole.to_str().unwrap(),
        &["--steps", steps],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bin = env!("CARGO_BIN_EXE_tacfilm");
    // Killed at three moments after the first checkpoint, then interrupted once.
    for (signal, delay_ms) in [
        (libc::SIGKILL, 20),
        (libc::SIGKILL, 110),
        (libc::SIGKILL, 330),
        (libc::SIGINT, 110),
    ] {
        let out = dir.join(format!("killed-{signal}-{delay_ms}"));
        let args = train_args(
            base,
            e,
            out.to_str().unwrap(),
            &["--steps", steps, "--save-every", "1"],
        );
        let mut child = Command::new(bin)
            .args(&args)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // Until a few checkpoints have been written, then a little into the next.
        let state = out.join("training_state.safetensors");
        let t = Instant::now();
        while !state.exists() && t.elapsed() < Duration::from_secs(120) {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(state.exists(), "no checkpoint after 120 s");
        std::thread::sleep(Duration::from_millis(delay_ms));
        if signal == libc::SIGKILL && delay_ms == 20 {
            // The folder is locked while the run lives.
            let second = tacfilm(&train_args(
                base,
                e,
                out.to_str().unwrap(),
                &["--steps", steps, "--resume"],
            ));
            let stderr = String::from_utf8_lossy(&second.stderr);
            if child.try_wait().unwrap().is_none() {
                assert!(!second.status.success());
                assert!(
                    stderr.contains("another process is writing here")
                        && stderr.contains(&format!("pid {}", child.id())),
                    "{stderr}"
                );
            }
        }
        unsafe { libc::kill(child.id() as libc::pid_t, signal) };
        let status = child.wait().unwrap();
        if signal == libc::SIGKILL {
            assert_eq!(
                status.signal(),
                Some(libc::SIGKILL),
                "finished before the kill"
            );
        } else {
            let mut err = String::new();
            use std::io::Read;
            child
                .stderr
                .take()
                .unwrap()
                .read_to_string(&mut err)
                .unwrap();
            // 130: stopped by SIGINT, after saving (the shell's convention for Ctrl-C).
            assert_eq!(status.code(), Some(130), "SIGINT: {status:?}\n{err}");
        }
        // Every file under a real name reads whole.
        for f in std::fs::read_dir(&out).unwrap() {
            let p = f.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if name.starts_with('.') {
                continue;
            }
            if name.ends_with(".safetensors") {
                let bytes = std::fs::read(&p).unwrap();
                safetensors::SafeTensors::deserialize(&bytes)
                    .unwrap_or_else(|e| panic!("{name} after signal {signal}: {e}"));
            } else if name.ends_with(".json") {
                let bytes = std::fs::read(&p).unwrap();
                serde_json::from_slice::<serde_json::Value>(&bytes)
                    .unwrap_or_else(|e| panic!("{name} after signal {signal}: {e}"));
            }
        }
        let o = tacfilm(&train_args(
            base,
            e,
            out.to_str().unwrap(),
            &["--steps", steps, "--resume"],
        ));
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        for f in ["adapter_model.safetensors", "fusion.safetensors"] {
            assert_eq!(
                std::fs::read(whole.join(f)).unwrap(),
                std::fs::read(out.join(f)).unwrap(),
                "{f}: resumed after signal {signal} differs from the uninterrupted run"
            );
        }
        let left: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .map(|f| f.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(left.is_empty(), "left behind: {left:?}");
    }
}
