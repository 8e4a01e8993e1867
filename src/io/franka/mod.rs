//! A Franka arm (FR3 over FCI v10, Panda/FER over FCI v5) through `franka-rs`, the pure-Rust
//! FCI client.
//!
//! The policy produces end-effector targets at its own low rate; the FCI wants a command every
//! millisecond. `franka-rs`'s Cartesian target control runs that 1 kHz loop on a thread of its
//! own and turns each new target into a smooth, limit-respecting motion, so [`FrankaRobot`]
//! only publishes targets into it. The loop is started on the first command rather than at
//! connect, so that connecting (and reading) never moves or stiffens the arm.
//!
//! Every failure is reported as one line that names the robot (`franka://HOST: ...`), and no
//! call waits on the network without a bound: `franka-rs` blocks indefinitely on a command
//! reply, so connect, setup and stop run on helper threads with deadlines.

use super::{Pose, Robot, RobotState};
use ::franka::{
    Backend, CartesianTargetControl, FciVersion, FrankaError, Gripper, ImpedanceOptions,
    JointTargetControlOptions, OtgLimits, RealtimeConfig, RobotMode, RobotOptions,
    TargetControlOptions, VersionPolicy,
};
use anyhow::{anyhow, bail, Result};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What turns the target stream into commands on the 1 kHz loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ControlBackend {
    /// A pose stream (joint positions for [`FrankaRobot::move_to_joints`]) tracked by the
    /// robot's own impedance controller: libfranka's usual way, and what the FCI simulator
    /// tracks.
    RobotController,
    /// Joint torques from `franka-rs`'s impedance law. It anchors on the model's pose of the
    /// end effector, so it assumes `O_T_EE` is that frame (true on a robot; franka-sim reports
    /// link7, 0.107 m short of the flange, and its torque interface does not hold the arm).
    Impedance,
}

#[derive(Clone, Debug)]
pub struct FrankaOptions {
    /// Bound on reaching the robot: name resolution, TCP connect and the FCI handshake.
    pub connect_timeout: Duration,
    /// Bound on the setup commands after the handshake (collision thresholds, error recovery,
    /// gripper connect). Recovery on a real arm takes a few seconds.
    pub setup_timeout: Duration,
    /// Run automatic error recovery at connect, and before starting motion if the arm is in a
    /// reflex; without it a reflex left over from an earlier run makes the first command fail.
    pub recover_errors: bool,
    /// Connect to the Franka Hand on port 1338 (width in [`RobotState`], `command`'s gripper).
    pub gripper: bool,
    /// Demand a realtime kernel and `SCHED_FIFO` (`RealtimeConfig::Enforce`). Off, the loop
    /// still runs at 1 kHz but a loaded machine can drop cycles.
    pub realtime: bool,
    /// Collision thresholds (upper = lower, acceleration = nominal phase), Nm per joint.
    pub collision_torque: [f64; 7],
    /// Collision thresholds on the Cartesian wrench `[F; τ]`, N and Nm.
    pub collision_force: [f64; 6],
    pub backend: ControlBackend,
    /// Translational speed budget of the motion generator (norm, m/s).
    pub max_velocity: f64,
    /// Rotational speed budget of the motion generator (norm, rad/s).
    pub max_angular_velocity: f64,
    /// The loop ends (an error) when the measured pose strays this far (m) from where the
    /// motion started: a guard against a runaway target stream.
    pub max_deviation: f64,
    /// The same guard on orientation (rad).
    pub max_angular_deviation: f64,
    /// A read or command fails when no new robot state arrived for this long (the arm sends
    /// one every millisecond).
    pub state_timeout: Duration,
    /// Bound on `stop` settling the motion before it preempts it with a StopMove.
    pub stop_timeout: Duration,
    /// Finger speed (m/s) and grasp force (N) of the hand.
    pub gripper_speed: f64,
    pub gripper_force: f64,
}

impl Default for FrankaOptions {
    fn default() -> Self {
        FrankaOptions {
            connect_timeout: Duration::from_secs(3),
            setup_timeout: Duration::from_secs(10),
            recover_errors: true,
            gripper: true,
            realtime: false,
            // libfranka's examples (generate_*_motion.cpp).
            collision_torque: [20.0; 7],
            collision_force: [20.0; 6],
            backend: ControlBackend::RobotController,
            // franka-rs's defaults: well below where an FER's ready pose trips the joint-space
            // continuity check or the collision threshold.
            max_velocity: 0.3,
            max_angular_velocity: 0.5,
            max_deviation: 0.30,
            max_angular_deviation: 0.5,
            state_timeout: Duration::from_millis(500),
            stop_timeout: Duration::from_secs(3),
            gripper_speed: 0.1,
            gripper_force: 20.0,
        }
    }
}

/// The translational budget the motion generator runs under, as norms.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotionLimits {
    /// m/s.
    pub velocity: f64,
    /// m/s².
    pub acceleration: f64,
    /// m/s³.
    pub jerk: f64,
}

impl MotionLimits {
    /// The worst-case per-axis acceleration: the generator gets the norm budget divided by √3
    /// per axis, so a motion along one axis decelerates at no more than this.
    pub fn per_axis_acceleration(&self) -> f64 {
        self.acceleration / 3f64.sqrt()
    }

    /// The farthest the generator can carry the arm past a point it is asked to stop at when
    /// moving at `speed` (m/s): jerk-limited braking, the acceleration ramp (a/j) at full speed
    /// then v²/2a at the per-axis limit. What a tracking bound derived from the controller adds
    /// to the distance a target was away.
    pub fn stopping_distance(&self, speed: f64) -> f64 {
        let a = self.per_axis_acceleration();
        let j = self.jerk / 3f64.sqrt();
        speed * (a / j) + speed * speed / (2.0 * a)
    }
}

impl FrankaOptions {
    /// What [`FrankaOptions::max_velocity`] and franka-rs's acceleration and jerk budget give
    /// the Cartesian motion generator.
    fn translational_limits(&self) -> OtgLimits {
        OtgLimits {
            max_velocity: self.max_velocity,
            ..TargetControlOptions::default().limits
        }
    }

    /// [`FrankaOptions::translational_limits`] as plain numbers, for bounds derived from them.
    pub fn motion_limits(&self) -> MotionLimits {
        let l = self.translational_limits();
        MotionLimits {
            velocity: l.max_velocity,
            acceleration: l.max_acceleration,
            jerk: l.max_jerk,
        }
    }
}

/// `franka://HOST[:PORT][?fci=5|10]` taken apart.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrankaUrl {
    /// The address handed to `franka-rs`: `HOST` or `HOST:PORT`.
    pub address: String,
    pub fci: Option<FciVersion>,
}

impl FrankaUrl {
    pub fn parse(url: &str) -> Result<FrankaUrl> {
        let rest = url
            .strip_prefix("franka://")
            .ok_or_else(|| anyhow!("{url}: expected franka://HOST[?fci=5|10]"))?;
        let (address, query) = match rest.split_once('?') {
            Some((a, q)) => (a, Some(q)),
            None => (rest, None),
        };
        let address = address.trim_end_matches('/');
        if address.is_empty() || address.contains('/') || address.chars().any(char::is_whitespace) {
            bail!("{url}: expected franka://HOST[?fci=5|10]");
        }
        let mut fci = None;
        for kv in query
            .into_iter()
            .flat_map(|q| q.split('&'))
            .filter(|kv| !kv.is_empty())
        {
            fci = Some(match kv {
                "fci=10" => FciVersion::V10,
                "fci=5" => FciVersion::V5,
                _ => bail!("{url}: unknown parameter {kv:?} (expected fci=5 for Panda/FER or fci=10 for FR3)"),
            });
        }
        Ok(FrankaUrl {
            address: address.to_string(),
            fci,
        })
    }
}

pub struct FrankaRobot {
    label: String,
    robot: Arc<::franka::Robot>,
    opts: FrankaOptions,
    control: Option<CartesianTargetControl>,
    gripper: Option<GripperLink>,
    /// The robot clock of the newest state seen, and when it was seen.
    last_state: Option<(::franka::Duration, Instant)>,
    /// The last gripper command, for `hold`.
    gripper_cmd: f64,
    stopped: bool,
    /// Set once the session is unusable (connection lost); every later call reports it.
    dead: Option<String>,
    /// The last error a motion ended with, including one `stop` collected.
    last_error: Option<String>,
}

/// Runs `f` on a helper thread and gives up waiting after `timeout`; the thread is left to
/// finish on its own, dropping what it returns.
fn bounded<T: Send + 'static>(
    timeout: Duration,
    f: impl FnOnce() -> T + Send + 'static,
) -> Option<T> {
    let (tx, rx) = mpsc::sync_channel(1);
    std::thread::Builder::new()
        .name("franka-call".into())
        .spawn(move || {
            let _ = tx.send(f());
        })
        .ok()?;
    rx.recv_timeout(timeout).ok()
}

/// A `franka-rs` error as one line, without libfranka's prefixes.
fn franka_text(e: &FrankaError) -> String {
    one_line(&e.to_string())
}

fn one_line(s: &str) -> String {
    let parts: Vec<&str> = s
        .lines()
        .map(|l| l.trim())
        .filter(|l| !l.is_empty())
        .map(|l| {
            l.strip_prefix("libfranka: ")
                .or_else(|| l.strip_prefix("libfranka "))
                .unwrap_or(l)
        })
        .collect();
    parts.join("; ")
}

fn secs(d: Duration) -> String {
    format!("{:.1} s", d.as_secs_f64())
}

fn version_name(v: FciVersion) -> &'static str {
    match v {
        FciVersion::V10 => "FR3, FCI v10",
        FciVersion::V5 => "Panda/FER, FCI v5",
    }
}

fn connect_error(e: &FrankaError, fci: Option<FciVersion>) -> String {
    match e {
        FrankaError::Network(m) if m.contains("refused") => {
            "cannot connect (connection refused; is FCI enabled in Desk?)".into()
        }
        FrankaError::Network(m) if m.to_lowercase().contains("timeout") => {
            "cannot connect (timed out)".into()
        }
        FrankaError::Network(m) => format!("cannot connect ({})", one_line(m)),
        FrankaError::IncompatibleVersion {
            server_version,
            library_version,
        } => {
            let hint = match (fci, *server_version) {
                (Some(_), 5) => "; use ?fci=5 or leave fci out",
                (Some(_), 10) => "; use ?fci=10 or leave fci out",
                _ => "",
            };
            format!("handshake failed (the robot speaks FCI v{server_version}, this client v{library_version}{hint})")
        }
        FrankaError::Protocol(m) => format!("handshake failed ({})", one_line(m)),
        other => format!("cannot connect ({})", franka_text(other)),
    }
}

pub fn connect(url: &str, opts: &FrankaOptions) -> Result<FrankaRobot> {
    let target = FrankaUrl::parse(url)?;
    let label = format!("franka://{}", target.address);
    let realtime = if opts.realtime {
        RealtimeConfig::Enforce
    } else {
        RealtimeConfig::Ignore
    };
    let policy = target.fci.map_or(VersionPolicy::Auto, VersionPolicy::Exact);
    let robot = {
        let address = target.address.clone();
        let options = RobotOptions::new(realtime).with_version(policy);
        bounded(opts.connect_timeout, move || {
            ::franka::Robot::with_options(&address, options)
        })
        .ok_or_else(|| {
            anyhow!(
                "{label}: cannot connect (no answer within {})",
                secs(opts.connect_timeout)
            )
        })?
        .map_err(|e| anyhow!("{label}: {}", connect_error(&e, target.fci)))?
    };
    let robot = Arc::new(robot);

    let setup = {
        let (robot, o, address) = (robot.clone(), opts.clone(), target.address.clone());
        bounded(
            opts.setup_timeout,
            move || -> Result<Option<Gripper>, String> {
                // A state first: a handshake alone does not prove the state stream reaches us
                // (a firewall dropping UDP shows up here, not at connect).
                let state = robot
                    .read_once()
                    .map_err(|e| format!("no robot state ({})", franka_text(&e)))?;
                if o.recover_errors && state.robot_mode == RobotMode::Reflex {
                    robot
                        .automatic_error_recovery()
                        .map_err(|e| format!("error recovery failed ({})", franka_text(&e)))?;
                }
                let (t, f) = (o.collision_torque, o.collision_force);
                // FCI v5 takes all eight arrays; FCI v10 the same call.
                robot
                    .set_collision_behavior(t, t, t, t, f, f, f, f)
                    .map_err(|e| {
                        format!("cannot set collision thresholds ({})", franka_text(&e))
                    })?;
                if !o.gripper {
                    return Ok(None);
                }
                // The hand listens on its own port (1338) of the same host.
                let host = match address.rsplit_once(':') {
                    Some((h, p)) if !h.contains(':') && p.parse::<u16>().is_ok() => h.to_string(),
                    _ => address.clone(),
                };
                Gripper::new(&host)
                    .map(Some)
                    .map_err(|e| format!("cannot connect to the gripper ({})", franka_text(&e)))
            },
        )
    };
    let gripper = match setup {
        None => bail!(
            "{label}: setup did not finish within {}",
            secs(opts.setup_timeout)
        ),
        Some(Err(e)) => bail!("{label}: {e}"),
        Some(Ok(g)) => g,
    };
    let gripper = match gripper {
        Some(g) => Some(
            GripperLink::start(g, opts.gripper_speed, opts.gripper_force)
                .map_err(|e| anyhow!("{label}: {e}"))?,
        ),
        None => None,
    };
    Ok(FrankaRobot {
        label,
        robot,
        opts: opts.clone(),
        control: None,
        gripper,
        last_state: None,
        gripper_cmd: 0.0,
        stopped: false,
        dead: None,
        last_error: None,
    })
}

impl FrankaRobot {
    /// The FCI version the connection negotiated.
    pub fn fci_version(&self) -> FciVersion {
        self.robot.fci_version()
    }

    /// Whether the 1 kHz target loop is running (after a command, before `stop` or an error).
    pub fn is_moving(&self) -> bool {
        self.control.as_ref().is_some_and(|c| c.is_running())
    }

    /// Why the last motion ended abnormally, if it did (a reflex, a lost connection, the
    /// deviation guard), including an error `stop` collected and did not return.
    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }

    /// Allows commands again after `stop`, recovering from a reflex first when
    /// `recover_errors` is set. The next command starts a new motion from the current pose.
    pub fn resume(&mut self) -> Result<()> {
        self.check_dead()?;
        self.stop()?;
        if self.opts.recover_errors {
            self.recover()?;
        }
        self.stopped = false;
        Ok(())
    }

    /// Moves the arm to joint configuration `q` (rad) at `speed` (a fraction of the joint
    /// velocity/acceleration limits, 0.05..=1) and returns once it is there (within 5 mrad,
    /// at rest) or fails after `timeout`. For resets between episodes: it ends a running
    /// Cartesian motion first, and the next command starts a new one from the new pose.
    pub fn move_to_joints(&mut self, q: [f64; 7], speed: f64, timeout: Duration) -> Result<()> {
        self.check_dead()?;
        if !q.iter().all(|v| v.is_finite()) {
            bail!("{}: joint target is not finite", self.label);
        }
        let was_stopped = self.stopped;
        self.stop()?;
        self.stopped = was_stopped;
        self.check_dead()?;
        if self.opts.recover_errors {
            let robot = self.robot.clone();
            let reflex = bounded(
                self.opts.state_timeout.max(Duration::from_secs(1)),
                move || robot.read_once(),
            )
            .and_then(|r| r.ok())
            .is_some_and(|s| s.robot_mode == RobotMode::Reflex);
            if reflex {
                self.recover()?;
            }
        }
        let start = self.fresh_state()?.q;
        let span = (0..7).map(|i| (q[i] - start[i]).abs()).fold(0.0, f64::max);
        let version = self.robot.fci_version();
        let backend = match self.opts.backend {
            ControlBackend::RobotController => Backend::RobotController,
            ControlBackend::Impedance => Backend::Impedance(ImpedanceOptions::joint()),
        };
        let options = JointTargetControlOptions::default()
            .with_backend(backend)
            .with_limits(JointTargetControlOptions::scaled_limits(
                version,
                speed.clamp(0.05, 1.0),
            ))
            // The guard is on the distance from the start; this move goes `span` on purpose.
            .with_max_deviation(span + 0.2);
        let robot = self.robot.clone();
        let control = match bounded(self.opts.setup_timeout, move || {
            robot.start_joint_target_control(options)
        }) {
            None => bail!(
                "{}: joint motion did not start within {}",
                self.label,
                secs(self.opts.setup_timeout)
            ),
            Some(Err(e)) => {
                let t = self.note(&e);
                bail!("{}: cannot start joint motion ({t})", self.label)
            }
            Some(Ok(c)) => c,
        };
        if let Err(e) = control.set_joints(q) {
            let t = self.note(&e);
            let _ = bounded(self.opts.stop_timeout, move || control.stop());
            bail!("{}: joint target rejected ({t})", self.label);
        }
        let deadline = Instant::now() + timeout;
        let mut arrived = false;
        let mut worst = (0, 0.0);
        while control.is_running() && Instant::now() < deadline {
            let s = control.state();
            worst = (0..7)
                .map(|i| (i, (s.q[i] - q[i]).abs()))
                .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
            let moving = s.dq.iter().map(|v| v.abs()).fold(0.0, f64::max);
            if worst.1 < 5e-3 && moving < 1e-2 {
                arrived = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let ended = bounded(self.opts.stop_timeout, move || control.stop());
        self.last_state = None;
        match ended {
            None => bail!(
                "{}: joint motion did not finish within {}",
                self.label,
                secs(self.opts.stop_timeout)
            ),
            Some(Err(e)) => {
                let t = self.note(&e);
                self.last_error = Some(t.clone());
                bail!("{}: joint motion failed ({t})", self.label)
            }
            Some(Ok(())) if !arrived => bail!(
                "{}: joint motion did not arrive within {} (joint {} {:.3} rad off)",
                self.label,
                secs(timeout),
                worst.0 + 1,
                worst.1
            ),
            Some(Ok(())) => Ok(()),
        }
    }

    fn check_dead(&self) -> Result<()> {
        match &self.dead {
            Some(e) => bail!("{}: {e}", self.label),
            None => Ok(()),
        }
    }

    /// Marks the session unusable when `e` says the connection is gone.
    fn note(&mut self, e: &FrankaError) -> String {
        let text = franka_text(e);
        let lost = matches!(e, FrankaError::Network(_))
            || text.contains("server closed connection")
            || text.contains("UDP receive")
            || text.contains("TCP ");
        let text = if lost {
            format!("connection lost ({text})")
        } else {
            text
        };
        if lost {
            self.dead = Some(text.clone());
        }
        text
    }

    fn recover(&mut self) -> Result<()> {
        let robot = self.robot.clone();
        match bounded(self.opts.setup_timeout, move || {
            robot.automatic_error_recovery()
        }) {
            None => bail!(
                "{}: error recovery did not finish within {}",
                self.label,
                secs(self.opts.setup_timeout)
            ),
            Some(Err(e)) => {
                let t = self.note(&e);
                bail!("{}: error recovery failed ({t})", self.label)
            }
            Some(Ok(())) => Ok(()),
        }
    }

    /// The loop's result once it has ended on its own, as the error to report.
    fn collect_ended(&mut self) -> Option<String> {
        if self.control.as_ref().is_some_and(|c| !c.is_running()) {
            let control = self.control.take().unwrap();
            let text = match control.stop() {
                Ok(()) => "motion ended".to_string(),
                Err(e) => {
                    let t = self.note(&e);
                    if t.contains("reflex") {
                        format!("motion aborted ({t})")
                    } else {
                        t
                    }
                }
            };
            self.last_error = Some(text.clone());
            return Some(text);
        }
        None
    }

    fn target_options(&self) -> TargetControlOptions {
        let o = &self.opts;
        let mut t = TargetControlOptions::default();
        let backend = match o.backend {
            ControlBackend::Impedance => t.backend,
            ControlBackend::RobotController => Backend::RobotController,
        };
        let limits = o.translational_limits();
        let rotation = OtgLimits {
            max_velocity: o.max_angular_velocity,
            ..t.rotation_limits
        };
        t = t
            .with_backend(backend)
            .with_limits(limits)
            .with_rotation_limits(rotation)
            .with_max_deviation(o.max_deviation)
            .with_max_angular_deviation(o.max_angular_deviation);
        t
    }

    fn ensure_control(&mut self) -> Result<()> {
        if let Some(e) = self.collect_ended() {
            bail!("{}: {e}", self.label);
        }
        if self.control.is_some() {
            return Ok(());
        }
        let mut recovered = false;
        loop {
            let robot = self.robot.clone();
            let options = self.target_options();
            // The start returns after the loop's first cycle; bounded in case the robot never
            // answers the Move.
            match bounded(self.opts.setup_timeout, move || {
                robot.start_cartesian_target_control(options)
            }) {
                None => {
                    let t = format!(
                        "motion did not start within {}",
                        secs(self.opts.setup_timeout)
                    );
                    self.dead = Some(t.clone());
                    bail!("{}: {t}", self.label);
                }
                Some(Ok(c)) => {
                    self.control = Some(c);
                    self.last_state = None;
                    return Ok(());
                }
                Some(Err(e)) => {
                    let t = self.note(&e);
                    if self.opts.recover_errors && !recovered && self.dead.is_none() {
                        // A reflex left from before refuses the Move; clear it once and retry.
                        let in_reflex = self
                            .robot
                            .read_once()
                            .map(|s| s.robot_mode == RobotMode::Reflex)
                            .unwrap_or(false);
                        if in_reflex {
                            recovered = true;
                            self.recover()?;
                            continue;
                        }
                    }
                    self.last_error = Some(t.clone());
                    bail!("{}: cannot start motion ({t})", self.label);
                }
            }
        }
    }

    /// Records that `s` was seen and fails when the robot clock has not moved for
    /// `state_timeout`: the arm sends a state every millisecond, so a still clock means the
    /// stream is gone even while the loop has not noticed yet.
    fn check_fresh(&mut self, s: &::franka::RobotState) -> Result<()> {
        let now = Instant::now();
        match self.last_state {
            Some((t, at)) if t == s.time => {
                if now.duration_since(at) > self.opts.state_timeout {
                    bail!(
                        "{}: no robot state for {} ms (connection lost?)",
                        self.label,
                        now.duration_since(at).as_millis()
                    );
                }
            }
            _ => self.last_state = Some((s.time, now)),
        }
        Ok(())
    }

    /// A state newer than the last one returned, from the running loop or the idle stream.
    fn fresh_state(&mut self) -> Result<::franka::RobotState> {
        self.check_dead()?;
        if let Some(e) = self.collect_ended() {
            bail!("{}: {e}", self.label);
        }
        if let Some(control) = &self.control {
            let deadline = Instant::now() + self.opts.state_timeout;
            loop {
                let s = control.state();
                if self.last_state.map(|(t, _)| t) != Some(s.time) {
                    self.last_state = Some((s.time, Instant::now()));
                    return Ok(s);
                }
                if !control.is_running() {
                    let e = self.collect_ended().unwrap_or_default();
                    bail!("{}: {e}", self.label);
                }
                if Instant::now() >= deadline {
                    let waited = self
                        .last_state
                        .map_or(0, |(_, at)| at.elapsed().as_millis());
                    bail!(
                        "{}: no robot state for {waited} ms (connection lost?)",
                        self.label
                    );
                }
                std::thread::sleep(Duration::from_micros(500));
            }
        }
        // Idle: the socket's own timeout (1 s) bounds this; the read drains stale datagrams.
        match self.robot.read_once() {
            Ok(s) => {
                self.last_state = Some((s.time, Instant::now()));
                Ok(s)
            }
            Err(e) => {
                let t = self.note(&e);
                bail!("{}: {t}", self.label)
            }
        }
    }

    fn convert(&self, s: &::franka::RobotState) -> RobotState {
        RobotState {
            q: s.q,
            dq: s.dq,
            o_t_ee: s.O_T_EE,
            o_f_ext_hat_k: s.O_F_ext_hat_K,
            gripper_width: self.gripper.as_ref().map_or(0.0, |g| g.width()),
            gripper_closed: self
                .gripper
                .as_ref()
                .and_then(|g| g.closed)
                .unwrap_or(false),
        }
    }
}

impl Robot for FrankaRobot {
    fn resume(&mut self) -> Result<()> {
        FrankaRobot::resume(self)
    }

    fn describe(&self) -> String {
        let backend = match self.opts.backend {
            ControlBackend::Impedance => "impedance",
            ControlBackend::RobotController => "robot controller",
        };
        format!(
            "{} ({}, server version {}, {backend} backend, {})",
            self.label,
            version_name(self.robot.fci_version()),
            self.robot.server_version(),
            if self.gripper.is_some() {
                "Franka Hand"
            } else {
                "no gripper"
            }
        )
    }

    fn read(&mut self) -> Result<RobotState> {
        let s = self.fresh_state()?;
        Ok(self.convert(&s))
    }

    fn command(&mut self, target: &Pose, gripper: f64) -> Result<()> {
        self.check_dead()?;
        if self.stopped {
            bail!("{}: stopped (call resume to move again)", self.label);
        }
        if !target.iter().all(|v| v.is_finite()) {
            bail!("{}: target pose is not finite", self.label);
        }
        self.ensure_control()?;
        let s = self.control.as_ref().unwrap().state();
        self.check_fresh(&s)?;
        let sent = self.control.as_ref().unwrap().set_pose(target);
        if let Err(e) = sent {
            if let Some(ended) = self.collect_ended() {
                bail!("{}: {ended}", self.label);
            }
            let t = self.note(&e);
            bail!("{}: target rejected ({t})", self.label);
        }
        self.gripper_cmd = gripper.clamp(0.0, 1.0);
        if let Some(g) = &mut self.gripper {
            g.command(self.gripper_cmd)
                .map_err(|e| anyhow!("{}: {e}", self.label))?;
        }
        Ok(())
    }

    fn hold(&mut self) -> Result<()> {
        let s = self.fresh_state()?;
        self.command(&s.O_T_EE, self.gripper_cmd)
    }

    fn stop(&mut self) -> Result<()> {
        self.stopped = true;
        let Some(control) = self.control.take() else {
            return Ok(());
        };
        if control.is_running() {
            // Settle where the arm is, not on a target the policy set further on.
            let _ = control.set_pose(&control.state().O_T_EE);
        }
        match bounded(self.opts.stop_timeout, move || control.stop()) {
            Some(Ok(())) => Ok(()),
            Some(Err(e)) => {
                // The motion has ended either way, which is what stop promises; why it ended
                // badly stays readable.
                let t = self.note(&e);
                self.last_error = Some(t);
                Ok(())
            }
            None => {
                // Still settling (or the loop is stuck on the network): preempt the motion.
                if self.dead.is_some() {
                    return Ok(());
                }
                let robot = self.robot.clone();
                match bounded(self.opts.stop_timeout, move || robot.stop()) {
                    Some(Ok(())) => Ok(()),
                    Some(Err(e)) => {
                        let t = self.note(&e);
                        if self.dead.is_some() {
                            return Ok(());
                        }
                        bail!("{}: cannot stop the motion ({t})", self.label)
                    }
                    None => bail!(
                        "{}: the robot did not answer StopMove within {}",
                        self.label,
                        secs(self.opts.stop_timeout)
                    ),
                }
            }
        }
    }
}

impl Drop for FrankaRobot {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

mod gripper;

use gripper::GripperLink;

#[cfg(test)]
mod tests;
