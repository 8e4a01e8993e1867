//! The paper's comparison figure as a PNG, drawn with `plotters` (bitmap backend).
//!
//! One row of four panels per task (tasks sorted by name, as in [`evaluate`]), the task name in
//! each panel's title:
//!
//! 1. **force over time**: ‖force‖ (N) against seconds since the episode's first observation,
//!    one line per episode (labelled or not), coloured by method, with a legend naming each
//!    method and its episode count;
//! 2. **success / direct (%)**: one bar per method for each of the two rates;
//! 3. **completion time (s)**: mean per method, whisker ± std;
//! 4. **max force (N)**: mean of the per-episode peak per method, whisker ± std.
//!
//! Panels 2–4 are [`evaluate`]'s numbers (labelled episodes only), printed above each bar. A
//! header strip names the methods in their colours once more. Colours are per method over the
//! whole figure ([`legend`]). Text uses DejaVu Sans, compiled in (the `dejavu` crate), so the
//! plot needs no system fonts.
//!
//! Methods are [`row_method`]s, as in [`evaluate`]'s rows: a touch ablation (`touch` other than
//! `own` in the metadata's `extra`) is drawn as its own method, `METHOD+touch=none`.
//!
//! [`plot_offset`] draws the companion figure `F-offset.png` ([`offset_plot_path`]) when episodes
//! carry `inhand_tip_mm`: one panel per task, success % against |in-hand offset| in the bins of
//! [`success_by_offset`], one line per method in the same colours, each point marked with its
//! successes/episodes.

use super::eval::{evaluate, row_method, success_by_offset, OFFSET_BIN_EDGES_MM};
use super::{Episode, MethodStats};
use anyhow::{anyhow, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// Figure width in pixels.
pub const PLOT_WIDTH: u32 = 1600;
/// Height of the header strip (title and method legend).
pub const PLOT_HEADER_HEIGHT: u32 = 44;
/// Height of one task's row of panels.
pub const PLOT_ROW_HEIGHT: u32 = 420;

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

const FONT: &str = "sans-serif";

fn method_of(ep: &Episode) -> String {
    row_method(ep)
}

fn task_of(ep: &Episode) -> String {
    ep.meta
        .as_ref()
        .map_or_else(|| "?".to_string(), |m| m.task.clone())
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

/// Width and height in pixels of the PNG that [`plot`] writes for these episodes: a header and
/// one row per task (one empty row when there are no episodes).
pub fn plot_size(episodes: &[Episode]) -> (u32, u32) {
    let tasks = episodes.iter().map(task_of).collect::<BTreeSet<_>>().len();
    (
        PLOT_WIDTH,
        PLOT_HEADER_HEIGHT + PLOT_ROW_HEIGHT * tasks.max(1) as u32,
    )
}

/// Makes DejaVu Sans (regular and bold) the `sans-serif` family of plotters' text renderer.
pub fn register_fonts() -> Result<()> {
    static DONE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular())
            .and_then(|_| {
                plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold())
            })
            .map_err(|_| "the embedded DejaVu Sans font does not parse".to_string())
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

/// plotters' errors borrow nothing but are not all `Send + Sync`; keep their text.
fn de<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("drawing the plot: {e}")
}

/// Writes the figure to `path` as PNG.
pub fn plot(episodes: &[Episode], path: &Path) -> Result<()> {
    register_fonts()?;
    let (w, h) = plot_size(episodes);
    let mut buf = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        draw(&root, episodes)?;
        root.present().map_err(de)?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).context("plot buffer size")?;
    save_png(&img, path)
}

fn colour(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

fn draw(root: &DrawingArea<BitMapBackend, Shift>, episodes: &[Episode]) -> Result<()> {
    root.fill(&WHITE).map_err(de)?;
    let colours: Vec<(String, RGBColor)> = legend(episodes)
        .into_iter()
        .map(|(m, c)| (m, colour(c)))
        .collect();
    let (header, body) = root.split_vertically(PLOT_HEADER_HEIGHT);
    let title = format!(
        "tacfilm eval: {} episode{}",
        episodes.len(),
        if episodes.len() == 1 { "" } else { "s" }
    );
    draw_header(&header, &title, &colours)?;

    let mut tasks: Vec<String> = episodes
        .iter()
        .map(task_of)
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    if tasks.is_empty() {
        tasks.push("no episodes".to_string());
    }
    let stats = evaluate(episodes);
    let rows = body.split_evenly((tasks.len(), 1));
    for (row, task) in rows.iter().zip(&tasks) {
        let eps: Vec<&Episode> = episodes.iter().filter(|e| task_of(e) == *task).collect();
        let task_stats: Vec<&MethodStats> = stats.iter().filter(|s| s.task == *task).collect();
        let panels = row.split_evenly((1, 4));
        draw_forces(root, &panels[0], task, &eps, &colours)?;
        let bar_colours: Vec<RGBColor> = task_stats
            .iter()
            .map(|s| lookup(&colours, &s.method))
            .collect();
        let names: Vec<String> = task_stats.iter().map(|s| s.method.clone()).collect();
        // Success and direct: two groups, one bar per method in each.
        let rates: Vec<Vec<(f64, f64)>> = vec![
            task_stats.iter().map(|s| (s.success_pct, 0.0)).collect(),
            task_stats.iter().map(|s| (s.direct_pct, 0.0)).collect(),
        ];
        draw_bars(
            root,
            &panels[1],
            &BarPanel {
                title: format!("{task}: success / direct"),
                y_desc: "labelled episodes (%)",
                x_desc: "outcome",
                groups: vec!["success".into(), "direct".into()],
                values: rates,
                colours: bar_colours.clone(),
                colour_per_bar: true,
                y_max: Some(100.0),
                decimals: 1,
            },
        )?;
        // Time and force: one group per method, one bar each.
        let per_method = |f: &dyn Fn(&MethodStats) -> (f64, f64)| -> Vec<Vec<(f64, f64)>> {
            task_stats.iter().map(|s| vec![f(s)]).collect()
        };
        draw_bars(
            root,
            &panels[2],
            &BarPanel {
                title: format!("{task}: completion time"),
                y_desc: "time (s), mean ± std",
                x_desc: "method",
                groups: names.clone(),
                values: per_method(&|s| (s.time_mean_s, s.time_std_s)),
                colours: bar_colours.clone(),
                colour_per_bar: false,
                y_max: None,
                decimals: 1,
            },
        )?;
        draw_bars(
            root,
            &panels[3],
            &BarPanel {
                title: format!("{task}: max force"),
                y_desc: "peak ‖F‖ (N), mean ± std",
                x_desc: "method",
                groups: names,
                values: per_method(&|s| (s.max_force_mean, s.max_force_std)),
                colours: bar_colours,
                colour_per_bar: false,
                y_max: None,
                decimals: 2,
            },
        )?;
    }
    Ok(())
}

fn lookup(colours: &[(String, RGBColor)], method: &str) -> RGBColor {
    colours
        .iter()
        .find(|(m, _)| m == method)
        .map_or(BLACK, |(_, c)| *c)
}

fn draw_header(
    area: &DrawingArea<BitMapBackend, Shift>,
    title: &str,
    colours: &[(String, RGBColor)],
) -> Result<()> {
    let title = title.to_string();
    let style = TextStyle::from((FONT, 22).into_font().style(FontStyle::Bold))
        .pos(Pos::new(HPos::Left, VPos::Center));
    let y = PLOT_HEADER_HEIGHT as i32 / 2;
    area.draw(&Text::new(title.clone(), (16, y), style.clone()))
        .map_err(de)?;
    let (tw, _) = area.estimate_text_size(&title, &style).map_err(de)?;
    let mut x = 16 + tw as i32 + 40;
    let label = TextStyle::from((FONT, 17)).pos(Pos::new(HPos::Left, VPos::Center));
    for (method, c) in colours {
        area.draw(&Rectangle::new([(x, y - 8), (x + 24, y + 8)], c.filled()))
            .map_err(de)?;
        area.draw(&Text::new(method.clone(), (x + 32, y), label.clone()))
            .map_err(de)?;
        let (mw, _) = area.estimate_text_size(method, &label).map_err(de)?;
        x += 32 + mw as i32 + 28;
    }
    area.draw(&PathElement::new(
        vec![
            (0, PLOT_HEADER_HEIGHT as i32 - 1),
            (area.dim_in_pixel().0 as i32, PLOT_HEADER_HEIGHT as i32 - 1),
        ],
        RGBColor(200, 200, 200),
    ))
    .map_err(de)?;
    Ok(())
}

/// A tick label: no trailing zeros ("20", "2.5", "0.25").
fn tick(v: &f64) -> String {
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

fn caption_style() -> TextStyle<'static> {
    TextStyle::from((FONT, 19).into_font().style(FontStyle::Bold))
}

fn draw_forces(
    root: &DrawingArea<BitMapBackend, Shift>,
    area: &DrawingArea<BitMapBackend, Shift>,
    task: &str,
    eps: &[&Episode],
    colours: &[(String, RGBColor)],
) -> Result<()> {
    let traces: Vec<(String, Vec<(f64, f64)>)> = eps
        .iter()
        .map(|ep| {
            let t0 = ep.observations.iter().map(|(t, _)| *t).min().unwrap_or(0);
            let pts = ep
                .observations
                .iter()
                .map(|(t, o)| ((t - t0) as f64 / 1e9, o.force_magnitude()))
                .filter(|(_, f)| f.is_finite())
                .collect();
            (method_of(ep), pts)
        })
        .collect();
    let tmax = traces
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| q.0))
        .fold(0.0, f64::max)
        .max(1.0);
    // Headroom above the highest trace for the legend (about one line per method).
    let methods = traces.iter().map(|(m, _)| m).collect::<BTreeSet<_>>().len();
    let fmax = traces
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| q.1))
        .fold(0.0, f64::max)
        .max(1.0)
        * (1.08 + 0.08 * methods as f64);
    let mut chart = ChartBuilder::on(area)
        .caption(format!("{task}: force over time"), caption_style())
        .margin(12)
        .x_label_area_size(46)
        .y_label_area_size(62)
        .build_cartesian_2d(0f64..tmax, 0f64..fmax)
        .map_err(de)?;
    chart
        .configure_mesh()
        .x_desc("time since first observation (s)")
        .y_desc("‖F‖ (N)")
        .x_labels(8)
        .y_labels(8)
        .x_label_formatter(&tick)
        .y_label_formatter(&tick)
        .max_light_lines(2)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()
        .map_err(de)?;
    let width = if traces.len() > 12 { 1 } else { 2 };
    let mut labelled = BTreeSet::new();
    for (method, pts) in &traces {
        let c = lookup(colours, method);
        let style = c.mix(0.85).stroke_width(width);
        let anno = if let [only] = pts.as_slice() {
            chart
                .draw_series(std::iter::once(Circle::new(*only, 3, c.filled())))
                .map_err(de)?
        } else {
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), style))
                .map_err(de)?
        };
        if !pts.is_empty() && labelled.insert(method.clone()) {
            let n = traces
                .iter()
                .filter(|(m, p)| m == method && !p.is_empty())
                .count();
            anno.label(format!(
                "{method} ({n} episode{})",
                if n == 1 { "" } else { "s" }
            ))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], c.stroke_width(3)));
        }
    }
    if labelled.is_empty() {
        let (x, y) = chart.backend_coord(&(tmax / 2.0, fmax / 2.0));
        root.draw(&Text::new(
            "no observations",
            (x, y),
            TextStyle::from((FONT, 16))
                .color(&RGBColor(120, 120, 120))
                .pos(Pos::new(HPos::Center, VPos::Center)),
        ))
        .map_err(de)?;
    } else {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(RGBColor(160, 160, 160))
            .label_font((FONT, 14))
            .draw()
            .map_err(de)?;
    }
    Ok(())
}

struct BarPanel {
    title: String,
    y_desc: &'static str,
    x_desc: &'static str,
    /// Category names along x.
    groups: Vec<String>,
    /// Per group, per bar: (value, whisker half-length; 0 for none). NaN values draw no bar.
    values: Vec<Vec<(f64, f64)>>,
    /// Bar colours: indexed by the bar's place in its group, or by the group.
    colours: Vec<RGBColor>,
    colour_per_bar: bool,
    y_max: Option<f64>,
    decimals: usize,
}

fn draw_bars(
    root: &DrawingArea<BitMapBackend, Shift>,
    area: &DrawingArea<BitMapBackend, Shift>,
    p: &BarPanel,
) -> Result<()> {
    let n_groups = p.groups.len().max(1);
    let top = p
        .values
        .iter()
        .flatten()
        .filter(|(v, _)| v.is_finite())
        .map(|(v, e)| v + if e.is_finite() { *e } else { 0.0 })
        .fold(0.0, f64::max);
    let y_max = p.y_max.unwrap_or(top).max(top).max(1.0) * 1.12;
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, caption_style())
        .margin(12)
        .x_label_area_size(46)
        .y_label_area_size(62)
        .build_cartesian_2d(0f64..n_groups as f64, 0f64..y_max)
        .map_err(de)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .y_labels(8)
        .y_label_formatter(&tick)
        .max_light_lines(2)
        .x_desc(p.x_desc)
        .y_desc(p.y_desc)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()
        .map_err(de)?;

    let value_style = TextStyle::from((FONT, 13)).pos(Pos::new(HPos::Center, VPos::Bottom));
    let name_style = TextStyle::from((FONT, 14)).pos(Pos::new(HPos::Center, VPos::Top));
    // Pixels per data unit along x, to size the labels under the groups.
    let group_px = {
        let (a, _) = chart.backend_coord(&(0.0, 0.0));
        let (b, _) = chart.backend_coord(&(1.0, 0.0));
        (b - a).max(1)
    };
    for (g, (name, bars)) in p.groups.iter().zip(&p.values).enumerate() {
        let k = bars.len().max(1) as f64;
        let slot = 0.8 / k;
        for (i, (v, e)) in bars.iter().enumerate() {
            let c = p
                .colours
                .get(if p.colour_per_bar { i } else { g })
                .copied()
                .unwrap_or(BLACK);
            let x0 = g as f64 + 0.1 + slot * i as f64 + slot * 0.08;
            let x1 = g as f64 + 0.1 + slot * (i + 1) as f64 - slot * 0.08;
            let xc = (x0 + x1) / 2.0;
            if !v.is_finite() {
                chart
                    .draw_series(std::iter::once(Text::new(
                        "n/a",
                        (xc, 0.0),
                        value_style.clone().color(&RGBColor(120, 120, 120)),
                    )))
                    .map_err(de)?;
                continue;
            }
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x0, 0.0), (x1, *v)],
                    c.mix(0.9).filled(),
                )))
                .map_err(de)?;
            let mut label_y = *v;
            if e.is_finite() && *e > 0.0 {
                let (lo, hi) = ((v - e).max(0.0), v + e);
                let cap = (x1 - x0) * 0.25;
                let whisker = BLACK.stroke_width(2);
                chart
                    .draw_series([
                        PathElement::new(vec![(xc, lo), (xc, hi)], whisker),
                        PathElement::new(vec![(xc - cap, hi), (xc + cap, hi)], whisker),
                        PathElement::new(vec![(xc - cap, lo), (xc + cap, lo)], whisker),
                    ])
                    .map_err(de)?;
                label_y = hi;
            }
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("{:.*}", p.decimals, v),
                    (xc, label_y),
                    value_style.clone(),
                )))
                .map_err(de)?;
        }
        // The group's name under the axis, shortened to its slot's width.
        let (x, y) = chart.backend_coord(&(g as f64 + 0.5, 0.0));
        let text = fit(root, name, &name_style, group_px as u32 - 4)?;
        root.draw(&Text::new(text, (x, y + 6), name_style.clone()))
            .map_err(de)?;
    }
    Ok(())
}

/// Width of [`plot_offset`]'s figure in pixels.
pub const OFFSET_PLOT_WIDTH: u32 = 1000;

/// `F-offset.png` beside `--plot F.png` (`F-offset.EXT` for another extension; the file is PNG
/// whatever its name).
pub fn offset_plot_path(plot: &Path) -> PathBuf {
    let mut name = plot.file_stem().unwrap_or_default().to_os_string();
    name.push("-offset.");
    name.push(plot.extension().unwrap_or("png".as_ref()));
    plot.with_file_name(name)
}

/// Width and height of [`plot_offset`]'s figure: a header and one row per task with offsets.
pub fn offset_plot_size(episodes: &[Episode]) -> (u32, u32) {
    let tasks = success_by_offset(episodes)
        .into_iter()
        .map(|c| c.task)
        .collect::<BTreeSet<_>>()
        .len();
    (
        OFFSET_PLOT_WIDTH,
        PLOT_HEADER_HEIGHT + PLOT_ROW_HEIGHT * tasks.max(1) as u32,
    )
}

/// Writes success against |in-hand offset| ([`success_by_offset`]) to `path` as PNG; `false`
/// (and no file) when no labelled episode carries `inhand_tip_mm`.
pub fn plot_offset(episodes: &[Episode], path: &Path) -> Result<bool> {
    let curves = success_by_offset(episodes);
    if curves.is_empty() {
        return Ok(false);
    }
    register_fonts()?;
    let (w, h) = offset_plot_size(episodes);
    let mut buf = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(de)?;
        let colours: Vec<(String, RGBColor)> = legend(episodes)
            .into_iter()
            .map(|(m, c)| (m, colour(c)))
            .collect();
        let used: BTreeSet<&str> = curves.iter().map(|c| c.method.as_str()).collect();
        let shown: Vec<(String, RGBColor)> = colours
            .iter()
            .filter(|(m, _)| used.contains(m.as_str()))
            .cloned()
            .collect();
        let (header, body) = root.split_vertically(PLOT_HEADER_HEIGHT);
        draw_header(&header, "success against |in-hand offset|", &shown)?;
        let tasks: Vec<&str> = curves
            .iter()
            .map(|c| c.task.as_str())
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        let rows = body.split_evenly((tasks.len(), 1));
        for (area, task) in rows.iter().zip(&tasks) {
            draw_offset_panel(&root, area, task, &curves, &colours)?;
        }
        root.present().map_err(de)?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).context("plot buffer size")?;
    save_png(&img, path)?;
    Ok(true)
}

fn draw_offset_panel(
    root: &DrawingArea<BitMapBackend, Shift>,
    area: &DrawingArea<BitMapBackend, Shift>,
    task: &str,
    curves: &[super::eval::OffsetCurve],
    colours: &[(String, RGBColor)],
) -> Result<()> {
    let curves: Vec<_> = curves.iter().filter(|c| c.task == task).collect();
    let bins = OFFSET_BIN_EDGES_MM.len();
    // Headroom above 100 % for the legend (about one line per method).
    let y_max = 100.0 * (1.12 + 0.07 * curves.len() as f64);
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!("{task}: success against |in-hand offset|"),
            caption_style(),
        )
        .margin(12)
        .x_label_area_size(46)
        .y_label_area_size(62)
        .build_cartesian_2d(-0.5f64..bins as f64 - 0.5, 0f64..y_max)
        .map_err(de)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .y_labels(8)
        .y_label_formatter(&|v: &f64| if *v <= 100.0 { tick(v) } else { String::new() })
        .max_light_lines(2)
        .x_desc("|in-hand offset of the peg tip| (mm)")
        .y_desc("success (% of labelled episodes)")
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()
        .map_err(de)?;
    let name_style = TextStyle::from((FONT, 14)).pos(Pos::new(HPos::Center, VPos::Top));
    for i in 0..bins {
        let lo = OFFSET_BIN_EDGES_MM[i];
        let name = match OFFSET_BIN_EDGES_MM.get(i + 1) {
            Some(hi) => format!("{}–{}", tick(&lo), tick(hi)),
            None => format!("≥ {}", tick(&lo)),
        };
        let (x, y) = chart.backend_coord(&(i as f64, 0.0));
        root.draw(&Text::new(name, (x, y + 6), name_style.clone()))
            .map_err(de)?;
    }
    let count_style = TextStyle::from((FONT, 12)).pos(Pos::new(HPos::Center, VPos::Bottom));
    for c in &curves {
        let col = lookup(colours, &c.method);
        let pts: Vec<(f64, f64)> = c
            .bins
            .iter()
            .filter_map(|b| {
                let i = OFFSET_BIN_EDGES_MM.iter().position(|e| *e == b.lo_mm)?;
                Some((i as f64, b.success_pct))
            })
            .collect();
        let n: usize = c.bins.iter().map(|b| b.episodes).sum();
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), col.stroke_width(2)))
            .map_err(de)?
            .label(format!(
                "{} ({n} episode{})",
                c.method,
                if n == 1 { "" } else { "s" }
            ))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], col.stroke_width(3)));
        chart
            .draw_series(pts.iter().map(|p| Circle::new(*p, 4, col.filled())))
            .map_err(de)?;
        chart
            .draw_series(c.bins.iter().zip(&pts).map(|(b, p)| {
                Text::new(
                    format!("{}/{}", b.successes, b.episodes),
                    (p.0, p.1 + 2.0),
                    count_style.clone().color(&col),
                )
            }))
            .map_err(de)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.9))
        .border_style(RGBColor(160, 160, 160))
        .label_font((FONT, 14))
        .draw()
        .map_err(de)?;
    Ok(())
}

/// `s`, or its longest prefix with "…" that fits in `max_px`.
fn fit(
    root: &DrawingArea<BitMapBackend, Shift>,
    s: &str,
    style: &TextStyle,
    max_px: u32,
) -> Result<String> {
    let width = |t: &str| {
        root.estimate_text_size(t, style)
            .map(|(w, _)| w)
            .map_err(de)
    };
    if width(s)? <= max_px {
        return Ok(s.to_string());
    }
    let chars: Vec<char> = s.chars().collect();
    for n in (1..chars.len()).rev() {
        let t: String = chars[..n].iter().collect::<String>() + "…";
        if width(&t)? <= max_px {
            return Ok(t);
        }
    }
    Ok("…".to_string())
}

/// Writes a plot through a temporary file, so a kill never leaves half a PNG.
pub(crate) fn save_png(img: &image::RgbImage, path: &Path) -> Result<()> {
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .with_context(|| format!("encoding plot {}", path.display()))?;
    crate::files::write_atomic(path, &png)
        .with_context(|| format!("writing plot {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::super::{EpisodeMeta, Label, ObservationRecord};
    use super::*;

    fn mk(task: &str, method: &str, peak: f64, secs: u64) -> Episode {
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
                task: task.into(),
                method: method.into(),
                ..Default::default()
            }),
            label: Some(Label {
                success: peak < 10.0,
                ..Default::default()
            }),
            observations,
            ..Default::default()
        }
    }

    #[test]
    fn writes_a_png_with_method_colours() {
        let eps = vec![
            mk("peg", "oft", 20.0, 30),
            mk("peg", "tacfilm", 8.0, 12),
            mk("peg", "tacfilm", 6.0, 10),
            mk("usb", "a-method-with-a-very-long-name-indeed", 6.0, 10),
            Episode::default(),
        ];
        let dir = std::env::temp_dir().join(format!("tacfilm-log-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("plot.png");
        plot(&eps, &p).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        // Three tasks: "?", "peg", "usb".
        assert_eq!(img.dimensions(), plot_size(&eps));
        assert_eq!(
            plot_size(&eps),
            (PLOT_WIDTH, PLOT_HEADER_HEIGHT + 3 * PLOT_ROW_HEIGHT)
        );
        let lg = legend(&eps);
        assert_eq!(
            lg.iter().map(|(m, _)| m.as_str()).collect::<Vec<_>>(),
            [
                "?",
                "a-method-with-a-very-long-name-indeed",
                "oft",
                "tacfilm"
            ]
        );
        for (m, c) in &lg {
            assert!(img.pixels().any(|p| p.0 == *c), "no pixel in {m}'s colour");
        }
        std::fs::remove_dir_all(&dir).unwrap();
        // Nothing to draw is still a valid (empty) plot.
        let p2 =
            std::env::temp_dir().join(format!("tacfilm-log-plot-empty-{}.png", std::process::id()));
        plot(&[], &p2).unwrap();
        let img = image::open(&p2).unwrap().to_rgb8();
        assert_eq!(
            img.dimensions(),
            (PLOT_WIDTH, PLOT_HEADER_HEIGHT + PLOT_ROW_HEIGHT)
        );
        std::fs::remove_file(&p2).unwrap();
    }

    #[test]
    fn offset_figure_beside_the_plot() {
        assert_eq!(
            offset_plot_path(Path::new("out/eval/rollouts.png")),
            Path::new("out/eval/rollouts-offset.png")
        );
        assert_eq!(offset_plot_path(Path::new("f")), Path::new("f-offset.png"));
        let with = |task: &str, method: &str, peak: f64, r: &str, touch: Option<&str>| {
            let mut e = mk(task, method, peak, 1);
            let extra = &mut e.meta.as_mut().unwrap().extra;
            extra.insert("inhand_tip_mm".into(), r.into());
            if let Some(t) = touch {
                extra.insert("touch".into(), t.into());
            }
            e
        };
        let eps = vec![
            with("peg", "tacfilm", 1.0, "0.5", None),
            with("peg", "tacfilm", 20.0, "3.5", Some("own")),
            with("peg", "tacfilm", 1.0, "7", Some("none")),
            with("peg", "oft", 20.0, "2.5", None),
            with("usb", "oft", 1.0, "1.5", None),
            mk("hdmi", "oft", 1.0, 1), // no offset: no panel
        ];
        let dir = std::env::temp_dir().join(format!("tacfilm-log-offset-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("f-offset.png");
        assert!(plot_offset(&eps, &p).unwrap());
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(
            img.dimensions(),
            (OFFSET_PLOT_WIDTH, PLOT_HEADER_HEIGHT + 2 * PLOT_ROW_HEIGHT)
        );
        assert_eq!(img.dimensions(), offset_plot_size(&eps));
        // The ablation is its own method, in its own colour.
        let lg = legend(&eps);
        assert_eq!(
            lg.iter().map(|(m, _)| m.as_str()).collect::<Vec<_>>(),
            ["oft", "tacfilm", "tacfilm+touch=none"]
        );
        for (m, c) in &lg {
            assert!(img.pixels().any(|p| p.0 == *c), "no pixel in {m}'s colour");
        }
        // Without offsets: nothing written.
        let q = dir.join("none-offset.png");
        assert!(!plot_offset(&[mk("peg", "oft", 1.0, 1)], &q).unwrap());
        assert!(!q.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
