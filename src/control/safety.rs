//! The safety guard between the policy and the arm. Always on; every limit has a conservative
//! default and can be set from flags or a TOML file. Every intervention is reported with its
//! reason so it can be logged.

use crate::io::{
    pose_from, pose_rotation, pose_translation, rotation_angle, rotation_slerp, Pose, RobotState,
};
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

/// The published motion envelope of the arms we drive (Franka Panda/FER and FR3: where they
/// differ, the tighter of the two). Limits inside it are accepted as they are; a limit beyond it
/// needs an explicit override and is written to the episode log.
pub struct ArmEnvelope {
    /// Cartesian translation speed (m/s): Panda's datasheet limit (FR3 allows 3.0).
    pub max_speed: f64,
    /// Cartesian rotation speed (rad/s): both datasheets.
    pub max_rotation_speed: f64,
    /// External force (N) the guard may let through before stopping. Not a datasheet figure: the
    /// arm's own reflexes are configured at 20 N in libfranka's examples and contact-rich
    /// insertions stay under 30 N, so a guard that tolerates more than 100 N is not guarding.
    pub max_force: f64,
    /// Sensor age (ms) the guard may accept: an observation older than a second is not live.
    pub max_stale_ms: f64,
    /// Centre of the reach sphere: the shoulder (joint 2) axis, 0.333 m above the base.
    pub reach_center: [f64; 3],
    /// Reach of the flange (0.855 m, datasheet) plus the Franka Hand's TCP offset (0.1034 m).
    pub reach_radius: f64,
}

pub const ARM_ENVELOPE: ArmEnvelope = ArmEnvelope {
    max_speed: 1.7,
    max_rotation_speed: 2.5,
    max_force: 100.0,
    max_stale_ms: 1000.0,
    reach_center: [0.0, 0.0, 0.333],
    reach_radius: 0.855 + 0.1034,
};

impl SafetyLimits {
    pub fn from_toml_file(path: &std::path::Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}: invalid safety limits", path.display()))
    }

    /// Checks the limits for a loop at `hz`. Every limit must be finite and positive and the box
    /// non-empty and inside the arm's reach, always. Limits beyond [`ARM_ENVELOPE`] are refused
    /// unless `allow_beyond_envelope`; then they are returned, one line each, for the log.
    pub fn validate(&self, hz: f64, allow_beyond_envelope: bool) -> Result<Vec<String>> {
        anyhow::ensure!(
            hz.is_finite() && hz > 0.0,
            "control rate {hz} Hz: must be finite and positive"
        );
        let positive = [
            ("max_step_translation", self.max_step_translation, "m"),
            ("max_step_rotation", self.max_step_rotation, "rad"),
            ("max_speed", self.max_speed, "m/s"),
            ("max_force", self.max_force, "N"),
            ("stale_ms", self.stale_ms, "ms"),
        ];
        for (name, v, unit) in positive {
            anyhow::ensure!(
                v.is_finite() && v > 0.0,
                "safety limit {name} = {v} {unit}: must be finite and positive"
            );
        }
        anyhow::ensure!(
            self.max_step_rotation <= std::f64::consts::PI,
            "safety limit max_step_rotation = {} rad: a rotation step cannot exceed π",
            self.max_step_rotation
        );
        for i in 0..3 {
            let (lo, hi) = (self.workspace_min[i], self.workspace_max[i]);
            let axis = ["x", "y", "z"][i];
            anyhow::ensure!(
                lo.is_finite() && hi.is_finite(),
                "safety limit workspace_min/max.{axis} = [{lo}, {hi}] m: must be finite"
            );
            anyhow::ensure!(
                lo < hi,
                "safety limit workspace {axis}: workspace_min {lo} m must be below workspace_max {hi} m"
            );
        }
        let e = &ARM_ENVELOPE;
        for corner in 0..8 {
            let p: [f64; 3] = std::array::from_fn(|i| {
                if corner >> i & 1 == 0 {
                    self.workspace_min[i]
                } else {
                    self.workspace_max[i]
                }
            });
            let d = (0..3)
                .map(|i| (p[i] - e.reach_center[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            anyhow::ensure!(
                d <= e.reach_radius,
                "safety limit workspace: corner ({:.3}, {:.3}, {:.3}) m is {:.3} m from the \
                 shoulder, beyond the arm's reach of {:.3} m",
                p[0],
                p[1],
                p[2],
                d,
                e.reach_radius
            );
        }
        let mut beyond = Vec::new();
        let mut over = |what: String| beyond.push(what);
        if self.max_force > e.max_force {
            over(format!(
                "max_force {} N > {} N",
                self.max_force, e.max_force
            ));
        }
        if self.max_speed > e.max_speed {
            over(format!(
                "max_speed {} m/s > {} m/s",
                self.max_speed, e.max_speed
            ));
        }
        if self.max_step_translation * hz > e.max_speed {
            over(format!(
                "max_step_translation {} m at {hz} Hz is {:.3} m/s > {} m/s",
                self.max_step_translation,
                self.max_step_translation * hz,
                e.max_speed
            ));
        }
        if self.max_step_rotation * hz > e.max_rotation_speed {
            over(format!(
                "max_step_rotation {} rad at {hz} Hz is {:.3} rad/s > {} rad/s",
                self.max_step_rotation,
                self.max_step_rotation * hz,
                e.max_rotation_speed
            ));
        }
        if self.stale_ms > e.max_stale_ms {
            over(format!(
                "stale_ms {} ms > {} ms",
                self.stale_ms, e.max_stale_ms
            ));
        }
        anyhow::ensure!(
            beyond.is_empty() || allow_beyond_envelope,
            "safety limits beyond the arm's envelope: {} (pass --override-envelope to run anyway)",
            beyond.join("; ")
        );
        Ok(beyond)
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
    /// The limits that were let beyond the arm's envelope by an explicit override.
    pub overrides: Vec<String>,
}

impl SafetyGuard {
    /// A guard for a loop at `hz`; refuses limits that [`SafetyLimits::validate`] refuses.
    pub fn new(limits: SafetyLimits, hz: f64, allow_beyond_envelope: bool) -> Result<Self> {
        let overrides = limits.validate(hz, allow_beyond_envelope)?;
        Ok(SafetyGuard {
            limits,
            hz,
            overrides,
        })
    }

    /// Why the measured state alone ends the episode, if it does: a non-finite reading (the
    /// state cannot be trusted to steer by) or an external force over the limit. Checked at every
    /// step, whether or not an action is ready.
    pub fn state_fault(&self, state: &RobotState) -> Option<String> {
        let fields: [(&str, &[f64]); 5] = [
            ("O_T_EE", &state.o_t_ee),
            ("O_F_ext_hat_K", &state.o_f_ext_hat_k),
            ("q", &state.q),
            ("dq", &state.dq),
            ("gripper_width", std::slice::from_ref(&state.gripper_width)),
        ];
        for (name, v) in fields {
            if v.iter().any(|x| !x.is_finite()) {
                return Some(format!("robot state {name} has non-finite values"));
            }
        }
        let f = state.force_norm();
        (f > self.limits.max_force).then(|| {
            format!(
                "external force {f:.1} N over the limit {:.1} N",
                self.limits.max_force
            )
        })
    }

    /// The verdict for a step with no action to execute: hold for `why`, unless the state
    /// itself demands a stop.
    pub fn hold(&self, state: &RobotState, why: String) -> Verdict {
        match self.state_fault(state) {
            Some(stop) => Verdict::Stop(stop),
            None => Verdict::Hold(why),
        }
    }

    /// Check a proposed target against the state and the sensors' ages.
    pub fn check(&self, state: &RobotState, target: &Pose, newest_frame_age_ms: f64) -> Verdict {
        let l = &self.limits;
        if let Some(stop) = self.state_fault(state) {
            return Verdict::Stop(stop);
        }
        if target.iter().any(|v| !v.is_finite()) {
            return Verdict::Stop("policy produced a non-finite target".into());
        }
        if !(newest_frame_age_ms <= l.stale_ms) {
            return Verdict::Hold(format!(
                "stale sensor: newest frame is {newest_frame_age_ms:.0} ms old (limit {:.0} ms)",
                l.stale_ms
            ));
        }
        let cur = pose_translation(&state.o_t_ee);
        let mut t = pose_translation(target);
        let mut why = Vec::new();
        // The target into the workspace box first, then the step towards it limited, so that an
        // arm that starts outside the box is brought in at the step limit, never in one jump.
        // (max/min rather than clamp: a box the limits' validation would refuse cannot panic.)
        for i in 0..3 {
            let c = t[i].max(l.workspace_min[i]).min(l.workspace_max[i]);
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
            r = rotation_slerp(&r_cur, &r, l.max_step_rotation / ang);
            why.push(format!(
                "rotation {:.3} rad clamped to {:.3} rad",
                ang, l.max_step_rotation
            ));
        }
        let target = pose_from(r, t);
        if target.iter().any(|v| !v.is_finite()) {
            return Verdict::Stop("safety guard produced a non-finite target".into());
        }
        Verdict::Execute {
            target,
            clamped: (!why.is_empty()).then(|| why.join("; ")),
        }
    }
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
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0, false).unwrap();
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
            true,
        )
        .unwrap();
        assert_eq!(g.overrides.len(), 2, "{:?}", g.overrides);
        let mut target = home_pose();
        target[14] = -1.0;
        let Verdict::Execute { target: t, .. } = g.check(&state(), &target, 0.0) else {
            panic!()
        };
        assert!((t[14] - 0.05).abs() < 1e-12);
    }

    #[test]
    fn an_arm_outside_the_box_is_brought_in_at_the_step_limit() {
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0, false).unwrap();
        let mut s = state();
        s.o_t_ee[14] = 0.80; // above the box
        let Verdict::Execute { target: t, .. } = g.check(&s, &s.o_t_ee.clone(), 0.0) else {
            panic!()
        };
        assert!((t[14] - 0.79).abs() < 1e-9, "{}", t[14]);
    }

    #[test]
    fn rotation_is_clamped_along_the_geodesic() {
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0, false).unwrap();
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
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0, false).unwrap();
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

    fn refused(l: SafetyLimits) -> String {
        format!("{:#}", l.validate(10.0, true).unwrap_err())
    }

    #[test]
    fn negative_zero_and_non_finite_limits_are_refused_even_with_the_override() {
        let d = SafetyLimits::default;
        for (l, field) in [
            (
                SafetyLimits {
                    max_step_translation: -0.5,
                    ..d()
                },
                "max_step_translation",
            ),
            (
                SafetyLimits {
                    max_step_translation: 0.0,
                    ..d()
                },
                "max_step_translation",
            ),
            (
                SafetyLimits {
                    max_step_rotation: -0.05,
                    ..d()
                },
                "max_step_rotation",
            ),
            (
                SafetyLimits {
                    max_step_rotation: 4.0,
                    ..d()
                },
                "max_step_rotation",
            ),
            (
                SafetyLimits {
                    max_speed: f64::NAN,
                    ..d()
                },
                "max_speed",
            ),
            (
                SafetyLimits {
                    max_force: f64::NAN,
                    ..d()
                },
                "max_force",
            ),
            (
                SafetyLimits {
                    max_force: f64::INFINITY,
                    ..d()
                },
                "max_force",
            ),
            (
                SafetyLimits {
                    max_force: -1.0,
                    ..d()
                },
                "max_force",
            ),
            (
                SafetyLimits {
                    stale_ms: f64::NAN,
                    ..d()
                },
                "stale_ms",
            ),
        ] {
            let e = refused(l);
            assert!(e.contains(field), "{e}");
        }
        assert!(SafetyLimits::default().validate(f64::NAN, true).is_err());
        assert!(SafetyLimits::default().validate(0.0, true).is_err());
    }

    #[test]
    fn an_empty_non_finite_or_unreachable_box_is_refused() {
        let d = SafetyLimits::default;
        let e = refused(SafetyLimits {
            workspace_min: [0.75, -0.35, 0.05],
            workspace_max: [0.25, 0.35, 0.65],
            ..d()
        });
        assert!(e.contains("workspace x"), "{e}");
        let e = refused(SafetyLimits {
            workspace_min: [0.25, f64::NAN, 0.05],
            ..d()
        });
        assert!(e.contains("finite"), "{e}");
        let e = refused(SafetyLimits {
            workspace_max: [0.75, 0.35, 0.65 + 16.0],
            ..d()
        });
        assert!(e.contains("reach"), "{e}");
        // A box the size of a point is empty too.
        let e = refused(SafetyLimits {
            workspace_min: [0.5, 0.0, 0.3],
            workspace_max: [0.5, 0.1, 0.4],
            ..d()
        });
        assert!(e.contains("below"), "{e}");
    }

    #[test]
    fn limits_beyond_the_envelope_need_the_override_and_are_listed() {
        let l = SafetyLimits {
            max_force: 1e9,
            ..Default::default()
        };
        let e = format!("{:#}", l.validate(10.0, false).unwrap_err());
        assert!(
            e.contains("max_force") && e.contains("--override-envelope"),
            "{e}"
        );
        assert_eq!(l.validate(10.0, true).unwrap().len(), 1);
        // A step that is within the envelope at 10 Hz is beyond it at 100 Hz.
        let l = SafetyLimits {
            max_step_translation: 0.05,
            ..Default::default()
        };
        assert!(l.validate(10.0, false).unwrap().is_empty());
        assert!(l.validate(100.0, false).is_err());
        assert!(SafetyGuard::new(
            SafetyLimits {
                max_speed: 5.0,
                ..Default::default()
            },
            10.0,
            false
        )
        .is_err());
        assert!(SafetyLimits::default()
            .validate(10.0, false)
            .unwrap()
            .is_empty());
    }

    #[test]
    fn a_hold_still_stops_on_force_and_on_a_non_finite_state() {
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0, false).unwrap();
        assert!(matches!(
            g.hold(&state(), "waiting".into()),
            Verdict::Hold(_)
        ));
        let mut s = state();
        s.o_f_ext_hat_k[2] = 100.0;
        assert!(matches!(g.hold(&s, "waiting".into()), Verdict::Stop(r) if r.contains("100.0 N")));
        let mut s = state();
        s.o_f_ext_hat_k[0] = f64::NAN;
        assert!(
            matches!(g.hold(&s, "waiting".into()), Verdict::Stop(r) if r.contains("non-finite"))
        );
        let mut s = state();
        s.o_t_ee[13] = f64::INFINITY;
        assert!(matches!(g.check(&s, &home_pose(), 0.0), Verdict::Stop(r) if r.contains("O_T_EE")));
    }

    #[test]
    fn a_non_finite_target_or_sensor_age_never_executes() {
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0, false).unwrap();
        let mut t = home_pose();
        t[12] = f64::NAN;
        assert!(matches!(g.check(&state(), &t, 0.0), Verdict::Stop(_)));
        assert!(matches!(
            g.check(&state(), &home_pose(), f64::NAN),
            Verdict::Hold(_)
        ));
    }

    #[test]
    fn a_half_turn_target_is_clamped_to_a_proper_rotation() {
        // 180° about z: the axis-angle of the relative rotation is singular here.
        let g = SafetyGuard::new(SafetyLimits::default(), 10.0, false).unwrap();
        let r = crate::io::matmul3(
            &crate::io::pose_rotation(&home_pose()),
            &rpy_matrix(0.0, 0.0, std::f64::consts::PI),
        );
        let target = pose_from(r, crate::io::pose_translation(&home_pose()));
        let Verdict::Execute { target: t, .. } = g.check(&state(), &target, 0.0) else {
            panic!()
        };
        let got = rotation_angle(&pose_rotation(&home_pose()), &pose_rotation(&t));
        assert!((got - 0.05).abs() < 1e-9, "{got}");
        let rt = pose_rotation(&t);
        let rtr = crate::io::matmul3(
            &rt,
            &[
                [rt[0][0], rt[1][0], rt[2][0]],
                [rt[0][1], rt[1][1], rt[2][1]],
                [rt[0][2], rt[1][2], rt[2][2]],
            ],
        );
        for i in 0..3 {
            for j in 0..3 {
                assert!((rtr[i][j] - f64::from(i == j)).abs() < 1e-12);
            }
        }
    }
}
