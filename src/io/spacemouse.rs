//! 3Dconnexion SpaceMouse over Linux hidraw: 6-DoF motion and two buttons, for teleoperation.
//!
//! HID reports (all little-endian `i16`): report 1 holds translation x, y, z (older models) or
//! all six axes (SpaceMouse Wireless/Compact, 12 bytes); report 2 holds rotation rx, ry, rz;
//! report 3 holds the button bitmask. Axes span about ±350.

use anyhow::{anyhow, bail, Context, Result};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Vendor ids of 3Dconnexion devices (Logitech-era and current).
const VENDORS: [u32; 2] = [0x046d, 0x256f];
/// Full scale of one axis.
pub const AXIS_RANGE: f64 = 350.0;

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SpaceMouseState {
    /// Translation x, y, z and rotation rx, ry, rz, each in about [−1, 1].
    pub axes: [f64; 6],
    pub buttons: u32,
}

/// Apply one HID report to the state. Unknown reports are ignored (some models send others).
pub fn apply_report(state: &mut SpaceMouseState, report: &[u8]) {
    let val =
        |b: &[u8], i: usize| i16::from_le_bytes([b[1 + 2 * i], b[2 + 2 * i]]) as f64 / AXIS_RANGE;
    match report.first() {
        Some(1) if report.len() >= 13 => {
            for i in 0..6 {
                state.axes[i] = val(report, i);
            }
        }
        Some(1) if report.len() >= 7 => {
            for i in 0..3 {
                state.axes[i] = val(report, i);
            }
        }
        Some(2) if report.len() >= 7 => {
            for i in 0..3 {
                state.axes[3 + i] = val(report, i);
            }
        }
        Some(3) if report.len() >= 2 => {
            state.buttons = report[1..]
                .iter()
                .take(4)
                .enumerate()
                .fold(0u32, |b, (i, &v)| b | (v as u32) << (8 * i));
        }
        _ => {}
    }
}

/// The first hidraw node of a 3Dconnexion device, from sysfs (`root` is `/sys` normally).
pub fn find_spacemouse_in(root: &Path) -> Result<PathBuf> {
    let class = root.join("class/hidraw");
    let entries =
        std::fs::read_dir(&class).with_context(|| format!("listing {}", class.display()))?;
    let mut names: Vec<_> = entries
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    for n in names {
        let uevent =
            std::fs::read_to_string(class.join(&n).join("device/uevent")).unwrap_or_default();
        // HID_ID=0003:0000256F:0000C635 (bus:vendor:product)
        if let Some(id) = uevent.lines().find_map(|l| l.strip_prefix("HID_ID=")) {
            let vendor = id
                .split(':')
                .nth(1)
                .and_then(|v| u32::from_str_radix(v, 16).ok());
            if vendor.is_some_and(|v| VENDORS.contains(&v)) {
                return Ok(PathBuf::from("/dev").join(n));
            }
        }
    }
    bail!("no 3Dconnexion SpaceMouse found among hidraw devices")
}

/// A SpaceMouse read on its own thread; `state()` is the latest motion and buttons.
pub struct SpaceMouse {
    path: PathBuf,
    state: Arc<Mutex<Result<SpaceMouseState, String>>>,
}

impl SpaceMouse {
    /// `spec`: `auto` or a hidraw path.
    pub fn open(spec: &str) -> Result<Self> {
        let path = if spec == "auto" {
            find_spacemouse_in(Path::new("/sys"))?
        } else {
            PathBuf::from(spec)
        };
        let mut f = std::fs::File::open(&path)
            .map_err(|e| anyhow!("{}: cannot open the SpaceMouse ({e})", path.display()))?;
        let state = Arc::new(Mutex::new(Ok(SpaceMouseState::default())));
        let shared = state.clone();
        let p = path.clone();
        std::thread::Builder::new()
            .name("spacemouse".into())
            .spawn(move || {
                let mut buf = [0u8; 64];
                loop {
                    match f.read(&mut buf) {
                        Ok(0) | Err(_) => {
                            *shared.lock().unwrap() = Err(format!(
                                "{}: the SpaceMouse stopped sending (unplugged?)",
                                p.display()
                            ));
                            return;
                        }
                        Ok(n) => {
                            let mut s = shared.lock().unwrap();
                            if let Ok(st) = s.as_mut() {
                                apply_report(st, &buf[..n]);
                            }
                        }
                    }
                }
            })?;
        Ok(SpaceMouse { path, state })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn state(&self) -> Result<SpaceMouseState> {
        self.state.lock().unwrap().clone().map_err(|e| anyhow!(e))
    }
}

/// Teleoperation gains: axis (after the dead zone) → metres / radians per control step.
#[derive(Clone, Copy, Debug)]
pub struct TeleopGains {
    pub translation: f64,
    pub rotation: f64,
    pub deadzone: f64,
}

impl Default for TeleopGains {
    fn default() -> Self {
        TeleopGains {
            translation: 0.01,
            rotation: 0.04,
            deadzone: 0.08,
        }
    }
}

/// `[dx, dy, dz, droll, dpitch, dyaw]` for one step from the device state.
pub fn teleop_delta(s: &SpaceMouseState, g: &TeleopGains) -> [f64; 6] {
    let mut d = [0.0; 6];
    for i in 0..6 {
        let a = s.axes[i].clamp(-1.0, 1.0);
        let a = if a.abs() < g.deadzone {
            0.0
        } else {
            (a.abs() - g.deadzone) / (1.0 - g.deadzone) * a.signum()
        };
        d[i] = a * if i < 3 { g.translation } else { g.rotation };
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(id: u8, v: &[i16]) -> Vec<u8> {
        let mut r = vec![id];
        for x in v {
            r.extend_from_slice(&x.to_le_bytes());
        }
        r
    }

    #[test]
    fn parses_split_and_combined_reports() {
        let mut s = SpaceMouseState::default();
        apply_report(&mut s, &report(1, &[350, -175, 0]));
        apply_report(&mut s, &report(2, &[0, 35, -350]));
        assert_eq!(s.axes, [1.0, -0.5, 0.0, 0.0, 0.1, -1.0]);
        apply_report(&mut s, &report(1, &[1, 2, 3, 4, 5, 6]));
        assert!((s.axes[5] - 6.0 / 350.0).abs() < 1e-12);
        apply_report(&mut s, &[3, 0b10, 0]);
        assert_eq!(s.buttons, 2);
        apply_report(&mut s, &[7, 1, 2]);
        assert_eq!(s.buttons, 2, "unknown reports are ignored");
    }

    #[test]
    fn dead_zone_and_gains() {
        let g = TeleopGains::default();
        let s = SpaceMouseState {
            axes: [0.05, 1.0, -1.0, 0.0, 0.5, 0.0],
            buttons: 0,
        };
        let d = teleop_delta(&s, &g);
        assert_eq!(d[0], 0.0);
        assert!((d[1] - 0.01).abs() < 1e-12 && (d[2] + 0.01).abs() < 1e-12);
        assert!(d[4] > 0.0 && d[4] < 0.04);
    }

    #[test]
    fn finds_the_device_in_sysfs() {
        let root = std::env::temp_dir().join(format!("tacfilm-sm-{}", std::process::id()));
        for (n, id) in [
            ("hidraw0", "0003:0000046A:00000011"),
            ("hidraw3", "0003:0000256F:0000C635"),
        ] {
            let d = root.join("class/hidraw").join(n).join("device");
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(
                d.join("uevent"),
                format!("DRIVER=hid-generic\nHID_ID={id}\n"),
            )
            .unwrap();
        }
        assert_eq!(
            find_spacemouse_in(&root).unwrap(),
            PathBuf::from("/dev/hidraw3")
        );
        std::fs::remove_dir_all(root.join("class/hidraw/hidraw3")).unwrap();
        assert!(find_spacemouse_in(&root)
            .unwrap_err()
            .to_string()
            .contains("no 3Dconnexion"));
        let _ = std::fs::remove_dir_all(&root);
    }
}
