//! A quick-look PNG of a set of episodes, drawn pixel by pixel (no plotting dependency).
//!
//! Left panel: ‖force‖ over time since each episode's first observation, one line per episode,
//! coloured by method. Right panel: for each (task, method) row of [`evaluate`], completion time
//! mean (square) ± std (bar), same colours, in the table's order. Light grid lines are every
//! 5 N / 10 s (left) and 10 s (right) when that gives at most 20 lines, else a coarser 1-2-5
//! step; the axis maxima are printed at the top and right ends of the axes. [`legend`] gives the
//! method colours (`tacfilm eval --plot` prints them).

use super::{eval::evaluate, Episode};
use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use std::collections::BTreeSet;
use std::path::Path;

const W: u32 = 1200;
const H: u32 = 500;
const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

fn method_of(ep: &Episode) -> String {
    ep.meta
        .as_ref()
        .map_or_else(|| "?".to_string(), |m| m.method.clone())
}

/// Method → colour used by [`plot`], methods sorted by name (colours repeat after eight).
pub fn legend(episodes: &[Episode]) -> Vec<(String, [u8; 3])> {
    let methods: BTreeSet<String> = episodes.iter().map(method_of).collect();
    methods
        .into_iter()
        .enumerate()
        .map(|(i, m)| (m, PALETTE[i % PALETTE.len()]))
        .collect()
}

struct Panel {
    x0: i64,
    y0: i64,
    x1: i64,
    y1: i64,
    xmax: f64,
    ymax: f64,
}

impl Panel {
    fn px(&self, x: f64) -> i64 {
        self.x0 + ((x / self.xmax).clamp(0.0, 1.0) * (self.x1 - self.x0) as f64).round() as i64
    }
    fn py(&self, y: f64) -> i64 {
        self.y1 - ((y / self.ymax).clamp(0.0, 1.0) * (self.y1 - self.y0) as f64).round() as i64
    }
}

/// Writes the two-panel PNG to `path`.
pub fn plot(episodes: &[Episode], path: &Path) -> Result<()> {
    let mut img = RgbImage::from_pixel(W, H, Rgb([255, 255, 255]));
    let colours = legend(episodes);
    let colour_of = |method: &str| {
        colours
            .iter()
            .find(|(m, _)| m == method)
            .map(|(_, c)| *c)
            .unwrap_or([0, 0, 0])
    };

    // Left: force traces.
    type Trace = (Vec<(f64, f64)>, [u8; 3]);
    let traces: Vec<Trace> = episodes
        .iter()
        .map(|ep| {
            let t0 = ep.observations.iter().map(|(t, _)| *t).min().unwrap_or(0);
            let pts = ep
                .observations
                .iter()
                .map(|(t, o)| ((t - t0) as f64 / 1e9, o.force_magnitude()))
                .filter(|(_, f)| f.is_finite())
                .collect();
            (pts, colour_of(&method_of(ep)))
        })
        .collect();
    let tmax = traces
        .iter()
        .flat_map(|(p, _)| p.iter().map(|q| q.0))
        .fold(0.0, f64::max)
        .max(1.0);
    let fmax = traces
        .iter()
        .flat_map(|(p, _)| p.iter().map(|q| q.1))
        .fold(0.0, f64::max)
        .max(1.0)
        * 1.05;
    let left = Panel {
        x0: 60,
        y0: 30,
        x1: 570,
        y1: 460,
        xmax: tmax,
        ymax: fmax,
    };
    grid(&mut img, &left, 10.0, 5.0);
    for (pts, c) in &traces {
        for w in pts.windows(2) {
            line(
                &mut img,
                left.px(w[0].0),
                left.py(w[0].1),
                left.px(w[1].0),
                left.py(w[1].1),
                *c,
            );
        }
        if let [only] = pts.as_slice() {
            dot(&mut img, left.px(only.0), left.py(only.1), 1, *c);
        }
    }
    axes(&mut img, &left, true);

    // Right: completion time per (task, method).
    let stats = evaluate(episodes);
    let top = stats
        .iter()
        .filter(|s| s.time_mean_s.is_finite())
        .map(|s| s.time_mean_s + s.time_std_s)
        .fold(0.0, f64::max)
        .max(1.0)
        * 1.1;
    let n = stats.len().max(1) as f64;
    let right = Panel {
        x0: 660,
        y0: 30,
        x1: 1170,
        y1: 460,
        xmax: n,
        ymax: top,
    };
    grid(&mut img, &right, f64::INFINITY, 10.0);
    for (i, s) in stats.iter().enumerate() {
        if !s.time_mean_s.is_finite() {
            continue;
        }
        let c = colour_of(&s.method);
        let x = right.px(i as f64 + 0.5);
        let (lo, hi) = (
            right.py(s.time_mean_s - s.time_std_s),
            right.py(s.time_mean_s + s.time_std_s),
        );
        line(&mut img, x, lo, x, hi, c);
        line(&mut img, x - 6, lo, x + 6, lo, c);
        line(&mut img, x - 6, hi, x + 6, hi, c);
        dot(&mut img, x, right.py(s.time_mean_s), 4, c);
    }
    // Its x axis is the row index, not a quantity.
    axes(&mut img, &right, false);

    img.save_with_format(path, image::ImageFormat::Png)
        .with_context(|| format!("writing plot {}", path.display()))
}

/// A step from {1, 2, 5}·10ᵏ, at least `preferred`, giving at most 20 lines up to `max`.
fn grid_step(preferred: f64, max: f64) -> f64 {
    let mut step = preferred;
    let mut k = 0;
    while max / step > 20.0 {
        k += 1;
        step = [1.0, 2.0, 5.0][k % 3] * 10f64.powi((k / 3) as i32) * preferred;
    }
    step
}

fn grid(img: &mut RgbImage, p: &Panel, xstep: f64, ystep: f64) {
    let g = [225, 225, 225];
    if xstep.is_finite() {
        let step = grid_step(xstep, p.xmax);
        let mut x = step;
        while x < p.xmax {
            line(img, p.px(x), p.y0, p.px(x), p.y1, g);
            x += step;
        }
    }
    let step = grid_step(ystep, p.ymax);
    let mut y = step;
    while y < p.ymax {
        line(img, p.x0, p.py(y), p.x1, p.py(y), g);
        y += step;
    }
}

fn axes(img: &mut RgbImage, p: &Panel, label_x: bool) {
    let k = [0, 0, 0];
    line(img, p.x0, p.y1, p.x1, p.y1, k);
    line(img, p.x0, p.y0, p.x0, p.y1, k);
    // Axis maxima: y at the top-left, x under the right end.
    text(
        img,
        p.x0 - 4 - text_width(&label(p.ymax)),
        p.y0 - 2,
        &label(p.ymax),
    );
    if label_x {
        let s = label(p.xmax);
        text(img, p.x1 - text_width(&s), p.y1 + 6, &s);
    }
}

fn label(x: f64) -> String {
    if x >= 100.0 {
        format!("{x:.0}")
    } else {
        format!("{x:.1}")
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(c));
    }
}

fn dot(img: &mut RgbImage, x: i64, y: i64, r: i64, c: [u8; 3]) {
    for dy in -r..=r {
        for dx in -r..=r {
            put(img, x + dx, y + dy, c);
        }
    }
}

/// Bresenham.
fn line(img: &mut RgbImage, mut x0: i64, mut y0: i64, x1: i64, y1: i64, c: [u8; 3]) {
    let dx = (x1 - x0).abs();
    let dy = -(y1 - y0).abs();
    let sx = if x0 < x1 { 1 } else { -1 };
    let sy = if y0 < y1 { 1 } else { -1 };
    let mut err = dx + dy;
    loop {
        put(img, x0, y0, c);
        if x0 == x1 && y0 == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x0 += sx;
        }
        if e2 <= dx {
            err += dx;
            y0 += sy;
        }
    }
}

/// 3×5 digits and '.', drawn at 2× scale.
const GLYPHS: [(char, [u8; 5]); 11] = [
    ('0', [0b111, 0b101, 0b101, 0b101, 0b111]),
    ('1', [0b010, 0b110, 0b010, 0b010, 0b111]),
    ('2', [0b111, 0b001, 0b111, 0b100, 0b111]),
    ('3', [0b111, 0b001, 0b111, 0b001, 0b111]),
    ('4', [0b101, 0b101, 0b111, 0b001, 0b001]),
    ('5', [0b111, 0b100, 0b111, 0b001, 0b111]),
    ('6', [0b111, 0b100, 0b111, 0b101, 0b111]),
    ('7', [0b111, 0b001, 0b010, 0b010, 0b010]),
    ('8', [0b111, 0b101, 0b111, 0b101, 0b111]),
    ('9', [0b111, 0b101, 0b111, 0b001, 0b111]),
    ('.', [0b000, 0b000, 0b000, 0b000, 0b010]),
];
const SCALE: i64 = 2;

fn text_width(s: &str) -> i64 {
    s.chars().count() as i64 * 4 * SCALE
}

fn text(img: &mut RgbImage, x: i64, y: i64, s: &str) {
    for (i, ch) in s.chars().enumerate() {
        let Some((_, rows)) = GLYPHS.iter().find(|(g, _)| *g == ch) else {
            continue;
        };
        let gx = x + i as i64 * 4 * SCALE;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..3 {
                if bits & (0b100 >> col) != 0 {
                    for sy in 0..SCALE {
                        for sx in 0..SCALE {
                            put(
                                img,
                                gx + col * SCALE + sx,
                                y + r as i64 * SCALE + sy,
                                [0, 0, 0],
                            );
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{EpisodeMeta, Label, ObservationRecord};
    use super::*;

    #[test]
    fn writes_a_png_with_method_colours() {
        let mk = |method: &str, peak: f64, secs: u64| {
            let observations = (0..=secs * 10)
                .map(|i| {
                    let f = peak * (i as f64 / (secs * 10) as f64);
                    let o = ObservationRecord {
                        step: i,
                        q: [0.0; 7],
                        dq: [0.0; 7],
                        ee_pose: [0.0; 16],
                        wrench: [f, 0.0, 0.0, 0.0, 0.0, 0.0],
                        gripper_width: 0.0,
                        gripper_closed: true,
                    };
                    (i * 100_000_000, o)
                })
                .collect();
            Episode {
                meta: Some(EpisodeMeta {
                    task: "peg".into(),
                    method: method.into(),
                    ..Default::default()
                }),
                label: Some(Label {
                    success: true,
                    ..Default::default()
                }),
                observations,
                ..Default::default()
            }
        };
        let eps = vec![
            mk("oft", 20.0, 30),
            mk("tacfilm", 8.0, 12),
            mk("tacfilm", 6.0, 10),
            Episode::default(),
        ];
        let dir = std::env::temp_dir().join(format!("tacfilm-log-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("plot.png");
        plot(&eps, &p).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (W, H));
        let lg = legend(&eps);
        assert_eq!(
            lg.iter().map(|(m, _)| m.as_str()).collect::<Vec<_>>(),
            ["?", "oft", "tacfilm"]
        );
        for (m, c) in &lg[1..] {
            assert!(img.pixels().any(|p| p.0 == *c), "no pixel in {m}'s colour");
        }
        std::fs::remove_dir_all(&dir).unwrap();
        // Nothing to draw is still a valid (empty) plot.
        let p2 =
            std::env::temp_dir().join(format!("tacfilm-log-plot-empty-{}.png", std::process::id()));
        plot(&[], &p2).unwrap();
        std::fs::remove_file(&p2).unwrap();
    }

    #[test]
    fn grid_steps() {
        assert_eq!(grid_step(5.0, 30.0), 5.0);
        assert_eq!(grid_step(5.0, 150.0), 10.0);
        assert_eq!(grid_step(10.0, 900.0), 50.0);
    }
}
