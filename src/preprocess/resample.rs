//! PIL's `Image.resize` on 8-bit RGB, to the bit (Pillow's `libImaging/Resample.c`).
//!
//! torchvision's `Resize` on a PIL image (what Sparsh's and T3's loaders feed their encoders)
//! and PIL's Lanczos after the JPEG round trip (OFT's camera path as the PyTorch trainer and
//! the lab's tools run it) both come down to this one algorithm: separable, the horizontal pass
//! first and then the vertical one through an 8-bit intermediate, each output pixel's weights
//! taken from the filter over a support widened by the scale when shrinking (antialiasing),
//! normalised in f64 and applied as 22-bit fixed point with rounding.

use image::RgbImage;

/// The filters of PIL's that the input paths use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PilFilter {
    /// `Image.BILINEAR`: the triangle, support 1.
    Bilinear,
    /// `Image.LANCZOS`: sinc windowed by sinc over [−3, 3), support 3.
    Lanczos,
}

impl PilFilter {
    fn support(self) -> f64 {
        match self {
            PilFilter::Bilinear => 1.0,
            PilFilter::Lanczos => 3.0,
        }
    }

    fn weight(self, x: f64) -> f64 {
        fn sinc(x: f64) -> f64 {
            if x == 0.0 {
                1.0
            } else {
                let x = x * std::f64::consts::PI;
                x.sin() / x
            }
        }
        match self {
            PilFilter::Bilinear => {
                let x = x.abs();
                if x < 1.0 {
                    1.0 - x
                } else {
                    0.0
                }
            }
            PilFilter::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
        }
    }
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Per output pixel along one axis: the first input index and the fixed-point weights
/// (`precompute_coeffs` + `normalize_coeffs_8bpc`).
fn coefficients(in_size: u32, out_size: u32, filter: PilFilter) -> Vec<(usize, Vec<i64>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filter.support() * filterscale;
    let ss = 1.0 / filterscale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // C's (int) truncates toward zero.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let n = xmax.saturating_sub(xmin);
            let mut k: Vec<f64> = (0..n)
                .map(|x| filter.weight(((x + xmin) as f64 - center + 0.5) * ss))
                .collect();
            let ww: f64 = k.iter().sum();
            if ww != 0.0 {
                k.iter_mut().for_each(|v| *v /= ww);
            }
            let one = (1u32 << PRECISION_BITS) as f64;
            let fixed = k
                .iter()
                .map(|&v| {
                    if v < 0.0 {
                        (-0.5 + v * one) as i64
                    } else {
                        (0.5 + v * one) as i64
                    }
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

fn clip8(acc: i64) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// One pass along x: `src` is `sw × rows`, the result `w × rows`.
fn horizontal(src: &[u8], sw: u32, rows: usize, w: u32, filter: PilFilter) -> Vec<u8> {
    let half = 1i64 << (PRECISION_BITS - 1);
    let cx = coefficients(sw, w, filter);
    let stride = sw as usize * 3;
    let mut out = vec![0u8; w as usize * rows * 3];
    for y in 0..rows {
        let row = &src[y * stride..(y + 1) * stride];
        for (x, (xmin, k)) in cx.iter().enumerate() {
            for c in 0..3 {
                let mut acc = half;
                for (j, &kj) in k.iter().enumerate() {
                    acc += row[(xmin + j) * 3 + c] as i64 * kj;
                }
                out[(y * w as usize + x) * 3 + c] = clip8(acc);
            }
        }
    }
    out
}

/// One pass along y with the coefficients `cy` (their first rows counted from `row0` of
/// `src`): `src` is `sw` wide, the result `sw × cy.len()`.
fn vertical(src: &[u8], sw: u32, cy: &[(usize, Vec<i64>)], row0: usize) -> Vec<u8> {
    let half = 1i64 << (PRECISION_BITS - 1);
    let stride = sw as usize * 3;
    let mut out = vec![0u8; stride * cy.len()];
    for (y, (ymin, k)) in cy.iter().enumerate() {
        let ymin = ymin - row0;
        for i in 0..stride {
            let mut acc = half;
            for (j, &kj) in k.iter().enumerate() {
                acc += src[(ymin + j) * stride + i] as i64 * kj;
            }
            out[y * stride + i] = clip8(acc);
        }
    }
    out
}

/// `Image.resize((w, h), filter)` of an RGB image. An image already `w × h` is returned as is.
pub fn pil_resize(img: &RgbImage, w: u32, h: u32, filter: PilFilter) -> RgbImage {
    let (iw, ih) = img.dimensions();
    if (iw, ih) == (w, h) {
        return img.clone();
    }
    let src = img.as_raw();
    let cy = coefficients(ih, h, filter);
    // Pillow runs the vertical pass first when the height shrinks by more than twice what the
    // width does (a speed heuristic that also changes the 8-bit intermediate, so it is kept;
    // checked against Pillow 13 on random sizes, both filters).
    let vertical_first =
        w != iw && h != ih && ih > h && (ih as i64 - h as i64) > 2 * (iw as i64 - w as i64);
    let out = if vertical_first {
        horizontal(&vertical(src, iw, &cy, 0), iw, h as usize, w, filter)
    } else if w != iw {
        // The horizontal pass reads only the rows the vertical pass will use (Pillow's
        // `ybox_first..ybox_last`); the result is the same as resampling every row.
        let (first, last) = if h != ih {
            let (lmin, lk) = cy.last().expect("h ≥ 1");
            (cy[0].0, lmin + lk.len())
        } else {
            (0, ih as usize)
        };
        let stride = iw as usize * 3;
        let rows = &src[first * stride..last * stride];
        let tmp = horizontal(rows, iw, last - first, w, filter);
        if h != ih {
            vertical(&tmp, w, &cy, first)
        } else {
            tmp
        }
    } else {
        vertical(src, iw, &cy, 0)
    };
    RgbImage::from_raw(w, h, out).expect("sized above")
}
