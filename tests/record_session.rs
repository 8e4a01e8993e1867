//! `tacfilm record --episodes N --out DIR`: numbered episodes, keep / discard / re-record,
//! the outcome of each, the scripted reset in the sim, and a second session adding to DIR.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tacfilm::log::read_episode;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tacfilm-session-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn record(out: &Path, episodes: &str, task: &str, keys: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "record",
            "--teleop",
            "scripted",
            "--episodes",
            episodes,
            "--task",
            task,
            "--prompt",
            "insert the peg",
            "--max-seconds",
            "1",
            &format!("--session-keys={keys}"),
            "--json",
            "--out",
        ])
        .arg(out)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn names(d: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn a_session_numbers_keeps_discards_rerecords_and_resumes() {
    let out = dir("a");
    // Episode 0: success, kept. Episode 1: fail, discarded; again: direct, re-recorded; again:
    // success, kept.
    let o = record(&out, "2", "peg", "y k n x d r y k");
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(
        names(&out),
        [
            "discarded",
            "episode_000.mcap",
            "episode_001.mcap",
            "session.json"
        ]
    );
    assert_eq!(names(&out.join("discarded")), ["episode_001-0.mcap"]);
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let choices: Vec<&str> = doc["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["choice"].as_str().unwrap())
        .collect();
    assert_eq!(choices, ["keep", "discard", "re-record", "keep"]);
    for (f, success) in [("episode_000.mcap", true), ("episode_001.mcap", true)] {
        let ep = read_episode(&out.join(f)).unwrap();
        assert!(ep.complete, "{f}");
        assert_eq!(ep.label.as_ref().unwrap().success, success, "{f}");
        assert_eq!(ep.meta.as_ref().unwrap().task, "peg");
        let executed = ep.actions.iter().filter(|(_, a)| !a.held).count();
        assert!(executed >= 5, "{f}: {executed} executed actions");
    }
    let discarded = read_episode(&out.join("discarded/episode_001-0.mcap")).unwrap();
    assert!(!discarded.label.unwrap().success);
    // The scripted reset put the arm back: the kept second take starts where the first did.
    let z_first = read_episode(&out.join("episode_000.mcap"))
        .unwrap()
        .observations[0]
        .1
        .ee_pose[14];
    let z_second = read_episode(&out.join("episode_001.mcap"))
        .unwrap()
        .observations[0]
        .1
        .ee_pose[14];
    assert!(
        (z_first - z_second).abs() < 2e-3,
        "the reset did not bring the arm back: {z_first} vs {z_second}"
    );

    // A second session in the folder adds to it; q keeps the take and ends the session early.
    let o = record(&out, "3", "peg", "- q");
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("2 episode(s) there already"),
        "{}",
        text(&o)
    );
    assert_eq!(
        names(&out),
        [
            "discarded",
            "episode_000.mcap",
            "episode_001.mcap",
            "episode_002.mcap",
            "session.json"
        ]
    );
    assert!(read_episode(&out.join("episode_002.mcap"))
        .unwrap()
        .label
        .is_none());

    // Another task in the same folder is a one-line error naming the session file.
    let o = record(&out, "1", "drawer", "");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("session.json") && err.contains("\"peg\""),
        "{err}"
    );
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn session_flags_go_together_and_record_has_no_policy_flags() {
    let o = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(["record", "--episodes", "2"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--out"));
    let help = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(["record", "--help"])
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    assert!(help.contains("--episodes") && help.contains("--out"));
    for flag in [
        "--random-weights",
        "--device",
        "--execute-steps",
        "--adapter",
    ] {
        assert!(!help.contains(flag), "record --help lists {flag}");
    }
}

/// Two `record` sessions into one folder at once: the second stops before recording, names
/// the first's pid, and the first's episodes are numbered and kept as if it were alone. The
/// lock leaves nothing in the folder.
#[test]
fn a_second_session_into_the_same_folder_is_refused() {
    let out = dir("locked");
    let mut first = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args([
            "record",
            "--teleop",
            "scripted",
            "--episodes",
            "2",
            "--task",
            "peg",
            "--prompt",
            "insert the peg",
            "--max-seconds",
            "1",
            "--session-keys=k k",
            "--out",
        ])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let lock = out.join(".tacfilm.lock");
    let t = std::time::Instant::now();
    while !lock.exists() && t.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    assert!(lock.exists(), "the first session never locked the folder");
    let second = record(&out, "1", "peg", "k");
    let said = text(&second);
    let first_done = first.wait().unwrap();
    assert!(first_done.success());
    assert!(!second.status.success(), "{said}");
    assert!(
        said.contains("another process is writing here") && said.contains(&first.id().to_string()),
        "{said}"
    );
    assert_eq!(
        names(&out),
        ["episode_000.mcap", "episode_001.mcap", "session.json"]
    );
}
