//! Device spec strings (`--robot`, `--camera`, `--tactile`, `--teleop`) to devices.
//!
//! | spec | device |
//! |---|---|
//! | `sim` | the built-in simulated arm ([`super::sim::SimRobot`]) |
//! | `mujoco:SCENE`, `mujoco:NAME`, `mujoco` | the MuJoCo arm, its cameras and its DIGIT ([`super::mujoco`]) |
//! | `franka://HOST` | a Franka over FCI (connects at once: an unreachable host fails here) |
//! | `synthetic` | a camera or DIGIT-like sensor drawn from the sim's state |
//! | `replay:FILE.mcap` | the frames of a recorded episode |
//! | `v4l2:/dev/videoN` | a V4L2 camera (or a DIGIT by its node) |
//! | `digit:SERIAL` | a DIGIT found by its serial |
//! | `spacemouse`, `spacemouse:/dev/hidrawN`, `scripted` | the operator's device when recording |

use super::sim::{SimConfig, SimRobot, SimWorld, SyntheticCamera, SyntheticTactile};
use super::{Camera, Clock, Robot, TactileSensor};
use anyhow::{bail, Result};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// The robot of `spec`. The sim is always built, since the synthetic sensors draw its world:
/// with a real robot they draw a world that stays still.
pub fn robot(
    spec: &str,
    sim: SimConfig,
    franka: &super::franka::FrankaOptions,
    clock: Clock,
) -> Result<(Box<dyn Robot>, Arc<Mutex<SimWorld>>)> {
    let sim = SimRobot::new(sim, clock.clone());
    let world = sim.world.clone();
    let robot: Box<dyn Robot> = if spec == "sim" {
        Box::new(sim)
    } else if spec.starts_with("franka://") {
        let robot = super::franka::connect(spec, franka).map_err(|e| {
            if franka.realtime && format!("{e:#}").contains("realtime") {
                e.context("realtime scheduling is required by default; on a machine without a realtime kernel, pass --no-realtime")
            } else {
                e
            }
        })?;
        Box::new(robot)
    } else if spec.starts_with("mujoco:") {
        Box::new(super::mujoco::MujocoRobot::open(spec, clock)?)
    } else {
        bail!("--robot {spec:?}: expected franka://HOST, mujoco:SCENE or sim");
    };
    Ok((robot, world))
}

/// The camera of `spec`; `wrist` picks the wrist view of a synthetic or replayed camera.
pub fn camera(
    spec: &str,
    wrist: bool,
    world: &Arc<Mutex<SimWorld>>,
    synthetic_size: u32,
    clock: &Clock,
) -> Result<Box<dyn Camera>> {
    Ok(match spec {
        "synthetic" => Box::new(SyntheticCamera::new(
            world.clone(),
            synthetic_size,
            30.0,
            wrist,
        )),
        s if s.starts_with("replay:") => Box::new(super::replay::ReplayCamera::open(
            Path::new(&s["replay:".len()..]),
            if wrist {
                "/camera/wrist"
            } else {
                "/camera/third_person"
            },
        )?),
        "mujoco" => Box::new(super::mujoco::MujocoCamera::open(
            if wrist { "wrist" } else { "third_person" },
            synthetic_size,
        )?),
        s if s.starts_with("mujoco:") => {
            Box::new(super::mujoco::MujocoCamera::open(s, synthetic_size)?)
        }
        s if s.starts_with("v4l2:") => Box::new(super::v4l2::V4l2Camera::open(
            Path::new(&s["v4l2:".len()..]),
            &super::v4l2::V4l2Options::default(),
            clock.clone(),
        )?),
        s => bail!("camera source {s:?}: expected v4l2:/dev/videoN, replay:FILE.mcap or synthetic"),
    })
}

/// The tactile sensor of `spec`. `synthetic_stop_after` is the sim's fault injection: the
/// synthetic sensor stops sending after that many frames.
///
/// A DIGIT's background follows `bg` ([`super::digit_background::resolve`]); where it came from
/// is returned beside the sensor (`None` for the other sensors), for the log.
pub fn tactile(
    spec: &str,
    world: &Arc<Mutex<SimWorld>>,
    synthetic_stop_after: Option<u64>,
    clock: &Clock,
    bg: &super::digit_background::BackgroundChoice,
) -> Result<(Box<dyn TactileSensor>, Option<String>)> {
    super::digit_background::check_applies(spec, bg)?;
    if spec.starts_with("digit:") || spec.starts_with("v4l2:") {
        let r = super::digit_background::resolve(spec, bg)?;
        let opts = super::digit::DigitOptions {
            background: r.background,
            ..Default::default()
        };
        let d = super::digit::Digit::open(spec, &opts, clock.clone())?;
        // Said once the sensor is there: an absent DIGIT is one error line, not two.
        if let Some(w) = r.warning {
            eprintln!("{w}");
        }
        return Ok((Box::new(d), Some(r.source)));
    }
    let sensor: Box<dyn TactileSensor> = match spec {
        "synthetic" => {
            let mut t = SyntheticTactile::new(world.clone(), 60.0);
            t.stop_after = synthetic_stop_after;
            Box::new(t)
        }
        s if s == "mujoco" || s.starts_with("mujoco:") => {
            Box::new(super::mujoco::MujocoTactile::open(s)?)
        }
        s if s.starts_with("replay:") => Box::new(super::replay::ReplayTactile::open(Path::new(
            &s["replay:".len()..],
        ))?),
        s => bail!(
            "tactile source {s:?}: expected digit:SERIAL, v4l2:/dev/videoN, replay:FILE.mcap, mujoco[:gel|grasp] or synthetic"
        ),
    };
    Ok((sensor, None))
}

/// The operator's device for `record`.
pub fn teleop(
    spec: &str,
    gains: super::spacemouse::TeleopGains,
) -> Result<Box<dyn super::teleop::Teleop>> {
    use super::spacemouse::SpaceMouse;
    use super::teleop::{ScriptedTeleop, SpaceMouseTeleop};
    Ok(match spec {
        // On the MuJoCo arm the scripted operator is the task's expert.
        "scripted" => match super::mujoco::scripted_expert() {
            Some(e) => Box::new(e),
            None => Box::new(ScriptedTeleop),
        },
        "spacemouse" => Box::new(SpaceMouseTeleop::new(SpaceMouse::open("auto")?, gains)),
        s if s.starts_with("spacemouse:") => Box::new(SpaceMouseTeleop::new(
            SpaceMouse::open(&s["spacemouse:".len()..])?,
            gains,
        )),
        other => {
            bail!("--teleop {other:?}: expected spacemouse, spacemouse:/dev/hidrawN or scripted")
        }
    })
}
