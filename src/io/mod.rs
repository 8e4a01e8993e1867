//! The devices a policy step reads and commands, behind small traits so that the real
//! drivers, replayed logs and synthetic sources are interchangeable.

pub mod clock;
pub mod digit;
pub mod digit_background;
pub mod franka;
pub mod mujoco;
pub mod perturb;
pub mod replay;
pub mod sim;
pub mod sources;
pub mod spacemouse;
pub mod teleop;
pub mod v4l2;

pub use clock::Clock;

use anyhow::Result;
use image::RgbImage;

/// A homogeneous transform, column-major as libfranka's `O_T_EE`.
pub type Pose = [f64; 16];

pub fn pose_translation(p: &Pose) -> [f64; 3] {
    [p[12], p[13], p[14]]
}

/// The rotation block of a column-major pose as rows.
pub fn pose_rotation(p: &Pose) -> [[f64; 3]; 3] {
    [[p[0], p[4], p[8]], [p[1], p[5], p[9]], [p[2], p[6], p[10]]]
}

pub fn pose_from(rot: [[f64; 3]; 3], t: [f64; 3]) -> Pose {
    [
        rot[0][0], rot[1][0], rot[2][0], 0.0, rot[0][1], rot[1][1], rot[2][1], 0.0, rot[0][2],
        rot[1][2], rot[2][2], 0.0, t[0], t[1], t[2], 1.0,
    ]
}

/// Rotation matrix from roll/pitch/yaw (extrinsic XYZ, as OFT's end-effector deltas).
pub fn rpy_matrix(r: f64, p: f64, y: f64) -> [[f64; 3]; 3] {
    let (sr, cr) = r.sin_cos();
    let (sp, cp) = p.sin_cos();
    let (sy, cy) = y.sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

pub fn matmul3(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// Angle of the rotation taking `a` to `b`.
pub fn rotation_angle(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> f64 {
    // trace(aᵀb) = 1 + 2 cos θ
    let tr: f64 = (0..3)
        .map(|i| (0..3).map(|k| a[k][i] * b[k][i]).sum::<f64>())
        .sum();
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos()
}

/// What the robot reports each control step (libfranka's names).
#[derive(Clone, Debug, PartialEq)]
pub struct RobotState {
    pub q: [f64; 7],
    pub dq: [f64; 7],
    pub o_t_ee: Pose,
    /// Estimated external wrench on the end effector in the base frame, `[F; τ]`.
    pub o_f_ext_hat_k: [f64; 6],
    pub gripper_width: f64,
    pub gripper_closed: bool,
}

impl RobotState {
    /// The state an episode log recorded at one observation.
    pub fn from_observation(o: &crate::log::ObservationRecord) -> RobotState {
        RobotState {
            q: o.q,
            dq: o.dq,
            o_t_ee: o.ee_pose,
            o_f_ext_hat_k: o.wrench,
            gripper_width: o.gripper_width,
            gripper_closed: o.gripper_closed,
        }
    }

    /// OFT's proprio for a Franka: end-effector position, axis-angle orientation (scipy's
    /// `as_rotvec`, [`crate::io::rotation_log`]), and the two finger positions, cut or
    /// zero-padded to the policy's proprio dimension.
    ///
    /// A gripper pointing down is a half-turn about x, where an axis-angle's sign is decided by
    /// milliradians of tilt: the orientation components can flip between ≈ +π and −π there, as
    /// in every OFT dataset of such an arm. What they must not do is lose their magnitude.
    pub fn proprio(&self, dim: usize) -> Vec<f32> {
        let t = pose_translation(&self.o_t_ee);
        let aa = rotation_log(&pose_rotation(&self.o_t_ee));
        let mut v = vec![
            t[0],
            t[1],
            t[2],
            aa[0],
            aa[1],
            aa[2],
            self.gripper_width / 2.0,
            -self.gripper_width / 2.0,
        ];
        v.resize(dim, 0.0);
        v.into_iter().map(|x| x as f32).collect()
    }

    pub fn force_norm(&self) -> f64 {
        self.o_f_ext_hat_k[..3]
            .iter()
            .map(|f| f * f)
            .sum::<f64>()
            .sqrt()
    }
}

pub trait Robot {
    fn describe(&self) -> String;
    fn read(&mut self) -> Result<RobotState>;
    /// Move towards an end-effector target (Cartesian) and set the gripper (0 open … 1 closed).
    fn command(&mut self, target: &Pose, gripper: f64) -> Result<()>;
    /// Keep the current pose.
    fn hold(&mut self) -> Result<()>;
    /// Stop all motion and leave the arm stopped; must be safe to call more than once.
    fn stop(&mut self) -> Result<()>;
    /// Allow commands again after `stop` (the next episode of a recording session).
    fn resume(&mut self) -> Result<()> {
        anyhow::bail!("{}: cannot move again after a stop", self.describe())
    }
    /// A simulated arm in lockstep: each command or hold advances it one control period, the
    /// run's clock is its simulated time, and the loop runs unpaced (None: a real-time arm).
    fn lockstep(&self) -> Option<Lockstep> {
        None
    }
    /// The task is done (a simulator that knows the peg is in): the episode ends with this.
    fn finished(&mut self) -> Option<String> {
        None
    }
}

/// How the loop runs against a lockstep simulator.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lockstep {
    /// The policy's latency in simulated time: a chunk requested at `t` arrives at
    /// `t + latency` (None: the inference's measured wall time).
    pub latency_ms: Option<f64>,
}

/// A camera or tactile frame with its capture time (monotonic ns since the run started).
#[derive(Clone, Debug)]
pub struct Frame {
    pub seq: u64,
    pub t_ns: u64,
    pub rgb: RgbImage,
    /// The JPEG the device delivered (MJPG, with its Huffman tables), when `rgb` was decoded
    /// from it: the log stores these bytes as received instead of encoding `rgb` again.
    pub jpeg: Option<std::sync::Arc<Vec<u8>>>,
}

pub trait Camera {
    fn describe(&self) -> String;
    /// The newest frame, if any arrived since the run started.
    fn latest(&mut self, now_ns: u64) -> Result<Option<Frame>>;
}

pub trait TactileSensor {
    fn describe(&self) -> String;
    /// The no-contact background captured at start (None: frames are already subtracted).
    fn background(&self) -> Option<&RgbImage>;
    /// Frame `t` and frame `t − stride` of the sensor stream.
    fn pair(&mut self, now_ns: u64, stride: usize) -> Result<Option<(Frame, Frame)>>;
    /// Every frame still held whose `seq` is above `after`, oldest first: what the log needs to
    /// hold the sensor's whole stream. A source that keeps no history returns none (the loop
    /// then logs the pairs' frames).
    fn frames_after(&mut self, _after: u64) -> Vec<Frame> {
        Vec::new()
    }
    /// A new episode begins: a source whose background changes between episodes (the
    /// simulated DIGIT's, each episode with its own sensor gain) takes the new one here, so
    /// that [`Self::background`] is this episode's when the log records it.
    fn start_episode(&mut self) {}
}

/// Unit quaternion `[w, x, y, z]` of a rotation matrix (Shepperd's method: the largest of the
/// four candidates is computed first, so it is accurate at every angle, 180° included).
pub fn quat_from_rotation(r: &[[f64; 3]; 3]) -> [f64; 4] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let q = if tr > r[0][0].max(r[1][1]).max(r[2][2]) {
        let s = (1.0 + tr).max(0.0).sqrt() * 2.0;
        [
            0.25 * s,
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
        ]
    } else if r[0][0] >= r[1][1] && r[0][0] >= r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).max(0.0).sqrt() * 2.0;
        [
            (r[2][1] - r[1][2]) / s,
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
        ]
    } else if r[1][1] >= r[2][2] {
        let s = (1.0 - r[0][0] + r[1][1] - r[2][2]).max(0.0).sqrt() * 2.0;
        [
            (r[0][2] - r[2][0]) / s,
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
        ]
    } else {
        let s = (1.0 - r[0][0] - r[1][1] + r[2][2]).max(0.0).sqrt() * 2.0;
        [
            (r[1][0] - r[0][1]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
        ]
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    q.map(|v| v / n)
}

/// The rotation vector (axis × angle, angle in [0, π]) of a rotation matrix, through its
/// quaternion taken with `w ≥ 0` (as scipy's `Rotation.as_rotvec`). The angle comes from
/// `atan2(|v|, w)`, which stays accurate at 180°, where the skew-symmetric part of the matrix
/// vanishes and `θ / (2 sin θ)` of it is noise; there the axis's sign is the quaternion's.
pub fn rotation_log(r: &[[f64; 3]; 3]) -> [f64; 3] {
    let mut q = quat_from_rotation(r);
    if q[0] < 0.0 {
        q = q.map(|v| -v);
    }
    let n = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let angle = 2.0 * n.atan2(q[0]);
    // angle / sin(angle / 2), with sin(angle / 2) = n; 2 + θ²/12 + 7θ⁴/2880 near 0.
    let k = if angle < 1e-3 {
        2.0 + angle * angle / 12.0 + 7.0 * angle.powi(4) / 2880.0
    } else {
        angle / n
    };
    [q[1] * k, q[2] * k, q[3] * k]
}

/// The rotation matrix of a (not necessarily normalised) quaternion `[w, x, y, z]`.
pub fn rotation_from_quat(q: &[f64; 4]) -> [[f64; 3]; 3] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// The rotation a fraction `s` of the way from `a` to `b` along the shortest geodesic
/// (quaternion slerp). Every result is a proper rotation, whatever `s` and the angle.
pub fn rotation_slerp(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3], s: f64) -> [[f64; 3]; 3] {
    let qa = quat_from_rotation(a);
    let mut qb = quat_from_rotation(b);
    let mut dot: f64 = qa.iter().zip(&qb).map(|(x, y)| x * y).sum();
    // q and −q are the same rotation: take the hemisphere of the short way round.
    if dot < 0.0 {
        qb = qb.map(|v| -v);
        dot = -dot;
    }
    let q = if dot > 0.9995 {
        // Nearly equal: linear interpolation, renormalised by rotation_from_quat.
        std::array::from_fn(|i| qa[i] + s * (qb[i] - qa[i]))
    } else {
        let th = dot.min(1.0).acos();
        let (wa, wb) = (((1.0 - s) * th).sin(), (s * th).sin());
        std::array::from_fn(|i| (wa * qa[i] + wb * qb[i]) / th.sin())
    };
    rotation_from_quat(&q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rotation_log_is_exact_at_every_angle_180_degrees_included() {
        use std::f64::consts::PI;
        // Rodrigues' matrix of axis × angle, then back.
        let rot = |v: [f64; 3]| {
            let th = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            let k = if th > 0.0 {
                v.map(|x| x / th)
            } else {
                [0.0, 0.0, 1.0]
            };
            rotation_from_quat(&[
                (th / 2.0).cos(),
                k[0] * (th / 2.0).sin(),
                k[1] * (th / 2.0).sin(),
                k[2] * (th / 2.0).sin(),
            ])
        };
        for v in [
            [0.0, 0.0, 0.0],
            [1e-9, -2e-9, 0.0],
            [3e-4, 1e-4, -2e-4],
            [0.3, -0.2, 1.1],
            [PI - 1e-6, 0.0, 0.0],
            [0.0, -(PI - 1e-7), 0.0],
            [2.0, 1.5, -1.2],
        ] {
            let back = rotation_log(&rot(v));
            for i in 0..3 {
                assert!((back[i] - v[i]).abs() < 1e-8, "{v:?} -> {back:?}");
            }
        }
        // The peg-down pose: 180° about x, and a few milliradians of tilt either side. The
        // angle is within the tilt of π; θ/(2 sin θ) of the skew part gives about 0 here.
        for tilt in [0.0, 2e-3, -2e-3] {
            let r = matmul3(&rpy_matrix(PI, tilt, 0.0), &rpy_matrix(0.0, 0.0, 0.01));
            let a = rotation_log(&r);
            let th = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
            assert!((th - PI).abs() < 0.02, "tilt {tilt}: {a:?}");
            assert!(a[0].abs() > 3.1, "tilt {tilt}: {a:?}");
            let back = rot(a);
            for i in 0..3 {
                for j in 0..3 {
                    assert!((back[i][j] - r[i][j]).abs() < 1e-9, "tilt {tilt}");
                }
            }
        }
    }

    #[test]
    fn quaternions_round_trip_at_every_angle_and_slerp_is_geodesic() {
        for (r, p, y) in [
            (0.0, 0.0, 0.0),
            (0.3, -0.2, 1.1),
            (std::f64::consts::PI, 0.0, 0.0),
            (0.0, 3.1, 0.2),
            (0.0, 0.0, -3.14159),
        ] {
            let m = rpy_matrix(r, p, y);
            let back = rotation_from_quat(&quat_from_rotation(&m));
            for i in 0..3 {
                for j in 0..3 {
                    assert!((back[i][j] - m[i][j]).abs() < 1e-12, "{r} {p} {y}");
                }
            }
            let id = rpy_matrix(0.0, 0.0, 0.0);
            let total = rotation_angle(&id, &m);
            let half = rotation_slerp(&id, &m, 0.5);
            assert!((rotation_angle(&id, &half) - total / 2.0).abs() < 1e-9);
            assert!((rotation_angle(&half, &m) - total / 2.0).abs() < 1e-9);
        }
    }
}
