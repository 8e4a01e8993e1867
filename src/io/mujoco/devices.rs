//! The simulated FR3, its cameras and its DIGIT as the loop's Robot, Camera and
//! TactileSensor, each a view of the shared world.

use super::*;
use super::{Camera, Clock, Frame, Lockstep, Pose, Robot, RobotState, TactileSensor};
use anyhow::{anyhow, bail, Result};
use image::RgbImage;
use std::sync::{Arc, Mutex};

/// `--robot mujoco:SCENE`.
pub struct MujocoRobot {
    pub world: Handle,
    /// Steps the peg has stayed inserted; the episode ends after a few.
    pub(super) inserted_steps: u32,
}

impl MujocoRobot {
    /// Starts the simulator; it becomes [`current`] for the cameras, touch and the expert.
    pub fn open(spec: &str, clock: Clock) -> Result<MujocoRobot> {
        let opts = parse_spec(spec)?;
        let world = Arc::new(Mutex::new(World::start(opts, clock)?));
        *CURRENT.lock().unwrap() = Some(world.clone());
        Ok(MujocoRobot {
            world,
            inserted_steps: 0,
        })
    }

    pub(super) fn step_or_catch_up(w: &mut World) -> Result<()> {
        if w.opts.lockstep {
            let p = w.period_s();
            w.advance(p)
        } else {
            Ok(())
        }
    }
}

impl Robot for MujocoRobot {
    fn describe(&self) -> String {
        let w = self.world.lock().unwrap();
        format!(
            "mujoco {} (FR3, seed {}{}{})",
            w.info.scene,
            w.info.seed,
            match w.opts.jitter_mm {
                Some(j) => format!(", base jitter ±{j} mm"),
                None => String::new(),
            } + &if w.opts.inhand_mm > 0.0 || w.opts.inhand_deg > 0.0 {
                format!(
                    ", peg in hand ±{} mm ±{}° (this episode {:+.2}/{:+.2} mm {:+.2}°)",
                    w.opts.inhand_mm,
                    w.opts.inhand_deg,
                    w.info.inhand_x_mm,
                    w.info.inhand_z_mm,
                    w.info.inhand_rot_deg
                )
            } else {
                String::new()
            },
            if w.opts.lockstep {
                match w.opts.latency_ms {
                    Some(l) => format!(", lockstep, latency {l} ms"),
                    None => ", lockstep, measured latency".to_string(),
                }
            } else {
                ", real time".to_string()
            }
        )
    }

    fn read(&mut self) -> Result<RobotState> {
        let mut w = self.world.lock().unwrap();
        w.catch_up()?;
        Ok(w.state.clone())
    }

    fn command(&mut self, target: &Pose, _gripper: f64) -> Result<()> {
        let mut w = self.world.lock().unwrap();
        if w.stopped {
            bail!("mujoco robot is stopped");
        }
        // The peg stays in the grasp whatever the gripper command (the task holds it).
        w.target = *target;
        Self::step_or_catch_up(&mut w)
    }

    fn hold(&mut self) -> Result<()> {
        let mut w = self.world.lock().unwrap();
        if w.stopped {
            bail!("mujoco robot is stopped");
        }
        w.target = w.state.o_t_ee;
        Self::step_or_catch_up(&mut w)
    }

    fn stop(&mut self) -> Result<()> {
        let mut w = self.world.lock().unwrap();
        w.target = w.state.o_t_ee;
        w.stopped = true;
        Ok(())
    }

    fn resume(&mut self) -> Result<()> {
        let mut w = self.world.lock().unwrap();
        let next = w.episode + 1;
        self.inserted_steps = 0;
        w.reset(next)
    }

    fn lockstep(&self) -> Option<Lockstep> {
        let w = self.world.lock().unwrap();
        w.opts.lockstep.then_some(Lockstep {
            latency_ms: w.opts.latency_ms,
        })
    }

    fn finished(&mut self) -> Option<String> {
        let w = self.world.lock().unwrap();
        if w.inserted() {
            self.inserted_steps += 1;
        } else {
            self.inserted_steps = 0;
        }
        (self.inserted_steps >= 3).then(|| {
            format!(
                "peg inserted {:.0} mm deep",
                (w.info.hole[2] - w.tip[2]) * 1e3
            )
        })
    }
}

/// `--camera mujoco:NAME` (`third_person`, `wrist`).
pub struct MujocoCamera {
    pub(super) world: Handle,
    pub(super) name: String,
    pub(super) size: u32,
    pub(super) seq: u64,
    pub(super) last: Option<Frame>,
    pub(super) period_ns: u64,
}

impl MujocoCamera {
    pub fn open(spec: &str, size: u32) -> Result<MujocoCamera> {
        let name = spec.strip_prefix("mujoco:").unwrap_or(spec);
        let name = if name.is_empty() {
            "third_person"
        } else {
            name
        };
        if !["third_person", "wrist"].contains(&name) {
            bail!(
                "camera {spec:?}: the simulator's cameras are mujoco:third_person and mujoco:wrist"
            );
        }
        let world = current().ok_or_else(|| {
            anyhow!("camera {spec:?} needs the simulated arm: --robot mujoco:SCENE")
        })?;
        Ok(MujocoCamera {
            world,
            name: name.to_string(),
            size,
            seq: 0,
            last: None,
            period_ns: (1e9 / 30.0) as u64,
        })
    }
}

impl Camera for MujocoCamera {
    fn describe(&self) -> String {
        format!("mujoco {} camera {}×{}", self.name, self.size, self.size)
    }

    fn latest(&mut self, _now_ns: u64) -> Result<Option<Frame>> {
        let mut w = self.world.lock().unwrap();
        let t = w.now_ns();
        if let Some(f) = &self.last {
            // 30 fps of simulated time (every control step in lockstep at 10 Hz).
            if t < f.t_ns + self.period_ns && t >= f.t_ns {
                return Ok(Some(f.clone()));
            }
        }
        let img = w.render(&self.name, self.size, self.size)?;
        self.seq += 1;
        let f = Frame {
            seq: self.seq,
            t_ns: t,
            rgb: img,
            jpeg: None,
        };
        self.last = Some(f.clone());
        Ok(Some(f))
    }
}

/// Which frame the simulated DIGIT's frames are background-subtracted against.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TactileBackground {
    /// The bare gel (`--tactile mujoco`, `mujoco:gel`): as a real DIGIT's background taken on
    /// purpose with nothing touching the gel (Sparsh's one background per sensor), so the held
    /// peg's imprint, which is where the peg sits in the hand, stays in every input frame.
    Gel,
    /// The settled grasp (`mujoco:grasp`, the named ablation): as a background taken at start
    /// with the peg already in hand; only what the task adds to the grasp shows, and the
    /// in-hand pose is subtracted away.
    Grasp,
}

impl TactileBackground {
    pub fn name(self) -> &'static str {
        match self {
            TactileBackground::Gel => "gel",
            TactileBackground::Grasp => "grasp",
        }
    }
}

/// `--tactile mujoco[:gel|grasp]`: the simulated DIGIT on the finger, 320×240 at 60 fps of
/// simulated time.
pub struct MujocoTactile {
    pub(super) world: Handle,
    pub(super) which: TactileBackground,
    pub(super) background: RgbImage,
    /// The episode `background` was taken in (each reset settles its own grasp).
    pub(super) episode: u64,
}

impl MujocoTactile {
    pub fn open(spec: &str) -> Result<MujocoTactile> {
        let which = match spec {
            "mujoco" | "mujoco:gel" => TactileBackground::Gel,
            "mujoco:grasp" => TactileBackground::Grasp,
            s => bail!("--tactile {s:?}: expected mujoco (bare-gel background), mujoco:gel or mujoco:grasp"),
        };
        let world = current().ok_or_else(|| {
            anyhow!("--tactile mujoco needs the simulated arm: --robot mujoco:SCENE")
        })?;
        let (background, episode) = {
            let w = world.lock().unwrap();
            (Self::background_of(&w, which), w.episode)
        };
        Ok(MujocoTactile {
            world,
            which,
            background,
            episode,
        })
    }

    pub(super) fn background_of(w: &World, which: TactileBackground) -> RgbImage {
        match which {
            TactileBackground::Grasp => w.grasp_background.clone(),
            TactileBackground::Gel => w.background.clone(),
        }
    }

    /// Takes the new episode's background after a reset.
    pub(super) fn follow_episode(&mut self, w: &World) {
        if w.episode != self.episode {
            self.background = Self::background_of(w, self.which);
            self.episode = w.episode;
        }
    }
}

impl TactileSensor for MujocoTactile {
    fn describe(&self) -> String {
        let bg = match self.which {
            TactileBackground::Grasp => {
                "background: the settled grasp (the in-hand pose subtracted away)"
            }
            TactileBackground::Gel => "background: the bare gel",
        };
        format!("mujoco DIGIT 320×240 at 60 fps (depth-rendered gel; {bg})")
    }

    fn background(&self) -> Option<&RgbImage> {
        Some(&self.background)
    }

    fn start_episode(&mut self) {
        let world = self.world.clone();
        let w = world.lock().unwrap();
        self.follow_episode(&w);
    }

    fn pair(&mut self, _now_ns: u64, stride: usize) -> Result<Option<(Frame, Frame)>> {
        let world = self.world.clone();
        let w = world.lock().unwrap();
        self.follow_episode(&w);
        let Some(cur) = w.tactile.back().cloned() else {
            return Ok(None);
        };
        let prev = w.tactile[w.tactile.len().saturating_sub(1 + stride)].clone();
        Ok(Some((cur, prev)))
    }

    fn frames_after(&mut self, after: u64) -> Vec<Frame> {
        let world = self.world.clone();
        let w = world.lock().unwrap();
        self.follow_episode(&w);
        w.tactile
            .iter()
            .filter(|f| f.seq > after)
            .cloned()
            .collect()
    }
}
