//! The paper's evaluation metrics, per (task, method).
//!
//! # Definitions
//!
//! - **Success (%)**: labelled episodes whose label says success *or* direct (a first-attempt
//!   insertion/opening is a success too), over labelled episodes.
//! - **Direct (%)**: labelled episodes labelled direct, over labelled episodes.
//! - **Avg. max force (N)**: per episode, the maximum over its observations of
//!   ‖`O_F_ext_hat_K[0..3]`‖ (force only, torque ignored); then mean ± std over episodes.
//! - **Avg. time (s)**: per episode, the last observation's log time minus the first's; then
//!   mean ± std over episodes.
//!
//! Force and time are averaged over **all labelled rollouts, failures included**, not over
//! successes only. The TacFiLM paper (`tacfilm-paper.tex`, "Evaluation Metrics") defines its
//! table columns as "average maximum force exerted (N) and average time to task completion across
//! all rollouts (s)" and "We report mean values across trials"; the results table's caption gives
//! the rollout counts (30 per method in distribution, 15 out of distribution) without restricting
//! to successes. The numbers confirm it: on HDMI plugging, OpenVLA-OFT succeeds in 6.67 % of 15
//! rollouts, i.e. once, yet reports 10.71 ± 8.93 N and 166.88 ± 38.29 s; an average over one
//! successful rollout would have no spread, so failures are in it. Only the
//! force/time *figure* is restricted ("across successfully recovered insertions"); that is not
//! what this table reproduces. A failed episode's time is therefore how long it ran (until the
//! time limit or the operator stopped it).
//!
//! The paper does not say which standard deviation it reports. We use the **population** standard
//! deviation (ddof = 0, NumPy's `np.std` default): √(Σ(xᵢ − x̄)² / n). With n = 30 the sample std
//! (ddof = 1) would be √(30/29) ≈ 1.7 % larger.
//!
//! Episodes without a label are counted in `unlabelled` and left out of every other number: an
//! episode nobody judged is an aborted run or one still to be labelled, not a trial. Labelled
//! episodes without observations count for success/direct but not for force/time. A statistic
//! with no episodes to average is NaN (`null` in JSON, `–` in the table).
//!
//! # Rows and touch ablations
//!
//! A row is a (task, method) pair. When the episode metadata's `extra` map holds `touch` and it
//! is not `own` (a closed-loop ablation that gave the policy no tactile input, `none`, or another
//! episode's, `shuffled`), the row's method is `METHOD+touch=none` etc. ([`row_method`]): the same
//! checkpoint without its own touch is a different trial condition and gets its own row, so it
//! can be compared with the intact policy like any other method.
//!
//! # Statistics for simulated runs
//!
//! Simulated episodes carry in `extra` (as strings of numbers; an episode lacking a key is left
//! out of the number that needs it): `sim_seed` (the same seed gives the same base and in-hand
//! pose), `inhand_tip_dx_mm`, `inhand_tip_dy_mm` and `inhand_tip_mm` (the peg tip's horizontal
//! offset from the tool centre point in the base frame, and its magnitude: the in-hand pose
//! error only touch can reveal), and `sim_hole_x_mm`, `sim_hole_y_mm`, `sim_hole_z_mm` (the
//! hole's centre at the base's top face, base frame). All of them use labelled episodes only,
//! like the table.
//!
//! - **Success / direct 95 % interval** (`success_ci95`, `direct_ci95`, in %): the Wilson score
//!   interval for k of n, z = 1.959963984540054 (the normal 97.5 % quantile):
//!   (p̂ + z²/2n ± z·√(p̂(1 − p̂)/n + z²/4n²)) / (1 + z²/n), p̂ = k/n, n the labelled episodes
//!   ([`wilson_ci95`]). Wilson, not the textbook Wald p̂ ± z√(p̂(1 − p̂)/n): with 10–30 rollouts
//!   and rates near 0 or 100 %, Wald's interval shrinks to nothing at 0/n and n/n and spills
//!   out of [0, 100], while Wilson's stays inside and keeps close to 95 % coverage at small n
//!   (Brown, Cai & DasGupta 2001). 5/10 gives [23.66, 76.34], 0/10 [0, 27.75]: ten rollouts
//!   cannot tell 50 % from 70 %. NaN when n = 0.
//! - **Paired comparison** ([`paired_comparisons`]): two rows of one task whose episodes share
//!   `sim_seed`s ran the same poses, so their outcomes pair up seed by seed. For each pair of
//!   rows with at least one pair: `both`, `neither`, `a_only` (a succeeded where b failed, b in
//!   McNemar's notation) and `b_only` (c), and **McNemar's exact test** on success, the
//!   two-sided binomial test of the discordant pairs: p = min(1, 2·Σ_{i ≤ min(b, c)}
//!   C(b + c, i) / 2^(b + c)), p = 1 when b + c = 0 ([`mcnemar_exact_p`], computed in log space
//!   with exact ratios so b + c in the thousands works). Paired because the poses differ in
//!   difficulty far more than the methods do: an unpaired test of two proportions spends its
//!   power on the pose variance both rows share, McNemar's looks only at the seeds where they
//!   disagree. A seed that occurs more than once in a row (rollouts of several training seeds
//!   pooled) pairs its k-th episode, in input order, with the other row's k-th; `eval` reads
//!   files in sorted path order, so `seed0/…` pairs with `seed0/…`.
//! - **Touch use slope** ([`touch_slopes`]): per episode, the first observation (in log-time
//!   order) whose tcp height `ee_pose[14]` (m) is below (`sim_hole_z_mm` − `inhand_tip_dz_mm`)
//!   /1000 + 0.010 (the tip's depth below the tcp taken as 0 where the log lacks it), i.e. the
//!   moment the peg's tip comes within 10 mm of the hole's top; there the lateral error
//!   e = tcp_xy − hole_xy (mm) and the in-hand offset o = (`inhand_tip_dx_mm`,
//!   `inhand_tip_dy_mm`). Least squares e = a_axis + s·o with x and y as separate samples and a
//!   separate intercept per axis (2n samples, 3 parameters): s = Σ(o − ō_axis)(e − ē_axis) /
//!   Σ(o − ō_axis)² (NaN when the offsets do not vary, so always for n < 2), `slope_se` =
//!   √(SSR / (2n − 3) / Σ(o − ō_axis)²),
//!   `r2` = 1 − SSR / Σ(e − ē_axis)² (the share of the error's spread the offset explains,
//!   beyond the per-axis bias). A policy that puts the peg's *tip* over the hole must move the
//!   tcp by −o, so s ≈ −1; one that ignores the in-hand pose aims the tcp and s ≈ 0. This asks
//!   whether touch is used, where success alone cannot: a hole wider than the offsets forgives
//!   a policy that ignores them. Episodes that never come that low are counted in `n_skipped`.
//! - **FiLM modulation variance** ([`film_variance`]): per chunk, γ's size is the sum over towers
//!   and blocks of the logged ‖γ‖ (β likewise): one scalar per chunk. `*_between` is the
//!   (population) variance across episodes of each episode's mean, `*_within` the mean over
//!   episodes of each episode's (population) variance over its chunks. The in-hand pose is fixed
//!   within an episode and varies between episodes, so touch that carries it modulates vision
//!   differently per episode but steadily within one: between ≫ within. Modulation that only
//!   follows contact events within an episode, or none at all, gives between ≲ within. Rows
//!   without FiLM records are left out; non-finite chunks are skipped.
//! - **Success against |in-hand offset|** ([`success_by_offset`], the `--plot` companion figure
//!   `F-offset.png`): success % per row in bins of `inhand_tip_mm` with edges 0, 1, 2, 3, 4, 6,
//!   ∞ mm (lower edge included), empty bins omitted: a policy that reads the in-hand pose from
//!   touch stays flat, one that does not falls off once the offset exceeds the hole's clearance.

use super::Episode;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// One row of the results table.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct MethodStats {
    pub task: String,
    pub method: String,
    /// All episodes of this (task, method), labelled or not.
    pub episodes: usize,
    pub unlabelled: usize,
    pub success_pct: f64,
    pub direct_pct: f64,
    /// Wilson 95 % score interval of `success_pct`, [lo, hi] in %; NaN without labelled episodes.
    pub success_ci95: [f64; 2],
    /// Wilson 95 % score interval of `direct_pct`.
    pub direct_ci95: [f64; 2],
    pub max_force_mean: f64,
    pub max_force_std: f64,
    pub time_mean_s: f64,
    pub time_std_s: f64,
}

/// Peak ‖force‖ over the episode in N; `None` without observations. NaN samples are skipped.
pub fn max_force(ep: &Episode) -> Option<f64> {
    ep.observations
        .iter()
        .map(|(_, o)| o.force_magnitude())
        .filter(|f| !f.is_nan())
        .fold(None, |m: Option<f64>, f| Some(m.map_or(f, |m| m.max(f))))
}

/// Seconds from the first observation to the last; `None` without observations.
pub fn completion_time_s(ep: &Episode) -> Option<f64> {
    let first = ep.observations.iter().map(|(t, _)| *t).min()?;
    let last = ep.observations.iter().map(|(t, _)| *t).max()?;
    Some((last - first) as f64 / 1e9)
}

/// The normal quantile of a two-sided 95 % interval, Φ⁻¹(0.975).
pub const Z95: f64 = 1.959963984540054;

/// `extra[key]` of the episode metadata, trimmed; `None` when there is no such key.
fn extra<'a>(ep: &'a Episode, key: &str) -> Option<&'a str> {
    ep.meta.as_ref()?.extra.get(key).map(|v| v.trim())
}

/// `extra[key]` as a finite number; `None` when missing or not one.
fn extra_f64(ep: &Episode, key: &str) -> Option<f64> {
    extra(ep, key)?
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
}

/// `extra["sim_seed"]` as an integer; `None` when missing or not one.
pub fn sim_seed(ep: &Episode) -> Option<u64> {
    extra(ep, "sim_seed")?.parse().ok()
}

/// The method name of the episode's row: the metadata's method (`"?"` without metadata), with
/// `+touch=VALUE` appended when `extra["touch"]` is present and not `own`.
pub fn row_method(ep: &Episode) -> String {
    let method = ep
        .meta
        .as_ref()
        .map_or_else(|| "?".to_string(), |m| m.method.clone());
    match extra(ep, "touch") {
        Some(t) if t != "own" => format!("{method}+touch={t}"),
        _ => method,
    }
}

/// The (task, method) of the episode's row: [`row_method`], and the task (`"?"` without
/// metadata).
pub fn row_key(ep: &Episode) -> (String, String) {
    let task = ep
        .meta
        .as_ref()
        .map_or_else(|| "?".to_string(), |m| m.task.clone());
    (task, row_method(ep))
}

/// Labelled episodes grouped by [`row_key`], rows sorted by task then method.
fn labelled_rows(episodes: &[Episode]) -> BTreeMap<(String, String), Vec<&Episode>> {
    let mut groups: BTreeMap<(String, String), Vec<&Episode>> = BTreeMap::new();
    for ep in episodes.iter().filter(|e| e.label.is_some()) {
        groups.entry(row_key(ep)).or_default().push(ep);
    }
    groups
}

fn is_success(ep: &Episode) -> bool {
    ep.label.as_ref().is_some_and(|l| l.is_success())
}

/// The Wilson score interval for `k` successes in `n` trials at 95 % ([`Z95`]), in percent,
/// clamped to [0, 100] (exactly 0 at k = 0 and 100 at k = n); NaN for n = 0.
pub fn wilson_ci95(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [f64::NAN; 2];
    }
    let (kf, nf) = (k as f64, n as f64);
    let p = kf / nf;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / nf;
    let centre = (p + z2 / (2.0 * nf)) / denom;
    let half = Z95 / denom * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt();
    let lo = if k == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if k >= n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    [100.0 * lo, 100.0 * hi]
}

/// McNemar's exact test, two-sided: with `b` and `c` discordant pairs, p = min(1,
/// 2·Σ_{i ≤ min(b, c)} C(b + c, i) / 2^(b + c)); 1 when b + c = 0.
///
/// The sum is taken relative to its largest term, C(n, m) with m = min(b, c) ≤ n/2: the ratios
/// C(n, i − 1)/C(n, i) = i/(n − i + 1) are exact rationals in (0, 1], so nothing overflows, and
/// ln C(n, m) is a sum of m logarithms of ratios, so the result keeps about 13 significant
/// digits for n in the thousands (it underflows to 0 only below 1e-308, n ≳ 1070 with m = 0).
pub fn mcnemar_exact_p(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let m = b.min(c);
    // ln C(n, m) = Σ_{j=1..m} ln((n − m + j) / j).
    let ln_top: f64 = (1..=m).map(|j| ((n - m + j) as f64 / j as f64).ln()).sum();
    // Σ_{i ≤ m} C(n, i) / C(n, m), from i = m down.
    let mut ratio = 1.0f64;
    let mut sum = 1.0f64;
    for i in (1..=m).rev() {
        ratio *= i as f64 / (n - i + 1) as f64;
        sum += ratio;
    }
    let ln_p = std::f64::consts::LN_2 + ln_top + sum.ln() - n as f64 * std::f64::consts::LN_2;
    ln_p.exp().min(1.0)
}

/// Groups episodes by [`row_key`] and computes each group's row, sorted by task then method.
pub fn evaluate(episodes: &[Episode]) -> Vec<MethodStats> {
    let mut groups: BTreeMap<(String, String), Vec<&Episode>> = BTreeMap::new();
    for ep in episodes {
        groups.entry(row_key(ep)).or_default().push(ep);
    }
    groups
        .into_iter()
        .map(|((task, method), eps)| {
            let labelled: Vec<&Episode> =
                eps.iter().copied().filter(|e| e.label.is_some()).collect();
            let n = labelled.len();
            let count = |f: &dyn Fn(&Episode) -> bool| labelled.iter().filter(|e| f(e)).count();
            let pct = |k: usize| {
                if n == 0 {
                    f64::NAN
                } else {
                    100.0 * k as f64 / n as f64
                }
            };
            let successes = count(&|e| e.label.as_ref().is_some_and(|l| l.is_success()));
            let directs = count(&|e| e.label.as_ref().is_some_and(|l| l.direct));
            let forces: Vec<f64> = labelled.iter().filter_map(|e| max_force(e)).collect();
            let times: Vec<f64> = labelled
                .iter()
                .filter_map(|e| completion_time_s(e))
                .collect();
            let (max_force_mean, max_force_std) = mean_std(&forces);
            let (time_mean_s, time_std_s) = mean_std(&times);
            MethodStats {
                task,
                method,
                episodes: eps.len(),
                unlabelled: eps.len() - n,
                success_pct: pct(successes),
                direct_pct: pct(directs),
                success_ci95: wilson_ci95(successes, n),
                direct_ci95: wilson_ci95(directs, n),
                max_force_mean,
                max_force_std,
                time_mean_s,
                time_std_s,
            }
        })
        .collect()
}

/// Mean and population standard deviation (ddof = 0); NaN for no values.
fn mean_std(x: &[f64]) -> (f64, f64) {
    if x.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// A number with `d` decimals, `–` when not finite.
fn num_d(x: f64, d: usize) -> String {
    if x.is_finite() {
        format!("{x:.d$}")
    } else {
        "–".to_string()
    }
}

fn num(x: f64) -> String {
    num_d(x, 2)
}

/// A table cell: `|` escaped.
fn cell(s: &str) -> String {
    s.replace('|', "\\|")
}

/// The results table in the paper's column order, two decimals, `mean ± std`; rates with their
/// Wilson 95 % interval, `50.00 [23.7, 76.3]`.
pub fn markdown_table(stats: &[MethodStats]) -> String {
    fn pm(m: f64, s: f64) -> String {
        if m.is_finite() {
            format!("{} ± {}", num(m), num(s))
        } else {
            "–".to_string()
        }
    }
    fn ci(p: f64, [lo, hi]: [f64; 2]) -> String {
        if p.is_finite() {
            format!("{} [{}, {}]", num(p), num_d(lo, 1), num_d(hi, 1))
        } else {
            "–".to_string()
        }
    }
    let mut out = String::from(
        "| Task | Method | Episodes | Unlabelled | Success (%) [95 % CI] | Direct (%) [95 % CI] | Avg. Max Force (N) | Avg. Time (s) |\n\
         |---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for s in stats {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            cell(&s.task),
            cell(&s.method),
            s.episodes,
            s.unlabelled,
            ci(s.success_pct, s.success_ci95),
            ci(s.direct_pct, s.direct_ci95),
            pm(s.max_force_mean, s.max_force_std),
            pm(s.time_mean_s, s.time_std_s),
        ));
    }
    out
}

/// McNemar's comparison of two rows of one task on the episodes they share `sim_seed`s with
/// (see the module documentation).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct PairedComparison {
    pub task: String,
    /// The two rows' methods ([`row_method`]), `a` before `b` in sort order.
    pub a: String,
    pub b: String,
    /// Seed-matched pairs of labelled episodes.
    pub n_pairs: usize,
    /// Pairs where only `a` succeeded (McNemar's b) / only `b` did (c).
    pub a_only: usize,
    pub b_only: usize,
    pub both: usize,
    pub neither: usize,
    /// [`mcnemar_exact_p`] of (`a_only`, `b_only`).
    pub p_value: f64,
}

/// Every pair of rows of the same task that share at least one `sim_seed` among their
/// labelled episodes, in row order; the k-th episode of a seed in one row (in the order given)
/// pairs with the k-th of that seed in the other.
pub fn paired_comparisons(episodes: &[Episode]) -> Vec<PairedComparison> {
    // Row → seed → outcomes in input order.
    let rows: Vec<((String, String), BTreeMap<u64, Vec<bool>>)> = labelled_rows(episodes)
        .into_iter()
        .map(|(key, eps)| {
            let mut by_seed: BTreeMap<u64, Vec<bool>> = BTreeMap::new();
            for ep in eps {
                if let Some(seed) = sim_seed(ep) {
                    by_seed.entry(seed).or_default().push(is_success(ep));
                }
            }
            (key, by_seed)
        })
        .filter(|(_, by_seed)| !by_seed.is_empty())
        .collect();
    let mut out = Vec::new();
    for (i, ((task, a), sa)) in rows.iter().enumerate() {
        for ((task_b, b), sb) in &rows[i + 1..] {
            if task_b != task {
                continue;
            }
            let (mut both, mut a_only, mut b_only, mut neither) = (0, 0, 0, 0);
            for (seed, xa) in sa {
                let Some(xb) = sb.get(seed) else { continue };
                for (&x, &y) in xa.iter().zip(xb) {
                    match (x, y) {
                        (true, true) => both += 1,
                        (true, false) => a_only += 1,
                        (false, true) => b_only += 1,
                        (false, false) => neither += 1,
                    }
                }
            }
            let n_pairs = both + a_only + b_only + neither;
            if n_pairs > 0 {
                out.push(PairedComparison {
                    task: task.clone(),
                    a: a.clone(),
                    b: b.clone(),
                    n_pairs,
                    a_only,
                    b_only,
                    both,
                    neither,
                    p_value: mcnemar_exact_p(a_only, b_only),
                });
            }
        }
    }
    out
}

/// How strongly a row's lateral error at the descent follows the in-hand offset (see the
/// module documentation): ≈ −1 when the policy aims the peg's tip, ≈ 0 when it ignores the
/// in-hand pose.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct TouchSlope {
    pub task: String,
    pub method: String,
    /// Episodes in the fit (each gives an x and a y sample).
    pub n: usize,
    /// Episodes with the in-hand and hole keys that never came within 10 mm of the hole's top.
    pub n_skipped: usize,
    pub slope: f64,
    pub slope_se: f64,
    pub r2: f64,
}

/// The lateral error e (mm) and in-hand offset o (mm) of one episode at its descent; `Ok(None)`
/// when it never descended, `Err(())` when it lacks a key.
fn descent_error_mm(ep: &Episode) -> Result<Option<([f64; 2], [f64; 2])>, ()> {
    let k = |key| extra_f64(ep, key).ok_or(());
    let o = [k("inhand_tip_dx_mm")?, k("inhand_tip_dy_mm")?];
    let hole = [
        k("sim_hole_x_mm")?,
        k("sim_hole_y_mm")?,
        k("sim_hole_z_mm")?,
    ];
    // The tcp is logged, the tip is what enters: 10 mm above the top face for the tip is the
    // tcp that far plus the tip's depth below it (where the log says).
    let tip_below_tcp = extra_f64(ep, "inhand_tip_dz_mm").map_or(0.0, |dz| -dz.min(0.0));
    let below = (hole[2] + tip_below_tcp) / 1000.0 + 0.010;
    let first = ep
        .observations
        .iter()
        .filter(|(_, ob)| {
            let p = &ob.ee_pose;
            p[14] < below && p[12].is_finite() && p[13].is_finite()
        })
        .min_by_key(|(t, _)| *t);
    Ok(first.map(|(_, ob)| {
        let p = &ob.ee_pose;
        ([p[12] * 1000.0 - hole[0], p[13] * 1000.0 - hole[1]], o)
    }))
}

/// Least squares e = a_axis + s·o over (error, offset) samples, x and y axes pooled with their
/// own intercepts: (slope, its standard error, r²).
fn fit_slope(samples: &[([f64; 2], [f64; 2])]) -> (f64, f64, f64) {
    let n = samples.len();
    if n == 0 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    // Per axis: deviations of offset and error from the axis means.
    let mut dev: Vec<(f64, f64)> = Vec::with_capacity(2 * n);
    for axis in 0..2 {
        let mo = samples.iter().map(|(_, o)| o[axis]).sum::<f64>() / n as f64;
        let me = samples.iter().map(|(e, _)| e[axis]).sum::<f64>() / n as f64;
        dev.extend(samples.iter().map(|(e, o)| (o[axis] - mo, e[axis] - me)));
    }
    let sxx: f64 = dev.iter().map(|(o, _)| o * o).sum();
    let sxy: f64 = dev.iter().map(|(o, e)| o * e).sum();
    let syy: f64 = dev.iter().map(|(_, e)| e * e).sum();
    if sxx == 0.0 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let s = sxy / sxx;
    let ssr: f64 = dev.iter().map(|(o, e)| (e - s * o) * (e - s * o)).sum();
    let se = if 2 * n > 3 {
        (ssr / (2 * n - 3) as f64 / sxx).sqrt()
    } else {
        f64::NAN
    };
    let r2 = if syy > 0.0 { 1.0 - ssr / syy } else { f64::NAN };
    (s, se, r2)
}

/// [`TouchSlope`] per row that has episodes with the in-hand and hole keys.
pub fn touch_slopes(episodes: &[Episode]) -> Vec<TouchSlope> {
    labelled_rows(episodes)
        .into_iter()
        .filter_map(|((task, method), eps)| {
            let mut samples = Vec::new();
            let mut n_skipped = 0;
            for ep in eps {
                match descent_error_mm(ep) {
                    Ok(Some(s)) => samples.push(s),
                    Ok(None) => n_skipped += 1,
                    Err(()) => {}
                }
            }
            if samples.is_empty() && n_skipped == 0 {
                return None;
            }
            let (slope, slope_se, r2) = fit_slope(&samples);
            Some(TouchSlope {
                task,
                method,
                n: samples.len(),
                n_skipped,
                slope,
                slope_se,
                r2,
            })
        })
        .collect()
}

/// Between- and within-episode variance of a row's per-chunk FiLM γ and β sizes (see the
/// module documentation).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct FilmVariance {
    pub task: String,
    pub method: String,
    /// Labelled episodes with FiLM records.
    pub episodes: usize,
    pub gamma_between: f64,
    pub gamma_within: f64,
    pub beta_between: f64,
    pub beta_within: f64,
}

/// Population variance (ddof = 0) of `x`; NaN for none.
fn pvar(x: &[f64]) -> f64 {
    let (_, s) = mean_std(x);
    s * s
}

/// (variance across groups of the group means, mean of the within-group variances), over the
/// non-empty groups; NaN for none.
fn between_within(groups: &[Vec<f64>]) -> (f64, f64) {
    let groups: Vec<&Vec<f64>> = groups.iter().filter(|g| !g.is_empty()).collect();
    let means: Vec<f64> = groups.iter().map(|g| mean_std(g).0).collect();
    let within: Vec<f64> = groups.iter().map(|g| pvar(g)).collect();
    (pvar(&means), mean_std(&within).0)
}

/// [`FilmVariance`] per row that has FiLM records.
pub fn film_variance(episodes: &[Episode]) -> Vec<FilmVariance> {
    labelled_rows(episodes)
        .into_iter()
        .filter_map(|((task, method), eps)| {
            let with: Vec<&Episode> = eps.into_iter().filter(|e| !e.films.is_empty()).collect();
            if with.is_empty() {
                return None;
            }
            let per_chunk = |f: fn(&super::FilmNorm) -> f64| -> Vec<Vec<f64>> {
                with.iter()
                    .map(|e| {
                        e.films
                            .iter()
                            .map(|(_, r)| r.towers.iter().flatten().map(f).sum::<f64>())
                            .filter(|v| v.is_finite())
                            .collect()
                    })
                    .collect()
            };
            let (gamma_between, gamma_within) = between_within(&per_chunk(|n| n.gamma_l2));
            let (beta_between, beta_within) = between_within(&per_chunk(|n| n.beta_l2));
            Some(FilmVariance {
                task,
                method,
                episodes: with.len(),
                gamma_between,
                gamma_within,
                beta_between,
                beta_within,
            })
        })
        .collect()
}

/// Edges (mm) of the |in-hand offset| bins of [`success_by_offset`]; the last bin is open.
pub const OFFSET_BIN_EDGES_MM: [f64; 6] = [0.0, 1.0, 2.0, 3.0, 4.0, 6.0];

/// One bin of [`success_by_offset`]: `inhand_tip_mm` in [lo_mm, hi_mm) (hi_mm infinite for the
/// last).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct OffsetBin {
    pub lo_mm: f64,
    pub hi_mm: f64,
    pub episodes: usize,
    pub successes: usize,
    pub success_pct: f64,
}

/// A row's success against |in-hand offset|.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct OffsetCurve {
    pub task: String,
    pub method: String,
    /// Non-empty bins, in order of offset.
    pub bins: Vec<OffsetBin>,
}

/// Success % per row in bins of `inhand_tip_mm` ([`OFFSET_BIN_EDGES_MM`]), labelled episodes
/// with the key only; rows without such episodes are left out.
pub fn success_by_offset(episodes: &[Episode]) -> Vec<OffsetCurve> {
    labelled_rows(episodes)
        .into_iter()
        .filter_map(|((task, method), eps)| {
            let mut counts = [(0usize, 0usize); OFFSET_BIN_EDGES_MM.len()];
            for ep in eps {
                let Some(r) = extra_f64(ep, "inhand_tip_mm").filter(|r| *r >= 0.0) else {
                    continue;
                };
                let bin = OFFSET_BIN_EDGES_MM
                    .iter()
                    .rposition(|lo| r >= *lo)
                    .unwrap_or(0);
                counts[bin].0 += 1;
                counts[bin].1 += is_success(ep) as usize;
            }
            let bins: Vec<OffsetBin> = counts
                .iter()
                .enumerate()
                .filter(|(_, (n, _))| *n > 0)
                .map(|(i, &(n, k))| OffsetBin {
                    lo_mm: OFFSET_BIN_EDGES_MM[i],
                    hi_mm: OFFSET_BIN_EDGES_MM
                        .get(i + 1)
                        .copied()
                        .unwrap_or(f64::INFINITY),
                    episodes: n,
                    successes: k,
                    success_pct: 100.0 * k as f64 / n as f64,
                })
                .collect();
            (!bins.is_empty()).then_some(OffsetCurve { task, method, bins })
        })
        .collect()
}

/// Everything `tacfilm eval` reports; `eval --json` prints it as one object.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct EvalReport {
    /// [`evaluate`].
    pub rows: Vec<MethodStats>,
    /// [`paired_comparisons`].
    pub paired: Vec<PairedComparison>,
    /// [`touch_slopes`].
    pub touch_slopes: Vec<TouchSlope>,
    /// [`film_variance`].
    pub film_variance: Vec<FilmVariance>,
}

/// All of [`EvalReport`] for these episodes.
pub fn eval_report(episodes: &[Episode]) -> EvalReport {
    EvalReport {
        rows: evaluate(episodes),
        paired: paired_comparisons(episodes),
        touch_slopes: touch_slopes(episodes),
        film_variance: film_variance(episodes),
    }
}

/// [`markdown_table`], then a table each for the paired comparisons, touch slopes and FiLM
/// variance that have any rows, each after a blank line.
pub fn report_markdown(r: &EvalReport) -> String {
    let mut out = markdown_table(&r.rows);
    if !r.paired.is_empty() {
        out.push_str(
            "\n| Task | A | B | Pairs (same sim_seed) | Both | A only | B only | Neither | McNemar exact p |\n\
             |---|---|---|---:|---:|---:|---:|---:|---:|\n",
        );
        for p in &r.paired {
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                cell(&p.task),
                cell(&p.a),
                cell(&p.b),
                p.n_pairs,
                p.both,
                p.a_only,
                p.b_only,
                p.neither,
                pvalue(p.p_value),
            ));
        }
    }
    if !r.touch_slopes.is_empty() {
        out.push_str(
            "\n| Task | Method | Episodes | Skipped (no descent) | Touch use slope ± se | R² |\n\
             |---|---|---:|---:|---:|---:|\n",
        );
        for t in &r.touch_slopes {
            let slope = if t.slope.is_finite() {
                format!("{} ± {}", num_d(t.slope, 3), num_d(t.slope_se, 3))
            } else {
                "–".to_string()
            };
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} |\n",
                cell(&t.task),
                cell(&t.method),
                t.n,
                t.n_skipped,
                slope,
                num_d(t.r2, 3),
            ));
        }
    }
    if !r.film_variance.is_empty() {
        out.push_str(
            "\n| Task | Method | Episodes | γ between | γ within | β between | β within |\n\
             |---|---|---:|---:|---:|---:|---:|\n",
        );
        for f in &r.film_variance {
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                cell(&f.task),
                cell(&f.method),
                f.episodes,
                sig(f.gamma_between),
                sig(f.gamma_within),
                sig(f.beta_between),
                sig(f.beta_within),
            ));
        }
    }
    out
}

/// A p-value: four decimals, or scientific below 0.001.
fn pvalue(p: f64) -> String {
    if !p.is_finite() {
        "–".to_string()
    } else if p < 1e-3 {
        format!("{p:.2e}")
    } else {
        format!("{p:.4}")
    }
}

/// Four significant digits (variances span many orders of magnitude).
fn sig(x: f64) -> String {
    if !x.is_finite() {
        "–".to_string()
    } else if x == 0.0 {
        "0".to_string()
    } else if (1e-3..1e5).contains(&x.abs()) {
        let d = (3 - x.abs().log10().floor() as i32).max(0) as usize;
        format!("{x:.d$}")
    } else {
        format!("{x:.3e}")
    }
}

/// One episode as a row of `tacfilm eval --csv` (columns in field order, header from the
/// field names). Empty optional fields are empty cells.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct EpisodeRow {
    /// The log file as given (or found under a given directory).
    pub path: String,
    /// From the episode metadata; `"?"` without it, as in [`evaluate`].
    pub task: String,
    pub method: String,
    /// `success` (recovered), `direct` (first attempt), `fail` or `unlabelled`.
    pub label: String,
    /// Observations logged: one per control step.
    pub steps: u64,
    /// Log time from the first to the last runtime record of any kind (observations,
    /// actions, chunks, FiLM norms, timings, safety events; not the label, which can be written
    /// later); empty when there are none.
    pub duration_s: Option<f64>,
    /// [`max_force`]: the peak ‖force‖ in N; empty without observations.
    pub max_force_n: Option<f64>,
    /// [`completion_time_s`]: first to last observation, the time [`evaluate`] averages over
    /// labelled episodes; empty without observations.
    pub completion_s: Option<f64>,
    /// Why the runtime ended the episode: the reason of the last `stop` safety event (its
    /// `episode end: ` prefix dropped); empty when the log has none (e.g. a killed run).
    pub stop_reason: String,
    /// The log ends with its footer and nothing in it was damaged.
    pub complete: bool,
    /// `extra["inhand_tip_mm"]`: |the peg tip's in-hand offset| in mm (simulated runs); empty
    /// when missing.
    pub inhand_tip_mm: Option<f64>,
    /// `extra["sim_seed"]` (simulated runs); empty when missing.
    pub sim_seed: Option<u64>,
    /// `extra["touch"]`: `own`, `none` or `shuffled` (closed-loop touch ablation); empty when
    /// missing. `method` stays the metadata's; [`evaluate`]'s rows append `+touch=…`.
    pub touch: String,
}

impl EpisodeRow {
    pub fn new(path: &Path, ep: &Episode) -> EpisodeRow {
        let (task, method) = match &ep.meta {
            Some(m) => (m.task.clone(), m.method.clone()),
            None => ("?".to_string(), "?".to_string()),
        };
        let label = match &ep.label {
            None => "unlabelled",
            Some(l) if l.direct => "direct",
            Some(l) if l.is_success() => "success",
            Some(_) => "fail",
        };
        let times = ep
            .observations
            .iter()
            .map(|r| r.0)
            .chain(ep.actions.iter().map(|r| r.0))
            .chain(ep.chunks.iter().map(|r| r.0))
            .chain(ep.films.iter().map(|r| r.0))
            .chain(ep.timings.iter().map(|r| r.0))
            .chain(ep.safety.iter().map(|r| r.0));
        let span = times.fold(None, |acc: Option<(u64, u64)>, t| {
            Some(acc.map_or((t, t), |(lo, hi)| (lo.min(t), hi.max(t))))
        });
        let stop_reason = ep
            .safety
            .iter()
            .rev()
            .find(|(_, e)| e.kind == "stop")
            .map(|(_, e)| {
                e.reason
                    .strip_prefix("episode end: ")
                    .unwrap_or(&e.reason)
                    .to_string()
            })
            .unwrap_or_default();
        EpisodeRow {
            path: path.display().to_string(),
            task,
            method,
            label: label.to_string(),
            steps: ep.observations.len() as u64,
            duration_s: span.map(|(lo, hi)| (hi - lo) as f64 / 1e9),
            max_force_n: max_force(ep),
            completion_s: completion_time_s(ep),
            stop_reason,
            complete: ep.complete,
            inhand_tip_mm: extra_f64(ep, "inhand_tip_mm"),
            sim_seed: sim_seed(ep),
            touch: extra(ep, "touch").unwrap_or_default().to_string(),
        }
    }
}

/// Writes `rows` as CSV (RFC 4180: comma-separated, a header row, fields with commas, quotes
/// or line breaks quoted with `"` and inner quotes doubled).
pub fn write_csv<W: std::io::Write>(rows: &[EpisodeRow], w: W) -> Result<()> {
    let mut out = csv::WriterBuilder::new()
        .terminator(csv::Terminator::CRLF)
        .from_writer(w);
    if rows.is_empty() {
        // `serialize` writes the header with the first row; say the columns anyway.
        out.write_record(CSV_COLUMNS)?;
    }
    for r in rows {
        out.serialize(r)?;
    }
    out.flush()?;
    Ok(())
}

/// The CSV header of [`write_csv`].
pub const CSV_COLUMNS: [&str; 13] = [
    "path",
    "task",
    "method",
    "label",
    "steps",
    "duration_s",
    "max_force_n",
    "completion_s",
    "stop_reason",
    "complete",
    "inhand_tip_mm",
    "sim_seed",
    "touch",
];

#[cfg(test)]
mod tests {
    use super::super::{EpisodeMeta, Label, ObservationRecord};
    use super::*;

    fn ep(method: &str, label: Option<Label>, forces: &[[f64; 3]], dt_ns: u64) -> Episode {
        let observations = forces
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let o = ObservationRecord {
                    step: i as u64,
                    q: [0.0; 7],
                    dq: [0.0; 7],
                    ee_pose: [0.0; 16],
                    wrench: [f[0], f[1], f[2], 100.0, 100.0, 100.0],
                    gripper_width: 0.0,
                    gripper_closed: true,
                };
                (5 + i as u64 * dt_ns, o)
            })
            .collect();
        Episode {
            meta: Some(EpisodeMeta {
                task: "t".into(),
                method: method.into(),
                ..Default::default()
            }),
            label,
            observations,
            ..Default::default()
        }
    }

    #[test]
    fn edge_cases() {
        assert!(evaluate(&[]).is_empty());
        let none = ep("a", None, &[[1.0, 0.0, 0.0]], 1);
        let empty = ep(
            "a",
            Some(Label {
                success: true,
                ..Default::default()
            }),
            &[],
            1,
        );
        let s = &evaluate(&[none, empty])[0];
        assert_eq!(
            (s.episodes, s.unlabelled, s.success_pct, s.direct_pct),
            (2, 1, 100.0, 0.0)
        );
        assert!(s.max_force_mean.is_nan() && s.time_std_s.is_nan());
        let t = markdown_table(&evaluate(&[ep("a|b", None, &[], 1)]));
        assert!(
            t.ends_with("| t | a\\|b | 1 | 1 | – | – | – | – |\n"),
            "{t}"
        );
        // Torque is not force, and NaN samples do not poison the peak.
        let e = ep("a", None, &[[f64::NAN, 0.0, 0.0], [0.0, -2.0, 0.0]], 1);
        assert_eq!(max_force(&e), Some(2.0));
        assert_eq!(completion_time_s(&e), Some(1e-9));
        let mut anon = ep("a", None, &[], 1);
        anon.meta = None;
        assert_eq!(evaluate(&[anon])[0].method, "?");
    }

    #[test]
    fn episode_rows() {
        use super::super::SafetyEvent;
        let lab = |success, direct| {
            Some(Label {
                success,
                direct,
                ..Default::default()
            })
        };
        let mut e = ep(
            "a",
            lab(false, true),
            &[[3.0, 4.0, 0.0], [1.0, 0.0, 0.0]],
            500_000_000,
        );
        e.safety = vec![
            (
                100,
                SafetyEvent {
                    step: 0,
                    kind: "stop".into(),
                    reason: "force limit".into(),
                },
            ),
            (
                2_000_000_005,
                SafetyEvent {
                    step: 2,
                    kind: "stop".into(),
                    reason: "episode end: time limit of 2 s reached".into(),
                },
            ),
            (
                2_000_000_006,
                SafetyEvent {
                    step: 2,
                    kind: "hold".into(),
                    reason: "x".into(),
                },
            ),
        ];
        let r = EpisodeRow::new(Path::new("d/e.mcap"), &e);
        assert_eq!(
            r,
            EpisodeRow {
                path: "d/e.mcap".into(),
                task: "t".into(),
                method: "a".into(),
                label: "direct".into(),
                steps: 2,
                duration_s: Some((2_000_000_006 - 5) as f64 / 1e9),
                max_force_n: Some(5.0),
                completion_s: Some(0.5),
                stop_reason: "time limit of 2 s reached".into(),
                complete: false,
                inhand_tip_mm: None,
                sim_seed: None,
                touch: String::new(),
            }
        );
        // The simulator's keys, and a header that names the serialized fields in order.
        let mut s = e.clone();
        let extra = &mut s.meta.as_mut().unwrap().extra;
        for (k, v) in [
            ("inhand_tip_mm", " 2.5"),
            ("sim_seed", "1007"),
            ("touch", "none"),
        ] {
            extra.insert(k.into(), v.into());
        }
        let r = EpisodeRow::new(Path::new("s"), &s);
        assert_eq!(
            (
                r.inhand_tip_mm,
                r.sim_seed,
                r.touch.as_str(),
                r.method.as_str()
            ),
            (Some(2.5), Some(1007), "none", "a")
        );
        let mut out = Vec::new();
        write_csv(&[r], &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let mut lines = text.split("\r\n");
        assert_eq!(lines.next().unwrap(), CSV_COLUMNS.join(","));
        assert!(
            lines.next().unwrap().ends_with(",false,2.5,1007,none"),
            "{text}"
        );
        let mut out = Vec::new();
        write_csv(
            &[EpisodeRow::new(Path::new("x"), &Episode::default())],
            &mut out,
        )
        .unwrap();
        assert!(String::from_utf8(out).unwrap().ends_with(",false,,,\r\n"));
        let labels: Vec<String> = [lab(true, false), lab(false, false), None]
            .into_iter()
            .map(|l| EpisodeRow::new(Path::new("x"), &ep("a", l, &[], 1)).label)
            .collect();
        assert_eq!(labels, ["success", "fail", "unlabelled"]);
        let bare = EpisodeRow::new(Path::new("x"), &Episode::default());
        assert_eq!(
            (bare.task.as_str(), bare.duration_s, bare.max_force_n),
            ("?", None, None)
        );
        let mut out = Vec::new();
        write_csv(&[], &mut out).unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            CSV_COLUMNS.join(",") + "\r\n"
        );
    }

    fn with_extra(mut e: Episode, kv: &[(&str, String)]) -> Episode {
        let extra = &mut e.meta.as_mut().unwrap().extra;
        for (k, v) in kv {
            extra.insert(k.to_string(), v.clone());
        }
        e
    }

    fn lab(success: bool) -> Option<Label> {
        Some(Label {
            success,
            ..Default::default()
        })
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * b.abs().max(1.0)
    }

    #[test]
    fn wilson_intervals() {
        let ci = |k, n| wilson_ci95(k, n);
        let check = |k, n, lo: f64, hi: f64| {
            let [a, b] = ci(k, n);
            assert!(
                close(a, lo, 1e-12) && close(b, hi, 1e-12),
                "{k}/{n}: [{a}, {b}]"
            );
        };
        // Reference values from the closed form in exact rational arithmetic.
        check(5, 10, 23.6593090512564, 76.3406909487436);
        check(1, 2, 9.453120573423075, 90.54687942657694);
        check(2, 3, 20.765960080204763, 93.85080552796038);
        check(1, 3, 6.149194472039615, 79.23403991979524);
        check(7, 20, 18.119182410108206, 56.714572331476376);
        // The ends are exactly 0 and 100.
        assert_eq!(ci(0, 10)[0], 0.0);
        assert!(close(ci(0, 10)[1], 27.75327998628892, 1e-12));
        assert_eq!(ci(10, 10)[1], 100.0);
        assert!(close(ci(10, 10)[0], 72.24672001371107, 1e-12));
        assert!(ci(0, 0).iter().all(|x| x.is_nan()));

        // On the rows, over labelled episodes, and in the table.
        let eps: Vec<Episode> = (0..10)
            .map(|i| {
                let mut e = ep("m", lab(i < 5), &[], 1);
                e.label.as_mut().unwrap().direct = i == 0;
                e
            })
            .chain([ep("m", None, &[], 1)])
            .collect();
        let s = &evaluate(&eps)[0];
        assert_eq!(s.success_ci95, wilson_ci95(5, 10));
        assert_eq!(s.direct_ci95, wilson_ci95(1, 10));
        let t = markdown_table(&evaluate(&eps));
        assert!(
            t.contains("| t | m | 11 | 1 | 50.00 [23.7, 76.3] | 10.00 [1.8, 40.4] | – | – |"),
            "{t}"
        );
        let json = serde_json::to_value(&evaluate(&[ep("m", None, &[], 1)])).unwrap();
        assert_eq!(json[0]["success_ci95"], serde_json::json!([null, null]));
    }

    #[test]
    fn mcnemar_exact() {
        // Reference values: exact binomial sums with Python's fractions.
        let cases = [
            (0, 5, 0.0625),
            (5, 0, 0.0625),
            (1, 9, 0.021484375),
            (2, 7, 0.1796875),
            (10, 0, 0.001953125),
            (400, 600, 2.7284641560660184e-10),
            (480, 520, 0.21744829320414094),
            (0, 1000, 1.8665272370064378e-301),
        ];
        for (b, c, p) in cases {
            let got = mcnemar_exact_p(b, c);
            assert!((got - p).abs() <= 1e-11 * p, "b={b} c={c}: {got} vs {p}");
        }
        assert_eq!(mcnemar_exact_p(0, 0), 1.0);
        assert_eq!(mcnemar_exact_p(3, 3), 1.0);
        assert_eq!(mcnemar_exact_p(500, 500), 1.0);
        assert_eq!(mcnemar_exact_p(0, 1), 1.0);
    }

    /// Row a succeeds on seeds 0..6, row b on 4..10, over seeds 0..10, plus seeds only one row
    /// has, an unlabelled one, an episode without a seed, a touch ablation and another task.
    #[test]
    fn paired_by_seed() {
        let seeded = |method: &str, seed: u64, success: Option<bool>| {
            let mut e = with_extra(
                ep(method, success.map(lab).unwrap_or(None), &[], 1),
                &[("sim_seed", seed.to_string())],
            );
            if success.is_none() {
                e.label = None;
            }
            e
        };
        let mut eps = Vec::new();
        for s in 0..10 {
            eps.push(seeded("a", s, Some(s < 6)));
            eps.push(seeded("b", s, Some(s >= 4)));
        }
        eps.push(seeded("a", 50, Some(true))); // b has no seed 50
        eps.push(seeded("b", 3, None)); // unlabelled: no trial
        eps.push(ep("b", lab(true), &[], 1)); // no seed
        let ablated = |s: u64| with_extra(seeded("a", s, Some(false)), &[("touch", "none".into())]);
        eps.extend((0..10).map(ablated));
        let mut other = seeded("a", 1, Some(true));
        other.meta.as_mut().unwrap().task = "u".into();
        eps.push(other);
        // A seed twice in each row: the k-th pairs with the k-th.
        eps.push(seeded("a", 20, Some(true)));
        eps.push(seeded("b", 20, Some(false)));
        eps.push(seeded("a", 20, Some(false)));
        eps.push(seeded("b", 20, Some(true)));
        eps.push(seeded("a", 20, Some(true))); // a third in a only: unpaired

        let p = paired_comparisons(&eps);
        let got: Vec<_> = p
            .iter()
            .map(|c| {
                (
                    c.task.as_str(),
                    c.a.as_str(),
                    c.b.as_str(),
                    (c.n_pairs, c.a_only, c.b_only, c.both, c.neither),
                )
            })
            .collect();
        assert_eq!(
            got,
            [
                ("t", "a", "a+touch=none", (10, 6, 0, 0, 4)),
                ("t", "a", "b", (12, 5, 5, 2, 0)),
                ("t", "a+touch=none", "b", (10, 0, 6, 0, 4)),
            ]
        );
        assert_eq!(p[0].p_value, mcnemar_exact_p(6, 0));
        assert!(close(p[0].p_value, 0.03125, 1e-12));
        assert_eq!(p[1].p_value, 1.0);
        // The rows themselves: the ablation is its own row.
        let rows: Vec<String> = evaluate(&eps).into_iter().map(|r| r.method).collect();
        assert_eq!(rows, ["a", "a+touch=none", "b", "a"]);
        // `touch=own` is the intact policy.
        let own = with_extra(ep("a", None, &[], 1), &[("touch", "own".into())]);
        assert_eq!(row_method(&own), "a");

        let md = report_markdown(&eval_report(&eps));
        assert!(
            // 1/32 = 0.03125, its last digit at the rounding tie.
            md.contains("\n| t | a | a+touch=none | 10 | 0 | 6 | 0 | 4 | 0.031"),
            "{md}"
        );
        assert!(
            md.contains("| t | a | b | 12 | 2 | 5 | 5 | 0 | 1.0000 |"),
            "{md}"
        );
    }

    /// An episode whose tcp passes (x, y) mm at 25 mm height after starting at 50 mm, the hole
    /// at (100, −50, 20) mm: the threshold is 30 mm.
    fn descending(method: &str, o: [f64; 2], e: [f64; 2], descends: bool) -> Episode {
        let mut e0 = ep(method, lab(true), &[[0.0; 3]; 3], 1);
        let hole = [100.0, -50.0, 20.0];
        let heights = if descends {
            [0.050, 0.025, 0.021]
        } else {
            [0.050, 0.040, 0.0301]
        };
        for (i, (_, ob)) in e0.observations.iter_mut().enumerate() {
            // Only the first observation below the threshold has the error of interest.
            let off = if i == 1 { 0.0 } else { 7.0 };
            ob.ee_pose[12] = (hole[0] + e[0] + off) / 1000.0;
            ob.ee_pose[13] = (hole[1] + e[1] - off) / 1000.0;
            ob.ee_pose[14] = heights[i];
        }
        with_extra(
            e0,
            &[
                ("inhand_tip_dx_mm", o[0].to_string()),
                ("inhand_tip_dy_mm", o[1].to_string()),
                ("sim_hole_x_mm", hole[0].to_string()),
                ("sim_hole_y_mm", hole[1].to_string()),
                ("sim_hole_z_mm", hole[2].to_string()),
            ],
        )
    }

    #[test]
    fn touch_use_slope() {
        // Aims the tip: e = 0.3 − o in x, −0.2 − o in y (per-axis biases).
        let aims: Vec<Episode> = [[0.0, 1.0], [1.5, -2.0], [-3.0, 0.5], [2.0, 2.0]]
            .iter()
            .map(|o| descending("aims", *o, [0.3 - o[0], -0.2 - o[1]], true))
            .collect();
        // Ignores the offset: the same error whatever it is.
        let ignores: Vec<Episode> = [[0.0, 1.0], [1.5, -2.0], [-3.0, 0.5]]
            .iter()
            .map(|o| descending("ignores", *o, [0.4, 0.1], true))
            .collect();
        // x (o, e) = (0, 1), (1, 0.5), (2, −1.5); y (o, e) = (−1, 2), (0, 1), (2, −2).
        let noisy: Vec<Episode> = [
            ([0.0, -1.0], [1.0, 2.0]),
            ([1.0, 0.0], [0.5, 1.0]),
            ([2.0, 2.0], [-1.5, -2.0]),
        ]
        .iter()
        .map(|(o, e)| descending("noisy", *o, *e, true))
        .collect();
        let mut eps: Vec<Episode> = aims.into_iter().chain(ignores).chain(noisy).collect();
        eps.push(descending("aims", [1.0, 1.0], [0.0, 0.0], false)); // never descends
        let mut missing = descending("aims", [1.0, 1.0], [0.0, 0.0], true);
        missing.meta.as_mut().unwrap().extra.remove("sim_hole_z_mm");
        eps.push(missing); // not counted at all
        let mut unlabelled = descending("aims", [9.0, 9.0], [9.0, 9.0], true);
        unlabelled.label = None;
        eps.push(unlabelled);
        eps.push(ep("plain", lab(true), &[], 1)); // no keys: no row

        let t = touch_slopes(&eps);
        assert_eq!(
            t.iter()
                .map(|s| (s.method.as_str(), s.n, s.n_skipped))
                .collect::<Vec<_>>(),
            [("aims", 4, 1), ("ignores", 3, 0), ("noisy", 3, 0)]
        );
        assert!(close(t[0].slope, -1.0, 1e-9), "{:?}", t[0]);
        assert!(
            t[0].slope_se.abs() < 1e-9 && close(t[0].r2, 1.0, 1e-9),
            "{:?}",
            t[0]
        );
        assert!(t[1].slope.abs() < 1e-9, "{:?}", t[1]);
        // Reference: the same least squares in Python.
        assert!(close(t[2].slope, -1.325, 1e-9), "{:?}", t[2]);
        assert!(
            close(t[2].slope_se, 0.15206906325745548, 1e-9),
            "{:?}",
            t[2]
        );
        assert!(close(t[2].r2, 0.9619863013698631, 1e-9), "{:?}", t[2]);
        // One episode: the per-axis intercepts absorb it, no slope. Two: a slope, exact here.
        let one = touch_slopes(&eps[..1]);
        assert!(one[0].n == 1 && one[0].slope.is_nan() && one[0].slope_se.is_nan());
        let two = touch_slopes(&eps[..2]);
        assert!(close(two[0].slope, -1.0, 1e-9) && two[0].slope_se.abs() < 1e-9);
        let md = report_markdown(&eval_report(&eps));
        assert!(
            md.contains("| t | noisy | 3 | 0 | -1.325 ± 0.152 | 0.962 |"),
            "{md}"
        );
    }

    #[test]
    fn film_between_and_within() {
        use super::super::{FilmNorm, FilmRecord};
        // Two towers of two blocks; per chunk γ sums to `g`, β to `2g + 1`.
        let rec = |chunk: u64, g: f64| FilmRecord {
            chunk,
            towers: vec![
                vec![
                    FilmNorm {
                        block: 0,
                        gamma_l2: g / 2.0,
                        beta_l2: g,
                    },
                    FilmNorm {
                        block: 1,
                        gamma_l2: g / 4.0,
                        beta_l2: 0.5,
                    },
                ],
                vec![FilmNorm {
                    block: 0,
                    gamma_l2: g / 4.0,
                    beta_l2: g + 0.5,
                }],
            ],
        };
        let with_films = |gs: &[f64]| {
            let mut e = ep("f", lab(true), &[], 1);
            e.films = gs
                .iter()
                .enumerate()
                .map(|(i, g)| (i as u64, rec(i as u64, *g)))
                .collect();
            e
        };
        let eps = vec![
            with_films(&[f64::NAN, 1.0, 3.0]), // the NaN chunk is skipped: γ 1, 3 → mean 2, var 1
            with_films(&[4.0, 4.0, 7.0]),      // mean 5, var 2
            ep("f", lab(true), &[], 1),        // no FiLM: not counted
            ep("none", lab(true), &[], 1),     // row without FiLM: omitted
        ];
        let f = film_variance(&eps);
        assert_eq!(f.len(), 1);
        assert_eq!((f[0].method.as_str(), f[0].episodes), ("f", 2));
        // Means 2 and 5: between (1.5²·2)/2 = 2.25; within (1 + 2)/2 = 1.5.
        assert!(close(f[0].gamma_between, 2.25, 1e-12), "{:?}", f[0]);
        assert!(close(f[0].gamma_within, 1.5, 1e-12), "{:?}", f[0]);
        // β = 2g + 1 chunk by chunk: twice the spread, four times the variances.
        assert!(close(f[0].beta_between, 4.0 * 2.25, 1e-12), "{:?}", f[0]);
        assert!(close(f[0].beta_within, 4.0 * 1.5, 1e-12), "{:?}", f[0]);
        let md = report_markdown(&eval_report(&eps));
        assert!(
            md.contains("| t | f | 2 | 2.250 | 1.500 | 9.000 | 6.000 |"),
            "{md}"
        );
    }

    #[test]
    fn success_against_offset() {
        let at = |r: &str, success: bool| {
            with_extra(
                ep("m", lab(success), &[], 1),
                &[("inhand_tip_mm", r.into())],
            )
        };
        let eps = vec![
            at("0", true),
            at("0.99", false),
            at("1", true), // lower edge included
            at("4.5", true),
            at("5.99", false),
            at("6", false),
            at("12", true),
            at("nan", true), // not a number: left out
            ep("m", lab(true), &[], 1),
            ep("other", lab(true), &[], 1), // no offsets: no curve
        ];
        let c = success_by_offset(&eps);
        assert_eq!(c.len(), 1);
        let bins: Vec<_> = c[0]
            .bins
            .iter()
            .map(|b| (b.lo_mm, b.hi_mm, b.episodes, b.successes, b.success_pct))
            .collect();
        assert_eq!(
            bins,
            [
                (0.0, 1.0, 2, 1, 50.0),
                (1.0, 2.0, 1, 1, 100.0),
                (4.0, 6.0, 2, 1, 50.0),
                (6.0, f64::INFINITY, 2, 1, 50.0),
            ]
        );
    }

    #[test]
    fn report_json_shape() {
        let v = serde_json::to_value(eval_report(&[ep("a", lab(true), &[], 1)])).unwrap();
        let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        keys.sort();
        assert_eq!(keys, ["film_variance", "paired", "rows", "touch_slopes"]);
        assert_eq!(v["rows"][0]["method"], "a");
        assert_eq!(v["paired"], serde_json::json!([]));
        // Without simulator keys the markdown is the table alone.
        let r = eval_report(&[ep("a", lab(true), &[], 1)]);
        assert_eq!(report_markdown(&r), markdown_table(&r.rows));
    }
}
