//! What a closed-loop run checks before anything connects or loads. `tacfilm run` and `record`
//! call these in this order: the touch ablation's sources, the teleoperation gains, the safety
//! guard (its limits, the rate and the duration: a run that would not be guarded never
//! starts), `--lockstep`, and the simulator's fault injections. Each error names its flag.

use super::safety::{SafetyGuard, SafetyLimits};
use super::touch::{self, TouchMode};
use crate::io::sim::SimConfig;
use anyhow::{anyhow, bail, ensure, Result};
use std::path::{Path, PathBuf};

/// `--touch MODE [--touch-source LOG_OR_DIR]`: the mode and, for `shuffled`, the source's
/// episodes (listed now; each is read as its episode starts).
pub fn touch_plan(mode: &str, source: Option<&Path>) -> Result<(TouchMode, Vec<PathBuf>)> {
    let touch = TouchMode::parse(mode)?;
    let files = match (touch, source) {
        (TouchMode::Shuffled, Some(src)) => touch::source_files(src)?,
        (TouchMode::Shuffled, None) => bail!(
            "--touch shuffled needs --touch-source LOG_OR_DIR: the episodes whose touch to give"
        ),
        (_, Some(_)) => bail!("--touch-source is for --touch shuffled"),
        (_, None) => Vec::new(),
    };
    Ok((touch, files))
}

/// `--teleop-translation-gain` and `--teleop-rotation-gain`: at full deflection a gain is one
/// step's motion: positive, finite, and within the guard's own per-step limits would be
/// typical; beyond 0.1 m or 0.5 rad per step it is surely a typo (the guard clamps it either
/// way).
pub fn check_teleop_gains(translation: f64, rotation: f64) -> Result<()> {
    for (flag, v, max) in [
        ("--teleop-translation-gain", translation, 0.1),
        ("--teleop-rotation-gain", rotation, 0.5),
    ] {
        ensure!(
            v.is_finite() && v > 0.0 && v <= max,
            "{flag} {v}: must be positive and at most {max} per step"
        );
    }
    Ok(())
}

/// The safety guard of a run at `hz`: the limits of `--safety FILE` (else the defaults) with
/// `--max-force` and `--stale-ms` over them, checked against the arm's envelope unless
/// `--override-envelope` (the guard's `overrides` then list what goes beyond it). After the
/// file is read, and before the limits are checked, `--hz` and `--max-seconds`.
pub fn safety_guard(
    file: Option<&Path>,
    max_force: Option<f64>,
    stale_ms: Option<f64>,
    hz: f64,
    max_seconds: f64,
    override_envelope: bool,
) -> Result<SafetyGuard> {
    let mut limits = match file {
        Some(p) => SafetyLimits::from_toml_file(p)?,
        None => SafetyLimits::default(),
    };
    if let Some(f) = max_force {
        limits.max_force = f;
    }
    if let Some(s) = stale_ms {
        limits.stale_ms = s;
    }
    ensure!(
        (1.0..=100.0).contains(&hz),
        "--hz {hz}: the control rate must be between 1 and 100 Hz"
    );
    ensure!(
        max_seconds > 0.0 && max_seconds <= 86_400.0,
        "--max-seconds {max_seconds}: must be positive and at most a day (86400 s)"
    );
    SafetyGuard::new(limits, hz, override_envelope).map_err(|e| {
        let from = file.map_or(String::new(), |p| {
            format!(" (from {} and the flags)", p.display())
        });
        anyhow!("{e:#}{from}")
    })
}

/// `--lockstep` needs an arm that steps on command: the MuJoCo simulator.
pub fn check_lockstep(lockstep: bool, robot_spec: &str) -> Result<()> {
    ensure!(
        !lockstep || robot_spec.starts_with("mujoco:"),
        "--lockstep needs a simulated arm that steps on command (--robot mujoco:SCENE)"
    );
    Ok(())
}

/// The built-in simulated arm with the test-only fault injections: `--sim-fail-at-step N`,
/// `--sim-stall STEP:MS` (that step's command takes MS ms) and `--sim-inject-force STEP:N`.
pub fn sim_config(
    fail_at_step: Option<u64>,
    stall: Option<&str>,
    inject_force: Option<&str>,
) -> Result<SimConfig> {
    let mut sim = SimConfig {
        fail_at_step,
        ..SimConfig::default()
    };
    if let Some(spec) = stall {
        let bad = || anyhow!("--sim-stall STEP:MS (MS in 0 to 10000)");
        let (s, ms) = spec.split_once(':').ok_or_else(bad)?;
        let (s, ms): (u64, f64) = (
            s.parse().map_err(|_| bad())?,
            ms.parse().map_err(|_| bad())?,
        );
        ensure!(ms.is_finite() && (0.0..=10_000.0).contains(&ms), bad());
        sim.stall = Some((s, ms));
    }
    if let Some(spec) = inject_force {
        let bad = || anyhow!("--sim-inject-force STEP:NEWTONS");
        let (s, f) = spec.split_once(':').ok_or_else(bad)?;
        sim.inject_force = Some((s.parse().map_err(|_| bad())?, f.parse().map_err(|_| bad())?));
    }
    Ok(sim)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_check_names_its_flag() {
        let e = |r: Result<()>| format!("{:#}", r.unwrap_err());
        assert!(e(check_teleop_gains(0.2, 0.1)).contains("--teleop-translation-gain 0.2"));
        assert!(e(check_teleop_gains(0.01, f64::NAN)).contains("--teleop-rotation-gain NaN"));
        check_teleop_gains(0.1, 0.5).unwrap();
        let guard = |hz, secs| safety_guard(None, None, None, hz, secs, false).map(|_| ());
        assert!(e(guard(0.5, 10.0)).contains("--hz 0.5"));
        assert!(e(guard(10.0, 0.0)).contains("--max-seconds 0"));
        guard(10.0, 86_400.0).unwrap();
        assert!(e(check_lockstep(true, "sim")).contains("--lockstep"));
        check_lockstep(true, "mujoco:peg").unwrap();
        let sim = |stall| sim_config(None, Some(stall), None).map(|_| ());
        assert!(e(sim("3")).contains("--sim-stall STEP:MS"));
        assert!(e(sim("3:20000")).contains("--sim-stall STEP:MS"));
        assert_eq!(
            sim_config(Some(4), Some("2:350"), Some("5:40"))
                .unwrap()
                .stall,
            Some((2, 350.0))
        );
        let t = |m, s: Option<&Path>| touch_plan(m, s).map(|_| ());
        assert!(e(t("shuffled", None)).contains("--touch-source LOG_OR_DIR"));
        assert!(e(t("none", Some(Path::new("x")))).contains("--touch-source is for"));
        assert_eq!(touch_plan("own", None).unwrap(), (TouchMode::Own, vec![]));
    }
}
