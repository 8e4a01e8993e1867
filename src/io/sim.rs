//! The built-in simulated arm and its synthetic sensors: enough physics for the closed loop to
//! be exercised end to end without hardware (first-order pose tracking, a contact surface that
//! pushes back, a camera and a DIGIT-like sensor that see the state).

use super::{
    pose_from, pose_rotation, pose_translation, Camera, Frame, Pose, Robot, RobotState,
    TactileSensor,
};
use anyhow::{bail, Result};
use image::{Rgb, RgbImage};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

#[derive(Clone, Debug)]
pub struct SimConfig {
    /// Time constant of the pose tracking (s).
    pub tau: f64,
    /// Height of the table surface (m): below it the contact model produces an upward force.
    pub surface_z: f64,
    /// Contact stiffness (N/m).
    pub stiffness: f64,
    /// Add this force (N, along −z as if pressing) from this step on (fault injection).
    pub inject_force: Option<(u64, f64)>,
    /// Fail every command from this step on (a robot reflex/error).
    pub fail_at_step: Option<u64>,
    /// Make the command of this step take this many ms (a stalled driver: the next step
    /// misses its deadline).
    pub stall: Option<(u64, f64)>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            tau: 0.05,
            surface_z: 0.30,
            stiffness: 2000.0,
            inject_force: None,
            fail_at_step: None,
            stall: None,
        }
    }
}

/// Shared state of the simulated world (the robot writes it, the sensors read it).
#[derive(Clone, Debug)]
pub struct SimWorld {
    pub pose: Pose,
    pub target: Pose,
    pub gripper: f64,
    pub force: [f64; 3],
    pub steps: u64,
    pub last_ns: u64,
    pub stopped: bool,
}

pub fn home_pose() -> Pose {
    // Gripper pointing down (180° about x) above the table, as Franka's ready pose.
    pose_from(
        [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
        [0.45, 0.0, 0.40],
    )
}

pub struct SimRobot {
    pub cfg: SimConfig,
    pub world: Arc<Mutex<SimWorld>>,
    clock: super::Clock,
}

impl SimRobot {
    /// `clock` gives monotonic ns: the simulation integrates over real elapsed time.
    pub fn new(cfg: SimConfig, clock: super::Clock) -> Self {
        let home = home_pose();
        let world = SimWorld {
            pose: home,
            target: home,
            gripper: 0.0,
            force: [0.0; 3],
            steps: 0,
            last_ns: clock(),
            stopped: false,
        };
        SimRobot {
            cfg,
            world: Arc::new(Mutex::new(world)),
            clock,
        }
    }

    fn advance(&self, w: &mut SimWorld) {
        let now = (self.clock)();
        let dt = (now.saturating_sub(w.last_ns)) as f64 * 1e-9;
        w.last_ns = now;
        if !w.stopped {
            // First-order tracking: the position straight towards the target, the orientation
            // along the geodesic (a slerp), so the pose stays a rigid transform at every step.
            let a = 1.0 - (-dt / self.cfg.tau).exp();
            let (p, q) = (pose_translation(&w.pose), pose_translation(&w.target));
            let r = super::rotation_slerp(&pose_rotation(&w.pose), &pose_rotation(&w.target), a);
            w.pose = pose_from(r, std::array::from_fn(|i| p[i] + a * (q[i] - p[i])));
        }
        let z = w.pose[14];
        let pen = (self.cfg.surface_z - z).max(0.0);
        w.force = [0.0, 0.0, self.cfg.stiffness * pen];
        if let Some((from, f)) = self.cfg.inject_force {
            if w.steps >= from {
                w.force[2] += f;
            }
        }
    }
}

impl Robot for SimRobot {
    fn describe(&self) -> String {
        "sim (built-in first-order arm with a contact surface)".into()
    }

    fn read(&mut self) -> Result<RobotState> {
        let mut w = self.world.lock().unwrap();
        self.advance(&mut w);
        let t = pose_translation(&w.pose);
        // Joint angles are not simulated; report a smooth function of the pose so logs have
        // plausible, changing joint states.
        let q = [t[1], -0.3 + t[2], 0.0, -2.2 + t[0], 0.0, 2.0, 0.8];
        Ok(RobotState {
            q,
            dq: [0.0; 7],
            o_t_ee: w.pose,
            o_f_ext_hat_k: [w.force[0], w.force[1], w.force[2], 0.0, 0.0, 0.0],
            gripper_width: 0.08 * (1.0 - w.gripper),
            gripper_closed: w.gripper > 0.5,
        })
    }

    fn command(&mut self, target: &Pose, gripper: f64) -> Result<()> {
        let mut w = self.world.lock().unwrap();
        if w.stopped {
            bail!("sim robot is stopped");
        }
        if let Some(s) = self.cfg.fail_at_step {
            if w.steps >= s {
                w.stopped = true;
                bail!("robot reflex: cartesian_reflex (simulated)");
            }
        }
        w.target = *target;
        w.gripper = gripper.clamp(0.0, 1.0);
        w.steps += 1;
        if let Some((s, ms)) = self.cfg.stall {
            if w.steps == s + 1 {
                drop(w);
                std::thread::sleep(std::time::Duration::from_secs_f64(ms / 1e3));
            }
        }
        Ok(())
    }

    fn hold(&mut self) -> Result<()> {
        let mut w = self.world.lock().unwrap();
        self.advance(&mut w);
        w.target = w.pose;
        w.steps += 1;
        Ok(())
    }

    fn resume(&mut self) -> Result<()> {
        let mut w = self.world.lock().unwrap();
        self.advance(&mut w);
        w.target = w.pose;
        w.stopped = false;
        Ok(())
    }

    fn stop(&mut self) -> Result<()> {
        let mut w = self.world.lock().unwrap();
        self.advance(&mut w);
        w.target = w.pose;
        w.stopped = true;
        Ok(())
    }
}

/// A camera that draws the simulated scene: a table, a hole, and the gripper's shadow.
pub struct SyntheticCamera {
    world: Arc<Mutex<SimWorld>>,
    size: u32,
    wrist: bool,
    seq: u64,
    period_ns: u64,
    last: Option<Frame>,
}

impl SyntheticCamera {
    pub fn new(world: Arc<Mutex<SimWorld>>, size: u32, fps: f64, wrist: bool) -> Self {
        SyntheticCamera {
            world,
            size,
            wrist,
            seq: 0,
            period_ns: (1e9 / fps) as u64,
            last: None,
        }
    }
}

impl Camera for SyntheticCamera {
    fn describe(&self) -> String {
        format!(
            "synthetic {} camera {}×{}",
            if self.wrist { "wrist" } else { "third-person" },
            self.size,
            self.size
        )
    }

    fn latest(&mut self, now_ns: u64) -> Result<Option<Frame>> {
        if let Some(f) = &self.last {
            if now_ns < f.t_ns + self.period_ns {
                return Ok(Some(f.clone()));
            }
        }
        let w = self.world.lock().unwrap().clone();
        let t = pose_translation(&w.pose);
        let s = self.size as f64;
        let (cx, cy, r) = if self.wrist {
            (s / 2.0, s / 2.0, s * (0.05 + 0.5 * (t[2] - 0.25).max(0.0)))
        } else {
            (s * (t[0] - 0.2) / 0.5, s * (0.5 + t[1]), s * 0.06)
        };
        let img = RgbImage::from_fn(self.size, self.size, |x, y| {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            let hole =
                ((x as f64 - s * 0.5).powi(2) + (y as f64 - s * 0.5).powi(2)).sqrt() < s * 0.04;
            if dx * dx + dy * dy < r * r {
                Rgb([200, 60, 40])
            } else if hole {
                Rgb([20, 20, 20])
            } else {
                Rgb([90 + (y * 60 / self.size) as u8, 110, 130])
            }
        });
        self.seq += 1;
        let f = Frame {
            seq: self.seq,
            t_ns: now_ns,
            rgb: img,
            jpeg: None,
        };
        self.last = Some(f.clone());
        Ok(Some(f))
    }
}

/// A DIGIT-like sensor: 320×240 landscape frames at a fixed rate whose imprint grows with the
/// simulated contact force, with a ring buffer serving frame t and t − stride.
pub struct SyntheticTactile {
    world: Arc<Mutex<SimWorld>>,
    bg: RgbImage,
    ring: VecDeque<Frame>,
    period_ns: u64,
    next_ns: u64,
    seq: u64,
    /// Stop producing frames after this many (fault injection: a sensor that goes silent).
    pub stop_after: Option<u64>,
}

const RING: usize = 64;

impl SyntheticTactile {
    pub fn new(world: Arc<Mutex<SimWorld>>, fps: f64) -> Self {
        let bg = RgbImage::from_fn(320, 240, |x, y| {
            Rgb([120 + (x % 7) as u8, 130 + (y % 5) as u8, 140])
        });
        SyntheticTactile {
            world,
            bg,
            ring: VecDeque::new(),
            period_ns: (1e9 / fps) as u64,
            next_ns: 0,
            seq: 0,
            stop_after: None,
        }
    }

    fn render(&self, force: f64) -> RgbImage {
        let r = (force / 5.0).min(1.0) * 60.0;
        let mut img = self.bg.clone();
        for (x, y, px) in img.enumerate_pixels_mut() {
            let d = ((x as f64 - 160.0).powi(2) + (y as f64 - 120.0).powi(2)).sqrt();
            if d < r {
                let k = (1.0 - d / r.max(1e-6)) * 80.0;
                px.0 = [
                    px.0[0].saturating_add(k as u8),
                    px.0[1],
                    px.0[2].saturating_sub(k as u8),
                ];
            }
        }
        img
    }
}

impl TactileSensor for SyntheticTactile {
    fn describe(&self) -> String {
        "synthetic DIGIT 320×240".into()
    }

    fn background(&self) -> Option<&RgbImage> {
        Some(&self.bg)
    }

    fn pair(&mut self, now_ns: u64, stride: usize) -> Result<Option<(Frame, Frame)>> {
        // Produce every frame the sensor would have sent since the last call (the stream
        // starts at the first call).
        if self.next_ns == 0 {
            self.next_ns = now_ns;
        }
        // Unread for longer than the ring holds (between a session's episodes): the frames
        // before the last RING are gone, as from a driver's ring, and their numbers skipped.
        let behind = now_ns.saturating_sub(self.next_ns) / self.period_ns.max(1);
        if behind > RING as u64 && self.stop_after.is_none() {
            let skip = behind - RING as u64;
            self.seq += skip;
            self.next_ns += skip * self.period_ns;
        }
        while self.next_ns <= now_ns {
            if self.stop_after.is_some_and(|n| self.seq >= n) {
                break;
            }
            let force = self.world.lock().unwrap().force[2];
            self.seq += 1;
            self.ring.push_back(Frame {
                seq: self.seq,
                t_ns: self.next_ns,
                rgb: self.render(force),
                jpeg: None,
            });
            if self.ring.len() > RING {
                self.ring.pop_front();
            }
            self.next_ns += self.period_ns;
        }
        if self.stop_after.is_some_and(|n| self.seq >= n) {
            self.next_ns = now_ns + self.period_ns;
        }
        let Some(cur) = self.ring.back().cloned() else {
            return Ok(None);
        };
        let prev_idx = self.ring.len().saturating_sub(1 + stride);
        Ok(Some((cur, self.ring[prev_idx].clone())))
    }

    fn frames_after(&mut self, after: u64) -> Vec<Frame> {
        self.ring
            .iter()
            .filter(|f| f.seq > after)
            .cloned()
            .collect()
    }
}

/// Rotation/translation of a pose, for tests.
pub fn pose_parts(p: &Pose) -> ([[f64; 3]; 3], [f64; 3]) {
    (pose_rotation(p), pose_translation(p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::{matmul3, rotation_angle, rpy_matrix};

    fn orthonormality_error(r: &[[f64; 3]; 3]) -> f64 {
        let mut e: f64 = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                e = e.max((d - f64::from(i == j)).abs());
            }
        }
        e
    }

    #[test]
    fn tracking_a_rotated_target_keeps_the_pose_a_rotation() {
        let t = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let tc = t.clone();
        let mut sim = SimRobot::new(
            SimConfig::default(),
            Arc::new(move || tc.load(std::sync::atomic::Ordering::SeqCst)),
        );
        let home = home_pose();
        // A half turn about the tool axis: entry-wise interpolation passes through a matrix of
        // rank 1 on the way (the x and y columns shrink towards zero).
        let r = matmul3(&pose_rotation(&home), &rpy_matrix(0.0, 0.0, 3.0));
        sim.command(&pose_from(r, pose_translation(&home)), 0.0)
            .unwrap();
        let mut last = f64::INFINITY;
        for step in 1..=40 {
            t.store(step * 20_000_000, std::sync::atomic::Ordering::SeqCst);
            let s = sim.read().unwrap();
            let rs = pose_rotation(&s.o_t_ee);
            assert!(orthonormality_error(&rs) < 1e-9, "step {step}: {rs:?}");
            let left = rotation_angle(&rs, &r);
            assert!(
                left <= last + 1e-12,
                "step {step}: moving away from the target"
            );
            last = left;
        }
        assert!(last < 1e-3, "{last}");
    }
}
