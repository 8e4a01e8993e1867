//! `tacfilm run`, `record` and `demo`: the closed loop on a robot, teleoperated
//! demonstrations, and the built-in demo.

use super::open_checkpoint;
use crate::{DemoArgs, RunArgs};
use anyhow::Result;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::runtime::Checkpoint;

pub fn run_loop(a: &RunArgs, record: bool) -> Result<i32> {
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;
    use tacfilm::control::{self, safety, ActionSpace, LoopConfig};
    use tacfilm::control::{spawn_worker, DeviceChoice};
    use tacfilm::io::sim::SimConfig;
    use tacfilm::io::sources;
    use tacfilm::runtime::checkpoint_hash;

    let action_space = match a.action_space.as_str() {
        "ee_delta" => ActionSpace::EeDelta,
        "ee_abs" => ActionSpace::EeAbs,
        other => anyhow::bail!("--action-space {other:?}: expected ee_delta or ee_abs"),
    };
    let mut limits = match &a.safety {
        Some(p) => safety::SafetyLimits::from_toml_file(p)?,
        None => safety::SafetyLimits::default(),
    };
    if let Some(f) = a.max_force {
        limits.max_force = f;
    }
    if let Some(s) = a.stale_ms {
        limits.stale_ms = s;
    }
    anyhow::ensure!(
        (1.0..=100.0).contains(&a.hz),
        "--hz {}: the control rate must be between 1 and 100 Hz",
        a.hz
    );
    anyhow::ensure!(
        a.max_seconds > 0.0 && a.max_seconds <= 86_400.0,
        "--max-seconds {}: must be positive and at most a day (86400 s)",
        a.max_seconds
    );
    // The limits are checked before anything connects or loads: a run that would not be
    // guarded never starts.
    let guard = safety::SafetyGuard::new(limits, a.hz, a.override_envelope).map_err(|e| {
        let from = a.safety.as_ref().map_or(String::new(), |p| {
            format!(" (from {} and the flags)", p.display())
        });
        anyhow::anyhow!("{e:#}{from}")
    })?;
    for o in &guard.overrides {
        eprintln!("warning: safety limit beyond the arm's envelope (--override-envelope): {o}");
    }

    // Devices first: an unreachable robot or a missing sensor fails before the model loads.
    let clock = tacfilm::io::clock::run_clock();
    let mut sim_cfg = SimConfig {
        fail_at_step: a.sim_fail_at_step,
        ..SimConfig::default()
    };
    if let Some(spec) = &a.sim_inject_force {
        let (s, f) = spec
            .split_once(':')
            .ok_or_else(|| anyhow::anyhow!("--sim-inject-force STEP:NEWTONS"))?;
        sim_cfg.inject_force = Some((s.parse()?, f.parse()?));
    }
    let franka_opts = tacfilm::io::franka::FrankaOptions {
        recover_errors: a.recover_errors,
        gripper: !a.no_gripper,
        ..Default::default()
    };
    let (mut robot, world) = sources::robot(&a.robot, sim_cfg, &franka_opts, clock.clone())?;
    let mut teleop: Option<Box<dyn control::Teleop>> = None;
    if record {
        let gains = tacfilm::io::spacemouse::TeleopGains {
            translation: a.teleop_translation_gain,
            rotation: a.teleop_rotation_gain,
            ..Default::default()
        };
        teleop = Some(sources::teleop(&a.teleop, gains)?);
    }
    let ov = ConfigOverrides::default();
    // Recording needs no policy: the tiny config only sizes the sensors' inputs.
    let ck = if record {
        Checkpoint::random("tiny-tacfilm", 0)?
    } else {
        open_checkpoint(a.ckpt.as_ref(), a.random_weights.as_deref(), &ov)?
    };
    let cfg = ck.cfg.clone();
    let prompt_ids = ck.prompt_ids(&a.prompt)?;
    let ck_name = if record {
        "teleop".to_string()
    } else {
        a.ckpt.as_ref().map_or_else(
            || format!("random:{}", a.random_weights.clone().unwrap_or_default()),
            |p| p.display().to_string(),
        )
    };
    let hash = if record {
        String::new()
    } else {
        checkpoint_hash(&ck)
    };
    let cam_size = (cfg.towers[0].img_size as u32).max(64);
    let mut camera = sources::camera(&a.camera, false, &world, cam_size, &clock)?;
    let wrist_spec = a
        .wrist_camera
        .clone()
        .or_else(|| (cfg.num_images > 1).then(|| a.camera.clone()));
    let mut wrist = wrist_spec
        .map(|w| sources::camera(&w, true, &world, cam_size, &clock))
        .transpose()?;
    // Recording logs touch whatever the policy it feeds will use.
    let mut tactile = match &cfg.tactile {
        None if !record => None,
        _ => Some(sources::tactile(
            &a.tactile,
            &world,
            a.sim_tactile_stop_after,
            &clock,
        )?),
    };

    let device = match a.device.as_str() {
        "cpu" => DeviceChoice::Cpu,
        "gpu" => DeviceChoice::Gpu(a.gpu.options()?),
        other => anyhow::bail!("--device {other:?}: expected gpu or cpu"),
    };
    let is_demo = a.task == "demo";
    let (worker, describe) = if let Some(t) = &teleop {
        (None, t.describe())
    } else {
        let (w, d, _handle) = match spawn_worker(ck, device.clone(), true) {
            Ok(w) => w,
            Err(e) if is_demo && matches!(device, DeviceChoice::Gpu(_)) => {
                eprintln!("no GPU available ({e:#}); running the demo on the CPU");
                let ck = open_checkpoint(None, a.random_weights.as_deref(), &ov)?;
                spawn_worker(ck, DeviceChoice::Cpu, true)?
            }
            Err(e) => return Err(e),
        };
        eprintln!(
            "policy ready on {d}: warm-up step {:.1} s (compiles the kernels on a cold cache)",
            w.warmup_ms / 1e3
        );
        (Some(w), d)
    };
    let method = a.method.clone().unwrap_or_else(|| {
        if record {
            "teleop".into()
        } else {
            cfg.fusion.name()
        }
    });
    let meta = tacfilm::log::EpisodeMeta {
        task: a.task.clone(),
        method: method.clone(),
        prompt: a.prompt.clone(),
        checkpoint: ck_name,
        checkpoint_hash: hash,
        robot: robot.describe(),
        hz: a.hz,
        started_unix_ns: clock(),
        extra: [
            ("device".to_string(), describe.clone()),
            ("action_space".to_string(), a.action_space.clone()),
            (
                "safety_limits".to_string(),
                serde_json::to_string(&guard.limits)?,
            ),
            ("envelope_overrides".to_string(), guard.overrides.join("; ")),
        ]
        .into_iter()
        .collect(),
    };
    let mut log = tacfilm::log::EpisodeLog::create(&a.log, &meta)?;
    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        let _ = ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst));
    }
    let loop_cfg = LoopConfig {
        hz: a.hz,
        execute_steps: a.execute_steps.map(|n| n as usize),
        max_seconds: a.max_seconds,
        action_space,
        img_size: cfg.towers[0].img_size,
        tactile_size: cfg.tactile.as_ref().map(|t| t.img_size),
        frame_stride: cfg.frame_stride,
        proprio_dim: if cfg.proprio_bounds.is_some() {
            cfg.proprio_dim
        } else {
            0
        },
        num_images: cfg.num_images,
        prompt_ids,
    };
    let what = if record {
        "recording".to_string()
    } else {
        format!("running {}", cfg.fusion.name())
    };
    eprintln!(
        "{what} on {describe} at {} Hz for up to {} s; logging to {}",
        a.hz,
        a.max_seconds,
        a.log.display()
    );
    let devices = control::Devices {
        robot: robot.as_mut(),
        camera: camera.as_mut(),
        wrist: wrist
            .as_deref_mut()
            .map(|w| w as &mut dyn tacfilm::io::Camera),
        tactile: tactile
            .as_deref_mut()
            .map(|t| t as &mut dyn tacfilm::io::TactileSensor),
    };
    let clock_fn = clock.clone();
    let result = control::run_episode(
        &loop_cfg,
        devices,
        worker.as_ref(),
        teleop.as_deref_mut().map(|t| t as &mut dyn control::Teleop),
        &guard,
        &mut log,
        &move || clock_fn(),
        &interrupted,
    );
    // The arm is already stopped (run_episode guarantees it); now the label and the footer.
    let now = clock();
    let summary = match result {
        Ok(s) => s,
        Err(e) => {
            let _ = log.safety(
                now,
                &tacfilm::log::SafetyEvent {
                    step: 0,
                    kind: "stop".into(),
                    reason: format!("error: {e:#}"),
                },
            );
            let _ = log.finish();
            return Err(e);
        }
    };
    let label = match a.label.as_deref() {
        Some(l) => Some(l.to_string()),
        None if std::io::IsTerminal::is_terminal(&std::io::stdin()) => loop {
            // Asked until the answer is one of the three (or skipped): the episode has run, a
            // typo must not lose its label or leave its log unfinished.
            eprint!("outcome? [y] success  [d] direct success  [n] failure  (enter to skip): ");
            let mut line = String::new();
            if std::io::stdin().read_line(&mut line).unwrap_or(0) == 0 {
                break None;
            }
            match line.trim() {
                "" => break None,
                l @ ("y" | "d" | "n") => break Some(l.to_string()),
                other => eprintln!("{other:?} is not y, d or n"),
            }
        },
        None => None,
    };
    if let Some(l) = label {
        let (success, direct) = match l.as_str() {
            "y" => (true, false),
            "d" => (true, true),
            "n" => (false, false),
            other => anyhow::bail!("label {other:?}: expected y, d or n"),
        };
        log.label(
            clock(),
            &tacfilm::log::Label {
                success,
                direct,
                note: String::new(),
            },
        )?;
    }
    log.finish()?;
    let p = |x: &control::Percentiles| {
        format!(
            "p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
            x.p50, x.p99, x.max
        )
    };
    println!(
        "{} steps, {} chunks in {:.1} s; stopped: {}",
        summary.steps, summary.chunks, summary.seconds, summary.stop_reason
    );
    println!("  step period:        {}", p(&summary.period_ms));
    println!("  observe → command:  {}", p(&summary.obs_to_cmd_ms));
    println!("  inference / chunk:  {}", p(&summary.inference_ms));
    println!(
        "  safety: {} holds, {} clamps",
        summary.holds, summary.clamps
    );
    println!("log: {}", a.log.display());
    Ok(if summary.fault { 3 } else { 0 })
}

pub fn demo(args: DemoArgs) -> Result<i32> {
    let DemoArgs {
        seconds,
        log,
        device,
        gpu,
    } = args;
    // The demo's log is its own output: a rerun replaces it (`run` never overwrites).
    if log.exists() {
        std::fs::remove_file(&log)?;
    }
    // The demo is `run` with its defaults and the built-in small model: parsed from
    // the same flags, so a default changed in RunArgs changes here too.
    let m = <RunArgs as clap::Args>::augment_args(clap::Command::new("demo"))
        .try_get_matches_from([
            "demo",
            "--random-weights",
            "tiny-tacfilm",
            "--robot",
            "sim",
            "--task",
            "demo",
            "--label",
            "n",
        ])?;
    let args = RunArgs {
        log,
        max_seconds: seconds,
        device,
        gpu,
        ..<RunArgs as clap::FromArgMatches>::from_arg_matches(&m)?
    };
    run_loop(&args, false)
}
