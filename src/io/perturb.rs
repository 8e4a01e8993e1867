//! `run --perturb dim=F|drop=F` on live cameras: the offline perturbations of `tacfilm replay`
//! ([`crate::offline::Perturbation`]) applied to frames as they arrive.

use super::{Camera, Frame};
use crate::offline::Perturbation;
use anyhow::Result;

pub struct PerturbedCamera {
    inner: Box<dyn Camera>,
    p: Perturbation,
    /// Fresh frames the camera delivered so far.
    fresh: u64,
    last_seq: u64,
    /// The newest frame let through.
    kept: Option<Frame>,
}

/// `camera` under `p` (unchanged without one).
pub fn wrap(camera: Box<dyn Camera>, p: Option<Perturbation>) -> Box<dyn Camera> {
    match p {
        None | Some(Perturbation::None) => camera,
        Some(p) => Box::new(PerturbedCamera {
            inner: camera,
            p,
            fresh: 0,
            last_seq: 0,
            kept: None,
        }),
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
        let i = self.fresh;
        self.fresh += 1;
        match self.p {
            Perturbation::Freeze(p) => {
                // The same frames as the offline replay's: of each `period`, the first arrives.
                let period = (1.0 / (1.0 - p as f64)).round().max(1.0) as u64;
                if !i.is_multiple_of(period) && self.kept.is_some() {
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
    fn dim_scales_and_drop_keeps_every_other_frame() {
        let mut c = wrap(
            Box::new(Counter(0)),
            Some(Perturbation::parse("dim=0.8").unwrap()),
        );
        let f = c.latest(10).unwrap().unwrap();
        assert_eq!(f.rgb.get_pixel(0, 0).0, [20, 10, 0]);
        let mut c = wrap(
            Box::new(Counter(0)),
            Some(Perturbation::parse("drop=0.5").unwrap()),
        );
        let seqs: Vec<(u64, u64)> = (0..6)
            .map(|t| {
                let f = c.latest(t).unwrap().unwrap();
                (f.seq, f.t_ns)
            })
            .collect();
        // Frames 1, 3, 5 arrive; 2, 4, 6 never do: the previous one stays the newest, with
        // its own time (so the guard sees its age).
        assert_eq!(seqs, vec![(1, 0), (1, 0), (3, 2), (3, 2), (5, 4), (5, 4)]);
    }
}
