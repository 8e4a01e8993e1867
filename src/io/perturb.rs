//! `run --perturb dim=F|drop=F` on live cameras: the offline perturbations of `tacfilm replay`
//! ([`Perturbation`]) applied to frames as they arrive.
//!
//! `drop=F` loses each fresh frame with probability F, drawn from a fixed seed per camera, so
//! a lockstep run repeats. Not a fixed pattern (the replay's "first of each period"): the
//! policy reads the cameras once per chunk, every `chunk` steps, and a period that divides it
//! (2 into 8) would show the policy only fresh frames or only stale ones, by the phase its
//! first chunk happened to have.

use super::{Camera, Frame};
use anyhow::{bail, ensure, Result};
use image::RgbImage;
use serde::Serialize;

/// The paper's camera tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub enum Perturbation {
    #[default]
    None,
    /// Scale the camera images' brightness down by this fraction (`dim=0.8`: 80 % dimmer).
    Dim(f32),
    /// Only a `1 − p` fraction of the camera frames update (`freeze=0.5`: every other frame
    /// repeats the previous one).
    Freeze(f32),
}

impl Perturbation {
    pub fn parse(s: &str) -> Result<Self> {
        let (k, v) = s.split_once('=').ok_or_else(|| {
            anyhow::anyhow!("--perturb {s:?}: expected dim=F or freeze=F (drop=F)")
        })?;
        let v: f32 = v
            .parse()
            .map_err(|_| anyhow::anyhow!("--perturb {s:?}: {v:?} is not a number"))?;
        ensure!(
            (0.0..1.0).contains(&v),
            "--perturb {s:?}: the fraction must be in [0, 1)"
        );
        match k {
            "dim" => Ok(Perturbation::Dim(v)),
            // A dropped frame never arrives: the previous one stays the newest (live cameras).
            "freeze" | "drop" => Ok(Perturbation::Freeze(v)),
            _ => bail!("--perturb {s:?}: expected dim=F or freeze=F (drop=F)"),
        }
    }

    /// Applies the perturbation to a run of consecutive frames (a live camera passes one
    /// at a time for `Dim`; `Freeze` needs the run, see `io::perturb`).
    pub fn apply(&self, frames: &mut [(u64, RgbImage)]) {
        match *self {
            Perturbation::None => {}
            Perturbation::Dim(f) => {
                for (_, img) in frames.iter_mut() {
                    for p in img.iter_mut() {
                        *p = (*p as f32 * (1.0 - f)).round() as u8;
                    }
                }
            }
            Perturbation::Freeze(p) => {
                let period = (1.0 / (1.0 - p as f64)).round().max(1.0) as usize;
                for i in 0..frames.len() {
                    let keep = i - i % period;
                    if keep != i {
                        frames[i].1 = frames[keep].1.clone();
                    }
                }
            }
        }
    }
}

pub struct PerturbedCamera {
    inner: Box<dyn Camera>,
    p: Perturbation,
    last_seq: u64,
    /// The newest frame let through.
    kept: Option<Frame>,
    /// splitmix64 state of the drops.
    rng: u64,
}

/// A uniform draw in [0, 1) from a splitmix64 state.
fn uniform(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// `camera` under `p` (unchanged without one).
pub fn wrap(camera: Box<dyn Camera>, p: Option<Perturbation>) -> Box<dyn Camera> {
    match p {
        None | Some(Perturbation::None) => camera,
        Some(p) => {
            // Each camera its own drops (FNV-1a of its name), the same in every run.
            let rng = camera
                .describe()
                .bytes()
                .fold(0xCBF2_9CE4_8422_2325u64, |h, b| {
                    (h ^ b as u64).wrapping_mul(0x100_0000_01B3)
                });
            Box::new(PerturbedCamera {
                inner: camera,
                p,
                last_seq: 0,
                kept: None,
                rng,
            })
        }
    }
}

impl Camera for PerturbedCamera {
    fn describe(&self) -> String {
        format!("{} under {:?}", self.inner.describe(), self.p)
    }

    fn latest(&mut self, now_ns: u64) -> Result<Option<Frame>> {
        let Some(mut f) = self.inner.latest(now_ns)? else {
            return Ok(self.kept.clone());
        };
        if f.seq == self.last_seq {
            return Ok(self.kept.clone());
        }
        self.last_seq = f.seq;
        match self.p {
            Perturbation::Freeze(p) => {
                // A dropped frame never arrives: the previous one stays the newest, with its
                // own time (so the guard sees its age). The first frame always arrives.
                let lost = uniform(&mut self.rng) < p as f64;
                if lost && self.kept.is_some() {
                    return Ok(self.kept.clone());
                }
            }
            p => {
                let mut one = [(f.t_ns, std::mem::take(&mut f.rgb))];
                p.apply(&mut one);
                f.rgb = std::mem::take(&mut one[0].1);
                // The device's JPEG no longer matches the image.
                f.jpeg = None;
            }
        }
        self.kept = Some(f.clone());
        Ok(Some(f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgb, RgbImage};

    /// A camera with a new frame at every call, its pixels the frame's number.
    struct Counter(u64);

    impl Camera for Counter {
        fn describe(&self) -> String {
            "counter".into()
        }
        fn latest(&mut self, now_ns: u64) -> Result<Option<Frame>> {
            self.0 += 1;
            Ok(Some(Frame {
                seq: self.0,
                t_ns: now_ns,
                rgb: RgbImage::from_pixel(4, 4, Rgb([100, 50, (self.0 % 256) as u8])),
                jpeg: None,
            }))
        }
    }

    #[test]
    fn dim_scales_and_drop_loses_frames_at_its_rate() {
        let mut c = wrap(
            Box::new(Counter(0)),
            Some(Perturbation::parse("dim=0.8").unwrap()),
        );
        let f = c.latest(10).unwrap().unwrap();
        assert_eq!(f.rgb.get_pixel(0, 0).0, [20, 10, 0]);
        // A dropped frame never arrives: the previous one stays the newest, with its own time
        // (so the guard sees its age); about half of them arrive, the same ones every run.
        let seqs = |n: u64| -> Vec<(u64, u64)> {
            let mut c = wrap(
                Box::new(Counter(0)),
                Some(Perturbation::parse("drop=0.5").unwrap()),
            );
            (0..n)
                .map(|t| {
                    let f = c.latest(t).unwrap().unwrap();
                    (f.seq, f.t_ns)
                })
                .collect()
        };
        let s = seqs(4000);
        assert_eq!(s, seqs(4000));
        assert_eq!(s[0], (1, 0));
        let mut fresh = 0;
        for (t, &(seq, t_ns)) in s.iter().enumerate() {
            assert_eq!(seq, t_ns + 1, "a kept frame keeps its own time");
            if seq == t as u64 + 1 {
                fresh += 1;
            } else {
                assert_eq!(
                    (seq, t_ns),
                    s[t - 1],
                    "a dropped frame leaves the previous one"
                );
            }
        }
        assert!((1800..=2200).contains(&fresh), "{fresh} of 4000 arrived");
        // A policy reads the cameras once per chunk (every 8 steps here): whatever the phase
        // of its reads, about half of what it reads is stale. A fixed "one in two" pattern
        // gave one phase only fresh frames and the other only stale ones.
        for phase in 0..8 {
            let reads: Vec<usize> = (phase..s.len()).step_by(8).collect();
            let stale = reads.iter().filter(|&&t| s[t].0 != t as u64 + 1).count();
            let frac = stale as f64 / reads.len() as f64;
            assert!((0.4..=0.6).contains(&frac), "phase {phase}: {frac} stale");
        }
    }
}
