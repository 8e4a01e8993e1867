//! `evaluate` against numbers worked out by hand, on six synthetic episodes of two methods,
//! and once more after a write/read round trip through real log files; `eval --csv` rows and
//! the `eval --plot` figure for the same logs.

use std::path::{Path, PathBuf};
use tacfilm::log::eval::wilson_ci95;
use tacfilm::log::{
    evaluate, markdown_table, read_episode, Episode, EpisodeLog, EpisodeMeta, EpisodeRow, Label,
    MethodStats, ObservationRecord, SafetyEvent,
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
            success_ci95: wilson_ci95(1, 2),
            direct_ci95: wilson_ci95(1, 2),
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
            success_ci95: wilson_ci95(2, 3),
            direct_ci95: wilson_ci95(1, 3),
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
        "| Task | Method | Episodes | Unlabelled | Success (%) [95 % CI] | Direct (%) [95 % CI] | \
         Avg. Max Force (N) | Avg. Time (s) |"
    );
    // Each rate with its Wilson interval ([`wilson_ci95`], checked by hand in its own tests).
    let ci = |k, n| {
        let [lo, hi] = wilson_ci95(k, n);
        format!("[{lo:.1}, {hi:.1}]")
    };
    assert_eq!(
        lines[2],
        format!(
            "| circle-peg-3mm | oft | 3 | 1 | 50.00 {} | 50.00 {} | 9.00 ± 6.00 | 60.00 ± 20.00 |",
            ci(1, 2),
            ci(1, 2)
        )
    );
    assert_eq!(
        lines[3],
        format!(
            "| circle-peg-3mm | tacfilm | 3 | 0 | 66.67 {} | 33.33 {} | 9.00 ± 1.63 | 70.00 ± 21.60 |",
            ci(2, 3),
            ci(1, 3)
        )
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
/// Writes each episode to `dir/ep{i}.mcap` (observations, its safety events, then its label at
/// the last observation's time) and returns the paths.
fn write_logs(dir: &Path, eps: &[Episode]) -> Vec<PathBuf> {
    let mut paths = Vec::new();
    for (i, ep) in eps.iter().enumerate() {
        let path = dir.join(format!("ep{i}.mcap"));
        let meta = EpisodeMeta {
            started_unix_ns: ep.observations[0].0,
            ..ep.meta.clone().unwrap()
        };
        let mut log = EpisodeLog::create(&path, &meta).unwrap();
        for (t, o) in &ep.observations {
            log.observation(*t, o).unwrap();
        }
        for (t, e) in &ep.safety {
            log.safety(*t, e).unwrap();
        }
        if let Some(l) = &ep.label {
            log.label(ep.observations.last().unwrap().0, l).unwrap();
        }
        log.finish().unwrap();
        paths.push(path);
    }
    paths
}

fn fresh_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tacfilm-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn evaluate_from_log_files() {
    let dir = std::env::temp_dir().join(format!("tacfilm-log-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let paths = write_logs(&dir, &episodes());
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
            Some(&dir.join("plot.png")),
            None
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
        tacfilm::log::eval_cli(std::slice::from_ref(&dir), false, None, None).unwrap(),
        1
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `eval --csv`: the header, then one row per episode in path order with the values the logs
/// hold, quoted per RFC 4180 where a field needs it.
#[test]
fn csv_has_one_row_per_episode() {
    let dir = fresh_dir("log-csv");
    let mut eps = episodes();
    // A stop event half a second after the last observation: duration 50.5 s, completion 50 s.
    let end = eps[0].observations.last().unwrap().0 + S / 2;
    eps[0].safety.push((
        end,
        SafetyEvent {
            step: 501,
            kind: "stop".into(),
            reason: "episode end: time limit of 50 s reached".into(),
        },
    ));
    // A task name that needs quoting.
    eps[4].meta.as_mut().unwrap().task = "peg, \"3mm\"".into();
    let paths = write_logs(&dir, &eps);
    let csv_path = dir.join("episodes.csv");
    assert_eq!(
        tacfilm::log::eval_cli(std::slice::from_ref(&dir), false, None, Some(&csv_path)).unwrap(),
        0
    );
    let text = std::fs::read_to_string(&csv_path).unwrap();
    let lines: Vec<&str> = text.split("\r\n").collect();
    assert_eq!(
        lines[0],
        "path,task,method,label,steps,duration_s,max_force_n,completion_s,stop_reason,complete,\
         inhand_tip_mm,sim_seed,touch"
    );
    assert_eq!(lines[0], tacfilm::log::CSV_COLUMNS.join(","));
    assert_eq!(lines.len(), 1 + eps.len() + 1, "{text}"); // header, rows, "" after the last CRLF
    assert!(
        lines[5].contains(",\"peg, \"\"3mm\"\"\",oft,fail,801,80.0,15.0,80.0,,true,,,"),
        "{}",
        lines[5]
    );
    assert!(
        lines[1].ends_with(",tacfilm,direct,501,50.5,7.0,50.0,time limit of 50 s reached,true,,,")
    );

    let rows: Vec<EpisodeRow> = csv::Reader::from_path(&csv_path)
        .unwrap()
        .deserialize()
        .map(|r| r.unwrap())
        .collect();
    let row = |i: usize, label: &str, secs: u64, force: f64| EpisodeRow {
        path: paths[i].display().to_string(),
        task: eps[i].meta.as_ref().unwrap().task.clone(),
        method: eps[i].meta.as_ref().unwrap().method.clone(),
        label: label.into(),
        steps: secs * 10 + 1,
        duration_s: Some(secs as f64),
        max_force_n: Some(force),
        completion_s: Some(secs as f64),
        stop_reason: String::new(),
        complete: true,
        inhand_tip_mm: None,
        sim_seed: None,
        touch: String::new(),
    };
    let mut first = row(0, "direct", 50, 7.0);
    first.duration_s = Some(50.5);
    first.stop_reason = "time limit of 50 s reached".into();
    assert_eq!(
        rows,
        [
            first,
            row(1, "success", 60, 9.0),
            row(2, "fail", 100, 11.0),
            row(3, "direct", 40, 3.0),
            row(4, "fail", 80, 15.0),
            row(5, "unlabelled", 10, 100.0),
        ]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `tacfilm eval DIR --csv -`: stdout is the CSV alone, the table goes to stderr.
#[test]
fn csv_to_stdout_from_the_command_line() {
    let dir = fresh_dir("log-csv-stdout");
    write_logs(&dir, &episodes());
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .arg("eval")
        .arg(&dir)
        .args(["--csv", "-"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stdout.starts_with("path,task,method,label,"), "{stdout}");
    assert_eq!(stdout.lines().count(), 1 + 6, "{stdout}");
    assert!(!stdout.contains("| Task |"));
    assert!(stderr.contains("| circle-peg-3mm | tacfilm |"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `eval --plot`: a PNG of the documented size with something drawn on it, and the methods'
/// colours and legend: logs of two methods give a different figure from one method's.
#[test]
fn plot_is_a_png_with_a_legend() {
    let dir = fresh_dir("log-plot");
    let eps = episodes();
    let both = dir.join("both");
    let oft = dir.join("oft");
    std::fs::create_dir_all(&both).unwrap();
    std::fs::create_dir_all(&oft).unwrap();
    write_logs(&both, &eps);
    let oft_only: Vec<Episode> = eps
        .iter()
        .filter(|e| e.meta.as_ref().unwrap().method == "oft")
        .cloned()
        .collect();
    write_logs(&oft, &oft_only);
    let draw = |logs: &Path, png: &Path| {
        assert_eq!(
            tacfilm::log::eval_cli(&[logs.to_path_buf()], false, Some(png), None).unwrap(),
            0
        );
        let bytes = std::fs::read(png).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .unwrap()
            .to_rgb8()
    };
    let two = draw(&both, &dir.join("both.png"));
    let one = draw(&oft, &dir.join("oft.png"));
    // One task: the header and one row of panels.
    let size = (
        tacfilm::log::PLOT_WIDTH,
        tacfilm::log::PLOT_HEADER_HEIGHT + tacfilm::log::PLOT_ROW_HEIGHT,
    );
    assert_eq!(size, (1600, 464));
    assert_eq!(two.dimensions(), size);
    assert_eq!(one.dimensions(), size);
    assert_eq!(tacfilm::log::plot_size(&eps), size);
    for img in [&two, &one] {
        let first = img.get_pixel(0, 0);
        let other = img.pixels().filter(|p| *p != first).count();
        assert!(
            other > 10_000,
            "only {other} pixels differ from the background"
        );
    }
    assert_ne!(two, one);
    // Colours are by method, sorted: "oft" first (blue), then "tacfilm" (orange).
    let legend = tacfilm::log::legend(&eps);
    assert_eq!(legend.len(), 2);
    let count = |img: &image::RgbImage, c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    let (blue, orange) = (legend[0].1, legend[1].1);
    assert!(count(&two, blue) > 0 && count(&two, orange) > 0);
    assert!(count(&one, blue) > 0);
    assert_eq!(count(&one, orange), 0);
    // The header's legend names the methods: it differs between the two figures.
    let header = |img: &image::RgbImage| {
        image::imageops::crop_imm(img, 0, 0, size.0, tacfilm::log::PLOT_HEADER_HEIGHT).to_image()
    };
    assert_ne!(header(&two), header(&one));
    std::fs::remove_dir_all(&dir).unwrap();
}
