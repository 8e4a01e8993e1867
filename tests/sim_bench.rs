//! `benches/sim.sh --quick`: every stage of the MuJoCo experiment runs (scripted demos, the
//! vision-only base trained from scratch, the pretrained tactile encoder, one fine-tuned policy
//! per method, seeded lockstep rollouts, the camera ablation, eval with plots) and the table
//! has a row per method. It checks that the pipeline works, not that anything learns.
//!
//! Needs the simulator's venv (`tools/mujoco-sim.sh --install-only`, which `.ci/run` runs) and
//! EGL. Without them the test prints SKIPPED and passes; under CI=true it fails.

use std::path::{Path, PathBuf};
use std::process::Command;

const METHODS: [&str; 7] = [
    "none",
    "film-all",
    "film-early",
    "film-middle",
    "film-late",
    "concat",
    "cross-attn",
];

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn sim_available() -> bool {
    let ok = Command::new("bash")
        .arg(repo().join("tools/mujoco-sim.sh"))
        .arg("--install-only")
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        let ci = std::env::var("CI").is_ok_and(|v| v == "true");
        assert!(!ci, "the MuJoCo simulator could not be installed (CI=true)");
        eprintln!(
            "SKIPPED: the MuJoCo simulator is not installed (tools/mujoco-sim.sh --install-only; \
             under CI=true this fails)"
        );
    }
    ok
}

fn mcaps(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .map(|r| {
            r.filter_map(|e| e.ok())
                .filter(|e| e.path().extension().is_some_and(|x| x == "mcap"))
                .count()
        })
        .unwrap_or(0)
}

fn must(p: &Path) {
    assert!(p.exists(), "missing {}", p.display());
}

#[test]
fn quick_bench_runs_every_stage() {
    if !sim_available() {
        return;
    }
    let out = std::env::temp_dir().join(format!("tacfilm-sim-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let t0 = std::time::Instant::now();
    let mut cmd = Command::new("bash");
    cmd.arg(repo().join("benches/sim.sh"))
        .args(["--quick", "--out"])
        .arg(&out)
        .env("TACFILM", env!("CARGO_BIN_EXE_tacfilm"));
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        let d = std::env::temp_dir().join(format!("tacfilm-xdg-{}", std::process::id()));
        let _ = std::fs::create_dir_all(&d);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o700));
        }
        cmd.env("XDG_RUNTIME_DIR", d);
    }
    let o = cmd.output().expect("bash benches/sim.sh");
    assert!(
        o.status.success(),
        "sim.sh --quick failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    eprintln!("sim.sh --quick: {:.0} s", t0.elapsed().as_secs_f64());

    let task = "round-1mm";
    assert!(
        mcaps(&out.join("demos").join(task)) >= 2,
        "fewer than 2 demos"
    );
    must(&out.join("base/tacfilm.json"));
    must(&out.join("tactile_encoder.safetensors"));
    for m in METHODS {
        must(&out.join("policies/seed0").join(m).join("tacfilm.json"));
        let r = out.join("rollouts/seed0").join(m).join(task);
        assert!(mcaps(&r) >= 1, "no rollout in {}", r.display());
    }
    for p in ["dim=0.8", "drop=0.5"] {
        for m in ["none", "film-all"] {
            let r = out
                .join("ablation")
                .join(p)
                .join("seed0")
                .join(m)
                .join(task);
            assert!(mcaps(&r) >= 1, "no ablation rollout in {}", r.display());
        }
        must(&out.join("eval").join(format!("ablation_{p}.png")));
    }
    must(&out.join("eval/rollouts.png"));
    must(&out.join("eval/rollouts.csv"));

    // Every rollout is labelled by the simulator, so eval counts it.
    let csv = std::fs::read_to_string(out.join("eval/rollouts.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + METHODS.len(), "{csv}");

    let md = std::fs::read_to_string(out.join("SIM_RESULTS.md")).unwrap();
    for m in METHODS {
        let row = format!("| {task} | {m} |");
        assert!(md.contains(&row), "no row {row:?} in SIM_RESULTS.md:\n{md}");
    }
    // The touch ablations (film-all in --quick): replays of the held-out demos and closed
    // loop without touch, and the control without an in-hand offset for every method.
    let replays = out.join("replay/seed0/film-all").join(task);
    let n_replays = std::fs::read_dir(&replays).map_or(0, |r| r.count());
    assert!(n_replays >= 2, "no touch replays in {}", replays.display());
    for mode in ["none", "shuffled"] {
        let r = out
            .join("touch")
            .join(mode)
            .join("seed0/film-all")
            .join(task);
        assert!(
            mcaps(&r) >= 1,
            "no touch ablation rollout in {}",
            r.display()
        );
    }
    for m in METHODS {
        let r = out.join("control/seed0").join(m).join(task);
        assert!(mcaps(&r) >= 1, "no control rollout in {}", r.display());
    }
    let pre: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("pretrain.json")).unwrap()).unwrap();
    assert!(pre["gates"]["passed"].is_boolean(), "no gates in {pre}");
    assert!(md.contains("## The tactile encoder's gates"), "{md}");
    assert!(
        md.contains("film-all+touch=none"),
        "no touch ablation row:\n{md}"
    );
    for stage in [
        "record", "base", "pretrain", "finetune", "rollouts", "control", "ablation", "replay",
        "touch", "eval",
    ] {
        assert!(
            md.lines().any(|l| l.starts_with(&format!("| {stage} |"))),
            "no wall time for {stage}"
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}
