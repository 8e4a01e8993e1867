//! Policies from scratch: `tacfilm init` draws a vision-only base that `train --full` teaches
//! the scripted demonstrations of the built-in sim; `pretrain-tactile` lowers its loss on
//! tactile frames and writes an encoder that `init --from` puts into a FiLM policy, which then
//! starts exactly as its base.

use std::path::{Path, PathBuf};
use std::process::Command;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::load::Checkpoint;
use tacfilm::log::{EpisodeLog, EpisodeMeta};
use tacfilm::model::{Policy, StepInputs};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tacfilm-scratch-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tacfilm(args: &[&str]) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(args)
        .output()
        .expect("run tacfilm");
    assert!(
        o.status.success(),
        "tacfilm {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap_or(serde_json::Value::Null)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn a_base_from_scratch_learns_the_scripted_demonstrations() {
    let dir = tmp("base");
    let demos = dir.join("demos");
    tacfilm(&[
        "record",
        "--teleop",
        "scripted",
        "--episodes",
        "2",
        "--task",
        "peg",
        "--prompt",
        "insert the peg",
        "--max-seconds",
        "2",
        "--session-keys=y k y k",
        "--json",
        "--out",
        s(&demos),
    ]);
    let base = dir.join("base");
    let made = tacfilm(&[
        "init",
        "--config",
        "tiny-tacfilm",
        "--fusion",
        "none",
        "--out",
        s(&base),
        "--json",
    ]);
    assert_eq!(made["fusion"], "none");
    let out = dir.join("trained");
    let t = tacfilm(&[
        "train",
        s(&base),
        "--data",
        s(&demos),
        "--out",
        s(&out),
        "--full",
        "--steps",
        "40",
        "--batch",
        "4",
        "--lr",
        "1e-3",
        "--no-image-aug",
        "--device",
        "cpu",
        "--json",
    ]);
    // Every tensor of the base is trained.
    assert_eq!(t["trainable_params"], made["parameters"], "{t}");
    let log = std::fs::read_to_string(out.join("train_log.csv")).unwrap();
    let losses: Vec<f64> = log
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect();
    let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    eprintln!(
        "train --full: loss {:.4} at step 1, {last:.4} over the last 10 of {} steps, {:.1} s",
        losses[0],
        losses.len(),
        t["seconds"].as_f64().unwrap()
    );
    assert!(
        last < 0.75 * losses[0],
        "loss {} → {last}: not clearly lower",
        losses[0]
    );

    // The output is full shards that load and step.
    assert!(out.join("model.safetensors").exists());
    assert!(!out.join("adapter_model.safetensors").exists());
    let ck = Checkpoint::open(&out, &ConfigOverrides::default()).unwrap();
    let ds = tacfilm::train::read_dataset(&[demos.clone()], &ck.cfg, false).unwrap();
    let ops = CpuOps::new();
    let policy = Policy::load(&ops, &ck.store, &ck.cfg).unwrap();
    let e = &ds.episodes[0];
    let chunk = policy
        .step(
            &ops,
            &StepInputs {
                images: e.images[0].iter().map(|i| i.as_ref().clone()).collect(),
                tactile: None,
                proprio: Some(e.proprio[0].clone()),
                prompt_ids: ck.prompt_ids(&e.prompt).unwrap(),
            },
        )
        .unwrap();
    assert!(chunk.actions.iter().flatten().all(|a| a.is_finite()));
    let _ = std::fs::remove_dir_all(&dir);
}

fn png(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb(f(x, y)));
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

/// A full-rate tactile stream (60 fps) of a contact blob moving over the gel.
fn tactile_log(path: &Path, frames: u64) {
    let meta = EpisodeMeta {
        task: "peg".into(),
        method: "scripted".into(),
        prompt: "insert the peg".into(),
        robot: "sim".into(),
        hz: 10.0,
        ..Default::default()
    };
    let mut log = EpisodeLog::create(path, &meta).unwrap();
    let bg = |x: u32, y: u32| [60 + (x % 7) as u8, 70 + (y % 5) as u8, 80];
    log.image("/tactile/background", 0, "digit", "png", &png(32, 32, bg))
        .unwrap();
    for i in 0..frames {
        let a = i as f64 * 0.21;
        let (cx, cy, r) = (
            16.0 + 9.0 * a.cos(),
            16.0 + 9.0 * (1.3 * a).sin(),
            4.0 + (i % 4) as f64,
        );
        let img = png(32, 32, |x, y| {
            let d2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
            let k = (120.0 * (-d2 / (2.0 * r * r)).exp()) as u8;
            let b = bg(x, y);
            [b[0].saturating_add(k), b[1].saturating_add(k / 2), b[2]]
        });
        log.image("/tactile", 1_000 + i * 16_666_667, "digit", "png", &img)
            .unwrap();
    }
    log.finish().unwrap();
}

#[test]
fn pretraining_lowers_the_loss_and_the_encoder_runs_in_a_film_policy() {
    let dir = tmp("pretrain");
    let ep = dir.join("touch.mcap");
    tactile_log(&ep, 90);
    let enc = dir.join("tactile_encoder.safetensors");
    let p = tacfilm(&[
        "pretrain-tactile",
        "--data",
        s(&ep),
        "--out",
        s(&enc),
        "--steps",
        "150",
        "--batch",
        "8",
        // One episode: the gates cannot hold one out, so they miss (checked below).
        "--force",
        "--json",
    ]);
    let (first, last) = (
        p["first_tenth_loss"].as_f64().unwrap(),
        p["last_tenth_loss"].as_f64().unwrap(),
    );
    eprintln!(
        "pretrain-tactile (mae): {} frames, loss {first:.4} → {last:.4} (first/last tenth of 150 \
         steps), {:.1} s",
        p["frames"],
        p["seconds"].as_f64().unwrap()
    );
    // Predicting every normalised pixel as 0 scores 1: the encoder must beat that clearly.
    assert!(
        last < 0.75 * first && last < 0.8,
        "MAE loss {first} → {last}: not clearly lower"
    );
    let c = tacfilm(&[
        "pretrain-tactile",
        "--data",
        s(&ep),
        "--out",
        s(&dir.join("contact.safetensors")),
        "--objective",
        "contact",
        "--steps",
        "40",
        "--batch",
        "8",
        "--force",
        "--json",
    ]);
    assert!(
        c["last_tenth_loss"].as_f64().unwrap() < 0.6 * c["first_tenth_loss"].as_f64().unwrap(),
        "contact loss: {c}"
    );

    // A vision-only base, then the same base with the pretrained encoder under FiLM.
    let base = dir.join("base");
    tacfilm(&["init", "--fusion", "none", "--out", s(&base), "--json"]);
    let film = dir.join("film");
    // The encoder's file records its missed gates, and init refuses it unless forced.
    assert_eq!(p["gates"]["passed"], serde_json::Value::Bool(false), "{p}");
    let refused = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "init",
            "--from",
            s(&base),
            "--fusion",
            "film-late",
            "--tactile-encoder",
        ])
        .args([s(&enc), "--out", s(&dir.join("refused"))])
        .output()
        .unwrap();
    assert!(!refused.status.success());
    let why = String::from_utf8_lossy(&refused.stderr);
    assert!(why.contains("missed its pretraining gates"), "{why}");
    tacfilm(&[
        "init",
        "--from",
        s(&base),
        "--fusion",
        "film-late",
        "--tactile-encoder",
        s(&enc),
        "--force",
        "--out",
        s(&film),
        "--json",
    ]);
    assert_eq!(
        std::fs::read(film.join("tactile_encoder.safetensors")).unwrap(),
        std::fs::read(&enc).unwrap()
    );
    let ops = CpuOps::new();
    let ck = Checkpoint::open(&film, &ConfigOverrides::default()).unwrap();
    let policy = Policy::load(&ops, &ck.store, &ck.cfg).unwrap();
    assert!(policy.uses_tactile());
    let log = tacfilm::io::replay::TactileLog::open(&ep, &[]).unwrap();
    let tc = ck.cfg.tactile.clone().unwrap();
    let touch = tacfilm::preprocess::tactile_encoder_input(
        &tc,
        &log.frames[40].rgb,
        &log.frames[35].rgb,
        log.background.as_ref(),
    )
    .unwrap();
    let size = ck.cfg.towers[0].img_size;
    let inp = StepInputs {
        images: vec![(0..size * size * 3).map(|i| (i * 7 % 251) as u8).collect()],
        tactile: Some(touch),
        proprio: Some(vec![0.1; ck.cfg.proprio_dim]),
        prompt_ids: ck.prompt_ids("insert the peg").unwrap(),
    };
    let with_touch = policy.step(&ops, &inp).unwrap();
    // Fresh FiLM (γ = β = 0): exactly the base's chunk.
    let bck = Checkpoint::open(&base, &ConfigOverrides::default()).unwrap();
    let bpol = Policy::load(&ops, &bck.store, &bck.cfg).unwrap();
    let plain = bpol
        .step(
            &ops,
            &StepInputs {
                tactile: None,
                ..inp.clone()
            },
        )
        .unwrap();
    assert_eq!(with_touch.normalized, plain.normalized);
    let _ = std::fs::remove_dir_all(&dir);
}
