//! `tacfilm export --format lerobot` / `tacfilm import` / `train --data DS`: a recorded sim
//! session round-trips through a LeRobot v3.0 dataset value for value, training reads the
//! dataset as it reads the logs, and bad datasets are one-line errors naming the file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tacfilm::checkpoint::config::{Fusion, PolicyConfig};
use tacfilm::dataset::lerobot as lr;
use tacfilm::io::replay::{read_images, TactileLog};
use tacfilm::log::read_episode;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tacfilm-lerobot-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn tacfilm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The command fails with one line on stderr that contains every one of `want`.
fn one_line_error(o: &Output, want: &[&str]) {
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    for w in want {
        assert!(err.contains(w), "{err:?} lacks {w:?}");
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), t).unwrap();
        }
    }
}

fn edit_info(ds: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = ds.join(lr::INFO_PATH);
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

/// The executed steps of a log, as training takes them: `(log time, observation, action)`.
fn steps(ep: &tacfilm::log::Episode) -> Vec<(u64, tacfilm::log::ObservationRecord, Vec<f64>)> {
    let mut v: Vec<_> = ep
        .actions
        .iter()
        .filter(|(_, a)| !a.held && !a.action.is_empty())
        .filter_map(|(_, a)| {
            ep.observations
                .iter()
                .find(|(_, o)| o.step == a.step)
                .map(|(t, o)| (*t, o.clone(), a.action.clone()))
        })
        .collect();
    v.sort_by_key(|(_, o, _)| o.step);
    v
}

#[test]
fn a_session_round_trips_through_lerobot_and_trains_the_same() {
    let logs = dir("logs");
    let o = tacfilm(&[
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
        "--session-keys=d k n k",
        "--json",
        "--out",
        s(&logs),
    ]);
    ok(&o);
    let ds = dir("ds");
    ok(&tacfilm(&[
        "export",
        s(&logs),
        "--format",
        "lerobot",
        "--out",
        s(&ds),
    ]));
    for f in [
        lr::INFO_PATH,
        lr::STATS_PATH,
        lr::TASKS_PATH,
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ] {
        assert!(ds.join(f).is_file(), "{f}");
    }
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ds.join(lr::INFO_PATH)).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_episodes"], 2);
    assert_eq!(info["fps"], 10);
    for k in [
        "observation.images.third_person",
        "observation.images.tactile",
        "observation.images.tactile_prev",
        "observation.state",
        "action",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ] {
        assert!(info["features"].get(k).is_some(), "no feature {k}");
    }
    assert_eq!(
        info["features"]["observation.images.tactile"]["dtype"],
        "image"
    );
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ds.join(lr::STATS_PATH)).unwrap()).unwrap();
    for k in ["min", "max", "mean", "std", "count", "q01", "q99"] {
        assert!(
            stats["action"].get(k).is_some(),
            "stats.json: action has no {k}"
        );
    }
    assert_eq!(
        stats["observation.images.third_person"]["mean"]
            .as_array()
            .unwrap()
            .len(),
        3
    );

    // The dataset read back: metadata, tasks, outcome per episode.
    let d = lr::Dataset::open(&ds).unwrap();
    assert_eq!(d.tasks, ["insert the peg"]);
    assert_eq!(
        d.episodes
            .iter()
            .map(|e| e.outcome.clone().unwrap())
            .collect::<Vec<_>>(),
        ["direct", "fail"]
    );

    let back = dir("back");
    ok(&tacfilm(&["import", s(&ds), "--out", s(&back)]));
    for name in ["episode_000.mcap", "episode_001.mcap"] {
        let (a, b) = (logs.join(name), back.join(name));
        let (ea, eb) = (read_episode(&a).unwrap(), read_episode(&b).unwrap());
        assert!(eb.complete);
        assert_eq!(ea.meta, eb.meta, "{name}");
        assert_eq!(ea.label, eb.label, "{name}");
        let (sa, sb) = (steps(&ea), steps(&eb));
        assert_eq!(sa.len(), sb.len(), "{name}");
        for ((ta, oa, aa), (tb, ob, ab)) in sa.iter().zip(&sb) {
            assert_eq!(ta, tb, "{name}: log time of step {}", oa.step);
            assert_eq!(oa, ob, "{name}: observation of step {}", oa.step);
            // Actions travel as float32, the precision training reads them at.
            let f32s = |a: &[f64]| a.iter().map(|&x| x as f32).collect::<Vec<_>>();
            assert_eq!(f32s(aa), f32s(ab), "{name}: action of step {}", oa.step);
            assert!(ab.iter().zip(aa).all(|(b, a)| *b == *a as f32 as f64));
        }
        // Camera frames: the one shown at each step decodes to the same pixels.
        let (ca, cb) = (
            read_images(&a, "/camera/third_person").unwrap(),
            read_images(&b, "/camera/third_person").unwrap(),
        );
        let at = |f: &[(u64, image::RgbImage)], t: u64| {
            f[f.partition_point(|(ft, _)| *ft <= t).saturating_sub(1)]
                .1
                .clone()
        };
        for (t, o, _) in &sa {
            assert!(
                at(&ca, *t) == at(&cb, *t),
                "{name}: camera at step {}",
                o.step
            );
        }
        // The tactile pair of every step: the same sequence numbers, times and pixels.
        let pa: Vec<_> = ea.tactile_pairs.iter().map(|(_, p)| p.clone()).collect();
        let pb: Vec<_> = eb.tactile_pairs.iter().map(|(_, p)| p.clone()).collect();
        for (t, o, _) in &sa {
            let x = pa.iter().find(|p| p.step == o.step).unwrap();
            let y = pb.iter().find(|p| p.step == o.step).unwrap();
            assert_eq!(x, y, "{name}: pair of step {}", o.step);
            let (la, lb) = (
                TactileLog::open(&a, &ea.tactile_pairs).unwrap(),
                TactileLog::open(&b, &eb.tactile_pairs).unwrap(),
            );
            let (c1, p1) = la.pair(o.step, *t, 5).unwrap();
            let (c2, p2) = lb.pair(o.step, *t, 5).unwrap();
            assert!(
                c1 == c2 && p1 == p2,
                "{name}: tactile pixels of step {}",
                o.step
            );
            assert!(la.background == lb.background && la.background.is_some());
        }
    }

    // Training samples: the logs, the imported logs and the dataset give the same ones.
    let cfg = PolicyConfig::named("tiny-tacfilm").unwrap();
    assert!(cfg.tactile.is_some() && cfg.fusion != Fusion::None);
    let load = |p: &Path, c: &PolicyConfig| {
        tacfilm::train::read_dataset(&[p.to_path_buf()], c, true).unwrap()
    };
    let (x, y, z) = (load(&logs, &cfg), load(&back, &cfg), load(&ds, &cfg));
    assert!(x.num_samples() > 0);
    assert_eq!(x.num_samples(), d.info.total_frames);
    for other in [&y, &z] {
        assert_eq!(x.episodes.len(), other.episodes.len());
        assert_eq!(x.tactile_pairing, other.tactile_pairing);
        for (a, b) in x.episodes.iter().zip(&other.episodes) {
            assert_eq!(a.prompt, b.prompt);
            assert_eq!(a.task, b.task);
            assert_eq!(a.actions, b.actions);
            assert_eq!(a.proprio, b.proprio);
            assert_eq!(a.tactile, b.tactile);
            assert_eq!(a.images.len(), b.images.len());
            for (ia, ib) in a.images.iter().zip(&b.images) {
                assert!(ia.iter().zip(ib).all(|(p, q)| **p == **q));
            }
        }
    }
    // Failures are skipped as with logs.
    let w = tacfilm::train::read_dataset(&[ds.clone()], &cfg, false).unwrap();
    assert_eq!(w.episodes.len(), 1);
    assert_eq!(w.skipped.len(), 1);

    // A dataset without touch trains a vision-only policy, and is an error for one with touch.
    let notouch = dir("notouch");
    copy_dir(&ds, &notouch);
    edit_info(&notouch, |v| {
        let f = v["features"].as_object_mut().unwrap();
        f.remove("observation.images.tactile");
        f.remove("observation.images.tactile_prev");
    });
    let mut vision = cfg.clone();
    vision.fusion = Fusion::None;
    let v = tacfilm::train::read_dataset(&[notouch.clone()], &vision, true).unwrap();
    assert_eq!(v.num_samples(), x.num_samples());
    assert!(v.episodes[0].tactile.iter().all(|t| t.is_none()));
    let e = tacfilm::train::read_dataset(&[notouch.clone()], &cfg, true)
        .err()
        .unwrap();
    let e = format!("{e:#}");
    assert!(e.contains("uses touch") && e.contains("info.json"), "{e}");

    bad_datasets(&ds, &logs);
    for d in [logs, ds, back, notouch] {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// Each bad input is a one-line error naming its file.
fn bad_datasets(ds: &Path, logs: &Path) {
    let n = std::cell::Cell::new(0);
    let import = |d: &Path| {
        n.set(n.get() + 1);
        let out = dir(&format!("out{}", n.get()));
        let o = tacfilm(&["import", s(d), "--out", s(&out)]);
        let _ = std::fs::remove_dir_all(&out);
        o
    };

    // An unknown codebase_version.
    let v = dir("version");
    copy_dir(ds, &v);
    edit_info(&v, |i| i["codebase_version"] = "v2.1".into());
    one_line_error(&import(&v), &["meta/info.json", "v2.1"]);

    // A feature whose shape the frames do not have.
    let shape = dir("shape");
    copy_dir(ds, &shape);
    edit_info(&shape, |i| {
        i["features"]["observation.state"]["shape"] = serde_json::json!([7])
    });
    one_line_error(
        &import(&shape),
        &[
            "data/chunk-000/file-000.parquet",
            "observation.state",
            "[7]",
        ],
    );
    // An image of another size than info.json says, when training decodes it.
    let img = dir("image");
    copy_dir(ds, &img);
    edit_info(&img, |i| {
        i["features"]["observation.images.third_person"]["shape"] = serde_json::json!([32, 32, 3])
    });
    let cfg = PolicyConfig::named("tiny-tacfilm").unwrap();
    let e = tacfilm::train::read_dataset(&[img.clone()], &cfg, true)
        .err()
        .unwrap();
    let e = format!("{e:#}");
    assert!(
        e.contains("observation.images.third_person") && e.contains("info.json"),
        "{e}"
    );

    // Video features are not decoded: a one-line error, not a crash.
    let vid = dir("videods");
    copy_dir(ds, &vid);
    edit_info(&vid, |i| {
        i["features"]["observation.images.third_person"]["dtype"] = "video".into()
    });
    one_line_error(&import(&vid), &["meta/info.json", "video"]);
    let e = tacfilm::train::read_dataset(&[vid.clone()], &cfg, true)
        .err()
        .unwrap();
    let e = format!("{e:#}");
    assert!(e.contains("video") && e.contains("info.json"), "{e}");

    // A missing meta file.
    for f in [lr::STATS_PATH, lr::TASKS_PATH, lr::INFO_PATH] {
        let m = dir("missing");
        copy_dir(ds, &m);
        std::fs::remove_file(m.join(f)).unwrap();
        one_line_error(&import(&m), &[f]);
        let _ = std::fs::remove_dir_all(&m);
    }

    // A truncated episode: its last frames cut from the data file.
    let cut = dir("cut");
    copy_dir(ds, &cut);
    {
        let d = lr::Dataset::open(&cut).unwrap();
        let mut eps = Vec::new();
        d.for_each_episode(None, |_, f| {
            eps.push(f);
            Ok(())
        })
        .unwrap();
        let last = eps.last_mut().unwrap();
        let keep = last.rows - 3;
        for (k, c) in last.cols.iter_mut() {
            let w = d.info.features[k].width().max(1);
            match c {
                lr::Col::Image(v) => v.truncate(keep),
                lr::Col::F32(v) => v.truncate(keep * w),
                lr::Col::F64(v) => v.truncate(keep * w),
                lr::Col::I64(v) => v.truncate(keep * w),
                lr::Col::Bool(v) => v.truncate(keep * w),
            }
        }
        last.rows = keep;
        let mut w = lr::DataWriter::new(&cut, &d.info.features).unwrap();
        for f in &eps {
            w.episode(f).unwrap();
        }
        w.close().unwrap();
    }
    one_line_error(
        &import(&cut),
        &["data/chunk-000/file-000.parquet", "episode 1", "truncated"],
    );
    // A frame that is not an image, in the last episode: import writes none of the episodes
    // (the earlier ones included) and leaves no output folder behind.
    let bad_frame = dir("bad_frame");
    copy_dir(ds, &bad_frame);
    {
        let d = lr::Dataset::open(&bad_frame).unwrap();
        let mut eps = Vec::new();
        d.for_each_episode(None, |_, f| {
            eps.push(f);
            Ok(())
        })
        .unwrap();
        assert!(eps.len() >= 2, "the dataset has {} episodes", eps.len());
        let last = eps.last_mut().unwrap();
        let at = last.rows / 2;
        match last
            .cols
            .get_mut("observation.images.third_person")
            .unwrap()
        {
            lr::Col::Image(v) => v[at] = b"not an image".to_vec(),
            _ => panic!("observation.images.third_person is not an image column"),
        }
        let mut w = lr::DataWriter::new(&bad_frame, &d.info.features).unwrap();
        for f in &eps {
            w.episode(f).unwrap();
        }
        w.close().unwrap();
    }
    let out = dir("bad_frame-out");
    let o = tacfilm(&["import", s(&bad_frame), "--out", s(&out)]);
    one_line_error(
        &o,
        &[
            "nothing was written",
            "observation.images.third_person",
            "neither PNG nor JPEG",
        ],
    );
    assert!(!out.exists(), "import left {} behind", out.display());
    // Into a folder that exists (empty): it stays empty.
    std::fs::create_dir_all(&out).unwrap();
    let o = tacfilm(&["import", s(&bad_frame), "--out", s(&out)]);
    one_line_error(&o, &["nothing was written"]);
    assert_eq!(
        std::fs::read_dir(&out).unwrap().count(),
        0,
        "import left files behind"
    );
    // A data file cut short on disk.
    let short = dir("short");
    copy_dir(ds, &short);
    let p = short.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    one_line_error(&import(&short), &["data/chunk-000/file-000.parquet"]);

    // Path templates that leave the dataset's folder are refused before anything is read or
    // written, and so is a meta/info.json that disagrees with meta/episodes.
    for (name, template) in [
        (
            "dotdot",
            "../outside/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        ),
        (
            "absolute",
            "/tmp/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        ),
        ("inner_dotdot", "data/../../x/file-{file_index:03d}.parquet"),
    ] {
        let t = dir(name);
        copy_dir(ds, &t);
        edit_info(&t, |i| i["data_path"] = template.into());
        let out = dir(&format!("{name}-out"));
        let o = tacfilm(&["import", s(&t), "--out", s(&out)]);
        one_line_error(&o, &["meta/info.json", "data_path", "leaves the dataset"]);
        assert!(
            !out.exists(),
            "{name}: import wrote {} before refusing",
            out.display()
        );
    }
    let frames = dir("frames");
    copy_dir(ds, &frames);
    edit_info(&frames, |i| {
        i["total_frames"] = (i["total_frames"].as_u64().unwrap() + 1).into()
    });
    let out = dir("frames-out");
    let o = tacfilm(&["import", s(&frames), "--out", s(&out)]);
    one_line_error(&o, &["meta/info.json", "total_frames"]);
    assert!(!out.exists(), "import wrote before refusing");

    // A truncated episode log: export refuses it, naming it.
    let tl = dir("trunclogs");
    std::fs::create_dir_all(&tl).unwrap();
    let src = std::fs::read(logs.join("episode_000.mcap")).unwrap();
    std::fs::write(tl.join("episode_000.mcap"), &src[..src.len() * 2 / 3]).unwrap();
    let o = tacfilm(&[
        "export",
        s(&tl),
        "--format",
        "lerobot",
        "--out",
        s(&dir("never")),
    ]);
    one_line_error(&o, &["episode_000.mcap"]);
    // --video has no encoder here.
    let o = tacfilm(&[
        "export",
        s(logs),
        "--format",
        "lerobot",
        "--video",
        "--out",
        s(&dir("video")),
    ]);
    one_line_error(&o, &["--video"]);
    // An existing, non-empty --out is never written into.
    let o = tacfilm(&["export", s(logs), "--format", "lerobot", "--out", s(ds)]);
    one_line_error(&o, &[s(ds), "not empty"]);

    for d in [v, shape, img, vid, cut, short, tl] {
        let _ = std::fs::remove_dir_all(d);
    }
}
