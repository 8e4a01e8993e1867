//! `tacfilm dataset info` and `tacfilm dataset check`: each problem named with its file and
//! time, a clean folder passes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tacfilm::log::{ActionRecord, EpisodeLog, EpisodeMeta, Label, ObservationRecord};

const STEP: u64 = 100_000_000;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tacfilm-dataset-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn png() -> Vec<u8> {
    let img = image::RgbImage::from_pixel(8, 8, image::Rgb([10, 20, 30]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// 10 steps at 10 Hz with a 60 fps tactile stream; `skip_step` leaves a step's observation
/// out (a gap), `no_action` a step's action, `drop_frame` one tactile frame.
fn write(path: &Path, skip_step: Option<u64>, no_action: Option<u64>, drop_frame: Option<u64>) {
    let meta = EpisodeMeta {
        task: "peg".into(),
        hz: 10.0,
        ..Default::default()
    };
    let mut log = EpisodeLog::create(path, &meta).unwrap();
    let img = png();
    let mut seq = 0;
    for s in 0..10u64 {
        let t = 1_000_000_000 + s * STEP;
        log.image("/camera/third_person", t, "cam", "png", &img)
            .unwrap();
        for k in 0..6 {
            seq += 1;
            if Some(seq) != drop_frame {
                log.image_seq(
                    "/tactile",
                    t - 100_000_000 + k * 16_666_667 + 1,
                    "t",
                    "png",
                    &img,
                    Some(seq),
                )
                .unwrap();
            }
        }
        if Some(s) == skip_step {
            continue;
        }
        log.observation(
            t,
            &ObservationRecord {
                step: s,
                q: [0.0; 7],
                dq: [0.0; 7],
                ee_pose: [0.0; 16],
                wrench: [0.0; 6],
                gripper_width: 0.0,
                gripper_closed: false,
            },
        )
        .unwrap();
        if Some(s) != no_action {
            log.action(
                t,
                &ActionRecord {
                    step: s,
                    chunk: 0,
                    index_in_chunk: 0,
                    action: vec![0.0; 7],
                    target_pose: [0.0; 16],
                    gripper: 0.0,
                    held: false,
                },
            )
            .unwrap();
        }
    }
    log.label(
        3_000_000_000,
        &Label {
            success: true,
            direct: false,
            note: String::new(),
        },
    )
    .unwrap();
    log.finish().unwrap();
}

fn tacfilm(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(args)
        .arg(dir)
        .output()
        .unwrap()
}

#[test]
fn check_names_every_problem_with_its_file_and_time() {
    let d = tmp("check");
    write(&d.join("episode_000.mcap"), None, None, None);
    let o = tacfilm(&["dataset", "check"], &d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let info = tacfilm(&["dataset", "info"], &d);
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(
        text.starts_with("1 episodes, 10 steps (10 executed)"),
        "{text}"
    );
    assert!(text.contains("labels: success 1"), "{text}");
    assert!(
        text.contains("/camera/third_person") && text.contains("60.0"),
        "{text}"
    );

    write(&d.join("episode_001.mcap"), Some(4), Some(7), Some(20));
    // A truncated copy of the clean episode: no footer.
    let full = std::fs::read(d.join("episode_000.mcap")).unwrap();
    std::fs::write(d.join("episode_002.mcap"), &full[..full.len() - 40]).unwrap();
    let o = tacfilm(&["dataset", "check"], &d);
    assert_eq!(o.status.code(), Some(1));
    let out = String::from_utf8_lossy(&o.stdout);
    let f1 = d.join("episode_001.mcap").display().to_string();
    for want in [
        format!("{f1}: t=0.300 s: gap: 200 ms between steps 3 and 5"),
        format!("{f1}: t=0.500 s: step 4 is missing"),
        format!("{f1}: t=0.700 s: step 7 has no action"),
        "/tactile: frame 20 is missing from the stream".to_string(),
        format!(
            "{}: t=0.900 s: truncated",
            d.join("episode_002.mcap").display()
        ),
    ] {
        assert!(out.contains(&want), "missing {want:?} in\n{out}");
    }
    let o = tacfilm(&["dataset", "check", "--json"], &d);
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(doc["episodes"], 3);
    assert!(doc["problems"].as_array().unwrap().len() >= 5);

    let empty = tmp("empty");
    let o = tacfilm(&["dataset", "info"], &empty);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.trim().lines().count() == 1 && err.contains("no episode logs"),
        "{err}"
    );
    std::fs::remove_dir_all(&d).unwrap();
    std::fs::remove_dir_all(&empty).unwrap();
}
