use super::super::{EpisodeMeta, Label, ObservationRecord};
use super::*;
use std::path::Path;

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
