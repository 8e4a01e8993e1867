//! The MuJoCo simulator behind the device traits: the server starts and renders, contacts hold
//! (a peg pressed on the base's top stays outside), a scripted episode records a full log, a
//! lockstep run is a function of its seed, and a dead server is an error with the arm stopped.
//!
//! Needs the simulator's venv (`tools/mujoco-sim.sh --install-only`, which `.ci/run` runs) and
//! EGL (Mesa's llvmpipe). Without the venv, and when it cannot be installed (no PyPI), each
//! test prints SKIPPED and passes; under CI=true it fails. `TACFILM_WRITE_DOCS=1` also writes
//! the pictures of docs/devices.md.

use std::path::PathBuf;
use std::process::Command;
use std::sync::Mutex;
use tacfilm::control::{action_target, ActionSpace, Teleop};
use tacfilm::io::mujoco::{Expert, MujocoCamera, MujocoRobot, MujocoTactile};
use tacfilm::io::{pose_from, pose_rotation, pose_translation, Camera, Robot, TactileSensor};

/// One simulator at a time: the tests share the process's `current` simulator.
static SERIAL: Mutex<()> = Mutex::new(());

fn env() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        let d = std::env::temp_dir().join(format!("tacfilm-xdg-{}", std::process::id()));
        let _ = std::fs::create_dir_all(&d);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o700));
        }
        std::env::set_var("XDG_RUNTIME_DIR", d);
    }
}

/// Whether the simulator's venv is there (installed now if it can be).
fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(|| {
        let ok = Command::new("bash")
            .arg(tacfilm::io::mujoco::launcher())
            .arg("--install-only")
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            let ci = std::env::var("CI").is_ok_and(|v| v == "true");
            assert!(!ci, "the MuJoCo simulator could not be installed (CI=true)");
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED: the MuJoCo simulator is not installed (tools/mujoco-sim.sh \
                 --install-only; under CI=true this fails)"
            );
        }
        ok
    })
}

macro_rules! need_sim {
    () => {
        if !available() {
            return;
        }
    };
}

fn open(spec: &str) -> MujocoRobot {
    env();
    let clock = tacfilm::io::mujoco::clock_for(spec);
    MujocoRobot::open(spec, clock).unwrap_or_else(|e| panic!("{spec}: {e:#}"))
}

fn tmp(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("tacfilm-mujoco-{}-{name}", std::process::id()));
    let _ = std::fs::remove_file(&p);
    p
}

fn docs() -> Option<PathBuf> {
    std::env::var_os("TACFILM_WRITE_DOCS")
        .map(|_| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("docs"))
}

#[test]
fn the_server_starts_and_renders_both_cameras_and_the_digit() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    need_sim!();
    let mut robot = open("mujoco:round-1mm?lockstep=1&seed=4");
    let s = robot.read().unwrap();
    let p = pose_translation(&s.o_t_ee);
    assert!(
        (p[0] - 0.5).abs() < 1e-3 && p[1].abs() < 1e-3 && (p[2] - 0.2).abs() < 1e-3,
        "{p:?}"
    );
    assert!(
        s.q.iter().any(|q| q.abs() > 0.1),
        "the FR3's joints: {:?}",
        s.q
    );
    let mut third = MujocoCamera::open("mujoco:third_person", 224).unwrap();
    let mut wrist = MujocoCamera::open("mujoco:wrist", 224).unwrap();
    // The grasp ablation: its background is the settled grasp. The default subtracts the
    // bare gel (`mujoco` and `mujoco:gel` are the same).
    let mut touch = MujocoTactile::open("mujoco:grasp").unwrap();
    let gel = MujocoTactile::open("mujoco").unwrap();
    assert_eq!(
        MujocoTactile::open("mujoco:gel").unwrap().background(),
        gel.background()
    );
    assert!(MujocoTactile::open("mujoco:wrist").is_err());
    assert_eq!(touch.background().unwrap().dimensions(), (320, 240));
    // One control period: six DIGIT frames at 60 fps, each with its own number and time.
    robot.command(&s.o_t_ee, 1.0).unwrap();
    let frames = touch.frames_after(0);
    // Held still in free space, the DIGIT sees the settled grasp but for the grasp's residual
    // sway and its noise (σ 3/255 per pixel, compared here on 8×8 block means, where it is
    // 3/8); the bare gel lacks the peg's imprint, which the default input therefore keeps.
    let grasp = touch.background().unwrap();
    let imprint = block_mean_abs_diff(grasp, gel.background().unwrap(), 8);
    let free = block_mean_abs_diff(grasp, &frames.last().unwrap().rgb, 8);
    assert!(imprint > 2.0, "the held peg's imprint: {imprint}");
    assert!(
        free < 0.3 * imprint,
        "free frame vs grasp {free}, imprint {imprint}"
    );
    // Per pixel, the frame's own noise shows.
    let noise = mean_abs_diff(grasp, &frames.last().unwrap().rgb);
    assert!((1.5..4.0).contains(&noise), "per-pixel difference {noise}");
    assert!((6..=7).contains(&frames.len()), "{}", frames.len());
    for w in frames.windows(2) {
        assert_eq!(w[1].seq, w[0].seq + 1);
        let dt = w[1].t_ns - w[0].t_ns;
        assert!((16_000_000..=17_500_000).contains(&dt), "{dt}");
    }
    assert_eq!(frames[0].rgb.dimensions(), (320, 240));
    let t = third.latest(0).unwrap().unwrap();
    let w = wrist.latest(0).unwrap().unwrap();
    assert_eq!(t.rgb.dimensions(), (224, 224));
    // Not a blank frame: the scene has a table, a base and the arm in it.
    for img in [&t.rgb, &w.rgb] {
        let px: Vec<_> = img.pixels().map(|p| p.0).collect();
        let distinct: std::collections::BTreeSet<_> = px.iter().collect();
        assert!(distinct.len() > 50, "{} colours", distinct.len());
    }
    if let Some(d) = docs() {
        std::fs::create_dir_all(&d).unwrap();
        t.rgb.save(d.join("mujoco_third_person.png")).unwrap();
        w.rgb.save(d.join("mujoco_wrist.png")).unwrap();
    }
}

/// Mean absolute difference of two equal-sized RGB images, per channel value.
/// The mean absolute difference of the two images' `k`×`k` block means (per channel).
fn block_mean_abs_diff(a: &image::RgbImage, b: &image::RgbImage, k: u32) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let (w, h) = (a.width() / k, a.height() / k);
    let mut total = 0.0;
    for by in 0..h {
        for bx in 0..w {
            for c in 0..3 {
                let mut d = 0.0;
                for y in by * k..(by + 1) * k {
                    for x in bx * k..(bx + 1) * k {
                        d += a.get_pixel(x, y).0[c] as f64 - b.get_pixel(x, y).0[c] as f64;
                    }
                }
                total += (d / (k * k) as f64).abs();
            }
        }
    }
    total / (w * h * 3) as f64
}

fn mean_abs_diff(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let sum: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y) as u64)
        .sum();
    sum as f64 / a.as_raw().len() as f64
}

/// Above `xy` at tip height `z`, over a few periods, tracking.
fn move_to(robot: &mut MujocoRobot, xy: [f64; 2], z: f64, steps: usize) {
    let rot = pose_rotation(&robot.read().unwrap().o_t_ee);
    let p0 = pose_translation(&robot.read().unwrap().o_t_ee);
    for i in 1..=steps {
        let a = i as f64 / steps as f64;
        let t = [
            p0[0] + a * (xy[0] - p0[0]),
            p0[1] + a * (xy[1] - p0[1]),
            p0[2] + a * (z - p0[2]),
        ];
        robot.command(&pose_from(rot, t), 1.0).unwrap();
    }
}

#[test]
fn a_peg_pressed_on_the_base_off_the_hole_stays_outside() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    need_sim!();
    for scene in ["round-0.5mm", "square-0.5mm"] {
        let mut robot = open(&format!("mujoco:{scene}?lockstep=1&seed=1"));
        let (hole, goal) = {
            let w = robot.world.lock().unwrap();
            (w.info.hole, w.info.goal_depth)
        };
        let mut touch = MujocoTactile::open("mujoco").unwrap();
        // 22 mm off the hole's centre: the peg's face lies wholly on the top.
        let at = [hole[0] + 0.022, hole[1]];
        move_to(&mut robot, at, hole[2] + 0.01, 20);
        let free = touch.pair(0, 0).unwrap().unwrap().0;
        // Then a target 15 mm into the base for 2 s: about 22 N through the impedance.
        let rot = pose_rotation(&robot.read().unwrap().o_t_ee);
        let mut lowest = f64::INFINITY;
        let mut fz_max: f64 = 0.0;
        for _ in 0..20 {
            robot
                .command(&pose_from(rot, [at[0], at[1], hole[2] - 0.015]), 1.0)
                .unwrap();
            let s = robot.read().unwrap();
            fz_max = fz_max.max(s.o_f_ext_hat_k[2]);
            let tip = robot.world.lock().unwrap().tip;
            lowest = lowest.min(tip[2]);
        }
        assert!(
            lowest > hole[2] - 0.001,
            "{scene}: the peg's tip went {:.2} mm into the base",
            (hole[2] - lowest) * 1e3
        );
        assert!(fz_max > 10.0, "{scene}: pressing force {fz_max:.1} N");
        let pressed = touch.pair(0, 0).unwrap().unwrap().0;
        let diff: u64 = free
            .rgb
            .pixels()
            .zip(pressed.rgb.pixels())
            .map(|(a, b)| (0..3).map(|c| a.0[c].abs_diff(b.0[c]) as u64).sum::<u64>())
            .sum();
        assert!(
            diff > 20_000,
            "{scene}: the DIGIT did not see the press ({diff})"
        );
        assert!(!robot.world.lock().unwrap().inserted());
        let _ = goal;
        if let (Some(d), "round-0.5mm") = (docs(), scene) {
            std::fs::create_dir_all(&d).unwrap();
            pressed
                .rgb
                .save(d.join("mujoco_digit_contact.png"))
                .unwrap();
        }
    }
}

/// The expert's actions through the loop's own action mapping, `steps` periods in lockstep;
/// every state on the way.
fn expert_run(spec: &str, steps: usize) -> Vec<tacfilm::io::RobotState> {
    let mut robot = open(spec);
    let mut expert = Expert::new(robot.world.clone());
    let mut out = Vec::new();
    for step in 0..steps {
        let s = robot.read().unwrap();
        out.push(s.clone());
        let a = expert.action(step as u64).unwrap();
        let (target, g) = action_target(ActionSpace::EeDelta, &s, &a);
        robot.command(&target, g).unwrap();
    }
    out
}

#[test]
fn lockstep_runs_are_a_function_of_their_seed() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    need_sim!();
    let a = expert_run("mujoco:square-1mm?lockstep=1&seed=11", 40);
    let b = expert_run("mujoco:square-1mm?lockstep=1&seed=11", 40);
    assert_eq!(a, b, "same seed, same states");
    let c = expert_run("mujoco:square-1mm?lockstep=1&seed=12", 40);
    assert_ne!(a, c, "another seed moves the base");
    // The arm moved: the FR3's joints, not a floating frame.
    assert!((0..7).any(|j| (a[0].q[j] - a[39].q[j]).abs() > 0.01));
}

#[test]
fn a_scripted_episode_records_cameras_touch_wrench_and_its_outcome() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    need_sim!();
    env();
    let log = tmp("scripted.mcap");
    let o = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "record",
            "--robot",
            "mujoco:round-1mm",
            "--seed",
            "3",
            "--lockstep",
            "--camera",
            "mujoco",
            "--wrist-camera",
            "mujoco:wrist",
            "--tactile",
            "mujoco",
            "--operator",
            "scripted",
            "--max-seconds",
            "20",
            "--json",
            "--log",
        ])
        .arg(&log)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{text}");
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let label = doc["label"].as_str().unwrap_or_default().to_string();
    assert!(
        label == "direct" || label == "success",
        "the expert inserts a 1 mm clearance peg: {text}"
    );
    let ep = tacfilm::log::read_episode(&log).unwrap();
    assert!(ep.complete);
    assert_eq!(ep.meta.as_ref().unwrap().task, "round-1mm");
    let lab = ep.label.unwrap();
    assert!(lab.success);
    for topic in ["/camera/third_person", "/camera/wrist", "/tactile"] {
        assert!(
            ep.images.get(topic).copied().unwrap_or(0) > 5,
            "{topic}: {:?}",
            ep.images
        );
    }
    // Touch at the full 60 fps: six frames per 10 Hz step.
    let steps = ep.observations.len();
    let tac = ep.images["/tactile"];
    assert!(tac >= 5 * steps, "{tac} tactile frames for {steps} steps");
    // Seed 3 misses the hole at first: the wrench saw the press and the correction.
    assert_eq!(label, "success", "{text}");
    let fmax = ep
        .observations
        .iter()
        .map(|(_, o)| (o.wrench[0].powi(2) + o.wrench[1].powi(2) + o.wrench[2].powi(2)).sqrt())
        .fold(0.0, f64::max);
    assert!(fmax > 1.0, "max force {fmax}");
    // The episode says where the peg sat in the hand and which background was subtracted.
    let extra = &ep.meta.as_ref().unwrap().extra;
    for k in [
        "sim_seed",
        "sim_hole_x_mm",
        "inhand_x_mm",
        "inhand_rot_deg",
        "inhand_tip_mm",
    ] {
        assert!(extra.contains_key(k), "no {k} in {extra:?}");
    }
    assert_eq!(extra["sim_seed"], "3");
    assert_eq!(extra["tactile_background"], "gel");
    // Replayed with a touch policy (random weights: FiLM on), a chunk at every step, with its
    // own touch and with none: each step's chunk is in robot units, and with the bare gel
    // subtracted the held peg's imprint is in every frame, so hiding touch moves the commanded
    // tool poses at every step, free or pressed.
    let replay = |extra: &[&str]| -> serde_json::Value {
        let o = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
            .args([
                "replay",
                "--random-weights",
                "tiny-tacfilm",
                "--device",
                "cpu",
            ])
            .args(["--every-step", "--json"])
            .arg(&log)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let (with, without) = (replay(&[]), replay(&["--touch", "none"]));
    assert!(with["contact_steps"].as_u64().unwrap() > 0, "{with}");
    assert_eq!(with["touch"], "own");
    assert_eq!(without["touch"], "none");
    assert!(
        with["median_delta_mm"].is_null(),
        "own touch: nothing to compare"
    );
    for (a, b) in with["steps"]
        .as_array()
        .unwrap()
        .iter()
        .zip(without["steps"].as_array().unwrap())
    {
        assert_eq!(a["step"], b["step"]);
        let chunk = a["chunk"].as_array().unwrap();
        assert!(!chunk.is_empty() && chunk.iter().all(|r| r.as_array().unwrap().len() == 7));
        assert!(b["delta_mm"].as_f64().unwrap() >= 0.0, "{b}");
    }
    let median = without["median_delta_mm"].as_f64().unwrap();
    assert!(
        median > 0.0,
        "touch hidden, the chunks did not move: {without}"
    );
    let _ = std::fs::remove_file(&log);
}

#[test]
fn a_dead_server_is_an_error_and_the_arm_stays_stopped() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    need_sim!();
    let mut robot = open("mujoco:round-1mm?lockstep=1");
    let s = robot.read().unwrap();
    let pid = robot.world.lock().unwrap().server_pid();
    Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(200));
    let e = robot.command(&s.o_t_ee, 1.0).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("MuJoCo simulator is gone") && !msg.contains('\n'),
        "{msg}"
    );
    robot.stop().unwrap();
    robot.stop().unwrap();
    assert!(robot.command(&s.o_t_ee, 1.0).is_err());
}

/// `run` on the simulator in lockstep, with the policy's latency fixed: the same seed gives the
/// same states, steps and chunks, however long the inference took in wall time.
#[test]
fn a_policy_run_in_lockstep_with_a_fixed_latency_is_reproducible() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    need_sim!();
    env();
    let run = |name: &str| {
        let log = tmp(name);
        let o = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
            .args([
                "run",
                "--random-weights",
                "tiny-tacfilm",
                "--device",
                "cpu",
                "--robot",
                "mujoco:round-1mm",
                "--seed",
                "5",
                "--lockstep",
                "--latency-ms",
                "50",
                "--camera",
                "mujoco",
                "--tactile",
                "mujoco",
                "--perturb",
                "dim=0.5",
                "--max-seconds",
                "2",
                "--json",
                "--log",
            ])
            .arg(&log)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        let ep = tacfilm::log::read_episode(&log).unwrap();
        let _ = std::fs::remove_file(&log);
        ep
    };
    let (a, b) = (run("policy-a.mcap"), run("policy-b.mcap"));
    // 2 s of simulated time at 10 Hz, whatever the wall time.
    assert_eq!(a.observations.len(), 20);
    // Times from the run's start (the simulated clock counts on from the UNIX time).
    let obs = |e: &tacfilm::log::Episode| {
        let t0 = e.observations[0].0;
        e.observations
            .iter()
            .map(|(t, o)| (t - t0, o.q, o.ee_pose, o.wrench))
            .collect::<Vec<_>>()
    };
    assert_eq!(obs(&a), obs(&b));
    let chunks = |e: &tacfilm::log::Episode| {
        e.chunks
            .iter()
            .map(|(_, c)| (c.step, c.actions.clone()))
            .collect::<Vec<_>>()
    };
    assert!(!a.chunks.is_empty());
    assert_eq!(chunks(&a), chunks(&b));
    let meta = a.meta.unwrap();
    assert_eq!(
        meta.extra.get("perturb").map(String::as_str),
        Some("dim=0.5")
    );
}
