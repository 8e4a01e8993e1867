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

mod episode_rows;
pub use episode_rows::*;

#[cfg(test)]
mod tests;
