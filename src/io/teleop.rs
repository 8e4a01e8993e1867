//! Who drives the arm while demonstrations are recorded: the SpaceMouse, or a script.

use anyhow::Result;

/// A human (or a script) driving the arm for demonstrations: one action per control step.
pub trait Teleop {
    fn describe(&self) -> String;
    /// `[dx, dy, dz, droll, dpitch, dyaw, gripper]`, gripper −1 open … +1 closed.
    fn action(&mut self, step: u64) -> Result<Vec<f32>>;
}

/// The SpaceMouse: 6-DoF deltas through the gains; button 1 toggles the gripper.
pub struct SpaceMouseTeleop {
    pub mouse: super::spacemouse::SpaceMouse,
    pub gains: super::spacemouse::TeleopGains,
    closed: bool,
    last_buttons: u32,
}

impl SpaceMouseTeleop {
    pub fn new(
        mouse: super::spacemouse::SpaceMouse,
        gains: super::spacemouse::TeleopGains,
    ) -> Self {
        SpaceMouseTeleop {
            mouse,
            gains,
            closed: false,
            last_buttons: 0,
        }
    }
}

impl Teleop for SpaceMouseTeleop {
    fn describe(&self) -> String {
        format!("SpaceMouse {}", self.mouse.path().display())
    }

    fn action(&mut self, _step: u64) -> Result<Vec<f32>> {
        let s = self.mouse.state()?;
        if s.buttons & 1 != 0 && self.last_buttons & 1 == 0 {
            self.closed = !self.closed;
        }
        self.last_buttons = s.buttons;
        let d = super::spacemouse::teleop_delta(&s, &self.gains);
        let mut a: Vec<f32> = d.iter().map(|&v| v as f32).collect();
        a.push(if self.closed { 1.0 } else { -1.0 });
        Ok(a)
    }
}

/// A scripted operator (tests, dry runs): a slow descent with a sideways sweep, closing the
/// gripper half-way.
pub struct ScriptedTeleop;

impl Teleop for ScriptedTeleop {
    fn describe(&self) -> String {
        "scripted teleop".into()
    }

    fn action(&mut self, step: u64) -> Result<Vec<f32>> {
        let t = step as f32 * 0.1;
        Ok(vec![
            0.002 * t.sin(),
            0.002 * t.cos(),
            -0.003,
            0.0,
            0.0,
            0.0,
            if step > 20 { 1.0 } else { -1.0 },
        ])
    }
}
