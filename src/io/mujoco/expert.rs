//! The scripted expert: the demonstrations' operator in the simulator, in phases, with
//! seeded noise.

use super::*;
use super::{matmul3, pose_rotation, pose_translation, RobotState};
use anyhow::Result;

/// A small seeded generator (SplitMix64) for the expert's noise: reproducible from the seed.
pub(super) struct Noise(u64);

impl Noise {
    pub(super) fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box–Muller).
    pub(super) fn normal(&mut self) -> f64 {
        let u = self.next().max(1e-12);
        let v = self.next();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Phase {
    Approach,
    Descend,
    /// Touched the base off the hole: press a little and feel where the contact is.
    Press {
        n: u32,
    },
    /// Back off and move over the estimate touch gave.
    Correct {
        lift: u32,
    },
    Insert,
    Done,
}

/// The scripted expert (`record --operator scripted` on the simulated arm): approaches a
/// noisy estimate of the hole (the scene's true pose with seeded noise of a visual
/// localisation: σ 1 mm per axis, 0.5° in yaw), descends, and when the peg presses on the
/// base's top instead of entering, corrects by touch: the contact's centre on the peg's face,
/// from the wrench's torque about the tip (`c = (−τy, τx)/Fz`), lies on the supported side, so
/// the estimate moves the other way; without a usable direction it searches on a spiral.
/// Inserted to depth, it holds.
pub struct Expert {
    pub(super) world: Handle,
    pub(super) episode: Option<u64>,
    pub(super) est: [f64; 2],
    pub(super) est_yaw: f64,
    pub(super) phase: Phase,
    pub(super) noise: Noise,
    pub corrections: u32,
    pub(super) spiral: f64,
    /// The contact centre summed over a press, and the samples in it.
    pub(super) feel: [f64; 2],
    pub(super) feels: u32,
    /// The correction's step (halved each time touch says the last one went too far).
    pub(super) step: f64,
    pub(super) last_dir: [f64; 2],
    /// The peg tip relative to the tcp with the peg upright (m, base frame): the expert knows
    /// the in-hand pose and aims the tip, not the tcp, at the hole.
    pub(super) aim: [f64; 3],
    /// The hand's orientation that holds the peg upright at the estimated yaw.
    pub(super) hand: [[f64; 3]; 3],
}

impl Expert {
    pub fn new(world: Handle) -> Expert {
        Expert {
            world,
            episode: None,
            est: [0.0; 2],
            est_yaw: 0.0,
            phase: Phase::Approach,
            noise: Noise(0),
            corrections: 0,
            spiral: 0.0,
            feel: [0.0; 2],
            feels: 0,
            step: 0.0,
            last_dir: [0.0; 2],
            aim: [0.0; 3],
            hand: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
        }
    }

    pub(super) fn start_episode(&mut self, info: &SceneInfo) {
        self.noise = Noise(info.seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ 0x5EED);
        let clip = |v: f64, m: f64| v.clamp(-m, m);
        self.est = [
            info.hole[0] + clip(0.001 * self.noise.normal(), 0.003),
            info.hole[1] + clip(0.001 * self.noise.normal(), 0.003),
        ];
        self.est_yaw = info.yaw + clip(0.5f64.to_radians() * self.noise.normal(), 0.02);
        self.phase = Phase::Approach;
        self.corrections = 0;
        self.spiral = 0.0;
        self.step = (2.0 * info.clearance).clamp(0.0006, 0.0015);
        self.last_dir = [0.0; 2];
        self.hand = upright_hand(self.est_yaw, info.inhand_rot_deg);
        let t = info.tip_tcp_mm;
        let r = &self.hand;
        self.aim =
            std::array::from_fn(|i| (r[i][0] * t[0] + r[i][1] * t[1] + r[i][2] * t[2]) * 1e-3);
    }

    /// The tip's position when the tcp is at `p` and the hand holds the peg upright.
    pub(super) fn tip_of(&self, p: [f64; 3]) -> [f64; 3] {
        [p[0] + self.aim[0], p[1] + self.aim[1], p[2] + self.aim[2]]
    }

    /// [`Self::towards`] a goal for the peg's tip.
    pub(super) fn tip_towards(
        &self,
        s: &RobotState,
        tip_goal: [f64; 3],
        max_step: f64,
    ) -> [f64; 6] {
        let g = [
            tip_goal[0] - self.aim[0],
            tip_goal[1] - self.aim[1],
            tip_goal[2] - self.aim[2],
        ];
        self.towards(s, g, max_step)
    }

    /// `[dx, dy, dz, droll, dpitch, dyaw]` towards position `goal` (each axis step-limited)
    /// and the peg upright at the estimated yaw.
    pub(super) fn towards(&self, s: &RobotState, goal: [f64; 3], max_step: f64) -> [f64; 6] {
        let p = pose_translation(&s.o_t_ee);
        let mut d = [goal[0] - p[0], goal[1] - p[1], goal[2] - p[2]];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if n > max_step {
            d = d.map(|v| v * max_step / n);
        }
        let want = self.hand;
        let r = pose_rotation(&s.o_t_ee);
        // Rotation vector of want·rᵀ (small angles: roll, pitch, yaw deltas).
        let m = matmul3(&want, &transpose(&r));
        let mut w = [
            0.5 * (m[2][1] - m[1][2]),
            0.5 * (m[0][2] - m[2][0]),
            0.5 * (m[1][0] - m[0][1]),
        ];
        let wn = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        if wn > 0.03 {
            w = w.map(|v| v * 0.03 / wn);
        }
        [d[0], d[1], d[2], w[0], w[1], w[2]]
    }
}

pub(super) fn transpose(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[j][i]))
}

impl crate::io::teleop::Teleop for Expert {
    fn describe(&self) -> String {
        "scripted expert (noisy visual estimate, touch-driven correction)".into()
    }

    fn action(&mut self, _step: u64) -> Result<Vec<f32>> {
        let (s, info, tip) = {
            let w = self.world.lock().unwrap();
            (w.state.clone(), w.info.clone(), w.tip)
        };
        if self.episode != Some(info.seed) {
            self.episode = Some(info.seed);
            self.start_episode(&info);
        }
        // Positions below are the peg tip's (the tcp plus the in-hand offset it knows).
        let p = self.tip_of(pose_translation(&s.o_t_ee));
        let top = info.hole[2];
        let f = s.o_f_ext_hat_k;
        let d = match self.phase {
            Phase::Approach => {
                let goal = [self.est[0], self.est[1], top + 0.02];
                let a = self.tip_towards(&s, goal, 0.008);
                let lat = ((goal[0] - p[0]).powi(2) + (goal[1] - p[1]).powi(2)).sqrt();
                if lat < 0.0008 && (goal[2] - p[2]).abs() < 0.002 {
                    self.phase = Phase::Descend;
                }
                a
            }
            Phase::Descend => {
                let in_hole = p[2] < top - 0.004;
                if in_hole {
                    self.phase = Phase::Insert;
                } else if f[2] > 1.5 {
                    self.phase = Phase::Press { n: 0 };
                    self.feel = [0.0; 2];
                    self.feels = 0;
                }
                let dz = if p[2] > top + 0.008 { 0.006 } else { 0.002 };
                self.tip_towards(&s, [self.est[0], self.est[1], p[2] - dz], 0.008)
            }
            Phase::Press { n } => {
                if p[2] < top - 0.004 {
                    self.phase = Phase::Insert;
                } else if n >= 3 && self.feels > 0 {
                    // The contact's centre on the peg's face, relative to the tip: on the
                    // supported side, so the hole lies the other way.
                    let k = 1.0 / self.feels as f64;
                    let c = [self.feel[0] * k, self.feel[1] * k];
                    let cn = (c[0] * c[0] + c[1] * c[1]).sqrt();
                    let dir = if cn > 0.001 {
                        [-c[0] / cn, -c[1] / cn]
                    } else {
                        // The whole face is supported: try the next direction of a spiral.
                        self.spiral += 1.0;
                        let a = self.spiral * 2.4;
                        [a.cos(), a.sin()]
                    };
                    // Touch says the last step went past the hole: halve the next.
                    if dir[0] * self.last_dir[0] + dir[1] * self.last_dir[1] < -0.3 {
                        self.step = (self.step * 0.5).max(0.00015);
                    }
                    self.last_dir = dir;
                    self.est = [p[0] + dir[0] * self.step, p[1] + dir[1] * self.step];
                    self.corrections += 1;
                    self.phase = Phase::Correct { lift: 0 };
                } else {
                    if f[2] > 1.0 {
                        self.feel[0] += -f[4] / f[2];
                        self.feel[1] += f[3] / f[2];
                        self.feels += 1;
                    }
                    self.phase = Phase::Press { n: n + 1 };
                }
                // A light press where the peg is (about 3 N through the impedance).
                self.tip_towards(&s, [p[0], p[1], top - 0.002], 0.003)
            }
            Phase::Correct { lift } => {
                // Back off 2 mm, move over the new estimate, then descend again.
                let goal = [self.est[0], self.est[1], top + 0.002];
                let a = self.tip_towards(&s, goal, 0.004);
                let lat = ((goal[0] - p[0]).powi(2) + (goal[1] - p[1]).powi(2)).sqrt();
                self.phase = if (lat < 0.0003 && p[2] > top + 0.001) || lift > 8 {
                    Phase::Descend
                } else {
                    Phase::Correct { lift: lift + 1 }
                };
                a
            }
            Phase::Insert => {
                let goal_z = top - info.goal_depth - 0.004;
                if p[2] < goal_z + 0.001 {
                    self.phase = Phase::Done;
                }
                // Follow the hole: no lateral command of its own, the grasp's give centres it.
                self.tip_towards(&s, [p[0], p[1], goal_z], 0.003)
            }
            Phase::Done => self.tip_towards(&s, [p[0], p[1], p[2]], 0.001),
        };
        if std::env::var_os("TACFILM_EXPERT_DEBUG").is_some() {
            eprintln!(
                "expert {:?} p=({:.4},{:.4},{:.4}) est=({:.4},{:.4}) hole=({:.4},{:.4}) tip=({:.4},{:.4},{:.4}) f=({:.2},{:.2},{:.2}) tau=({:.3},{:.3})",
                self.phase, p[0], p[1], p[2], self.est[0], self.est[1], info.hole[0], info.hole[1],
                tip[0], tip[1], tip[2], f[0], f[1], f[2], f[3], f[4]
            );
        }
        let mut a: Vec<f32> = d.iter().map(|&v| v as f32).collect();
        a.push(1.0);
        Ok(a)
    }
}

/// The shared operator's device for `record --teleop scripted`: the expert on the simulated
/// arm when one runs.
pub fn scripted_expert() -> Option<Expert> {
    current().map(Expert::new)
}
