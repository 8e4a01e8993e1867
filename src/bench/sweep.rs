//! `tacfilm bench --sweep`: cost curves a user can plan with. One thing grows at a time — the
//! camera images, the tactile encoder's tokens, the action chunk, the FiLM blocks, the LoRA
//! rank, the training batch — on a TacFiLM policy (FiLM before attention in the chosen blocks)
//! of random weights, and each point reports its step time, its FLOPs, its peak memory and, on
//! a GPU, its dispatches per step. Per axis the growth is fitted on a log-log scale (time and
//! FLOPs), and the time against the FLOPs linearly: the slope is what the extra work runs at,
//! the intercept the part of the step that does not grow.

use super::count;
use crate::checkpoint::config::{FilmPlacement, Fusion, PolicyConfig};
use crate::checkpoint::WeightStore;
use crate::cpu::CpuOps;
use crate::dtype::DType;
use crate::gpu::GpuOptions;
use crate::model::{Policy, StepInputs};
use crate::ops::backward::Backward;
use crate::ops::Ops;
use crate::timing::Timing;
use anyhow::{bail, Result};
use serde::Serialize;
use std::path::Path;

/// What a sweep grows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    /// Camera images per step (1 third-person, then wrist, ...): vision tokens grow linearly.
    Images,
    /// Tokens of the tactile encoder (its grid side² at its patch size).
    TactileTokens,
    /// Actions per chunk K: the decoder's action tokens grow as K × action dim.
    Chunk,
    /// FiLM blocks per tower, the first n.
    FilmBlocks,
    /// LoRA rank of a training step (batch 1).
    LoraRank,
    /// Samples per training step.
    Batch,
}

impl Axis {
    pub const ALL: [Axis; 6] = [
        Axis::Images,
        Axis::TactileTokens,
        Axis::Chunk,
        Axis::FilmBlocks,
        Axis::LoraRank,
        Axis::Batch,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Axis::Images => "images",
            Axis::TactileTokens => "tactile-tokens",
            Axis::Chunk => "chunk",
            Axis::FilmBlocks => "film-blocks",
            Axis::LoraRank => "lora-rank",
            Axis::Batch => "batch",
        }
    }

    pub fn parse(s: &str) -> Result<Vec<Axis>> {
        if s == "all" {
            return Ok(Axis::ALL.to_vec());
        }
        s.split(',')
            .map(|n| {
                Axis::ALL
                    .into_iter()
                    .find(|a| a.name() == n.trim())
                    .ok_or_else(|| {
                        let names: Vec<_> = Axis::ALL.iter().map(|a| a.name()).collect();
                        anyhow::anyhow!("unknown sweep axis {n:?} ({} or all)", names.join(", "))
                    })
            })
            .collect()
    }

    /// A training step (forward, backward, AdamW) rather than a policy step.
    pub fn trains(self) -> bool {
        matches!(self, Axis::LoraRank | Axis::Batch)
    }

    /// What the model of the step predicts for the growth, said next to the fit.
    pub fn expectation(self) -> &'static str {
        match self {
            Axis::Images => "vision towers linear in images; decoder tokens grow too (its attention quadratically, a small share)",
            Axis::TactileTokens => "tactile encoder linear in tokens (projections) plus quadratic (attention); FiLM sees only the pooled embedding",
            Axis::Chunk => "decoder tokens grow by K × action dim: linear, plus the decoder's quadratic attention",
            Axis::FilmBlocks => "one generator product and one modulation per block: linear with a large fixed step",
            Axis::LoraRank => "adapter products linear in r, a small share of the frozen base's",
            Axis::Batch => "linear in samples (each sample is its own forward and backward)",
        }
    }

    /// The values swept on `base` (its tower depth and tactile patch size).
    fn values(self, base: &PolicyConfig) -> Vec<usize> {
        match self {
            Axis::Images => vec![1, 2, 3],
            // Grid sides 7, 10, 14: 49, 100, 196 tokens (Sparsh at 224 px is 14 × 14).
            Axis::TactileTokens => vec![49, 100, 196],
            Axis::Chunk => vec![8, 12, 16, 25],
            Axis::FilmBlocks => {
                // The last block never runs (the towers' output is block depth − 2's), so
                // depth − 1 is every block that FiLM can modulate.
                let d = base.towers.iter().map(|t| t.depth).min().unwrap_or(1);
                let mut v = vec![1, (d - 1) / 4, (d - 1) / 2, d - 1];
                v.retain(|&n| n >= 1);
                v.dedup();
                v
            }
            Axis::LoraRank => vec![8, 16, 32, 64],
            Axis::Batch => vec![1, 2, 4, 8, 16],
        }
    }

    /// `base` with this axis at `v` (the training axes change the step, not the policy).
    fn config(self, base: &PolicyConfig, v: usize) -> Result<PolicyConfig> {
        let mut c = base.clone();
        match self {
            Axis::Images => c.num_images = v,
            Axis::TactileTokens => {
                let t = c
                    .tactile
                    .as_mut()
                    .ok_or_else(|| anyhow::anyhow!("the config has no tactile encoder"))?;
                let side = (v as f64).sqrt().round() as usize;
                if side * side != v {
                    bail!("tactile tokens {v} are not a square grid");
                }
                t.img_size = side * t.patch_size;
            }
            Axis::Chunk => c.chunk = v,
            Axis::FilmBlocks => {
                c.fusion = Fusion::Film {
                    placement: FilmPlacement::PreAttn,
                    hidden_dim: 0,
                    blocks: c
                        .towers
                        .iter()
                        .map(|t| (0..v.min(t.depth)).collect())
                        .collect(),
                }
            }
            Axis::LoraRank | Axis::Batch => {}
        }
        c.validate()?;
        Ok(c)
    }
}

pub struct SweepOptions {
    /// A built-in config (`small-tacfilm`, ...); the sweep runs its FiLM-in-every-block mode.
    pub config: String,
    pub axes: Vec<Axis>,
    /// Timed policy steps per point (on the CPU: rounds over the axis's points); training
    /// points take at most 3.
    pub reps: usize,
    pub cpu: bool,
    pub gpu: Option<GpuOptions>,
}

/// One measured point.
#[derive(Clone, Debug, Serialize)]
pub struct SweepPoint {
    pub axis: String,
    pub value: usize,
    /// A training step (forward, backward, AdamW at LoRA r = 32 unless the axis is the rank).
    pub train: bool,
    pub backend: String,
    pub gflop: f64,
    pub step: Timing,
    /// CPU: the process's peak resident set while this point ran (its weights, activations
    /// and the process itself; the kernel's high-water mark is reset before each point). GPU:
    /// the weights plus the buffer pool's peak.
    pub peak_bytes: Option<u64>,
    /// GPU: compute dispatches per step.
    pub dispatches_per_step: Option<f64>,
    /// CPU: minor page faults per timed step.
    pub minor_faults_per_step: Option<f64>,
}

/// The fitted growth of one axis on one backend.
#[derive(Clone, Debug, Serialize)]
pub struct AxisFit {
    pub axis: String,
    pub backend: String,
    /// `e` of the least-squares fit `time = a + b·valueᵉ` (three points or more): how the part
    /// of the step that grows grows (1: linear, 2: quadratic). `None` where it cannot be told:
    /// the FLOPs grow by under [`MIN_GROWTH_FOR_EXPONENT`] along the axis (the time's growth is
    /// then within a shared machine's noise), or the best `e` is at the searched range's edge.
    pub time_exponent: Option<f64>,
    /// The same fit of the counted FLOPs: what the arithmetic predicts for the time's `e`.
    pub flop_exponent: Option<f64>,
    /// d ln(time) / d ln(value) over the points: the whole step's growth, fixed part included.
    pub loglog_time_slope: f64,
    /// d ln(FLOPs) / d ln(value).
    pub loglog_flop_slope: f64,
    /// Time against FLOPs as a line (least squares): the extra work's rate (GFLOP/s) and the
    /// time at zero FLOPs (ms); `None` where the FLOPs hardly change along the axis.
    pub marginal_gflop_per_s: Option<f64>,
    pub fixed_ms: Option<f64>,
    pub expectation: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct SweepReport {
    pub config: String,
    pub points: Vec<SweepPoint>,
    pub fits: Vec<AxisFit>,
}

/// The base the axes vary: the config with FiLM (before attention) in every block that runs.
fn sweep_base(name: &str) -> Result<PolicyConfig> {
    let mut c = PolicyConfig::named(name)?;
    if c.tactile.is_none() {
        bail!("--sweep needs a config with a tactile encoder (tiny-tacfilm, small-tacfilm, ...)");
    }
    c.fusion = Fusion::Film {
        placement: FilmPlacement::PreAttn,
        hidden_dim: 0,
        blocks: c.towers.iter().map(|t| (0..t.depth).collect()).collect(),
    };
    c.validate()?;
    Ok(c)
}

fn train_opts(axis: Axis, v: usize) -> crate::train::TrainOptions {
    crate::train::TrainOptions {
        batch: if axis == Axis::Batch { v } else { 1 },
        lora_rank: if axis == Axis::LoraRank { v } else { 32 },
        ..crate::train::TrainOptions::default()
    }
}

/// Give the memory of the last point back (the pool's idle buffers, then `malloc`'s free
/// pages) and reset the kernel's peak-RSS mark, so that the next point's peak is its own.
fn fresh_cpu_memory() -> bool {
    crate::cpu::pool::release_idle();
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free heap pages to the system.
    unsafe {
        libc::malloc_trim(0);
    }
    crate::cpu::profile::reset_peak_rss()
}

/// Time one point on `b`: a policy step, or a training step for the training axes.
/// Time one point on `b`: a policy step, or a training step for the training axes. Returns
/// the timing and how much `counter` (GPU dispatches, CPU page faults) grew per timed step:
/// the load and the warm-up step excluded, except for a training step, whose timer's warm-up
/// is inside it: there it is per step over all its steps, and the third value is the page
/// faults per timed step the training timer counted itself.
fn time_point<B: Backward>(
    b: &B,
    store: &WeightStore,
    axis: Axis,
    cfg: &PolicyConfig,
    v: usize,
    reps: usize,
    counter: &dyn Fn() -> u64,
) -> Result<(Timing, f64, Option<f64>)>
where
    B::Tensor: Clone,
{
    let reps = reps.max(1);
    if axis.trains() {
        let o = train_opts(axis, v);
        let c0 = counter();
        let t = crate::train::count::time_train_step_with(b, cfg, o.batch, reps, o.lora_rank)?;
        let per_step = (counter() - c0) as f64 / (reps + 1) as f64;
        // The training timer reports the median of each phase, not a spread.
        let timing = Timing {
            median_ms: t.step_ms,
            p99_ms: t.step_ms,
            min_ms: t.step_ms,
            reps,
        };
        return Ok((timing, per_step, Some(t.minor_faults_per_step)));
    }
    let inputs = StepInputs::stand_in(cfg);
    let p = Policy::load(b, store, cfg)?;
    p.step(b, &inputs)?;
    b.sync()?;
    let c0 = counter();
    let t = super::time_steps(b, &p, &inputs, reps, 0)?;
    Ok((t, (counter() - c0) as f64 / reps as f64, None))
}

pub fn run(opts: &SweepOptions, mut progress: impl FnMut(&str)) -> Result<SweepReport> {
    let base = sweep_base(&opts.config)?;
    let store = WeightStore::random(7, DType::BF16);
    let gpu = match &opts.gpu {
        Some(g) => Some(crate::kernel_check::tuned(g)?),
        None => None,
    };
    let mut points = Vec::new();
    for &axis in &opts.axes {
        let first = points.len();
        for v in axis.values(&base) {
            let cfg = axis.config(&base, v)?;
            progress(&format!("{} = {v}", axis.name()));
            let gflop = if axis.trains() {
                crate::train::count::count_train_step(
                    &cfg,
                    train_opts(axis, v).batch,
                    &train_opts(axis, v),
                )?
                .flops
                    / 1e9
            } else {
                count(&cfg, &StepInputs::stand_in(&cfg))?.0 / 1e9
            };
            let point = |backend: String| SweepPoint {
                axis: axis.name().into(),
                value: v,
                train: axis.trains(),
                backend,
                gflop,
                step: Timing {
                    median_ms: 0.0,
                    p99_ms: 0.0,
                    min_ms: 0.0,
                    reps: 0,
                },
                peak_bytes: None,
                dispatches_per_step: None,
                minor_faults_per_step: None,
            };
            if let Some(g) = &gpu {
                g.trim_pool();
                let dispatches = || g.stats().dispatches;
                let reps = if axis.trains() {
                    opts.reps.min(3)
                } else {
                    opts.reps
                };
                let (t, per_step, _) = time_point(g, &store, axis, &cfg, v, reps, &dispatches)?;
                let st = g.stats();
                let mut p = point(g.describe());
                p.dispatches_per_step = Some(per_step);
                p.peak_bytes = Some(st.pool_peak_bytes + st.weight_bytes);
                p.step = t;
                points.push(p);
                g.trim_pool();
            }
            if opts.cpu {
                let cpu = CpuOps::new();
                let reset = fresh_cpu_memory();
                let faults = || crate::cpu::profile::process_usage().minor_faults;
                // A policy step's time comes from the interleaved rounds below; this pass,
                // one policy at a time, gives its own peak memory and page faults.
                let reps = if axis.trains() { opts.reps.min(3) } else { 1 };
                let (t, per_step, train_faults) =
                    time_point(&cpu, &store, axis, &cfg, v, reps, &faults)?;
                let mut p = point(cpu.describe());
                p.peak_bytes = reset.then(crate::cpu::profile::peak_rss).flatten();
                p.minor_faults_per_step = Some(train_faults.unwrap_or(per_step));
                p.step = t;
                points.push(p);
            }
        }
        if opts.cpu && !axis.trains() {
            progress(&format!("{}: interleaved timing", axis.name()));
            let cfgs = axis
                .values(&base)
                .into_iter()
                .map(|v| axis.config(&base, v))
                .collect::<Result<Vec<_>>>()?;
            let times = interleaved_cpu_steps(&store, &cfgs, opts.reps)?;
            let cpu_points = points[first..]
                .iter_mut()
                .filter(|p| p.backend.starts_with("cpu"));
            for (p, t) in cpu_points.zip(times) {
                p.step = t;
            }
        }
    }
    let fits = fit(&opts.axes, &points);
    Ok(SweepReport {
        config: opts.config.clone(),
        points,
        fits,
    })
}

/// The distinct values of `it`, in first-seen order.
fn distinct<'a>(it: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut v: Vec<&str> = Vec::new();
    for s in it {
        if !v.contains(&s) {
            v.push(s);
        }
    }
    v
}

/// Policy steps of every config in `cfgs`, all loaded at once and timed in rounds (one step
/// of each per round, the order reversed every other round), so that every point of an axis
/// sees the same machine load: on a shared machine, timing one point after the other drifts
/// by more than the axis changes the step. One untimed step each first.
fn interleaved_cpu_steps(
    store: &WeightStore,
    cfgs: &[PolicyConfig],
    reps: usize,
) -> Result<Vec<Timing>> {
    let cpu = CpuOps::new();
    let policies = cfgs
        .iter()
        .map(|c| Ok((Policy::load(&cpu, store, c)?, StepInputs::stand_in(c))))
        .collect::<Result<Vec<_>>>()?;
    for (p, inputs) in &policies {
        p.step(&cpu, inputs)?;
    }
    let mut ms = vec![Vec::new(); policies.len()];
    for round in 0..reps.max(1) {
        let mut order: Vec<usize> = (0..policies.len()).collect();
        if round % 2 == 1 {
            order.reverse();
        }
        for i in order {
            let (p, inputs) = &policies[i];
            let t = std::time::Instant::now();
            p.step(&cpu, inputs)?;
            ms[i].push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(ms.into_iter().map(Timing::from_ms).collect())
}

/// Least-squares slope and intercept of y on x.
fn line(xs: &[f64], ys: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
    let sxy: f64 = xs.iter().zip(ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = xs.iter().map(|x| (x - mx).powi(2)).sum();
    let slope = if sxx > 0.0 { sxy / sxx } else { f64::NAN };
    (slope, my - slope * mx)
}

/// The least growth of the FLOPs along an axis (last point over first, minus one) for which
/// the time's growth exponent is fitted.
pub const MIN_GROWTH_FOR_EXPONENT: f64 = 0.25;

/// `e` of the least-squares fit `y = a + b·xᵉ`, `b > 0`, over `e` in [0.25, 3] (steps of
/// 0.01; `a` and `b` by linear least squares at each `e`): `None` under three points, where
/// `y` does not grow, or where the best `e` is an end of the range (no interior fit).
fn growth_exponent(xs: &[f64], ys: &[f64]) -> Option<f64> {
    if xs.len() < 3 || ys.last()? <= ys.first()? {
        return None;
    }
    let mut best: Option<(f64, f64)> = None;
    for i in 25..=300 {
        let e = i as f64 / 100.0;
        let xe: Vec<f64> = xs.iter().map(|x| x.powf(e)).collect();
        let (b, a) = line(&xe, ys);
        if !(b > 0.0) {
            continue;
        }
        let sse: f64 = xe
            .iter()
            .zip(ys)
            .map(|(x, y)| (a + b * x - y).powi(2))
            .sum();
        if best.is_none_or(|(_, s)| sse < s) {
            best = Some((e, sse));
        }
    }
    best.map(|(e, _)| e).filter(|&e| e > 0.25 && e < 3.0)
}

fn fit(axes: &[Axis], points: &[SweepPoint]) -> Vec<AxisFit> {
    let mut out = Vec::new();
    for &axis in axes {
        let backends = distinct(
            points
                .iter()
                .filter(|p| p.axis == axis.name())
                .map(|p| p.backend.as_str()),
        );
        for be in backends {
            let ps: Vec<&SweepPoint> = points
                .iter()
                .filter(|p| p.axis == axis.name() && p.backend == be)
                .collect();
            if ps.len() < 2 {
                continue;
            }
            let v: Vec<f64> = ps.iter().map(|p| p.value as f64).collect();
            let fl: Vec<f64> = ps.iter().map(|p| p.gflop).collect();
            // The fastest step of each point: on a shared machine the others carry the
            // neighbours' load, which has nothing to do with the axis.
            let ms: Vec<f64> = ps.iter().map(|p| p.step.min_ms).collect();
            let ln = |xs: &[f64]| xs.iter().map(|x| x.ln()).collect::<Vec<f64>>();
            let (ms_per_gflop, fixed) = line(&fl, &ms);
            let (f0, f1) = (
                fl.iter().cloned().fold(f64::INFINITY, f64::min),
                fl.iter().cloned().fold(0.0, f64::max),
            );
            // Under 2 % more FLOPs end to end, the line's slope is noise over noise.
            let flops_grow = f1 > 1.02 * f0 && ms_per_gflop > 0.0;
            let (first, last) = (fl[0], fl[fl.len() - 1]);
            let measurable = last > (1.0 + MIN_GROWTH_FOR_EXPONENT) * first;
            out.push(AxisFit {
                axis: axis.name().into(),
                backend: be.to_string(),
                time_exponent: growth_exponent(&v, &ms).filter(|_| measurable),
                flop_exponent: growth_exponent(&v, &fl),
                loglog_time_slope: line(&ln(&v), &ln(&ms)).0,
                loglog_flop_slope: line(&ln(&v), &ln(&fl)).0,
                marginal_gflop_per_s: flops_grow.then(|| 1e3 / ms_per_gflop),
                fixed_ms: flops_grow.then_some(fixed),
                expectation: axis.expectation().into(),
            });
        }
    }
    out
}

/// The report as markdown: the points, then the fits.
pub fn markdown(r: &SweepReport) -> String {
    let mut s = format!(
        "sweep of `{}` (FiLM before attention in every block unless the axis says otherwise)\n\n",
        r.config
    );
    s.push_str("| axis | value | step | backend | GFLOP | ms (median) | ms (min) | peak MiB | dispatches/step | faults/step |\n");
    s.push_str("|---|---:|---|---|---:|---:|---:|---:|---:|---:|\n");
    let opt = |v: Option<f64>, prec: usize| v.map_or("–".to_string(), |v| format!("{v:.prec$}"));
    for p in &r.points {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.2} | {:.1} | {:.1} | {} | {} | {} |\n",
            p.axis,
            p.value,
            if p.train { "train" } else { "policy" },
            p.backend,
            p.gflop,
            p.step.median_ms,
            p.step.min_ms,
            opt(p.peak_bytes.map(|b| b as f64 / 1048576.0), 0),
            opt(p.dispatches_per_step, 0),
            opt(p.minor_faults_per_step, 0),
        ));
    }
    s.push_str(&format!("\nGrowth per axis, from each point's fastest step: `e` of `a + b·valueᵉ` fitted to the time and to the FLOPs (the part that grows; 1 linear, 2 quadratic; the time's only where the FLOPs grow by {:.0} % or more, below which a shared machine's noise decides it), the log-log slope of the whole step, and time against FLOPs as a line (the extra work's rate, the fixed part).\n\n", 100.0 * MIN_GROWTH_FOR_EXPONENT));
    s.push_str("| axis | backend | time e | FLOP e | log-log time | log-log FLOPs | extra work, GFLOP/s | fixed ms | expected |\n");
    s.push_str("|---|---|---:|---:|---:|---:|---:|---:|---|\n");
    for f in &r.fits {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.2} | {:.2} | {} | {} | {} |\n",
            f.axis,
            f.backend,
            opt(f.time_exponent, 2),
            opt(f.flop_exponent, 2),
            f.loglog_time_slope,
            f.loglog_flop_slope,
            opt(f.marginal_gflop_per_s, 1),
            opt(f.fixed_ms, 1),
            f.expectation
        ));
    }
    s
}

/// The points as CSV, one row each.
pub fn csv(r: &SweepReport) -> String {
    let mut s = String::from(
        "axis,value,train,backend,gflop,median_ms,min_ms,peak_bytes,dispatches_per_step,minor_faults_per_step\n",
    );
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
    for p in &r.points {
        s.push_str(&format!(
            "{},{},{},\"{}\",{},{},{},{},{},{}\n",
            p.axis,
            p.value,
            p.train,
            p.backend.replace('"', "'"),
            p.gflop,
            p.step.median_ms,
            p.step.min_ms,
            p.peak_bytes.map_or(String::new(), |b| b.to_string()),
            opt(p.dispatches_per_step),
            opt(p.minor_faults_per_step),
        ));
    }
    s
}

/// One PNG: a panel per axis, time (each point's fastest step) and FLOPs relative to the
/// axis's first point, per backend
/// (where time follows the FLOPs line, the step costs what its arithmetic does).
pub fn plot(r: &SweepReport, path: &Path) -> Result<()> {
    crate::log::plot::register_fonts()?;
    let axes = distinct(r.points.iter().map(|p| p.axis.as_str()));
    if axes.is_empty() {
        bail!("nothing to plot: the sweep has no points");
    }
    let cols = axes.len().min(3);
    let rows = axes.len().div_ceil(cols);
    let (w, h) = (420 * cols as u32, 320 * rows as u32);
    let mut buf = vec![0u8; w as usize * h as usize * 3];
    draw(r, &axes, &mut buf, (w, h), (rows, cols))
        .map_err(|e| anyhow::anyhow!("drawing the plot {}: {e}", path.display()))?;
    let img =
        image::RgbImage::from_raw(w, h, buf).ok_or_else(|| anyhow::anyhow!("plot buffer size"))?;
    crate::log::plot::save_png(&img, path)
}

fn draw(
    r: &SweepReport,
    axes: &[&str],
    buf: &mut [u8],
    size: (u32, u32),
    grid: (usize, usize),
) -> std::result::Result<(), Box<dyn std::error::Error>> {
    use plotters::prelude::*;
    let root = BitMapBackend::with_buffer(buf, size).into_drawing_area();
    let (rows, cols) = grid;
    let err = |e: DrawingAreaErrorKind<_>| e.to_string();
    root.fill(&WHITE).map_err(err)?;
    let panels = root.split_evenly((rows, cols));
    let palette = [RED, BLUE, GREEN, MAGENTA];
    for (panel, axis) in panels.iter().zip(axes.iter()) {
        let ps: Vec<&SweepPoint> = r.points.iter().filter(|p| p.axis == *axis).collect();
        let x0 = ps.iter().map(|p| p.value).min().unwrap_or(0) as f64;
        let x1 = ps.iter().map(|p| p.value).max().unwrap_or(1) as f64;
        let backends = distinct(ps.iter().map(|p| p.backend.as_str()));
        // Per backend, each series relative to its first point.
        let mut series: Vec<(String, RGBColor, bool, Vec<(f64, f64)>)> = Vec::new();
        let first_gflop = ps.first().map_or(1.0, |p| p.gflop);
        series.push((
            "FLOPs".into(),
            BLACK,
            true,
            ps.iter()
                .filter(|p| p.backend == backends[0])
                .map(|p| (p.value as f64, p.gflop / first_gflop))
                .collect(),
        ));
        for (i, be) in backends.iter().enumerate() {
            let bp: Vec<&&SweepPoint> = ps.iter().filter(|p| p.backend == *be).collect();
            let t0 = bp.first().map_or(1.0, |p| p.step.min_ms);
            let short: String = be.split(':').next().unwrap_or(be).to_string();
            series.push((
                format!("time ({short})"),
                palette[i % palette.len()],
                false,
                bp.iter()
                    .map(|p| (p.value as f64, p.step.min_ms / t0))
                    .collect(),
            ));
        }
        let ymax = series
            .iter()
            .flat_map(|s| s.3.iter().map(|p| p.1))
            .fold(1.0f64, f64::max)
            * 1.1;
        let pad = ((x1 - x0) * 0.05).max(0.5);
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!(
                    "{axis} ({})",
                    if ps[0].train {
                        "training step"
                    } else {
                        "policy step"
                    }
                ),
                ("sans-serif", 16),
            )
            .margin(12)
            .x_label_area_size(28)
            .y_label_area_size(40)
            .build_cartesian_2d(x0 - pad..x1 + pad, 0f64..ymax)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(*axis)
            .y_desc("x first point")
            .draw()
            .map_err(err)?;
        for (name, color, dashed, pts) in series {
            let style = if dashed {
                color.stroke_width(1)
            } else {
                color.stroke_width(2)
            };
            chart
                .draw_series(LineSeries::new(pts.clone(), style))
                .map_err(err)?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(err)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_axis_makes_valid_configs_and_the_fit_recovers_a_power_law() {
        let base = sweep_base("tiny-tacfilm").unwrap();
        for a in Axis::ALL {
            let vs = a.values(&base);
            assert!(vs.len() >= 2, "{a:?}");
            for v in vs {
                a.config(&base, v).unwrap();
            }
        }
        assert_eq!(
            Axis::parse("chunk,batch").unwrap(),
            vec![Axis::Chunk, Axis::Batch]
        );
        assert!(Axis::parse("tokens").is_err());
        // t = 3 + 2 v², FLOPs = 5 v: growth exponents 2 and 1.
        let points: Vec<SweepPoint> = [1usize, 2, 4, 8]
            .iter()
            .map(|&v| SweepPoint {
                axis: "chunk".into(),
                value: v,
                train: false,
                backend: "cpu".into(),
                gflop: 5.0 * v as f64,
                step: Timing {
                    median_ms: 3.0 + 2.0 * (v * v) as f64,
                    p99_ms: 0.0,
                    min_ms: 3.0 + 2.0 * (v * v) as f64,
                    reps: 1,
                },
                peak_bytes: None,
                dispatches_per_step: None,
                minor_faults_per_step: None,
            })
            .collect();
        let f = &fit(&[Axis::Chunk], &points)[0];
        assert_eq!(f.time_exponent, Some(2.0), "{f:?}");
        assert_eq!(f.flop_exponent, Some(1.0), "{f:?}");
        assert!((f.loglog_flop_slope - 1.0).abs() < 1e-9, "{f:?}");
        assert!(
            f.loglog_time_slope < 2.0,
            "the fixed part flattens the whole step's slope"
        );
        assert!(
            growth_exponent(&[1.0, 2.0], &[1.0, 2.0]).is_none(),
            "two points"
        );
        let r = SweepReport {
            config: "tiny-tacfilm".into(),
            points,
            fits: vec![f.clone()],
        };
        assert_eq!(csv(&r).lines().count(), 5);
        let dir = std::env::temp_dir().join(format!("sweep-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let png = dir.join("sweep.png");
        plot(&r, &png).unwrap();
        let img = image::open(&png).unwrap();
        assert_eq!((img.width(), img.height()), (420, 320));
        std::fs::remove_dir_all(&dir).ok();
    }
}
