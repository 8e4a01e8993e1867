//! `evaluate` against numbers worked out by hand, on six synthetic episodes of two methods,
//! and once more after a write/read round trip through real log files.

use tacfilm::log::{
    evaluate, markdown_table, read_episode, Episode, EpisodeLog, EpisodeMeta, Label, MethodStats,
    ObservationRecord,
};

const S: u64 = 1_000_000_000;

fn label(success: bool, direct: bool) -> Option<Label> {
    Some(Label {
        success,
        direct,
        note: String::new(),
    })
}

/// An episode sampled at 10 Hz from `start_ns` for `secs` seconds. Every sample's force is half
/// of `peak` except one in the middle, which is `peak` itself; torques are large so that
/// counting them as force would show. Halving is exact in binary, so the peak magnitude is
/// exactly ‖peak‖ for the integer vectors used below.
fn episode(
    method: &str,
    label: Option<Label>,
    peak: [f64; 3],
    start_ns: u64,
    secs: u64,
) -> Episode {
    let n = secs * 10;
    let observations = (0..=n)
        .map(|i| {
            let k = if i == n / 2 { 1.0 } else { 0.5 };
            let o = ObservationRecord {
                step: i,
                q: [0.0; 7],
                dq: [0.0; 7],
                ee_pose: [0.0; 16],
                wrench: [k * peak[0], k * peak[1], k * peak[2], 40.0, -40.0, 40.0],
                gripper_width: 0.0,
                gripper_closed: true,
            };
            (start_ns + i * S / 10, o)
        })
        .collect();
    Episode {
        meta: Some(EpisodeMeta {
            task: "circle-peg-3mm".into(),
            method: method.into(),
            ..Default::default()
        }),
        label,
        observations,
        complete: true,
        ..Default::default()
    }
}

fn episodes() -> Vec<Episode> {
    vec![
        // "tacfilm": a direct success, a recovered success, a failure.
        episode("tacfilm", label(true, true), [2.0, 3.0, 6.0], 7 * S, 50), // ‖f‖ = 7, 50 s
        episode(
            "tacfilm",
            label(true, false),
            [-1.0, 4.0, -8.0],
            1000 * S,
            60,
        ), // 9, 60 s
        episode("tacfilm", label(false, false), [2.0, -6.0, 9.0], 3, 100), // 11, 100 s
        // "oft": a success marked only as direct, a failure, and one never labelled.
        episode("oft", label(false, true), [1.0, 2.0, 2.0], 0, 40), // 3, 40 s
        episode("oft", label(false, false), [2.0, 10.0, 11.0], 5 * S, 80), // 15, 80 s
        episode("oft", None, [0.0, 0.0, 100.0], 0, 10),             // 100, 10 s: must not count
    ]
}

/// The expected table, computed by hand.
///
/// tacfilm (3 labelled):
///   success: direct + recovered = 2 of 3 -> 100·2/3 = 66.67 %; direct: 1 of 3 -> 33.33 %
///   max force: 7, 9, 11 -> mean 27/3 = 9; deviations -2, 0, 2 -> var (4+0+4)/3 = 8/3,
///     std √(8/3) = 1.633
///   time: 50, 60, 100 -> mean 210/3 = 70; deviations -20, -10, 30 -> var (400+100+900)/3
///     = 1400/3, std √(1400/3) = 21.602
/// oft (2 labelled, 1 unlabelled):
///   success: the direct one counts as a success -> 1 of 2 = 50 %; direct: 1 of 2 = 50 %
///   max force: 3, 15 -> mean 9; deviations ±6 -> var 36, std 6 (the unlabelled 100 N is out)
///   time: 40, 80 -> mean 60; deviations ±20 -> var 400, std 20 (the unlabelled 10 s is out)
/// Rows sort by task, then method: "oft" before "tacfilm".
fn expected() -> Vec<MethodStats> {
    vec![
        MethodStats {
            task: "circle-peg-3mm".into(),
            method: "oft".into(),
            episodes: 3,
            unlabelled: 1,
            success_pct: 100.0 * 1.0 / 2.0,
            direct_pct: 100.0 * 1.0 / 2.0,
            max_force_mean: 9.0,
            max_force_std: 6.0,
            time_mean_s: 60.0,
            time_std_s: 20.0,
        },
        MethodStats {
            task: "circle-peg-3mm".into(),
            method: "tacfilm".into(),
            episodes: 3,
            unlabelled: 0,
            success_pct: 100.0 * 2.0 / 3.0,
            direct_pct: 100.0 * 1.0 / 3.0,
            max_force_mean: 9.0,
            max_force_std: (8.0f64 / 3.0).sqrt(),
            time_mean_s: 70.0,
            time_std_s: (1400.0f64 / 3.0).sqrt(),
        },
    ]
}

#[test]
fn evaluate_matches_the_hand_computation() {
    let stats = evaluate(&episodes());
    assert_eq!(stats, expected());
    // The episode order does not matter.
    let mut rev = episodes();
    rev.reverse();
    assert_eq!(evaluate(&rev), expected());

    let table = markdown_table(&stats);
    let lines: Vec<&str> = table.lines().collect();
    assert_eq!(lines.len(), 4, "{table}");
    assert_eq!(
        lines[0],
        "| Task | Method | Episodes | Unlabelled | Success (%) | Direct (%) | Avg. Max Force (N) | Avg. Time (s) |"
    );
    assert_eq!(
        lines[2],
        "| circle-peg-3mm | oft | 3 | 1 | 50.00 | 50.00 | 9.00 ± 6.00 | 60.00 ± 20.00 |"
    );
    assert_eq!(
        lines[3],
        "| circle-peg-3mm | tacfilm | 3 | 0 | 66.67 | 33.33 | 9.00 ± 1.63 | 70.00 ± 21.60 |"
    );

    let json = serde_json::to_value(&stats).unwrap();
    assert_eq!(json[1]["success_pct"].as_f64().unwrap(), 100.0 * 2.0 / 3.0);
}

#[test]
fn tasks_group_separately() {
    let mut eps = episodes();
    eps[2].meta.as_mut().unwrap().task = "usb".into();
    let stats = evaluate(&eps);
    assert_eq!(
        stats
            .iter()
            .map(|s| (s.task.as_str(), s.method.as_str(), s.episodes))
            .collect::<Vec<_>>(),
        [
            ("circle-peg-3mm", "oft", 3),
            ("circle-peg-3mm", "tacfilm", 2),
            ("usb", "tacfilm", 1),
        ]
    );
    let usb = &stats[2];
    assert_eq!(
        (
            usb.success_pct,
            usb.direct_pct,
            usb.max_force_mean,
            usb.max_force_std
        ),
        (0.0, 0.0, 11.0, 0.0)
    );
    assert_eq!((usb.time_mean_s, usb.time_std_s), (100.0, 0.0));
}

/// The same numbers after writing each episode to an MCAP file and reading it back: the
/// metrics see what the runtime logs, and an interrupted log without a label stays unlabelled.
#[test]
fn evaluate_from_log_files() {
    let dir = std::env::temp_dir().join(format!("tacfilm-log-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut paths = Vec::new();
    for (i, ep) in episodes().iter().enumerate() {
        let path = dir.join(format!("ep{i}.mcap"));
        let meta = EpisodeMeta {
            started_unix_ns: ep.observations[0].0,
            ..ep.meta.clone().unwrap()
        };
        let mut log = EpisodeLog::create(&path, &meta).unwrap();
        for (t, o) in &ep.observations {
            log.observation(*t, o).unwrap();
        }
        if let Some(l) = &ep.label {
            log.label(ep.observations.last().unwrap().0, l).unwrap();
        }
        log.finish().unwrap();
        paths.push(path);
    }
    let read: Vec<Episode> = paths.iter().map(|p| read_episode(p).unwrap()).collect();
    assert!(read.iter().all(|e| e.complete));
    // Integer force components and whole-ms times survive JSON exactly.
    assert_eq!(evaluate(&read), expected());

    // Label the unlabelled one as a failure: it joins the averages.
    tacfilm::log::relabel(&paths[5], &Label::default()).unwrap();
    let read: Vec<Episode> = paths.iter().map(|p| read_episode(p).unwrap()).collect();
    let oft = &evaluate(&read)[0];
    assert_eq!((oft.episodes, oft.unlabelled), (3, 0));
    assert_eq!(oft.success_pct, 100.0 * 1.0 / 3.0);
    assert_eq!(oft.max_force_mean, (3.0 + 15.0 + 100.0) / 3.0);

    // The CLI entry points.
    assert_eq!(
        tacfilm::log::eval_cli(
            std::slice::from_ref(&dir),
            true,
            Some(&dir.join("plot.png"))
        )
        .unwrap(),
        0
    );
    assert!(dir.join("plot.png").exists());
    assert_eq!(
        tacfilm::log::label_cli(
            &paths[5],
            tacfilm::log::LabelKind::Direct,
            Some("operator fixed")
        )
        .unwrap(),
        0
    );
    let ep5 = read_episode(&paths[5]).unwrap();
    assert_eq!(
        ep5.label,
        Some(Label {
            success: true,
            direct: true,
            note: "operator fixed".into()
        })
    );
    // A file that is not a log makes eval report it and exit 1, still printing the rest.
    std::fs::write(dir.join("junk.mcap"), b"not an mcap").unwrap();
    assert_eq!(
        tacfilm::log::eval_cli(std::slice::from_ref(&dir), false, None).unwrap(),
        1
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
