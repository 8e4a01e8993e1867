//! The safety guard between the policy and the arm. Always on; every limit has a conservative
//! default and can be set from flags or a TOML file. Every intervention is reported with its
//! reason so it can be logged.

use crate::io::{pose_from, pose_rotation, pose_translation, rotation_angle, Pose, RobotState};
use anyhow::{Context, Result};
use serde::Deserialize;

#[derive(Clone, Debug, Deserialize, serde::Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyLimits {
    /// Workspace box for the end-effector position in the base frame (m).
    pub workspace_min: [f64; 3],
    pub workspace_max: [f64; 3],
    /// Largest translation one control step may command (m).
    pub max_step_translation: f64,
    /// Largest rotation one control step may command (rad).
    pub max_step_rotation: f64,
    /// Largest commanded end-effector speed (m/s), translation per step × rate.
    pub max_speed: f64,
    /// Stop when |O_F_ext_hat_K| (force part) exceeds this (N).
    pub max_force: f64,
    /// Hold when the newest camera or tactile frame is older than this (ms).
    pub stale_ms: f64,
}

impl Default for SafetyLimits {
    fn default() -> Self {
        SafetyLimits {
            workspace_min: [0.25, -0.35, 0.05],
            workspace_max: [0.75, 0.35, 0.65],
            max_step_translation: 0.01,
            max_step_rotation: 0.05,
            max_speed: 0.10,
            max_force: 30.0,
            stale_ms: 250.0,
        }
    }
}

impl SafetyLimits {
    pub fn from_toml_file(path: &std::path::Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}: invalid safety limits", path.display()))
    }
}

/// What the guard decided for one step.
#[derive(Clone, Debug, PartialEq)]
pub enum Verdict {
    /// Send this target (possibly clamped: `clamped` says why).
    Execute {
        target: Pose,
        clamped: Option<String>,
    },
    /// Keep the current pose this step.
    Hold(String),
    /// End the episode and stop the arm.
    Stop(String),
}

pub struct SafetyGuard {
    pub limits: SafetyLimits,
    pub hz: f64,
}

impl SafetyGuard {
    pub fn new(limits: SafetyLimits, hz: f64) -> Self {
        SafetyGuard { limits, hz }
    }

    /// Check a proposed target against the state and the sensors' ages.
    pub fn check(&self, state: &RobotState, target: &Pose, newest_frame_age_ms: f64) -> Verdict {
        let l = &self.limits;
        let f = state.force_norm();
        if !f.is_finite() || f > l.max_force {
            return Verdict::Stop(format!(
                "external force {f:.1} N over the limit {:.1} N",
                l.max_force
            ));
        }
        if newest_frame_age_ms > l.stale_ms {
            return Verdict::Hold(format!(
                "stale sensor: newest frame is {newest_frame_age_ms:.0} ms old (limit {:.0} ms)",
                l.stale_ms
            ));
        }
        if target.iter().any(|v| !v.is_finite()) {
            return Verdict::Hold("policy produced a non-finite target".into());
        }
        let cur = pose_translation(&state.o_t_ee);
        let mut t = pose_translation(target);
        let mut why = Vec::new();
        // The target into the workspace box first, then the step towards it limited, so that an
        // arm that starts outside the box is brought in at the step limit, never in one jump.
        for i in 0..3 {
            let c = t[i].clamp(l.workspace_min[i], l.workspace_max[i]);
            if c != t[i] {
                why.push(format!(
                    "axis {} clamped to the workspace box",
                    ["x", "y", "z"][i]
                ));
                t[i] = c;
            }
        }
        // Per-step translation, and speed at the control rate, whichever is tighter.
        let max_step = l.max_step_translation.min(l.max_speed / self.hz);
        let d: Vec<f64> = (0..3).map(|i| t[i] - cur[i]).collect();
        let n = d.iter().map(|v| v * v).sum::<f64>().sqrt();
        if n > max_step {
            let s = max_step / n;
            for i in 0..3 {
                t[i] = cur[i] + d[i] * s;
            }
            why.push(format!(
                "step {:.1} mm clamped to {:.1} mm",
                n * 1e3,
                max_step * 1e3
            ));
        }
        let r_cur = pose_rotation(&state.o_t_ee);
        let mut r = pose_rotation(target);
        let ang = rotation_angle(&r_cur, &r);
        if ang > l.max_step_rotation {
            // Interpolate on the rotation by scaling its axis-angle: R = R_cur·exp(s·log(R_curᵀR)).
            r = slerp(&r_cur, &r, l.max_step_rotation / ang);
            why.push(format!(
                "rotation {:.3} rad clamped to {:.3} rad",
                ang, l.max_step_rotation
            ));
        }
        Verdict::Execute {
            target: pose_from(r, t),
            clamped: (!why.is_empty()).then(|| why.join("; ")),
        }
    }
}

/// Rotation a fraction `s` of the way from `a` to `b` (Rodrigues on the relative rotation).
fn slerp(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3], s: f64) -> [[f64; 3]; 3] {
    // rel = aᵀ b
    let mut rel = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            rel[i][j] = (0..3).map(|k| a[k][i] * b[k][j]).sum();
        }
    }
    let ang = ((rel[0][0] + rel[1][1] + rel[2][2] - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos();
    if ang < 1e-9 {
        return *a;
    }
    let k = 1.0 / (2.0 * ang.sin());
    let axis = [
        (rel[2][1] - rel[1][2]) * k,
        (rel[0][2] - rel[2][0]) * k,
        (rel[1][0] - rel[0][1]) * k,
    ];
    let th = ang * s;
    let (st, ct) = th.sin_cos();
    let [x, y, z] = axis;
    let c1 = 1.0 - ct;
    let rot = [
        [ct + x * x * c1, x * y * c1 - z * st, x * z * c1 + y * st],
        [y * x * c1 + z * st, ct + y * y * c1, y * z * c1 - x * st],
        [z * x * c1 - y * st, z * y * c1 + x * st, ct + z * z * c1],
    ];
    crate::io::matmul3(a, &rot)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::{rpy_matrix, sim::home_pose};

    fn state() -> RobotState {
        RobotState {
            q: [0.0; 7],
            dq: [0.0; 7],
            o_t_ee: home_pose(),
            o_f_ext_hat_k: [0.0; 6],
            gripper_width: 0.08,
            gripper_closed: false,
        }
    }

    #[test]
    fn a_large_step_is_clamped_to_the_limit() {
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0);
        let mut target = home_pose();
        target[12] += 0.05;
        let Verdict::Execute { target: t, clamped } = g.check(&state(), &target, 0.0) else {
            panic!()
        };
        assert!((t[12] - home_pose()[12] - 0.01).abs() < 1e-9);
        assert!(clamped.unwrap().contains("clamped"));
    }

    #[test]
    fn the_workspace_box_holds() {
        let g = SafetyGuard::new(
            SafetyLimits {
                max_step_translation: 1.0,
                max_speed: 100.0,
                ..Default::default()
            },
            10.0,
        );
        let mut target = home_pose();
        target[14] = -1.0;
        let Verdict::Execute { target: t, .. } = g.check(&state(), &target, 0.0) else {
            panic!()
        };
        assert!((t[14] - 0.05).abs() < 1e-12);
    }

    #[test]
    fn an_arm_outside_the_box_is_brought_in_at_the_step_limit() {
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0);
        let mut s = state();
        s.o_t_ee[14] = 0.80; // above the box
        let Verdict::Execute { target: t, .. } = g.check(&s, &s.o_t_ee.clone(), 0.0) else {
            panic!()
        };
        assert!((t[14] - 0.79).abs() < 1e-9, "{}", t[14]);
    }

    #[test]
    fn rotation_is_clamped_along_the_geodesic() {
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0);
        let r = crate::io::matmul3(
            &crate::io::pose_rotation(&home_pose()),
            &rpy_matrix(0.0, 0.0, 0.5),
        );
        let target = pose_from(r, crate::io::pose_translation(&home_pose()));
        let Verdict::Execute { target: t, clamped } = g.check(&state(), &target, 0.0) else {
            panic!()
        };
        let got = rotation_angle(&pose_rotation(&home_pose()), &pose_rotation(&t));
        assert!((got - 0.05).abs() < 1e-9, "{got}");
        assert!(clamped.is_some());
    }

    #[test]
    fn force_over_the_limit_stops_and_stale_sensors_hold() {
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0);
        let mut s = state();
        s.o_f_ext_hat_k[2] = 31.0;
        assert!(matches!(g.check(&s, &home_pose(), 0.0), Verdict::Stop(r) if r.contains("31.0 N")));
        assert!(
            matches!(g.check(&state(), &home_pose(), 400.0), Verdict::Hold(r) if r.contains("stale"))
        );
    }

    #[test]
    fn limits_come_from_toml() {
        let l: SafetyLimits = toml::from_str("max_force = 12.5\nstale_ms = 100").unwrap();
        assert_eq!(l.max_force, 12.5);
        assert_eq!(
            l.max_step_translation,
            SafetyLimits::default().max_step_translation
        );
        assert!(toml::from_str::<SafetyLimits>("max_forse = 1").is_err());
    }
}
