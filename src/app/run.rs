//! `tacfilm run`, `record` and `demo`: the closed loop on a robot, teleoperated
//! demonstrations, and the built-in demo.

use super::open_checkpoint;
use super::{ActionSpaceArg, DeviceKind, Outcome};
use anyhow::Result;
use std::path::PathBuf;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::load::Checkpoint;

/// What drives the arm: a policy (`run`) or an operator (`record`).
pub enum Driver<'a> {
    Policy(&'a RunArgs),
    Teleop(&'a RecordArgs),
}

pub fn run(args: &RunArgs) -> Result<i32> {
    run_loop(&args.lp, Driver::Policy(args))
}

pub fn record(args: &RecordArgs) -> Result<i32> {
    run_loop(&args.lp, Driver::Teleop(args))
}

pub fn run_loop(a: &LoopArgs, driver: Driver<'_>) -> Result<i32> {
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;
    use tacfilm::control::touch::{self, TouchFeed, TouchMode};
    use tacfilm::control::{self, setup, ActionSpace, LoopConfig};
    use tacfilm::control::{spawn_worker, DeviceChoice};
    use tacfilm::io::sources;
    use tacfilm::load::checkpoint_hash;

    let record = matches!(driver, Driver::Teleop(_));
    let action_space = match a.action_space {
        ActionSpaceArg::EeDelta => ActionSpace::EeDelta,
        ActionSpaceArg::EeAbs => ActionSpace::EeAbs,
    };
    // Outputs before anything else: a log that exists (or a folder that cannot take it) fails
    // now, not after the model has loaded and the robot has connected.
    let mut session = match &driver {
        Driver::Teleop(r) => match (r.episodes, &r.out) {
            (Some(n), Some(dir)) => Some(super::session::Session::open(dir, n as usize, a)?),
            _ => None,
        },
        Driver::Policy(_) => None,
    };
    if session.is_none() {
        tacfilm::log::check_new_log_path(&a.log)?;
    }
    // --touch: a closed-loop ablation of a touch policy. The source's episodes are listed now,
    // before anything connects; each is read as its episode starts.
    let (touch, touch_files) = match &driver {
        Driver::Policy(p) => setup::touch_plan(&p.touch, p.touch_source.as_deref())?,
        Driver::Teleop(_) => (TouchMode::Own, Vec::new()),
    };
    if let Driver::Teleop(r) = &driver {
        setup::check_teleop_gains(r.teleop_translation_gain, r.teleop_rotation_gain)?;
    }
    // The limits are checked before anything connects or loads: a run that would not be
    // guarded never starts.
    let guard = setup::safety_guard(
        a.safety.as_deref(),
        a.max_force,
        a.stale_ms,
        a.hz,
        a.max_seconds,
        a.override_envelope,
    )?;
    for o in &guard.overrides {
        eprintln!("warning: safety limit beyond the arm's envelope (--override-envelope): {o}");
    }

    // Devices first: an unreachable robot or a missing sensor fails before the model loads.
    // A mujoco: arm takes the loop's seed, rate and lockstep flags in its spec; in lockstep the
    // run's clock is its simulated time.
    let robot_spec =
        tacfilm::io::mujoco::spec_with_loop_flags(&a.robot, a.seed, a.hz, a.lockstep, a.latency_ms);
    setup::check_lockstep(a.lockstep, &robot_spec)?;
    let clock = tacfilm::io::mujoco::clock_for(&robot_spec);
    let sim_cfg = setup::sim_config(
        a.sim_fail_at_step,
        a.sim_stall.as_deref(),
        a.sim_inject_force.as_deref(),
    )?;
    let franka_opts = tacfilm::io::franka::FrankaOptions {
        recover_errors: a.recover_errors,
        gripper: !a.no_gripper,
        realtime: !a.no_realtime,
        ..Default::default()
    };
    let (mut robot, world) = sources::robot(&robot_spec, sim_cfg, &franka_opts, clock.clone())?;
    let mut teleop: Option<Box<dyn control::Teleop>> = None;
    if let Driver::Teleop(r) = &driver {
        let gains = tacfilm::io::spacemouse::TeleopGains {
            translation: r.teleop_translation_gain,
            rotation: r.teleop_rotation_gain,
            ..Default::default()
        };
        teleop = Some(sources::teleop(&r.teleop, gains)?);
    }
    let ov = ConfigOverrides::default();
    // Recording needs no policy: the tiny config only sizes the sensors' inputs.
    let ck = match &driver {
        Driver::Teleop(_) => Checkpoint::random("tiny-tacfilm", 0)?,
        Driver::Policy(p) => open_checkpoint(p.ckpt.as_ref(), p.random_weights.as_deref(), &ov)?,
    };
    let cfg = ck.cfg.clone();
    anyhow::ensure!(
        touch == TouchMode::Own || cfg.tactile.is_some(),
        "--touch {}: the policy does not use touch (no tactile encoder); there is nothing to ablate",
        touch.name()
    );
    // The first source episode is read now, so a log that cannot give touch fails before the
    // model loads.
    let mut touch_source: Option<Arc<touch::TouchSource>> = match touch_files.first() {
        Some(f) => Some(Arc::new(touch::TouchSource::open(f, cfg.frame_stride)?)),
        None => None,
    };
    let prompt_ids = ck.prompt_ids(&a.prompt)?;
    let ck_name = match &driver {
        Driver::Teleop(_) => "teleop".to_string(),
        Driver::Policy(p) => p.ckpt.as_ref().map_or_else(
            || format!("random:{}", p.random_weights.clone().unwrap_or_default()),
            |c| c.display().to_string(),
        ),
    };
    let hash = if record {
        String::new()
    } else {
        checkpoint_hash(&ck)
    };
    let cam_size = (cfg.towers[0].img_size as u32).max(64);
    let perturb = a
        .perturb
        .as_deref()
        .map(tacfilm::open_loop::Perturbation::parse)
        .transpose()?;
    let mut camera = tacfilm::io::perturb::wrap(
        sources::camera(&a.camera, false, &world, cam_size, &clock)?,
        perturb,
    );
    let wrist_spec = a
        .wrist_camera
        .clone()
        .or_else(|| (cfg.num_images > 1).then(|| a.camera.clone()));
    let mut wrist = wrist_spec
        .map(|w| sources::camera(&w, true, &world, cam_size, &clock))
        .transpose()?
        .map(|w| tacfilm::io::perturb::wrap(w, perturb));
    // Recording logs touch whatever the policy it feeds will use.
    let bg_choice = tacfilm::io::digit_background::BackgroundChoice::parse(a.tactile_bg.as_deref());
    let (mut tactile, tactile_bg_source) = match &cfg.tactile {
        None if !record => (None, None),
        _ => {
            let (t, src) = sources::tactile(
                &a.tactile,
                &world,
                a.sim_tactile_stop_after,
                &clock,
                &bg_choice,
            )?;
            (Some(t), src)
        }
    };

    let (device, random_weights) = match &driver {
        Driver::Policy(p) => (
            match p.device {
                DeviceKind::Cpu => DeviceChoice::Cpu,
                DeviceKind::Gpu => DeviceChoice::Gpu(p.gpu.options()?),
            },
            p.random_weights.clone(),
        ),
        Driver::Teleop(_) => (DeviceChoice::Cpu, None),
    };
    let is_demo = a.task == "demo";
    let (worker, describe) = if let Some(t) = &teleop {
        (None, t.describe())
    } else {
        let (w, d, _handle) = match spawn_worker(ck, device.clone(), true) {
            Ok(w) => w,
            Err(e) if is_demo && matches!(device, DeviceChoice::Gpu(_)) => {
                eprintln!("no GPU available ({e:#}); running the demo on the CPU");
                let ck = open_checkpoint(None, random_weights.as_deref(), &ov)?;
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
    let mut meta = tacfilm::log::EpisodeMeta {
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
            (
                "action_space".to_string(),
                clap::ValueEnum::to_possible_value(&a.action_space)
                    .map_or_else(String::new, |v| v.get_name().to_string()),
            ),
            (
                "safety_limits".to_string(),
                serde_json::to_string(&guard.limits)?,
            ),
            ("envelope_overrides".to_string(), guard.overrides.join("; ")),
            (
                "realtime".to_string(),
                if !a.robot.starts_with("franka://") {
                    "not applicable".to_string()
                } else if a.no_realtime {
                    "off (--no-realtime)".to_string()
                } else {
                    "enforced".to_string()
                },
            ),
        ]
        .into_iter()
        .collect(),
    };
    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        let _ = ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst));
    }
    let mut loop_cfg = LoopConfig {
        hz: a.hz,
        execute_steps: match &driver {
            Driver::Policy(p) => p.execute_steps.map(|n| n as usize),
            Driver::Teleop(_) => None,
        },
        max_seconds: a.max_seconds,
        action_space,
        img_size: cfg.towers[0].img_size,
        center_crop: cfg.image_aug,
        tactile_encoder: cfg.tactile.clone(),
        frame_stride: cfg.frame_stride,
        proprio_dim: if cfg.proprio_bounds.is_some() {
            cfg.proprio_dim
        } else {
            0
        },
        num_images: cfg.num_images,
        prompt_ids,
        touch: match touch {
            TouchMode::Own => TouchFeed::Own,
            TouchMode::None => TouchFeed::None,
            // Set per episode below.
            TouchMode::Shuffled => TouchFeed::Own,
        },
    };
    let what = if record {
        "recording".to_string()
    } else {
        format!("running {}", cfg.fusion.name())
    };
    let mut keys = match &driver {
        Driver::Teleop(r) => super::session::Keys::new(r.session_keys.as_deref()),
        Driver::Policy(_) => super::session::Keys::new(None),
    };
    // The pose a session's scripted reset drives the simulated arm back to.
    let start_pose = robot.read()?.o_t_ee;
    let mut reports = Vec::new();
    let mut episode_k = 0usize;
    loop {
        if !record {
            meta.extra
                .insert("touch".to_string(), touch.name().to_string());
        }
        if touch == TouchMode::Shuffled {
            // Episode k takes its touch from file k mod count of the sorted list.
            let file = &touch_files[episode_k % touch_files.len()];
            if touch_source.as_ref().is_none_or(|s| &s.path != file) {
                touch_source = Some(Arc::new(touch::TouchSource::open(file, cfg.frame_stride)?));
            }
            let src = touch_source.clone().expect("opened above");
            meta.extra
                .insert("touch_source".to_string(), src.path.display().to_string());
            eprintln!(
                "touch: shuffled, from {} ({} steps)",
                src.path.display(),
                src.len()
            );
            loop_cfg.touch = TouchFeed::Shuffled(src);
        }
        episode_k += 1;
        let path = match &session {
            Some(s) => s.next_path(),
            None => a.log.clone(),
        };
        if let Some(s) = &session {
            eprintln!(
                "episode {} of {} ({} kept so far)",
                s.kept() + 1,
                s.target(),
                s.kept()
            );
        }
        meta.started_unix_ns = clock();
        // A simulated session's episodes are named by their scene unless --task names them.
        if a.task == "task" {
            if let Some(scene) = tacfilm::io::mujoco::episode_scene() {
                meta.task = scene;
            }
        }
        if robot_spec.starts_with("mujoco:") {
            meta.robot = robot.describe();
            // The scene, seed, hole and the peg's pose in the hand: what eval pairs the
            // trials by and regresses the policy's correction on.
            meta.extra.extend(tacfilm::io::mujoco::episode_metadata(
                tactile.is_some().then_some(a.tactile.as_str()),
            ));
        }
        // Which background the policy's tactile input is subtracted from, by content: a
        // replay or an audit can tell a bare-gel background from one taken with the object
        // in hand. (The simulated DIGIT's, whose background changes per episode, is above.)
        if let Some(t) = tactile.as_deref() {
            meta.extra
                .insert("tactile_sensor".to_string(), t.describe());
            if let Some(src) = &tactile_bg_source {
                meta.extra
                    .insert("tactile_background_source".to_string(), src.clone());
            }
            if let (Some(bg), false) = (t.background(), a.tactile.starts_with("mujoco")) {
                use sha2::Digest;
                meta.extra.insert(
                    "tactile_background_sha256".to_string(),
                    format!("{:x}", sha2::Sha256::digest(bg.as_raw())),
                );
            }
        }
        if let Some(p) = &a.perturb {
            meta.extra.insert("perturb".to_string(), p.clone());
        }
        let mut log = tacfilm::log::EpisodeLog::create(&path, &meta)?;
        interrupted.store(false, std::sync::atomic::Ordering::SeqCst);
        eprintln!(
            "{what} on {describe} at {} Hz for up to {} s; logging to {}",
            a.hz,
            a.max_seconds,
            path.display()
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
        // The simulator knows the outcome: inserted at once, after a search, or not.
        let sim_label = tacfilm::io::mujoco::episode_outcome()
            .and_then(|o| <Outcome as clap::ValueEnum>::from_str(o.label(), true).ok());
        let label = match a.label {
            Some(l) => Some(l),
            None if sim_label.is_some() => sim_label,
            None if keys.scripted() => keys.outcome(),
            None if std::io::IsTerminal::is_terminal(&std::io::stdin()) => {
                ask_outcome(&interrupted)
            }
            None => None,
        };
        if let Some(l) = label {
            log.label(clock(), &l.kind().to_label(""))?;
        }
        log.finish()?;
        if !a.json {
            print_summary(&summary, &path);
        }
        let Some(s) = session.as_mut() else {
            if a.json {
                let doc = serde_json::json!({
                    "log": path,
                    "label": label.map(Outcome::name),
                    "summary": summary,
                });
                println!("{}", serde_json::to_string_pretty(&doc)?);
            }
            return Ok(if summary.fault { 3 } else { 0 });
        };
        // The operator's verdict on the take, then the reset before the next one.
        let interactive = keys.scripted() || std::io::IsTerminal::is_terminal(&std::io::stdin());
        let choice = if interactive {
            keys.choice(&interrupted)
        } else {
            super::session::Choice::Keep
        };
        let kept = s.settle(&path, choice)?;
        reports.push(serde_json::json!({
            "log": kept.as_ref().unwrap_or(&path),
            "kept": matches!(choice, super::session::Choice::Keep | super::session::Choice::KeepAndStop),
            "choice": choice.name(),
            "label": label.map(Outcome::name),
            "summary": summary,
        }));
        if s.done() || choice == super::session::Choice::KeepAndStop {
            break;
        }
        if interrupted.load(std::sync::atomic::Ordering::SeqCst) {
            eprintln!(
                "session interrupted: {} episode(s) kept in {}",
                s.kept(),
                s.dir().display()
            );
            break;
        }
        let scripted_reset = a.robot == "sim";
        robot.resume()?;
        if scripted_reset {
            eprintln!("reset: driving the simulated arm back to its start pose");
            super::session::sim_reset(robot.as_mut(), &start_pose, a.hz, &interrupted)?;
        }
        if interactive && !keys.reset(scripted_reset, &interrupted) {
            break;
        }
    }
    let s = session.as_ref().expect("only sessions loop");
    eprintln!(
        "session: {} episode(s) kept in {} ({} in all)",
        s.kept(),
        s.dir().display(),
        s.total()
    );
    if a.json {
        let doc = serde_json::json!({"out": s.dir(), "episodes": reports});
        println!("{}", serde_json::to_string_pretty(&doc)?);
    }
    Ok(0)
}

fn print_summary(summary: &tacfilm::control::RunSummary, log: &std::path::Path) {
    let p = |x: &tacfilm::control::Percentiles| {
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
        "  safety: {} holds, {} clamps; {} missed deadline(s)",
        summary.holds, summary.clamps, summary.missed_deadlines
    );
    println!("log: {}", log.display());
}

pub fn demo(args: DemoArgs) -> Result<i32> {
    let DemoArgs {
        seconds,
        log,
        device,
        gpu,
        json,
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
    let mut args = <RunArgs as clap::FromArgMatches>::from_arg_matches(&m)?;
    args.lp.log = log;
    args.lp.max_seconds = seconds;
    args.lp.json = json;
    args.device = device;
    args.gpu = gpu;
    run(&args)
}

/// Asks for the outcome at the terminal until the answer is one of the outcomes or empty (the
/// episode has run: a typo must not lose its label). Ctrl-C at the prompt skips the label and
/// ends the program, with the log still finished.
fn ask_outcome(interrupted: &std::sync::atomic::AtomicBool) -> Option<Outcome> {
    loop {
        eprint!("outcome? [y] success  [d] direct  [n] fail  (enter to skip): ");
        let line = super::session::read_line(interrupted)?;
        if line.trim().is_empty() {
            return None;
        }
        match <Outcome as clap::ValueEnum>::from_str(line.trim(), true) {
            Ok(o) => return Some(o),
            Err(_) => eprintln!(
                "{:?} is not one of success (y), direct (d), fail (n)",
                line.trim()
            ),
        }
    }
}

/// What `run` and `record` share: the devices, the loop, the safety limits and the log.
#[derive(clap::Args, Clone)]
pub struct LoopArgs {
    /// Take flags from a TOML file; flags given on the command line override it.
    ///
    /// Its keys are this command's flags in snake case (`max_seconds = 30`,
    /// `robot = "franka://172.16.0.2"`, `no_realtime = true`); a key that is not one of them is
    /// an error. The checkpoint is not a flag: give it on the command line.
    #[arg(long, value_name = "FILE.toml")]
    pub config: Option<PathBuf>,
    /// The arm: franka://HOST[?fci=5|10], or sim (the built-in simulated arm).
    ///
    /// franka:// connects over FCI at once, so an unreachable host fails before anything loads;
    /// fci=5 is Panda/FER, fci=10 is FR3, and without it the version is negotiated.
    #[arg(long, default_value = "sim")]
    pub robot: String,
    /// Third-person camera: v4l2:/dev/videoN, replay:FILE.mcap or synthetic.
    ///
    /// synthetic draws the simulated arm's scene; replay: plays a recorded episode's frames.
    #[arg(long, default_value = "synthetic")]
    pub camera: String,
    /// Wrist camera, as --camera (default: none, or --camera's wrist view for two-view policies).
    ///
    /// Without it a policy that takes two views reads the --camera source a second time as
    /// its wrist view (synthetic and replay: sources have one), and a one-view policy gets none.
    #[arg(long)]
    pub wrist_camera: Option<String>,
    /// Tactile sensor: digit:SERIAL, v4l2:/dev/videoN, replay:FILE.mcap or synthetic.
    ///
    /// Opened only when the policy uses touch (always when recording).
    #[arg(long, default_value = "synthetic")]
    pub tactile: String,
    /// A DIGIT's no-contact background: FILE, or at-open (averaged when the sensor opens,
    /// whatever touches it then). Default: the one `tacfilm digit-background` stored for the
    /// serial, else at open with a warning.
    #[arg(long, value_name = "FILE|at-open")]
    pub tactile_bg: Option<String>,
    /// The language instruction given to the policy, and logged with the episode.
    #[arg(long, default_value = "insert the peg into the hole")]
    pub prompt: String,
    /// The episode log to write (.mcap); an existing file is an error, before anything connects.
    #[arg(long, default_value = "episode.mcap")]
    pub log: PathBuf,
    /// Control rate (Hz), 1 to 100.
    #[arg(long, value_parser = tacfilm::cli::float(0.1, 1000.0), default_value_t = 10.0)]
    pub hz: f64,
    /// Episode length limit (s), at most a day (86400 s).
    #[arg(long, value_parser = tacfilm::cli::float(0.1, 86400.0), default_value_t = 60.0)]
    pub max_seconds: f64,
    /// What an action means: deltas of the measured end-effector pose, or absolute poses.
    #[arg(long, value_enum, default_value = "ee_delta")]
    pub action_space: ActionSpaceArg,
    /// Safety limits from a TOML file (the --max-force and --stale-ms flags override it).
    ///
    /// Its keys are the fields of SafetyLimits, each optional: workspace_min and workspace_max
    /// (m, base frame), max_step_translation (m), max_step_rotation (rad), max_speed (m/s),
    /// max_force (N), stale_ms (ms). Default: the built-in limits (30 N, 250 ms, 0.1 m/s,
    /// 0.01 m and 0.05 rad per step).
    #[arg(long)]
    pub safety: Option<PathBuf>,
    /// Stop when the external force exceeds this (N; default: 30, or the --safety file's).
    #[arg(long, value_parser = tacfilm::cli::float(0.1, 1e4))]
    pub max_force: Option<f64>,
    /// Hold when a sensor's newest frame is older than this (ms; default: 250, or --safety's).
    #[arg(long, value_parser = tacfilm::cli::float(1.0, 60000.0))]
    pub stale_ms: Option<f64>,
    /// Accept safety limits beyond the arm's published envelope (written to the log).
    ///
    /// The envelope: force up to 100 N, speed up to 1.7 m/s and 2.5 rad/s, sensors at most 1 s
    /// stale. Each limit beyond it is written to the episode log.
    #[arg(long)]
    pub override_envelope: bool,
    /// (franka) Run the robot's automatic error recovery on connect.
    #[arg(long)]
    pub recover_errors: bool,
    /// (franka) No gripper is attached (or it is not to be used).
    #[arg(long)]
    pub no_gripper: bool,
    /// (franka) Run without realtime scheduling (the choice is written to the log).
    ///
    /// By default, as libfranka does, the control thread must get SCHED_FIFO on a realtime
    /// kernel; without one (a workstation, a simulator) give this.
    #[arg(long)]
    pub no_realtime: bool,
    /// The task's name, logged with the episode; `tacfilm eval` groups by it.
    #[arg(long, default_value = "task")]
    pub task: String,
    /// The method's name, logged with the episode; `tacfilm eval` groups by it.
    ///
    /// Default: the policy's fusion mode (film (pre_attn), concat (pooled), ...), or teleop when
    /// recording.
    #[arg(long)]
    pub method: Option<String>,
    /// The outcome, instead of asking at the terminal after the episode (y, d and n too).
    ///
    /// Default: asked when stdin is a terminal; otherwise the episode stays unlabelled (label it
    /// later with `tacfilm label`).
    #[arg(long, value_enum)]
    pub label: Option<Outcome>,
    /// Print the episode summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Simulator fault injection: STEP:NEWTONS adds a pressing force from that step on.
    #[arg(long, hide = true)]
    pub sim_inject_force: Option<String>,
    /// Simulator fault injection: the synthetic tactile sensor stops after N frames.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, 1_000_000_000), hide = true)]
    pub sim_tactile_stop_after: Option<u64>,
    /// Simulator fault injection: `N:MS`, the N-th command (from 0) takes MS ms (the step
    /// after it misses its deadline).
    #[arg(long, hide = true)]
    pub sim_stall: Option<String>,
    /// Simulator fault injection: the robot reports a reflex from this step on.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, 1_000_000_000), hide = true)]
    pub sim_fail_at_step: Option<u64>,
    /// (mujoco) The first episode's seed (the base's pose); each next episode adds one.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, u64::MAX))]
    pub seed: Option<u64>,
    /// (mujoco) Lockstep: each step advances the simulation one control period, the run's clock
    /// is simulated time, and the run is reproducible from its seed.
    #[arg(long)]
    pub lockstep: bool,
    /// (mujoco, lockstep) The policy's latency in simulated time (ms; default: as measured).
    #[arg(long, value_parser = tacfilm::cli::float(0.0, 60000.0), requires = "lockstep")]
    pub latency_ms: Option<f64>,
    /// A camera perturbation on the live frames: dim=F (F dimmer) or drop=F (a fraction F of
    /// the frames never arrive; the previous one stays the newest), F in [0, 1).
    #[arg(long, value_name = "dim=F|drop=F")]
    pub perturb: Option<String>,
}

#[derive(clap::Args, Clone)]
#[command(
    args_override_self = true,
    after_help = concat!(
        "Examples:\n",
        "  # A Franka with a USB camera and a DIGIT; the outcome given up front\n",
        "  tacfilm run ./my-ckpt --robot franka://172.16.0.2 --camera v4l2:/dev/video0 \\\n",
        "      --tactile digit:D20001 --task peg-1mm --label y\n",
        "  # The devices and limits of a lab's file, at most 30 s\n",
        "  tacfilm run ./my-ckpt --config lab.toml --max-seconds 30\n",
        "  # A dry run on the simulated arm, without a checkpoint\n",
        "  tacfilm run --random-weights tiny-tacfilm --device cpu --log dry-run.mcap\n",
    )
)]
pub struct RunArgs {
    /// Checkpoint directory or Hugging Face repo id org/name[@revision] (omit with --random-weights).
    ///
    /// A directory as published: config.json, safetensors shards, .pt heads,
    /// dataset_statistics.json, tacfilm.json. A repo id `org/name` or `org/name@revision`
    /// (a branch, tag or commit; default: main) is resolved offline from the local Hugging
    /// Face cache ($HF_HUB_CACHE, else $HF_HOME/hub, else $XDG_CACHE_HOME/huggingface/hub,
    /// else ~/.cache/huggingface/hub) and never downloaded; a path that exists wins over a
    /// repo id of the same spelling.
    pub ckpt: Option<PathBuf>,
    /// Seeded random weights instead: tiny-tacfilm, small-tacfilm or openvla-7b-sparsh.
    ///
    /// The loop runs as with a checkpoint, but the policy has no skill.
    #[arg(long)]
    pub random_weights: Option<String>,
    /// Actions of each chunk to execute before the next inference, 1 to 4096 (default: all).
    #[arg(long, value_parser = tacfilm::cli::int(1u32, 4096))]
    pub execute_steps: Option<u32>,
    /// What touch the policy is given: own (its sensor's), none or shuffled (an ablation).
    ///
    /// none: the sensor's background as both frames of every pair (no contact); shuffled: for
    /// the run's episode k, episode file (k mod count) of --touch-source's sorted list, its
    /// pair logged at step min(i, m−1) at control step i. The log still records the sensor's
    /// real frames, the guard judges them, and the episode's metadata names the touch given
    /// (`touch`, `touch_source`). Only for a policy that uses touch.
    #[arg(long, value_name = "own|none|shuffled", default_value = "own",
          value_parser = clap::builder::PossibleValuesParser::new(["own", "none", "shuffled"]))]
    pub touch: String,
    /// The episode log or folder of them whose touch --touch shuffled gives the policy.
    #[arg(long, value_name = "LOG_OR_DIR")]
    pub touch_source: Option<PathBuf>,
    /// Where the policy runs: gpu (wgpu, on the --adapter) or cpu (faer).
    #[arg(long, value_enum, default_value = "gpu")]
    pub device: DeviceKind,
    #[command(flatten)]
    pub gpu: super::DeviceArgs,
    #[command(flatten)]
    pub lp: LoopArgs,
}

#[derive(clap::Args, Clone)]
#[command(
    args_override_self = true,
    after_help = concat!(
        "Examples:\n",
        "  tacfilm record --teleop spacemouse --log demo-01.mcap\n",
        "  tacfilm record --config lab.toml --log demo-02.mcap --label success\n",
        "  # A dry run: a fixed motion on the simulated arm\n",
        "  tacfilm record --teleop scripted --max-seconds 5 --log dry-run.mcap --label n\n",
        "  # A session of 80 demonstrations in one folder (run again to add to it)\n",
        "  tacfilm record --episodes 80 --out demos/peg --task peg --prompt \"insert the peg\"\n",
    )
)]
pub struct RecordArgs {
    /// The operator's device: spacemouse, spacemouse:/dev/hidrawN or scripted.
    ///
    /// spacemouse finds a 3Dconnexion SpaceMouse by its USB vendor id; spacemouse:/dev/hidrawN
    /// opens that node; scripted plays a fixed motion on the built-in sim (for dry runs) and
    /// is the peg-insertion expert on a mujoco: robot.
    #[arg(long, visible_alias = "operator", default_value = "spacemouse")]
    pub teleop: String,
    /// Translation gain: metres per step at full deflection (m).
    #[arg(long, value_parser = tacfilm::cli::float(1e-6, 1.0), default_value_t = 0.01)]
    pub teleop_translation_gain: f64,
    /// Rotation gain: radians per step at full deflection (rad).
    #[arg(long, value_parser = tacfilm::cli::float(1e-6, 1.0), default_value_t = 0.04)]
    pub teleop_rotation_gain: f64,
    /// Record a session of N episodes into --out (instead of one episode into --log).
    ///
    /// Between episodes: the outcome (y/d/n), keep (Enter), discard (x) or re-record (r) the
    /// take, q to keep it and stop; then the reset phase (the simulated arm is driven back to
    /// its start pose; at a terminal, Enter starts the next episode). Without a terminal every
    /// take is kept, labelled with --label.
    #[arg(long, requires = "out", value_parser = tacfilm::cli::int(1u32, 100_000))]
    pub episodes: Option<u32>,
    /// The session folder: episode_000.mcap, episode_001.mcap, ... (created if missing; a
    /// folder that holds a session already is added to, numbering on).
    #[arg(long, requires = "episodes", value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// The session's answers as keys, in order (tests and dry runs): y/d/n/- outcome, then
    /// k/x/r/q for the take, then Enter (k) or q at an operator reset.
    #[arg(long, hide = true)]
    pub session_keys: Option<String>,
    #[command(flatten)]
    pub lp: LoopArgs,
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm demo --device cpu\n",
    "  tacfilm demo --seconds 30 --log demo.mcap --json\n",
))]
pub struct DemoArgs {
    /// How long the demo runs (s).
    #[arg(long, value_parser = tacfilm::cli::float(0.1, 86400.0), default_value_t = 10.0)]
    pub seconds: f64,
    /// The episode log to write (.mcap); a rerun replaces it.
    #[arg(long, default_value = "tacfilm-demo.mcap")]
    pub log: PathBuf,
    /// Where the policy runs (gpu falls back to cpu when no adapter is found).
    #[arg(long, value_enum, default_value = "gpu")]
    pub device: DeviceKind,
    #[command(flatten)]
    pub gpu: super::DeviceArgs,
    /// Print the episode summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}
