//! The closed loop on the built-in simulated arm: tracking, logging, and every fault path
//! leaves the arm stopped and the log readable.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tacfilm::log::read_episode;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tacfilm-loop-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// `tacfilm run` on the sim with synthetic sensors; `extra` may replace any default device.
fn run(log: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "run",
        "--random-weights",
        "tiny-tacfilm",
        "--device",
        "cpu",
        "--log",
        log.to_str().unwrap(),
    ];
    for (flag, default) in [
        ("--robot", "sim"),
        ("--camera", "synthetic"),
        ("--tactile", "synthetic"),
    ] {
        if !extra.contains(&flag) {
            args.extend([flag, default]);
        }
    }
    Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(&args)
        .args(extra)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn a_sim_episode_tracks_targets_and_logs_every_topic() {
    let log = tmp("ok.mcap");
    let out = run(
        &log,
        &[
            "--max-seconds",
            "3",
            "--label",
            "y",
            "--task",
            "peg",
            "--method",
            "tacfilm",
        ],
    );
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("step period"),
        "no latency summary: {}",
        text(&out)
    );
    let ep = read_episode(&log).unwrap();
    assert!(ep.complete);
    for topic in [
        "/camera/third_person",
        "/tactile",
        "/observation",
        "/joint_states",
        "/ee_pose",
        "/wrench",
        "/action",
        "/chunk",
        "/film",
        "/timing",
        "/safety",
        "/episode",
        "/episode/label",
    ] {
        assert!(
            ep.topics.contains(topic),
            "missing topic {topic}: {:?}",
            ep.topics
        );
    }
    assert!(
        (25..=31).contains(&ep.observations.len()),
        "{} observations in 3 s at 10 Hz",
        ep.observations.len()
    );
    assert!(ep.chunks.len() >= 2);
    assert!(
        !ep.films.is_empty() && !ep.films[0].1.towers[0].is_empty(),
        "FiLM norms not logged"
    );
    let label = ep.label.unwrap();
    assert!(label.success && !label.direct);
    let meta = ep.meta.unwrap();
    assert_eq!(
        (meta.task.as_str(), meta.method.as_str()),
        ("peg", "tacfilm")
    );
    // The measured end-effector position follows each commanded target as the sim's first-order
    // tracking (τ = 50 ms) predicts over the time that actually passed until the next
    // observation: residual ≤ 1.5 × step × e^(−(Δt − 20 ms)/τ) + 0.2 mm. At 10 Hz that is
    // about 0.3 mm for a 10 mm step; a loop that commands the wrong target fails it.
    let mut checked = 0;
    for (_, a) in ep.actions.iter().filter(|(_, a)| !a.held) {
        let now = ep.observations.iter().find(|(_, o)| o.step == a.step);
        let next = ep.observations.iter().find(|(_, o)| o.step == a.step + 1);
        if let (Some((t0, o0)), Some((t1, o1))) = (now, next) {
            let dist = |p: &[f64; 16], q: &[f64; 16]| {
                (0..3)
                    .map(|i| (p[12 + i] - q[12 + i]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            };
            let step = dist(&o0.ee_pose, &a.target_pose);
            let dt = (*t1 - *t0) as f64 * 1e-9;
            let bound = 1.5 * step * (-(dt - 0.02).max(0.0) / 0.05).exp() + 2e-4;
            let err = dist(&o1.ee_pose, &a.target_pose);
            assert!(
                err <= bound,
                "step {}: tracking error {:.2} mm, bound {:.2} mm (Δt {:.0} ms)",
                a.step,
                err * 1e3,
                bound * 1e3,
                dt * 1e3
            );
            checked += 1;
        }
    }
    assert!(checked >= 10, "only {checked} executed actions to check");
}

#[test]
fn an_external_force_over_the_limit_stops_the_arm() {
    let log = tmp("force.mcap");
    let out = run(
        &log,
        &[
            "--max-seconds",
            "4",
            "--sim-inject-force",
            "15:50",
            "--max-force",
            "30",
        ],
    );
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    assert!(text(&out).contains("external force"), "{}", text(&out));
    let ep = read_episode(&log).unwrap();
    assert!(ep.complete);
    let stop = ep
        .safety
        .iter()
        .find(|(_, e)| e.kind == "stop")
        .expect("a stop event");
    assert!(stop.1.reason.contains("external force"), "{:?}", stop.1);
    // Nothing is commanded after the stop.
    assert!(ep.actions.iter().all(|(_, a)| a.step < stop.1.step));
}

#[test]
fn a_tactile_sensor_that_stops_sending_makes_the_arm_hold() {
    let log = tmp("stale.mcap");
    let out = run(
        &log,
        &[
            "--max-seconds",
            "3",
            "--sim-tactile-stop-after",
            "40",
            "--stale-ms",
            "200",
        ],
    );
    assert!(out.status.success(), "{}", text(&out));
    let ep = read_episode(&log).unwrap();
    let first = ep
        .safety
        .iter()
        .find(|(_, e)| e.kind == "hold" && e.reason.contains("stale sensor"))
        .expect("a stale-sensor hold");
    // From the first stale hold on, every step holds.
    assert!(ep
        .actions
        .iter()
        .filter(|(_, a)| a.step >= first.1.step)
        .all(|(_, a)| a.held));
}

#[test]
fn a_robot_fault_stops_with_its_reason_and_the_log_stays_readable() {
    let log = tmp("fault.mcap");
    let out = run(&log, &["--max-seconds", "4", "--sim-fail-at-step", "12"]);
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    assert!(text(&out).contains("robot error"), "{}", text(&out));
    let ep = read_episode(&log).unwrap();
    assert!(ep.complete);
    assert!(ep
        .safety
        .iter()
        .any(|(_, e)| e.reason.contains("robot reflex")));
}

#[test]
fn bad_devices_are_one_line_errors() {
    for (flag, value, expect) in [
        ("--robot", "franka://127.0.0.9", "127.0.0.9"),
        (
            "--robot",
            "ur5://x",
            "expected franka://HOST, mujoco:SCENE or sim",
        ),
        ("--camera", "v4l2:/dev/video99", "/dev/video99"),
        ("--tactile", "digit:D00000", "D00000"),
    ] {
        let log = tmp("bad.mcap");
        let out = run(&log, &[flag, value, "--max-seconds", "1", "--no-realtime"]);
        assert!(!out.status.success(), "{flag} {value} ran");
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(
            lines.len(),
            1,
            "{flag} {value}: expected one line, got {err}"
        );
        assert!(
            lines[0].starts_with("error: ") && lines[0].contains(expect),
            "{flag} {value}: {err}"
        );
    }
}

#[test]
fn eval_reads_labelled_episodes() {
    let a = tmp("eval-a.mcap");
    let b = tmp("eval-b.mcap");
    for (log, label) in [(&a, "y"), (&b, "d")] {
        let out = run(
            log,
            &[
                "--max-seconds",
                "1",
                "--label",
                label,
                "--task",
                "peg",
                "--method",
                "tacfilm",
            ],
        );
        assert!(out.status.success(), "{}", text(&out));
    }
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(["eval", "--json"])
        .arg(&a)
        .arg(&b)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // `eval --json`: {rows, paired, touch_slopes, film_variance}.
    let row = v["rows"][0].clone();
    assert_eq!(row["episodes"], 2, "{v}");
    assert_eq!(row["success_pct"].as_f64().unwrap(), 100.0, "{v}");
    assert_eq!(row["direct_pct"].as_f64().unwrap(), 50.0, "{v}");
    // Relabel one as a failure.
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(["label"])
        .arg(&a)
        .arg("--fail")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    assert!(!read_episode(&a).unwrap().label.unwrap().success);
}

#[test]
fn replay_compares_the_policy_with_a_recorded_episode() {
    let log = tmp("replay.mcap");
    let out = run(&log, &["--max-seconds", "2"]);
    assert!(out.status.success(), "{}", text(&out));
    let replay = |extra: &[&str]| -> serde_json::Value {
        let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
            .args([
                "replay",
                "--random-weights",
                "tiny-tacfilm",
                "--device",
                "cpu",
                "--json",
            ])
            .arg(&log)
            .args(extra)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", text(&out));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let plain = replay(&[]);
    let dim = replay(&["--perturb", "dim=0.8"]);
    let steps = plain["steps"].as_array().unwrap();
    assert!(steps.len() >= 10, "{plain}");
    let l1 = plain["mean_l1"].as_f64().unwrap();
    assert!(l1.is_finite() && l1 >= 0.0);
    // Dimming the camera by 80 % changes what the policy sees, and so its actions.
    assert!(
        (dim["mean_l1"].as_f64().unwrap() - l1).abs() > 1e-6,
        "dimming changed nothing: {plain} {dim}"
    );
    // Every step a chunk of its own: one entry per executed step, each its chunk's mean.
    let every = replay(&["--every-step"]);
    assert_eq!(every["every_step"], true);
    let k = 8;
    assert!(
        every["chunks"].as_u64().unwrap() >= (k * plain["chunks"].as_u64().unwrap()) - k,
        "{every}"
    );
    // One entry per observation with any recorded action in its chunk: every step scored
    // in the plain replay, and any step whose own action is missing but a later one is not.
    assert!(every["steps"].as_array().unwrap().len() >= steps.len());
    // No step of this short run touches anything (the MuJoCo test shows --touch none where
    // there is contact); the count of steps in contact agrees with the forces listed.
    let forces: Vec<f64> = every["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["force_n"].as_f64().unwrap())
        .collect();
    assert_eq!(
        every["contact_steps"].as_u64().unwrap() as usize,
        forces
            .iter()
            .filter(|&&f| f > tacfilm::open_loop::CONTACT_FORCE_N)
            .count()
    );
    let bad = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "replay",
            "--random-weights",
            "tiny-tacfilm",
            "--device",
            "cpu",
            "--perturb",
            "blur=0.3",
        ])
        .arg(&log)
        .output()
        .unwrap();
    assert!(
        !bad.status.success()
            && String::from_utf8_lossy(&bad.stderr).contains("expected dim=F or freeze=F")
    );
}

#[test]
fn record_logs_a_teleoperated_demonstration_in_the_same_layout() {
    let log = tmp("record.mcap");
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "record",
            "--teleop",
            "scripted",
            "--max-seconds",
            "2",
            "--label",
            "d",
            "--task",
            "peg",
            "--log",
        ])
        .arg(&log)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let ep = read_episode(&log).unwrap();
    assert!(ep.complete);
    for topic in [
        "/camera/third_person",
        "/tactile",
        "/tactile/background",
        "/observation",
        "/action",
        "/ee_pose",
    ] {
        assert!(ep.topics.contains(topic), "missing {topic}");
    }
    assert_eq!(ep.meta.as_ref().unwrap().method, "teleop");
    assert!(ep.label.unwrap().direct);
    // The scripted operator descends 3 mm per step: the arm follows.
    let z0 = ep.observations.first().unwrap().1.ee_pose[14];
    let z1 = ep.observations.last().unwrap().1.ee_pose[14];
    assert!(
        z0 - z1 > 0.03,
        "the arm did not follow the operator: {z0} -> {z1}"
    );
    let executed = ep.actions.iter().filter(|(_, a)| !a.held).count();
    assert!(executed >= 15, "{executed} executed teleop actions");
    // A SpaceMouse that is not there is a one-line error.
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "record",
            "--teleop",
            "spacemouse:/dev/hidraw-none",
            "--max-seconds",
            "1",
            "--log",
        ])
        .arg(tmp("record-bad.mcap"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr)
            .trim()
            .starts_with("error: /dev/hidraw-none: cannot open the SpaceMouse"),
        "{}",
        text(&out)
    );
}

#[test]
fn ctrl_c_stops_the_arm_and_finishes_the_log() {
    let log = tmp("sigint.mcap");
    let child = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "run",
            "--random-weights",
            "tiny-tacfilm",
            "--device",
            "cpu",
            "--robot",
            "sim",
            "--max-seconds",
            "30",
            "--log",
        ])
        .arg(&log)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_secs(2));
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let ep = read_episode(&log).unwrap();
    assert!(ep.complete);
    assert!(
        ep.safety
            .iter()
            .any(|(_, e)| e.kind == "stop" && e.reason.contains("Ctrl-C")),
        "{:?}",
        ep.safety
    );
    assert!(ep.observations.len() < 100, "the run went on after Ctrl-C");
}

/// A run that must be refused before it connects: the robot is an unreachable address, so a
/// refusal that names the limit (and not the host) was made first.
fn refused_before_connecting(extra: &[&str], expect: &str) {
    let log = tmp(&format!("refused-{}.mcap", expect.replace(['/', ' '], "_")));
    let _ = std::fs::remove_file(&log);
    let mut args = vec!["--robot", "franka://127.0.0.9", "--max-seconds", "1"];
    args.extend(extra);
    let out = run(&log, &args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{extra:?} ran: {}", text(&out));
    assert!(
        err.contains(expect) && !err.contains("127.0.0.9"),
        "{extra:?}: {err}"
    );
    assert!(!log.exists(), "{extra:?} created its log");
}

#[test]
fn invalid_safety_limits_are_refused_before_connecting() {
    let toml = |name: &str, body: &str| {
        let p = tmp(name);
        std::fs::write(&p, body).unwrap();
        p.to_str().unwrap().to_string()
    };
    for (body, expect) in [
        ("max_step_translation = -0.5", "max_step_translation"),
        ("max_step_rotation = -0.05", "max_step_rotation"),
        ("max_force = nan", "max_force"),
        ("max_force = inf", "max_force"),
        (
            "workspace_min = [0.75, -0.35, 0.05]\nworkspace_max = [0.25, 0.35, 0.65]",
            "workspace x",
        ),
        ("workspace_min = [nan, -0.35, 0.05]", "finite"),
        ("workspace_max = [16.0, 0.35, 0.65]", "reach"),
        ("max_speed = 5.0", "--override-envelope"),
    ] {
        let f = toml(
            &format!("limits-{}.toml", expect.replace(['-', ' '], "_")),
            body,
        );
        refused_before_connecting(&["--safety", &f], expect);
    }
    // The flag's own range first (named with the flag and the range), then the envelope.
    for value in ["nan", "inf", "-1", "0", "1e9"] {
        refused_before_connecting(&[&format!("--max-force={value}")], "--max-force");
    }
    refused_before_connecting(&["--max-force=1e9"], "the range is 0.1 to 10000.0");
    // Beyond the envelope: refused without the override.
    refused_before_connecting(&["--max-force", "500"], "--override-envelope");
    refused_before_connecting(&["--stale-ms", "nan"], "--stale-ms");
}

#[test]
fn limits_beyond_the_envelope_run_with_the_override_and_are_logged() {
    let log = tmp("override.mcap");
    let out = run(
        &log,
        &[
            "--max-force",
            "150",
            "--override-envelope",
            "--max-seconds",
            "1",
            "--label",
            "n",
        ],
    );
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("beyond the arm's envelope"),
        "{}",
        text(&out)
    );
    let meta = read_episode(&log).unwrap().meta.unwrap();
    assert!(
        meta.extra["envelope_overrides"].contains("max_force 150 N"),
        "{:?}",
        meta.extra
    );
    let limits: serde_json::Value = serde_json::from_str(&meta.extra["safety_limits"]).unwrap();
    assert_eq!(limits["max_force"], 150.0);
}

#[test]
fn force_stops_the_arm_while_the_loop_still_waits_for_its_first_chunk() {
    let log = tmp("force-holding.mcap");
    let out = run(&log, &["--max-seconds", "4", "--sim-inject-force", "0:100"]);
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    let ep = read_episode(&log).unwrap();
    assert!(ep.complete);
    let (_, first) = &ep.safety[0];
    assert_eq!(first.kind, "stop", "{:?}", ep.safety);
    assert!(first.reason.contains("external force 100.0 N"), "{first:?}");
    assert_eq!(first.step, 0, "{first:?}");
    assert!(
        !ep.safety.iter().any(|(_, e)| e.kind == "hold"),
        "{:?}",
        ep.safety
    );
    assert!(ep.actions.is_empty(), "an action was logged under 100 N");
}

#[test]
fn a_non_finite_robot_state_stops_the_arm() {
    let log = tmp("nan-state.mcap");
    let out = run(&log, &["--max-seconds", "4", "--sim-inject-force", "3:nan"]);
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    let ep = read_episode(&log).unwrap();
    assert!(ep.complete);
    assert!(
        ep.safety
            .iter()
            .any(|(_, e)| e.kind == "stop" && e.reason.contains("non-finite")),
        "{:?}",
        ep.safety
    );
    assert!(ep
        .actions
        .iter()
        .all(|(_, a)| a.target_pose.iter().all(|v| v.is_finite())));
}

#[test]
fn bad_loop_flags_are_refused_before_the_episode_runs() {
    for (args, expect) in [
        (&["--max-seconds", "nan"][..], "--max-seconds"),
        (&["--max-seconds", "inf"], "--max-seconds"),
        (&["--max-seconds", "1e300"], "--max-seconds"),
        (&["--max-seconds=-1"], "--max-seconds"),
        (&["--hz", "0.01"], "--hz"),
        (&["--hz", "nan"], "--hz"),
        (&["--label", "maybe"], "--label"),
        (&["--execute-steps", "0"], "--execute-steps"),
    ] {
        let log = tmp("bad-flag.mcap");
        let _ = std::fs::remove_file(&log);
        let t0 = std::time::Instant::now();
        let mut a = vec!["--robot", "franka://127.0.0.9"];
        a.extend(args);
        if !args.iter().any(|a| a.starts_with("--max-seconds")) {
            a.extend(["--max-seconds", "1"]);
        }
        let out = run(&log, &a);
        assert!(!out.status.success(), "{args:?} ran");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(expect) && !err.contains("127.0.0.9"),
            "{args:?}: {err}"
        );
        assert!(!log.exists(), "{args:?} created its log");
        assert!(
            t0.elapsed().as_secs() < 30,
            "{args:?} took {:?}",
            t0.elapsed()
        );
    }
}

#[test]
fn an_overlong_prompt_is_a_clear_error_at_once() {
    for n in [131_000usize, 100_000, 20_000] {
        let prompt = "a".repeat(n);
        let log = tmp("long-prompt.mcap");
        let t0 = std::time::Instant::now();
        let out = run(&log, &["--max-seconds", "1", "--prompt", &prompt]);
        assert!(!out.status.success(), "{n}-character prompt ran");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("prompt") && err.contains("context"), "{err}");
        assert!(err.lines().count() <= 2, "{err}");
        assert!(t0.elapsed().as_secs() < 30, "{:?}", t0.elapsed());
        assert!(!log.exists());
    }
}

#[test]
fn a_franka_run_demands_realtime_scheduling_unless_told_not_to() {
    if std::fs::read_to_string("/sys/kernel/realtime").is_ok_and(|v| v.trim() == "1") {
        eprintln!("this machine has a realtime kernel: nothing to refuse");
        return;
    }
    let log = tmp("realtime.mcap");
    let out = run(
        &log,
        &["--robot", "franka://127.0.0.9", "--max-seconds", "1"],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--no-realtime"), "{err}");
    assert!(!log.exists());
}

#[test]
fn non_finite_or_absurd_teleop_gains_are_refused_before_connecting() {
    for gain in ["nan", "inf", "0", "5"] {
        let log = tmp("gain.mcap");
        let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
            .args([
                "record",
                "--teleop",
                "scripted",
                "--robot",
                "franka://127.0.0.9",
            ])
            .arg(format!("--teleop-translation-gain={gain}"))
            .arg("--log")
            .arg(&log)
            .output()
            .unwrap();
        assert!(!out.status.success(), "gain {gain} ran");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("--teleop-translation-gain") && !err.contains("127.0.0.9"),
            "{err}"
        );
    }
}

/// A step that starts late by more than a period (the simulated driver stalls 350 ms at 10 Hz)
/// holds the arm instead of executing the stale plan: the step logs how many ticks it missed,
/// a `hold` safety event says why, its action is held, and the loop goes on afterwards.
#[test]
fn a_missed_deadline_holds_the_arm_and_is_logged() {
    let log = tmp("missed.mcap");
    let out = run(&log, &["--max-seconds", "2.5", "--sim-stall", "8:350"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("missed deadline(s)") && !text(&out).contains(" 0 missed deadline"),
        "{}",
        text(&out)
    );
    let ep = read_episode(&log).unwrap();
    let late: Vec<_> = ep
        .timings
        .iter()
        .filter(|(_, t)| t.missed_ticks > 0)
        .map(|(_, t)| (t.step, t.missed_ticks))
        .collect();
    assert!(!late.is_empty(), "no step logged a missed tick");
    let (step, ticks) = late[0];
    assert!(ticks >= 2, "{late:?}");
    assert!(
        ep.safety.iter().any(|(_, e)| e.step == step
            && e.kind == "hold"
            && e.reason.contains("missed deadline")),
        "{:?}",
        ep.safety
    );
    let action = ep.actions.iter().find(|(_, a)| a.step == step).unwrap();
    assert!(action.1.held, "step {step} was not held");
    // The loop goes on executing after the held step.
    assert!(
        ep.actions.iter().any(|(_, a)| a.step > step && !a.held),
        "nothing executed after the missed deadline"
    );
}
