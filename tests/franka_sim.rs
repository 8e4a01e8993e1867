//! The Franka driver against franka-sim, a MuJoCo FR3 that speaks the real FCI v10 protocol:
//! state, Cartesian target tracking, stop, a simulator that dies mid-motion, and unreachable
//! hosts. The simulator is started with tools/franka-sim.sh (or one already listening on
//! 127.0.0.1:1337 is reused). Everything here stays on loopback.
//!
//! Without the simulator (no PyPI, no mujoco wheel) the test prints SKIPPED, and fails when
//! CI=true.

use std::io::{Read, Seek, SeekFrom};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use tacfilm::io::franka::{connect, FrankaOptions, FrankaRobot};
use tacfilm::io::{pose_from, pose_rotation, pose_translation, rotation_angle, Pose, Robot};

const SIM_ADDR: &str = "127.0.0.1:1337";

/// libfranka's examples' ready pose.
const READY: [f64; 7] = [
    0.0,
    -std::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * std::f64::consts::FRAC_PI_4,
    0.0,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_4,
];

/// One simulator serves one client: the tests that use it take turns.
static SIM_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// A test that cannot run says so where it is seen: straight to the process's stderr, which
/// the test harness does not capture (it captures only the print macros), so `cargo test` shows
/// the line beside the test's `ok`.
fn skipped(why: &str) {
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED: {why} (install it with tools/franka-sim.sh --install-only; under CI=true this fails)"
    );
}

fn ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

/// The simulator this test started (killed on drop), or `None` for one that was running.
struct Sim {
    child: Option<Child>,
    log: PathBuf,
}

impl Drop for Sim {
    fn drop(&mut self) {
        if let Some(c) = &mut self.child {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn log_tail(path: &PathBuf) -> String {
    let mut s = String::new();
    if let Ok(mut f) = std::fs::File::open(path) {
        let len = f.metadata().map(|m| m.len()).unwrap_or(0);
        let _ = f.seek(SeekFrom::Start(len.saturating_sub(3000)));
        let _ = f.read_to_string(&mut s);
    }
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(12)..].join("\n")
}

fn listening(addr: &str) -> bool {
    let addr: SocketAddr = addr.parse().unwrap();
    TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_ok()
}

/// Starts franka-sim, or explains why it could not be.
fn start_sim() -> Result<Sim, String> {
    let log = std::env::temp_dir().join(format!("tacfilm-franka-sim-{}.log", std::process::id()));
    if listening(SIM_ADDR) {
        eprintln!("reusing the simulator already listening on {SIM_ADDR}");
        return Ok(Sim { child: None, log });
    }
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/franka-sim.sh");
    let out =
        std::fs::File::create(&log).map_err(|e| format!("cannot create {}: {e}", log.display()))?;
    let err = out.try_clone().map_err(|e| e.to_string())?;
    let child = Command::new("bash")
        .arg(&script)
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .spawn()
        .map_err(|e| format!("cannot run {}: {e}", script.display()))?;
    let mut sim = Sim {
        child: Some(child),
        log,
    };
    // The first run creates the venv and installs the simulator; later runs start in ~1 s.
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        if listening(SIM_ADDR) {
            return Ok(sim);
        }
        if let Some(status) = sim
            .child
            .as_mut()
            .unwrap()
            .try_wait()
            .map_err(|e| e.to_string())?
        {
            sim.child = None;
            return Err(format!(
                "tools/franka-sim.sh exited ({status}) before listening on {SIM_ADDR}:\n{}",
                log_tail(&sim.log)
            ));
        }
        if Instant::now() > deadline {
            return Err(format!(
                "the simulator did not listen on {SIM_ADDR} within 300 s:\n{}",
                log_tail(&sim.log)
            ));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn sim_options() -> FrankaOptions {
    // The simulator is started with --no-gripper.
    FrankaOptions {
        gripper: false,
        ..FrankaOptions::default()
    }
}

/// The listener is up before the physics is; retry the handshake for a few seconds.
fn connect_sim() -> FrankaRobot {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        match connect("franka://127.0.0.1", &sim_options()) {
            Ok(r) => return r,
            Err(e) if Instant::now() < deadline => {
                eprintln!("connect: {e} (retrying)");
                std::thread::sleep(Duration::from_millis(500));
            }
            Err(e) => panic!("{e}"),
        }
    }
}

fn offset(p: &Pose, d: [f64; 3]) -> Pose {
    let t = pose_translation(p);
    pose_from(pose_rotation(p), [t[0] + d[0], t[1] + d[1], t[2] + d[2]])
}

fn dist(a: &Pose, b: &Pose) -> f64 {
    let (a, b) = (pose_translation(a), pose_translation(b));
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

fn assert_one_line_naming(e: &anyhow::Error, host: &str) {
    let s = e.to_string();
    assert!(!s.contains('\n'), "error is not one line: {s:?}");
    assert!(
        s.starts_with(&format!("franka://{host}")),
        "error does not name {host}: {s}"
    );
}

// Measured on the 2-core development machine (franka-sim 1.1.7, MuJoCo, the default
// robot-controller backend, from the ready pose), 15 runs: the measured position lags the
// 10 Hz target staircase by at most 0.7–4.2 mm during the 3 s ramp; 0.5 s after the last new
// target it is 0.0000–0.002 mm from it; the orientation drifts ≤ 0.27 mrad. With one core
// kept busy the lag grows to 3–9.5 mm (the simulator publishes below 1 kHz and the generator
// steps once per state); the final error does not change. With both cores saturated the
// simulator falls so far behind that the arm is still 3 cm short after 3 s: that is beyond
// what these tolerances allow.
const RAMP_LAG_TOLERANCE: f64 = 0.020;
const FINAL_TOLERANCE: f64 = 0.001;
const ROTATION_TOLERANCE: f64 = 0.01;
const SETTLE_TIMEOUT: Duration = Duration::from_secs(8);

#[test]
fn franka_driver_against_the_fci_simulator() {
    let _turn = SIM_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let t0 = Instant::now();
    let mut sim = match start_sim() {
        Ok(s) => s,
        Err(reason) => {
            assert!(
                !ci(),
                "CI=true and the FCI simulator is unavailable: {reason}"
            );
            skipped(&format!("FCI simulator unavailable: {reason}"));
            return;
        }
    };
    // Once the simulator answers: a Panda/FER connection to an FR3 fails the handshake,
    // naming what the robot speaks. (The simulator serves one client at a time.)
    drop(connect_sim());
    let e = connect("franka://127.0.0.1?fci=5", &sim_options())
        .err()
        .expect("FCI v5 against an FR3");
    eprintln!("{e}");
    assert_one_line_naming(&e, "127.0.0.1");
    assert!(
        e.to_string().contains("handshake failed") && e.to_string().contains("v10"),
        "{e}"
    );
    let mut robot = connect_sim();
    let what = robot.describe();
    eprintln!("connected: {what}");
    assert!(what.contains("FCI v10"), "{what}");

    // (1) State.
    let s = robot.read().expect("read");
    assert!(s.q.iter().chain(&s.dq).all(|v| v.is_finite()));
    let p = s.o_t_ee;
    assert_eq!(
        [p[3], p[7], p[11], p[15]],
        [0.0, 0.0, 0.0, 1.0],
        "O_T_EE is column-major with a last row 0 0 0 1"
    );
    let r = pose_rotation(&p);
    for i in 0..3 {
        let n: f64 = r.iter().map(|row| row[i] * row[i]).sum();
        assert!((n - 1.0).abs() < 1e-6, "rotation column {i} has norm² {n}");
    }
    assert_eq!(s.gripper_width, 0.0, "no gripper: width 0");
    assert!(s.o_f_ext_hat_k.iter().all(|v| v.is_finite()));
    robot.read().expect("second read");

    // The simulator keeps the arm wherever the last client left it and starts at an upright
    // pose near a singularity: start from libfranka's ready pose.
    robot
        .move_to_joints(READY, 0.3, Duration::from_secs(15))
        .expect("move to the ready pose");
    let s2 = robot.read().expect("read at the ready pose");
    let off = (0..7)
        .map(|i| (s2.q[i] - READY[i]).abs())
        .fold(0.0, f64::max);
    assert!(off < 0.01, "{off} rad from the ready pose");

    // (2) 10 Hz targets: 3 cm along x and 2 cm along z over 3 s.
    let start = s2.o_t_ee;
    let goal = offset(&start, [0.03, 0.0, 0.02]);
    let steps = 30;
    let period = Duration::from_millis(100);
    let mut max_lag: f64 = 0.0;
    let mut max_rot: f64 = 0.0;
    let mut next = Instant::now();
    for k in 1..=steps {
        let a = k as f64 / steps as f64;
        let target = offset(&start, [0.03 * a, 0.0, 0.02 * a]);
        robot
            .command(&target, 0.0)
            .unwrap_or_else(|e| panic!("command {k}: {e}"));
        next += period;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        let m = robot
            .read()
            .unwrap_or_else(|e| panic!("read {k}: {e}"))
            .o_t_ee;
        max_lag = max_lag.max(dist(&m, &target));
        max_rot = max_rot.max(rotation_angle(&pose_rotation(&m), &pose_rotation(&start)));
    }
    let ramp_done = Instant::now();
    let mut final_err = f64::INFINITY;
    while ramp_done.elapsed() < SETTLE_TIMEOUT {
        robot.command(&goal, 0.0).expect("command goal");
        std::thread::sleep(period);
        let m = robot.read().expect("read while settling").o_t_ee;
        final_err = dist(&m, &goal);
        max_rot = max_rot.max(rotation_angle(&pose_rotation(&m), &pose_rotation(&start)));
        if final_err < FINAL_TOLERANCE / 5.0 && ramp_done.elapsed() > Duration::from_millis(500) {
            break;
        }
    }
    let settle = ramp_done.elapsed().as_secs_f64();
    eprintln!(
        "tracking: max lag during the ramp {:.2} mm, final error {:.4} mm after {settle:.2} s, max rotation drift {:.2} mrad",
        max_lag * 1e3,
        final_err * 1e3,
        max_rot * 1e3
    );
    assert!(
        max_lag <= RAMP_LAG_TOLERANCE,
        "lag {:.2} mm during the ramp",
        max_lag * 1e3
    );
    assert!(
        final_err <= FINAL_TOLERANCE,
        "final error {:.2} mm",
        final_err * 1e3
    );
    assert!(
        max_rot <= ROTATION_TOLERANCE,
        "orientation drifted {:.1} mrad",
        max_rot * 1e3
    );

    // (3) Stop, twice; the arm stays; commands are refused until resume.
    robot.stop().expect("stop");
    robot.stop().expect("second stop");
    assert!(!robot.is_moving());
    let e = robot.command(&goal, 0.0).expect_err("command after stop");
    assert_one_line_naming(&e, "127.0.0.1");
    let after = robot.read().expect("read after stop").o_t_ee;
    assert!(
        dist(&after, &goal) < FINAL_TOLERANCE,
        "stopped {:.2} mm from the goal",
        dist(&after, &goal) * 1e3
    );
    robot.hold().expect_err("hold after stop");

    // (4) The simulator dies mid-motion.
    let Some(child) = sim.child.as_mut() else {
        println!("(simulator not started by this test: not killing it)");
        return;
    };
    robot.resume().expect("resume");
    robot.hold().expect("hold after resume");
    let away = offset(&goal, [-0.05, 0.0, 0.0]);
    robot.command(&away, 0.0).expect("command after resume");
    std::thread::sleep(Duration::from_millis(300));
    assert!(robot.is_moving());
    let left = dist(&robot.read().expect("read while moving").o_t_ee, &away);
    assert!(
        left > 0.005,
        "the 5 cm move is over ({:.1} mm left) before the simulator dies",
        left * 1e3
    );
    child.kill().expect("kill the simulator");
    child.wait().expect("reap the simulator");
    let killed = Instant::now();
    let mut failure = None;
    for i in 0.. {
        let call = Instant::now();
        let r = if i % 2 == 0 {
            robot.read().map(|_| ())
        } else {
            robot.command(&goal, 0.0)
        };
        assert!(
            call.elapsed() < Duration::from_secs(2),
            "a call hung for {:?}",
            call.elapsed()
        );
        if let Err(e) = r {
            failure = Some(e);
            break;
        }
        assert!(
            killed.elapsed() < Duration::from_secs(2),
            "no error {:?} after the simulator died",
            killed.elapsed()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let e = failure.unwrap();
    eprintln!("after the kill ({:?}): {e}", killed.elapsed());
    assert_one_line_naming(&e, "127.0.0.1");
    let call = Instant::now();
    let e2 = robot
        .command(&goal, 0.0)
        .expect_err("command on a dead connection");
    eprintln!("then: {e2}");
    assert_one_line_naming(&e2, "127.0.0.1");
    robot.read().expect_err("read on a dead connection");
    robot.stop().expect("stop after the connection died");
    robot.stop().expect("stop again");
    drop(robot);
    assert!(
        call.elapsed() < Duration::from_secs(2),
        "calls on a dead connection took {:?}",
        call.elapsed()
    );
    eprintln!("total {:.1} s", t0.elapsed().as_secs_f64());
}

#[test]
fn unreachable_host_fails_quickly_with_one_line() {
    // Nothing listens on 127.0.0.9 unless a simulator bound every address; then use a port
    // that nothing serves.
    let url = if listening("127.0.0.9:1337") {
        "franka://127.0.0.9:9"
    } else {
        "franka://127.0.0.9"
    };
    let t = Instant::now();
    let e = connect(url, &FrankaOptions::default())
        .err()
        .expect("connect to nothing");
    let took = t.elapsed();
    eprintln!("{url}: {e} ({took:?})");
    assert!(took < Duration::from_secs(3), "took {took:?}");
    assert_one_line_naming(&e, &url["franka://".len()..]);
    assert!(e.to_string().contains("cannot connect"), "{e}");
}

#[test]
fn silent_host_fails_within_the_connect_timeout() {
    // Accepts the TCP connection but never answers the handshake.
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let opts = FrankaOptions {
        connect_timeout: Duration::from_millis(800),
        ..FrankaOptions::default()
    };
    let t = Instant::now();
    let e = connect(&format!("franka://127.0.0.1:{port}"), &opts)
        .err()
        .expect("connect to a silent host");
    let took = t.elapsed();
    eprintln!("{e} ({took:?})");
    assert!(took < Duration::from_millis(1500), "took {took:?}");
    assert_one_line_naming(&e, &format!("127.0.0.1:{port}"));
    drop(listener);
}

#[test]
fn malformed_urls_are_refused() {
    for url in ["127.0.0.1", "franka://", "franka://127.0.0.1?fci=7"] {
        let e = connect(url, &FrankaOptions::default()).err().expect(url);
        assert!(!e.to_string().contains('\n'));
    }
}

/// The simulator's Cartesian impedance lags the pose it is commanded by up to this much (m) at
/// the speeds here: 1–2 mm measured with the arm held at a constant speed, idle or loaded. The
/// one part of the tracking bound not derived from the motion generator's limits.
const IMPEDANCE_LAG: f64 = 0.002;

/// `tacfilm run` itself against the simulator: the policy loop over the real FCI protocol.
#[test]
fn tacfilm_run_drives_the_simulated_fr3() {
    drive_the_simulated_fr3(false);
}

/// The same with both cores kept busy by two spinning threads beside the loop and the
/// simulator: the bound is the same, because it is derived per step from what was commanded.
#[test]
fn tacfilm_run_drives_the_simulated_fr3_under_load() {
    drive_the_simulated_fr3(true);
}

fn drive_the_simulated_fr3(load: bool) {
    let _turn = SIM_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let _sim = match start_sim() {
        Ok(s) => s,
        Err(reason) => {
            assert!(
                !ci(),
                "CI=true and the FCI simulator is unavailable: {reason}"
            );
            skipped(&format!("FCI simulator unavailable: {reason}"));
            return;
        }
    };
    // Start from the ready pose (inside the default workspace box), then hand the robot over.
    {
        let mut robot = connect_sim();
        robot
            .move_to_joints(READY, 0.3, Duration::from_secs(15))
            .expect("move to the ready pose");
        robot.stop().unwrap();
    }
    let spinning = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(load));
    let hogs: Vec<_> = (0..if load { 2 } else { 0 })
        .map(|_| {
            let on = spinning.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while on.load(std::sync::atomic::Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            })
        })
        .collect();
    let log = std::env::temp_dir().join(format!(
        "tacfilm-franka-run-{}-{load}.mcap",
        std::process::id()
    ));
    let _ = std::fs::remove_file(&log);
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "run",
            "--random-weights",
            "tiny-tacfilm",
            "--device",
            "cpu",
            "--robot",
            "franka://127.0.0.1",
            "--no-gripper",
            "--no-realtime",
        ])
        .args([
            "--camera",
            "synthetic",
            "--tactile",
            "synthetic",
            "--max-seconds",
            "3",
            "--log",
        ])
        .arg(&log)
        .output()
        .unwrap();
    spinning.store(false, std::sync::atomic::Ordering::Relaxed);
    for h in hogs {
        h.join().unwrap();
    }
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    let ep = tacfilm::log::read_episode(&log).unwrap();
    assert!(ep.complete);
    for topic in [
        "/camera/third_person",
        "/tactile",
        "/observation",
        "/joint_states",
        "/ee_pose",
        "/action",
        "/chunk",
        "/film",
        "/safety",
    ] {
        assert!(ep.topics.contains(topic), "missing {topic}");
    }
    assert!(ep.meta.unwrap().robot.contains("FCI v10"));
    // Tracking, bounded from the motion generator's limits: one step after a target was sent,
    // the arm is no farther from it than it was when it was sent (d), plus the distance the
    // generator needs to brake from the speed the arm had then (it may carry the arm past
    // the point where the previous target would have had it), plus the impedance's lag. The
    // arm must also end its steps closer to their targets on average (it moves toward them).
    let limits = tacfilm::io::franka::FrankaOptions::default().motion_limits();
    let obs = |step: u64| ep.observations.iter().find(|(_, o)| o.step == step);
    let (mut steps, mut worst_margin, mut progress) = (0usize, f64::INFINITY, 0.0);
    let (mut errs, mut bounds) = (Vec::new(), Vec::new());
    for (_, a) in ep.actions.iter().filter(|(_, a)| !a.held) {
        let (Some((t0, o0)), Some((_, o1))) = (obs(a.step), obs(a.step + 1)) else {
            continue;
        };
        let speed = match a.step.checked_sub(1).and_then(obs) {
            Some((tp, op)) if t0 > tp => dist(&o0.ee_pose, &op.ee_pose) / ((t0 - tp) as f64 * 1e-9),
            _ => 0.0,
        };
        let d = dist(&o0.ee_pose, &a.target_pose);
        let err = dist(&o1.ee_pose, &a.target_pose);
        let bound = d + limits.stopping_distance(speed) + IMPEDANCE_LAG;
        assert!(
            err <= bound,
            "step {}: {:.2} mm from its target one step later, past the bound of {:.2} mm \
             (it was {:.2} mm away at {:.0} mm/s)",
            a.step,
            err * 1e3,
            bound * 1e3,
            d * 1e3,
            speed * 1e3
        );
        worst_margin = worst_margin.min(bound - err);
        progress += d - err;
        steps += 1;
        errs.push(err);
        bounds.push(bound);
    }
    assert!(steps >= 10, "only {steps} executed steps");
    let mean = errs.iter().sum::<f64>() / steps as f64;
    eprintln!(
        "tacfilm run on franka-sim{}: tracking error mean {:.2} mm, worst {:.2} mm over {steps} \
         steps; bound mean {:.2} mm, smallest margin {:.2} mm; {:.2} mm closer per step",
        if load { " (both cores busy)" } else { "" },
        mean * 1e3,
        errs.iter().cloned().fold(0.0, f64::max) * 1e3,
        bounds.iter().sum::<f64>() / steps as f64 * 1e3,
        worst_margin * 1e3,
        progress / steps as f64 * 1e3,
    );
    assert!(
        progress > 0.0,
        "the arm did not move toward its targets: {:.2} mm farther per step",
        -progress / steps as f64 * 1e3
    );
}

/// The simulator dies mid-episode: `tacfilm run` ends with a robot error (exit 3) and a
/// readable log that records why.
#[test]
fn tacfilm_run_survives_the_simulator_dying() {
    let _turn = SIM_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let mut sim = match start_sim() {
        Ok(s) => s,
        Err(reason) => {
            assert!(
                !ci(),
                "CI=true and the FCI simulator is unavailable: {reason}"
            );
            skipped(&format!("FCI simulator unavailable: {reason}"));
            return;
        }
    };
    let Some(mut child) = sim.child.take() else {
        skipped("the simulator was started outside this test; not killing it");
        return;
    };
    {
        let mut robot = connect_sim();
        robot
            .move_to_joints(READY, 0.3, Duration::from_secs(15))
            .expect("move to the ready pose");
        robot.stop().unwrap();
    }
    let log = std::env::temp_dir().join(format!("tacfilm-franka-kill-{}.mcap", std::process::id()));
    let _ = std::fs::remove_file(&log);
    let run = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "run",
            "--random-weights",
            "tiny-tacfilm",
            "--device",
            "cpu",
            "--robot",
            "franka://127.0.0.1",
            "--no-gripper",
            "--no-realtime",
        ])
        .args(["--max-seconds", "20", "--log"])
        .arg(&log)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(3));
    let _ = child.kill();
    let _ = child.wait();
    let t = Instant::now();
    let out = run.wait_with_output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "the run took {:?} to notice",
        t.elapsed()
    );
    assert_eq!(out.status.code(), Some(3), "{text}");
    assert!(text.contains("robot error"), "{text}");
    let ep = tacfilm::log::read_episode(&log).unwrap();
    assert!(ep.complete, "the log was not finished");
    assert!(
        ep.safety
            .iter()
            .any(|(_, e)| e.kind == "stop" && e.reason.contains("robot error")),
        "{:?}",
        ep.safety
    );
    assert!(ep.observations.len() >= 10);
}
