//! The MuJoCo peg-in-hole simulator (`--robot mujoco:SCENE`, `--camera mujoco:NAME`,
//! `--tactile mujoco`): the FR3 model with a peg in a compliant grasp, a base with a hole, two
//! cameras and a DIGIT, all from one simulated state.
//!
//! The physics and the rendering run in a Python process (`sim/mujoco/server.py`, PyPI's
//! `mujoco` in its own venv, installed by `tools/mujoco-sim.sh`) that this module starts and
//! speaks to over its stdin/stdout: one JSON line per request, one JSON line per reply followed
//! by the raw RGB bytes of the images it carries. A server that dies is a one-line error on the
//! next call and the arm counts as stopped.
//!
//! Spec: `mujoco:SCENE[,SCENE...][?seed=N&lockstep=1&latency_ms=MS&hz=HZ&jitter_mm=F&inhand_mm=F&inhand_deg=G]`.
//! SCENE is `round-2mm`, `round-1mm`, `round-0.5mm`, `square-2mm`, `square-1mm` or
//! `square-0.5mm` (peg shape and diametral clearance); with several, episode k runs scene k mod
//! n. Episode k of a run uses seed `seed + k` for the base's pose (a few mm and degrees about its
//! nominal pose) and, with `inhand_mm`/`inhand_deg`, for the peg's pose in the grasp: an offset
//! of up to ± F mm along the fingers' plane and along the approach axis and a rotation of up to
//! ± G degrees about the pads' normal, which the cameras cannot resolve and the DIGIT's image
//! against its bare-gel background shows (what touch is for in this task).
//!
//! Time: in real time (the default) the simulation catches up with the run's clock whenever
//! the arm is read. In lockstep each command or hold advances it by exactly one control period
//! and the run's clock is the simulation's ([`lockstep_clock`]), so a run is a function of its
//! seed and its commands; the control loop then accounts for the policy's latency in simulated
//! time (see `control::lockstep`).

use super::{
    matmul3, pose_from, pose_rotation, pose_translation, rpy_matrix, Camera, Clock, Frame,
    Lockstep, Pose, Robot, RobotState, TactileSensor,
};
use anyhow::{anyhow, bail, ensure, Context, Result};
use image::RgbImage;
use serde_json::{json, Value};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// The scenes the server builds.
pub const SCENES: [&str; 6] = [
    "round-2mm",
    "round-1mm",
    "round-0.5mm",
    "square-2mm",
    "square-1mm",
    "square-0.5mm",
];

/// Tactile frames kept for `pair` and `frames_after` (over a second at 60 fps).
const RING: usize = 90;

/// The Python server as a child process.
pub struct Server {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    dead: Option<String>,
}

/// The launcher: `$TACFILM_MUJOCO_SIM` or the repository's `tools/mujoco-sim.sh`.
pub fn launcher() -> PathBuf {
    std::env::var_os("TACFILM_MUJOCO_SIM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/mujoco-sim.sh"))
}

impl Server {
    pub fn spawn() -> Result<Server> {
        let script = launcher();
        let mut child = Command::new("bash")
            .arg(&script)
            .env(
                "MUJOCO_GL",
                std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()),
            )
            .env(
                "PYOPENGL_PLATFORM",
                std::env::var("PYOPENGL_PLATFORM").unwrap_or_else(|_| "egl".into()),
            )
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting the MuJoCo simulator ({})", script.display()))?;
        let stdin = child.stdin.take().expect("piped");
        let stdout = BufReader::new(child.stdout.take().expect("piped"));
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        let tail = stderr.clone();
        let err = child.stderr.take().expect("piped");
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                if std::env::var_os("TACFILM_MUJOCO_VERBOSE").is_some() {
                    eprintln!("mujoco-sim: {line}");
                }
                let mut t = tail.lock().unwrap();
                t.push_back(line);
                if t.len() > 20 {
                    t.pop_front();
                }
            }
        });
        Ok(Server {
            child,
            stdin,
            stdout,
            stderr,
            dead: None,
        })
    }

    /// The process id (tests end it to check what a dead server does).
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    fn died(&mut self, what: &str) -> anyhow::Error {
        // Give the stderr reader a moment to collect the last words.
        let status = (0..20)
            .find_map(|_| match self.child.try_wait() {
                Ok(Some(s)) => Some(s.to_string()),
                _ => {
                    std::thread::sleep(std::time::Duration::from_millis(25));
                    None
                }
            })
            .unwrap_or_else(|| "still running".into());
        std::thread::sleep(std::time::Duration::from_millis(50));
        let last = self
            .stderr
            .lock()
            .unwrap()
            .iter()
            .rev()
            .find(|l| !l.trim().is_empty())
            .cloned()
            .unwrap_or_default();
        let msg = format!(
            "the MuJoCo simulator is gone ({what}; {status}){}",
            if last.is_empty() {
                String::new()
            } else {
                format!(": {}", last.trim())
            }
        );
        self.dead = Some(msg.clone());
        let _ = self.child.kill();
        anyhow!(msg)
    }

    /// One request and its reply with its blobs.
    pub fn call(&mut self, req: &Value) -> Result<(Value, Vec<Vec<u8>>)> {
        if let Some(d) = &self.dead {
            bail!("{d}");
        }
        let mut line = serde_json::to_vec(req)?;
        line.push(b'\n');
        if self
            .stdin
            .write_all(&line)
            .and_then(|_| self.stdin.flush())
            .is_err()
        {
            return Err(self.died("writing a request"));
        }
        let mut reply = String::new();
        match self.stdout.read_line(&mut reply) {
            Ok(0) | Err(_) => return Err(self.died("no reply")),
            Ok(_) => {}
        }
        let v: Value = serde_json::from_str(&reply).map_err(|e| {
            anyhow!("the MuJoCo simulator sent a malformed reply ({e}): {reply:.200}")
        })?;
        let mut blobs = Vec::new();
        for n in v["blobs"].as_array().into_iter().flatten() {
            let mut b = vec![0u8; n.as_u64().unwrap_or(0) as usize];
            if self.stdout.read_exact(&mut b).is_err() {
                return Err(self.died("a reply's image cut short"));
            }
            blobs.push(b);
        }
        if v["ok"] != Value::Bool(true) {
            bail!(
                "MuJoCo simulator: {}",
                v["error"].as_str().unwrap_or("request failed")
            );
        }
        Ok((v, blobs))
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if self.dead.is_none() {
            let _ = self.stdin.write_all(b"{\"cmd\":\"quit\"}\n");
            let _ = self.stdin.flush();
            for _ in 0..40 {
                if let Ok(Some(_)) = self.child.try_wait() {
                    return;
                }
                std::thread::sleep(std::time::Duration::from_millis(25));
            }
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// What the server says about an episode's scene.
#[derive(Clone, Debug, Default)]
pub struct SceneInfo {
    pub scene: String,
    pub seed: u64,
    /// The hole's centre at the base's top face (x, y, z).
    pub hole: [f64; 3],
    /// The base's yaw about z (rad).
    pub yaw: f64,
    pub square: bool,
    pub clearance: f64,
    pub peg_half: f64,
    pub goal_depth: f64,
    /// The peg's pose in the grasp as drawn: offset along the fingers' plane (grasp x) and
    /// the approach axis (grasp z), mm, and rotation about the pads' normal, degrees.
    pub inhand_x_mm: f64,
    pub inhand_z_mm: f64,
    pub inhand_rot_deg: f64,
    /// The settled peg tip relative to the tcp, in the tcp's frame (mm): where the tip is when
    /// the tcp is where the policy puts it.
    pub tip_tcp_mm: [f64; 3],
    /// The same in the base frame at the start pose (mm).
    pub tip_base_mm: [f64; 3],
}

/// The hand's orientation that holds the peg upright at base yaw `yaw`: the peg sits in the
/// grasp turned by `rot_deg` about the pads' normal (grasp y), so the hand turns by −rot_deg.
pub fn upright_hand(yaw: f64, rot_deg: f64) -> [[f64; 3]; 3] {
    let (s, c) = (-rot_deg.to_radians()).sin_cos();
    let ry = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
    matmul3(
        &matmul3(
            &rpy_matrix(0.0, 0.0, yaw),
            &[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
        ),
        &ry,
    )
}

impl SceneInfo {
    /// The episode's scene, seed, hole and in-hand pose as `/episode` metadata (`extra`): what
    /// `eval` pairs trials by and regresses the policy's correction on.
    pub fn metadata(&self) -> Vec<(String, String)> {
        let t = self.tip_upright_mm();
        vec![
            ("sim_scene".into(), self.scene.clone()),
            ("sim_seed".into(), self.seed.to_string()),
            ("sim_hole_x_mm".into(), format!("{:.4}", self.hole[0] * 1e3)),
            ("sim_hole_y_mm".into(), format!("{:.4}", self.hole[1] * 1e3)),
            ("sim_hole_z_mm".into(), format!("{:.4}", self.hole[2] * 1e3)),
            ("inhand_x_mm".into(), format!("{:.4}", self.inhand_x_mm)),
            ("inhand_z_mm".into(), format!("{:.4}", self.inhand_z_mm)),
            (
                "inhand_rot_deg".into(),
                format!("{:.4}", self.inhand_rot_deg),
            ),
            ("inhand_tip_dx_mm".into(), format!("{:.4}", t[0])),
            ("inhand_tip_dy_mm".into(), format!("{:.4}", t[1])),
            ("inhand_tip_dz_mm".into(), format!("{:.4}", t[2])),
            ("inhand_tip_mm".into(), format!("{:.4}", t[0].hypot(t[1]))),
        ]
    }

    /// The peg tip's offset from the tcp in the base frame (mm) with the hand turned so that
    /// the peg stands upright over the hole: the lateral correction an insertion needs is
    /// minus its x and y.
    pub fn tip_upright_mm(&self) -> [f64; 3] {
        let r = upright_hand(self.yaw, self.inhand_rot_deg);
        let t = &self.tip_tcp_mm;
        std::array::from_fn(|i| r[i][0] * t[0] + r[i][1] * t[1] + r[i][2] * t[2])
    }
}

/// How an episode ended, from the simulated state.
#[derive(Clone, Debug)]
pub struct Outcome {
    pub inserted: bool,
    /// The peg pressed on the base's top face before it went in (a search was needed).
    pub touched_top: bool,
    pub max_force: f64,
    pub inserted_at_s: Option<f64>,
}

impl Outcome {
    /// `direct`, `success` or `fail`, as `--label`.
    pub fn label(&self) -> &'static str {
        match (self.inserted, self.touched_top) {
            (true, false) => "direct",
            (true, true) => "success",
            _ => "fail",
        }
    }
}

/// Options of a `mujoco:` spec.
#[derive(Clone, Debug)]
pub struct Options {
    pub scenes: Vec<String>,
    pub seed: u64,
    pub lockstep: bool,
    pub latency_ms: Option<f64>,
    pub hz: f64,
    /// The base's random offset, ± mm per axis (`jitter_mm=F`; the scene's 5 mm without it).
    pub jitter_mm: Option<f64>,
    /// The peg's random offset in the grasp, ± mm along the fingers' plane and the approach
    /// axis (`inhand_mm=F`; 0, the nominal grasp, without it).
    pub inhand_mm: f64,
    /// The peg's random rotation in the grasp about the pads' normal, ± degrees (`inhand_deg=G`).
    pub inhand_deg: f64,
}

pub fn parse_spec(spec: &str) -> Result<Options> {
    let rest = spec
        .strip_prefix("mujoco:")
        .ok_or_else(|| anyhow!("{spec:?}: not a mujoco: spec"))?;
    let (scenes, query) = rest.split_once('?').unwrap_or((rest, ""));
    let scenes: Vec<String> = scenes
        .split(',')
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .collect();
    if scenes.is_empty() {
        bail!("--robot {spec:?}: name a scene: {}", SCENES.join(", "));
    }
    for s in &scenes {
        if !SCENES.contains(&s.as_str()) {
            bail!(
                "--robot {spec:?}: unknown scene {s:?}; expected one of {}",
                SCENES.join(", ")
            );
        }
    }
    let mut o = Options {
        scenes,
        seed: 0,
        lockstep: false,
        latency_ms: None,
        hz: 10.0,
        jitter_mm: None,
        inhand_mm: 0.0,
        inhand_deg: 0.0,
    };
    for kv in query.split('&').filter(|s| !s.is_empty()) {
        let (k, v) = kv.split_once('=').unwrap_or((kv, "1"));
        let bad = |e: &dyn std::fmt::Display| anyhow!("--robot {spec:?}: {k}={v}: {e}");
        match k {
            "seed" => o.seed = v.parse().map_err(|e| bad(&e))?,
            "lockstep" => o.lockstep = matches!(v, "1" | "true" | "yes"),
            "latency_ms" => {
                let l: f64 = v.parse().map_err(|e| bad(&e))?;
                if !(l.is_finite() && l >= 0.0) {
                    return Err(bad(&"must be a non-negative number of ms"));
                }
                o.latency_ms = Some(l);
            }
            "hz" => {
                let h: f64 = v.parse().map_err(|e| bad(&e))?;
                if !(1.0..=100.0).contains(&h) {
                    return Err(bad(&"between 1 and 100 Hz"));
                }
                o.hz = h;
            }
            "jitter_mm" => {
                let j: f64 = v.parse().map_err(|e| bad(&e))?;
                if !(0.0..=10.0).contains(&j) {
                    return Err(bad(&"between 0 and 10 mm"));
                }
                o.jitter_mm = Some(j);
            }
            "inhand_mm" => {
                let j: f64 = v.parse().map_err(|e| bad(&e))?;
                if !(0.0..=6.0).contains(&j) {
                    return Err(bad(&"between 0 and 6 mm (the peg's 20 mm in a 15 mm pad)"));
                }
                o.inhand_mm = j;
            }
            "inhand_deg" => {
                let j: f64 = v.parse().map_err(|e| bad(&e))?;
                if !(0.0..=15.0).contains(&j) {
                    return Err(bad(&"between 0 and 15 degrees"));
                }
                o.inhand_deg = j;
            }
            _ => bail!(
                "--robot {spec:?}: unknown option {k:?} (seed, lockstep, latency_ms, hz, \
                 jitter_mm, inhand_mm, inhand_deg)"
            ),
        }
    }
    Ok(o)
}

/// A `mujoco:` spec with the loop's flags added (those the spec does not set itself).
pub fn spec_with_loop_flags(
    spec: &str,
    seed: Option<u64>,
    hz: f64,
    lockstep: bool,
    latency_ms: Option<f64>,
) -> String {
    if !spec.starts_with("mujoco:") {
        return spec.to_string();
    }
    let has = |k: &str| {
        spec.split_once('?')
            .is_some_and(|(_, q)| q.split('&').any(|kv| kv.split('=').next() == Some(k)))
    };
    let mut extra = vec![];
    if let (Some(s), false) = (seed, has("seed")) {
        extra.push(format!("seed={s}"));
    }
    if !has("hz") {
        extra.push(format!("hz={hz}"));
    }
    if lockstep && !has("lockstep") {
        extra.push("lockstep=1".into());
    }
    if let (Some(l), false) = (latency_ms, has("latency_ms")) {
        extra.push(format!("latency_ms={l}"));
    }
    if extra.is_empty() {
        return spec.to_string();
    }
    let sep = if spec.contains('?') { '&' } else { '?' };
    format!("{spec}{sep}{}", extra.join("&"))
}

/// The simulated world: the server, the latest state, the tactile stream, the clock mapping.
pub struct World {
    server: Server,
    pub opts: Options,
    pub info: SceneInfo,
    pub episode: u64,
    pub state: RobotState,
    /// The peg's tip (the real one, in the compliant grasp), base frame.
    pub tip: [f64; 3],
    /// Simulated time of this episode (s).
    pub sim_t: f64,
    /// The run clock's ns at this episode's simulated time 0.
    base_ns: u64,
    clock: Clock,
    target: Pose,
    pub stopped: bool,
    tactile: VecDeque<Frame>,
    tactile_seq: u64,
    /// The DIGIT's bare gel (nothing touching it).
    pub background: RgbImage,
    /// The DIGIT's frame of this episode's settled grasp: the held peg's imprint and no other
    /// contact, what a real DIGIT's background is when taken at start with the peg in hand.
    pub grasp_background: RgbImage,
    /// Seconds spent in physics and in DIGIT rendering, summed over the run (for reports).
    pub physics_ms: f64,
    pub digit_ms: f64,
    pub render_ms: f64,
    pub steps: u64,
}

pub type Handle = Arc<Mutex<World>>;

static CURRENT: Mutex<Option<Handle>> = Mutex::new(None);
static SIM_NS: AtomicU64 = AtomicU64::new(0);

/// The simulator the last `mujoco:` robot started (cameras, touch and the expert use it).
pub fn current() -> Option<Handle> {
    CURRENT.lock().unwrap().clone()
}

fn unix_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The run's clock in lockstep: simulated time, counted on from the UNIX time of its first use
/// (so logs still show wall-clock dates), advanced only by the simulation.
pub fn lockstep_clock() -> Clock {
    let _ = SIM_NS.compare_exchange(0, unix_now_ns(), Ordering::SeqCst, Ordering::SeqCst);
    Arc::new(|| SIM_NS.load(Ordering::SeqCst))
}

/// The clock a run with this `--robot` spec uses: the simulation's in lockstep, else `run_clock`.
pub fn clock_for(spec: &str) -> Clock {
    match parse_spec(spec) {
        Ok(o) if o.lockstep => lockstep_clock(),
        _ => super::clock::run_clock(),
    }
}

fn f64s<const N: usize>(v: &Value) -> Result<[f64; N]> {
    let a = v
        .as_array()
        .filter(|a| a.len() == N)
        .ok_or_else(|| anyhow!("MuJoCo simulator: expected {N} numbers, got {v}"))?;
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x.as_f64().unwrap_or(f64::NAN);
    }
    Ok(out)
}

fn rgb(w: u32, h: u32, bytes: Vec<u8>) -> Result<RgbImage> {
    RgbImage::from_raw(w, h, bytes)
        .ok_or_else(|| anyhow!("MuJoCo simulator: an image of the wrong size"))
}

impl World {
    /// Starts the server and the first episode.
    pub fn start(opts: Options, clock: Clock) -> Result<World> {
        let server = Server::spawn()?;
        let mut w = World {
            server,
            opts,
            info: SceneInfo::default(),
            episode: 0,
            state: RobotState {
                q: [0.0; 7],
                dq: [0.0; 7],
                o_t_ee: super::sim::home_pose(),
                o_f_ext_hat_k: [0.0; 6],
                gripper_width: 0.0,
                gripper_closed: true,
            },
            tip: [0.0; 3],
            sim_t: 0.0,
            base_ns: 0,
            clock,
            target: super::sim::home_pose(),
            stopped: false,
            tactile: VecDeque::new(),
            tactile_seq: 0,
            background: RgbImage::new(1, 1),
            grasp_background: RgbImage::new(1, 1),
            physics_ms: 0.0,
            digit_ms: 0.0,
            render_ms: 0.0,
            steps: 0,
        };
        w.reset(0)?;
        Ok(w)
    }

    pub fn lockstep(&self) -> bool {
        self.opts.lockstep
    }

    pub fn period_s(&self) -> f64 {
        1.0 / self.opts.hz
    }

    /// Episode `k` of the run: its scene and seed, the arm at the start pose.
    pub fn reset(&mut self, k: u64) -> Result<()> {
        let scene = self.opts.scenes[(k as usize) % self.opts.scenes.len()].clone();
        let seed = self.opts.seed + k;
        let mut req = json!({"cmd": "reset", "scene": scene, "seed": seed});
        if let Some(j) = self.opts.jitter_mm {
            req["jitter_mm"] = json!(j);
        }
        if self.opts.inhand_mm > 0.0 || self.opts.inhand_deg > 0.0 {
            req["inhand_mm"] = json!(self.opts.inhand_mm);
            req["inhand_deg"] = json!(self.opts.inhand_deg);
        }
        let (v, mut blobs) = self.server.call(&req)?;
        let i = &v["info"];
        self.info = SceneInfo {
            scene,
            seed,
            hole: f64s(&i["hole"])?,
            yaw: i["yaw"].as_f64().unwrap_or(0.0),
            square: i["shape"] == "square",
            clearance: i["clearance"].as_f64().unwrap_or(0.0),
            peg_half: i["peg_half"].as_f64().unwrap_or(0.0),
            goal_depth: i["goal_depth"].as_f64().unwrap_or(0.0),
            inhand_x_mm: i["inhand"]["x_mm"].as_f64().unwrap_or(0.0),
            inhand_z_mm: i["inhand"]["z_mm"].as_f64().unwrap_or(0.0),
            inhand_rot_deg: i["inhand"]["rot_deg"].as_f64().unwrap_or(0.0),
            tip_tcp_mm: f64s(&i["inhand"]["tip_tcp_mm"])?,
            tip_base_mm: f64s(&i["inhand"]["tip_base_mm"])?,
        };
        let [dw, dh] = f64s::<2>(&v["digit"])?;
        ensure!(
            blobs.len() == 2,
            "MuJoCo simulator: reset sent {} DIGIT backgrounds, expected 2 (bare gel, grasp)",
            blobs.len()
        );
        self.background = rgb(dw as u32, dh as u32, blobs.remove(0))?;
        self.grasp_background = rgb(dw as u32, dh as u32, blobs.remove(0))?;
        self.episode = k;
        self.base_ns = if self.opts.lockstep {
            lockstep_clock()()
        } else {
            (self.clock)()
        };
        self.tactile.clear();
        self.stopped = false;
        self.apply_state(&v["state"])?;
        self.target = self.state.o_t_ee;
        Ok(())
    }

    fn apply_state(&mut self, s: &Value) -> Result<()> {
        self.sim_t = s["t"].as_f64().unwrap_or(0.0);
        self.state = RobotState {
            q: f64s(&s["q"])?,
            dq: f64s(&s["dq"])?,
            o_t_ee: f64s(&s["pose"])?,
            o_f_ext_hat_k: f64s(&s["wrench"])?,
            gripper_width: s["gripper_width"].as_f64().unwrap_or(0.0),
            gripper_closed: true,
        };
        self.tip = f64s(&s["tip"])?;
        if self.opts.lockstep {
            SIM_NS.store(self.now_ns(), Ordering::SeqCst);
        }
        Ok(())
    }

    /// The run clock's time of the current simulated instant.
    pub fn now_ns(&self) -> u64 {
        self.base_ns + (self.sim_t * 1e9).round() as u64
    }

    /// Advances the simulation by `dt` seconds towards the current target.
    pub fn advance(&mut self, dt: f64) -> Result<()> {
        let (v, blobs) = self.server.call(&json!({
            "cmd": "step",
            "target": self.target.to_vec(),
            "dt": dt,
        }))?;
        self.physics_ms += v["step_ms"].as_f64().unwrap_or(0.0);
        self.digit_ms += v["digit_ms"].as_f64().unwrap_or(0.0);
        self.steps += 1;
        let ts: Vec<f64> = v["tactile_t"]
            .as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_default();
        let (w, h) = self.background.dimensions();
        for (t, b) in ts.into_iter().zip(blobs) {
            self.tactile_seq += 1;
            self.tactile.push_back(Frame {
                seq: self.tactile_seq,
                t_ns: self.base_ns + (t * 1e9).round() as u64,
                rgb: rgb(w, h, b)?,
                jpeg: None,
            });
            if self.tactile.len() > RING {
                self.tactile.pop_front();
            }
        }
        self.apply_state(&v["state"])
    }

    /// In real time: simulate up to the run clock's now (at most 0.25 s per call; a
    /// simulation that falls further behind lets the clock run ahead).
    fn catch_up(&mut self) -> Result<()> {
        if self.opts.lockstep || self.stopped {
            return Ok(());
        }
        let now = (self.clock)();
        let behind = now.saturating_sub(self.now_ns()) as f64 * 1e-9;
        let dt = (behind * 1e3).floor() / 1e3;
        if dt >= 0.001 {
            let dt = dt.min(0.25);
            self.advance(dt)?;
            if behind - dt > 0.25 {
                self.base_ns += ((behind - dt - 0.001) * 1e9) as u64;
            }
        }
        Ok(())
    }

    /// Renders camera `name` at `w`×`h` from the current state.
    pub fn render(&mut self, name: &str, w: u32, h: u32) -> Result<RgbImage> {
        let (v, mut blobs) = self.server.call(&json!({
            "cmd": "render", "camera": name, "width": w, "height": h,
        }))?;
        self.render_ms += v["ms"].as_f64().unwrap_or(0.0);
        let (rw, rh) = (
            v["width"].as_u64().unwrap_or(0) as u32,
            v["height"].as_u64().unwrap_or(0) as u32,
        );
        rgb(rw, rh, blobs.pop().unwrap_or_default())
    }

    pub fn outcome(&mut self) -> Result<Outcome> {
        let (v, _) = self.server.call(&json!({"cmd": "outcome"}))?;
        Ok(Outcome {
            inserted: v["inserted"].as_bool().unwrap_or(false),
            touched_top: v["touched_top"].as_bool().unwrap_or(false),
            max_force: v["max_force"].as_f64().unwrap_or(0.0),
            inserted_at_s: v["inserted_at"].as_f64(),
        })
    }

    /// Whether the peg's tip is in the hole to the goal depth (from the latest state).
    pub fn inserted(&self) -> bool {
        let i = &self.info;
        let lateral =
            ((self.tip[0] - i.hole[0]).powi(2) + (self.tip[1] - i.hole[1]).powi(2)).sqrt();
        self.tip[2] < i.hole[2] - i.goal_depth && lateral < i.peg_half + i.clearance + 0.002
    }

    pub fn server_pid(&self) -> u32 {
        self.server.pid()
    }
}

/// The outcome of the current episode, if a simulator runs (`record`'s automatic label).
pub fn episode_outcome() -> Option<Outcome> {
    let h = current()?;
    let mut w = h.lock().unwrap();
    w.outcome().ok()
}

/// The current episode's scene name, if a simulator runs.
pub fn episode_scene() -> Option<String> {
    let h = current()?;
    let w = h.lock().unwrap();
    Some(w.info.scene.clone())
}

/// The current episode's scene metadata (`/episode` extra: scene, seed, hole, in-hand pose),
/// if a simulator runs.
/// With the `--tactile` spec of a simulated DIGIT, also which background its frames are
/// subtracted from and that background's SHA-256 (of its RGB bytes; each episode has its own
/// sensor gain).
pub fn episode_metadata(tactile_spec: Option<&str>) -> Vec<(String, String)> {
    let Some(h) = current() else {
        return Vec::new();
    };
    let w = h.lock().unwrap();
    let mut m = w.info.metadata();
    if w.opts.inhand_mm > 0.0 || w.opts.inhand_deg > 0.0 {
        m.push(("inhand_range_mm".into(), w.opts.inhand_mm.to_string()));
        m.push(("inhand_range_deg".into(), w.opts.inhand_deg.to_string()));
    }
    let which = match tactile_spec {
        Some("mujoco" | "mujoco:gel") => Some(TactileBackground::Gel),
        Some("mujoco:grasp") => Some(TactileBackground::Grasp),
        _ => None,
    };
    if let Some(which) = which {
        use sha2::Digest;
        let bg = MujocoTactile::background_of(&w, which);
        m.push(("tactile_background".into(), which.name().into()));
        m.push((
            "tactile_background_sha256".into(),
            format!("{:x}", sha2::Sha256::digest(bg.as_raw())),
        ));
    }
    m
}

/// Pose at the start of every episode (for tests and tools).
pub fn start_pose() -> Pose {
    pose_from(
        [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
        [0.5, 0.0, 0.2],
    )
}

mod devices;
mod expert;

pub use devices::*;
pub use expert::*;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs() {
        let o = parse_spec("mujoco:round-1mm").unwrap();
        assert_eq!(o.scenes, vec!["round-1mm"]);
        assert!(!o.lockstep);
        let o =
            parse_spec("mujoco:round-1mm,square-0.5mm?seed=7&lockstep=1&latency_ms=40").unwrap();
        assert_eq!(o.scenes.len(), 2);
        assert_eq!((o.seed, o.lockstep, o.latency_ms), (7, true, Some(40.0)));
        assert!(parse_spec("mujoco:hex-1mm").is_err());
        assert!(parse_spec("mujoco:round-1mm?speed=2").is_err());
        assert_eq!(o.jitter_mm, None);
        let o = parse_spec("mujoco:round-2mm?jitter_mm=1.5").unwrap();
        assert_eq!(o.jitter_mm, Some(1.5));
        assert!(parse_spec("mujoco:round-2mm?jitter_mm=-1").is_err());
        assert_eq!(
            spec_with_loop_flags("mujoco:round-1mm?seed=2", Some(5), 10.0, true, None),
            "mujoco:round-1mm?seed=2&hz=10&lockstep=1"
        );
        assert_eq!(
            spec_with_loop_flags("sim", Some(5), 10.0, true, None),
            "sim"
        );
    }
}
