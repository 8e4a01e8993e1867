use super::scan::*;
use super::*;
use crate::log::{EpisodeLog, FilmNorm};
use mcap::read::{ChunkFlattener, Options};
use mcap::records::Record;
use std::path::PathBuf;

struct TempDir(PathBuf);
impl TempDir {
    fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("tacfilm-log-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Equal up to a few ULP in every number. The file holds the shortest exact decimal of each
/// f64, but serde_json parses floats best-effort (within an ULP or so) unless its
/// `float_roundtrip` feature is on.
fn assert_close<T: serde::Serialize + std::fmt::Debug>(a: &T, b: &T) {
    fn walk(a: &serde_json::Value, b: &serde_json::Value) -> bool {
        use serde_json::Value::*;
        match (a, b) {
            (Number(x), Number(y)) => {
                let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                x == y || (x - y).abs() <= 4.0 * f64::EPSILON * x.abs().max(y.abs())
            }
            (Array(x), Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(x, y)| walk(x, y)),
            (Object(x), Object(y)) => {
                x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| walk(v, w)))
            }
            _ => a == b,
        }
    }
    let (va, vb) = (
        serde_json::to_value(a).unwrap(),
        serde_json::to_value(b).unwrap(),
    );
    assert!(walk(&va, &vb), "{a:?}\n!=\n{b:?}");
}

const T0: u64 = 1_700_000_000_000_000_000;
const STEP_NS: u64 = 100_000_000; // 10 Hz

fn meta() -> EpisodeMeta {
    let mut extra = BTreeMap::new();
    extra.insert("operator".into(), "kb".into());
    EpisodeMeta {
        task: "circle-peg-3mm".into(),
        method: "tacfilm".into(),
        prompt: "insert the circle peg".into(),
        checkpoint: "ckpt/tacfilm-80k".into(),
        checkpoint_hash: "sha256:00ff".into(),
        robot: "panda@172.16.0.2".into(),
        hz: 10.0,
        started_unix_ns: T0,
        extra,
    }
}

fn obs(step: u64) -> ObservationRecord {
    let s = step as f64;
    let mut ee = [0.0; 16];
    // 180° about x: the gripper pointing down.
    ee[0] = 1.0;
    ee[5] = -1.0;
    ee[10] = -1.0;
    ee[12] = 0.4;
    ee[13] = 0.01 * s;
    ee[14] = 0.3;
    ee[15] = 1.0;
    ObservationRecord {
        step,
        q: std::array::from_fn(|i| 0.1 * i as f64 + 0.001 * s),
        dq: [0.01; 7],
        ee_pose: ee,
        wrench: [3.0, 4.0, 0.1 * s, 0.1, 0.2, 0.3],
        gripper_width: 0.02,
        gripper_closed: true,
    }
}

fn action(step: u64) -> ActionRecord {
    ActionRecord {
        step,
        chunk: step / 8,
        index_in_chunk: (step % 8) as u32,
        action: vec![0.001, -0.002, 0.0, 0.0, 0.0, 0.01, 1.0],
        target_pose: obs(step).ee_pose,
        gripper: 1.0,
        held: step == 3,
    }
}

/// Writes `steps` control steps at 10 Hz with every topic; returns the log.
fn write_steps(log: &mut EpisodeLog, steps: std::ops::Range<u64>) {
    for step in steps {
        let t = T0 + step * STEP_NS;
        log.observation(t, &obs(step)).unwrap();
        if step % 8 == 0 {
            log.chunk(
                t,
                &ChunkRecord {
                    chunk: step / 8,
                    step,
                    normalized: vec![vec![0.5, -0.5]; 8],
                    actions: vec![vec![0.001, 0.002]; 8],
                    inference_ms: 72.9,
                },
            )
            .unwrap();
            log.film(
                t,
                &FilmRecord {
                    chunk: step / 8,
                    towers: vec![
                        vec![FilmNorm {
                            block: 0,
                            gamma_l2: 1.5,
                            beta_l2: 0.25,
                        }],
                        vec![FilmNorm {
                            block: 0,
                            gamma_l2: 2.5,
                            beta_l2: 0.5,
                        }],
                    ],
                },
            )
            .unwrap();
        }
        log.action(t, &action(step)).unwrap();
        log.timing(
            t,
            &TimingRecord {
                step,
                period_ms: 100.0,
                obs_to_cmd_ms: 3.5,
                inference_ms: (step % 8 == 0).then_some(72.9),
                missed_ticks: 0,
            },
        )
        .unwrap();
        log.image(
            "/camera/third_person",
            t,
            "camera",
            "jpeg",
            &[0xff, 0xd8, step as u8, 0xff, 0xd9],
        )
        .unwrap();
        log.image(
            "/digit",
            t,
            "digit",
            "png",
            &[0x89, b'P', b'N', b'G', step as u8],
        )
        .unwrap();
    }
}

#[test]
fn round_trip_every_topic() {
    let dir = TempDir::new("roundtrip");
    let path = dir.0.join("ep.mcap");
    let mut log = EpisodeLog::create(&path, &meta()).unwrap();
    write_steps(&mut log, 0..20);
    log.safety(
        T0 + 3 * STEP_NS,
        &SafetyEvent {
            step: 3,
            kind: "hold".into(),
            reason: "force 31 N > 30 N".into(),
        },
    )
    .unwrap();
    let label = Label {
        success: true,
        direct: false,
        note: "recovered once".into(),
    };
    log.label(T0 + 20 * STEP_NS, &label).unwrap();
    log.finish().unwrap();

    let ep = read_episode(&path).unwrap();
    assert!(ep.complete);
    assert_eq!(ep.meta.as_ref(), Some(&meta()));
    assert_eq!(ep.label.as_ref(), Some(&label));
    assert_eq!(ep.observations.len(), 20);
    for (i, (t, o)) in ep.observations.iter().enumerate() {
        assert_eq!(*t, T0 + i as u64 * STEP_NS);
        assert_close(o, &obs(i as u64));
    }
    assert_eq!(ep.actions.len(), 20);
    for (i, (_, a)) in ep.actions.iter().enumerate() {
        assert_close(a, &action(i as u64));
    }
    assert_eq!(ep.chunks.len(), 3);
    assert_eq!(ep.chunks[1].1.step, 8);
    assert_eq!(ep.films.len(), 3);
    assert_eq!(ep.films[2].1.towers[1][0].gamma_l2, 2.5);
    assert_eq!(ep.timings.len(), 20);
    assert_eq!(ep.timings[8].1.inference_ms, Some(72.9));
    assert_eq!(ep.timings[9].1.inference_ms, None);
    assert_eq!(ep.safety.len(), 1);
    assert_eq!(ep.safety[0].1.kind, "hold");
    assert_eq!(ep.images.get("/camera/third_person"), Some(&20));
    assert_eq!(ep.images.get("/digit"), Some(&20));
    let want: BTreeSet<String> = [
        "/episode",
        "/observation",
        "/joint_states",
        "/ee_pose",
        "/wrench",
        "/action",
        "/chunk",
        "/film",
        "/timing",
        "/safety",
        "/episode/label",
        "/camera/third_person",
        "/digit",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    assert_eq!(ep.topics, want);

    // What other tools see: schema names, encodings, the metadata record, the derived
    // Foxglove messages.
    let buf = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&buf).unwrap().expect("summary");
    let schema_of = |topic: &str| {
        let c = summary
            .channels
            .values()
            .find(|c| c.topic == topic)
            .unwrap();
        assert_eq!(c.message_encoding, "json");
        let s = c.schema.as_ref().unwrap();
        assert_eq!(s.encoding, "jsonschema");
        s.name.clone()
    };
    assert_eq!(
        schema_of("/camera/third_person"),
        "foxglove.CompressedImage"
    );
    assert_eq!(schema_of("/digit"), "foxglove.CompressedImage");
    assert_eq!(schema_of("/ee_pose"), "foxglove.PoseInFrame");
    assert_eq!(schema_of("/joint_states"), "foxglove.JointStates");
    assert_eq!(schema_of("/observation"), "tacfilm.Observation");
    assert_eq!(
        summary
            .chunk_indexes
            .first()
            .map(|c| c.compression.as_str()),
        Some("zstd")
    );
    let md = &summary.metadata_indexes;
    assert_eq!(md.len(), 1);
    assert_eq!(md[0].name, "episode");
    let rec = mcap::read::metadata(&buf, &md[0]).unwrap();
    assert_eq!(
        rec.metadata.get("task").map(String::as_str),
        Some("circle-peg-3mm")
    );
    assert_eq!(
        rec.metadata.get("extra.operator").map(String::as_str),
        Some("kb")
    );

    let mut seen_image = false;
    let mut seen_pose = false;
    let mut seen_joints = false;
    let mut seen_wrench = false;
    for m in mcap::MessageStream::new(&buf).unwrap() {
        let m = m.unwrap();
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        match m.channel.topic.as_str() {
            "/digit" if !seen_image => {
                use base64::Engine as _;
                let bytes = base64::engine::general_purpose::STANDARD
                    .decode(v["data"].as_str().unwrap())
                    .unwrap();
                assert_eq!(bytes, vec![0x89, b'P', b'N', b'G', 0]);
                assert_eq!(v["format"], "png");
                assert_eq!(v["frame_id"], "digit");
                assert_eq!(v["timestamp"]["sec"], T0 / 1_000_000_000);
                seen_image = true;
            }
            "/ee_pose" if !seen_pose => {
                assert_eq!(v["frame_id"], "base");
                assert_eq!(v["pose"]["position"]["x"], 0.4);
                assert_eq!(v["pose"]["orientation"]["x"], 1.0);
                assert_eq!(v["pose"]["orientation"]["w"], 0.0);
                seen_pose = true;
            }
            "/joint_states" if !seen_joints => {
                let j = v["joints"].as_array().unwrap();
                assert_eq!(j.len(), 9);
                assert_eq!(j[0]["name"], "panda_joint1");
                assert!((j[6]["position"].as_f64().unwrap() - 0.6).abs() < 1e-12);
                assert_eq!(j[8]["name"], "panda_finger_joint2");
                assert_eq!(j[8]["position"], 0.01);
                seen_joints = true;
            }
            "/wrench" if !seen_wrench => {
                assert_eq!(v["magnitude"], 5.0);
                assert_eq!(v["torque"][2], 0.3);
                seen_wrench = true;
            }
            _ => {}
        }
    }
    assert!(seen_image && seen_pose && seen_joints && seen_wrench);
}

#[test]
fn killed_writer_loses_at_most_the_last_second() {
    let dir = TempDir::new("killed");
    let path = dir.0.join("ep.mcap");
    let mut log = EpisodeLog::create(&path, &meta()).unwrap();
    write_steps(&mut log, 0..50); // 5 s at 10 Hz
                                  // What a kill -9 now would leave: the bytes up to the last flush.
    let at_kill = std::fs::read(&path).unwrap();
    log.finish().unwrap();
    let full = std::fs::read(&path).unwrap();
    // The writer only appends, so the killed file is a prefix of the finished one, and
    // the next bytes it would have written are those that follow.
    assert!(full.starts_with(&at_kill));
    assert!(full.len() > at_kill.len() + 100);

    let last_t = T0 + 49 * STEP_NS;
    for extra in [0usize, 1, 17, 100] {
        let cut = &full[..at_kill.len() + extra];
        let p = dir.0.join(format!("cut{extra}.mcap"));
        std::fs::write(&p, cut).unwrap();
        let ep = read_episode(&p).unwrap();
        assert!(!ep.complete);
        assert_eq!(ep.meta.as_ref(), Some(&meta()));
        assert!(ep.label.is_none());
        // Every observation, action and timing older than a second before the kill is there,
        // in order and intact.
        let n_obs = ep.observations.len() as u64;
        // Flushes at t = 1, 2, 3, 4 s: steps 0..=40 are on disk, 41..=49 were pending.
        assert!((40..=50).contains(&n_obs), "{n_obs} observations kept");
        for (i, (t, o)) in ep.observations.iter().enumerate() {
            assert_eq!(*t, T0 + i as u64 * STEP_NS);
            assert_close(o, &obs(i as u64));
        }
        for (name, times) in [
            (
                "observation",
                ep.observations.iter().map(|x| x.0).collect::<Vec<_>>(),
            ),
            ("action", ep.actions.iter().map(|x| x.0).collect()),
            ("timing", ep.timings.iter().map(|x| x.0).collect()),
        ] {
            let kept_until = times.last().copied().unwrap_or(0);
            assert!(
                kept_until + FLUSH_NS >= last_t,
                "{name}: last kept at {} s, killed at {} s",
                (kept_until.saturating_sub(T0)) as f64 * 1e-9,
                (last_t - T0) as f64 * 1e-9
            );
        }
        let n_img = ep.images.get("/digit").copied().unwrap_or(0) as u64;
        assert!(n_img + 10 >= 50, "{n_img} images kept");
    }

    // Any cut at all reads without error and keeps a prefix that grows with the cut.
    let mut last_count = 0;
    let step = (full.len() / 300).max(1);
    for len in (mcap::MAGIC.len()..full.len())
        .step_by(step)
        .chain([full.len() - 1])
    {
        let p = dir.0.join("any.mcap");
        std::fs::write(&p, &full[..len]).unwrap();
        let ep = read_episode(&p).unwrap_or_else(|e| panic!("cut at {len}: {e:#}"));
        assert!(!ep.complete, "cut at {len}");
        assert!(ep.observations.len() >= last_count, "cut at {len}");
        last_count = ep.observations.len();
    }
    assert_eq!(last_count, 50);
    std::fs::write(dir.0.join("empty.mcap"), b"").unwrap();
    assert!(read_episode(&dir.0.join("empty.mcap")).is_err());
}

const FLUSH_NS: u64 = super::super::writer::FLUSH_INTERVAL_NS;

#[test]
fn relabel_adds_the_latest_label() {
    let dir = TempDir::new("relabel");
    let path = dir.0.join("ep.mcap");
    let mut log = EpisodeLog::create(&path, &meta()).unwrap();
    write_steps(&mut log, 0..12);
    log.label(
        T0 + 12 * STEP_NS,
        &Label {
            success: false,
            direct: false,
            note: "typo".into(),
        },
    )
    .unwrap();
    log.finish().unwrap();
    let before = read_episode(&path).unwrap();

    let fixed = Label {
        success: true,
        direct: true,
        note: "first try".into(),
    };
    relabel(&path, &fixed).unwrap();
    let after = read_episode(&path).unwrap();
    assert!(after.complete);
    assert_eq!(after.label.as_ref(), Some(&fixed));
    assert_eq!(after.meta, before.meta);
    assert_eq!(after.observations, before.observations);
    assert_eq!(after.actions, before.actions);
    assert_eq!(after.chunks, before.chunks);
    assert_eq!(after.films, before.films);
    assert_eq!(after.timings, before.timings);
    assert_eq!(after.images, before.images);
    assert_eq!(after.topics, before.topics);
    // Both labels are kept, in order; the metadata record survives.
    let buf = std::fs::read(&path).unwrap();
    let labels: Vec<(u64, u32, Label)> = mcap::MessageStream::new(&buf)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic == topics::LABEL)
        .map(|m| {
            (
                m.log_time,
                m.sequence,
                serde_json::from_slice(&m.data).unwrap(),
            )
        })
        .collect();
    assert_eq!(labels.len(), 2);
    assert!(!labels[0].2.success);
    assert_eq!(labels[1], (T0 + 12 * STEP_NS, 1, fixed.clone()));
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    assert_eq!(summary.metadata_indexes.len(), 1);
    // No temp file left behind.
    assert_eq!(std::fs::read_dir(&dir.0).unwrap().count(), 1);

    // A log that never got a label (and lost its footer) gets a label channel and comes
    // out complete.
    let p2 = dir.0.join("killed.mcap");
    let mut log = EpisodeLog::create(&p2, &meta()).unwrap();
    write_steps(&mut log, 0..25);
    let at_kill = std::fs::read(&p2).unwrap();
    log.finish().unwrap();
    std::fs::write(&p2, &at_kill).unwrap();
    let killed = read_episode(&p2).unwrap();
    assert!(!killed.complete && killed.label.is_none());
    let fail = Label {
        success: false,
        direct: false,
        note: String::new(),
    };
    relabel(&p2, &fail).unwrap();
    let ep = read_episode(&p2).unwrap();
    assert!(ep.complete);
    assert_eq!(ep.label, Some(fail));
    assert_eq!(ep.observations, killed.observations);
    assert!(ep.topics.contains(topics::LABEL));
    let stats = mcap::Summary::read(&std::fs::read(&p2).unwrap())
        .unwrap()
        .unwrap()
        .stats
        .unwrap();
    assert_eq!(stats.message_count, count_messages(&at_kill) + 1);
}

#[test]
fn crc32_is_the_ieee_one() {
    assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    assert_eq!(crc32(b""), 0);
}

#[test]
fn scan_bounds_lengths_and_resyncs() {
    // A record claiming u64::MAX bytes, then a metadata record: the claim is skipped as
    // broken framing and the metadata is found.
    let mut buf = mcap::MAGIC.to_vec();
    buf.push(op::CHUNK);
    buf.extend_from_slice(&u64::MAX.to_le_bytes());
    let mut body = Vec::new();
    body.extend_from_slice(&7u32.to_le_bytes());
    body.extend_from_slice(METADATA_NAME.as_bytes());
    body.extend_from_slice(&0u32.to_le_bytes());
    buf.push(op::METADATA);
    buf.extend_from_slice(&(body.len() as u64).to_le_bytes());
    buf.extend_from_slice(&body);
    let mut names = Vec::new();
    let r = scan(&buf, &mut |item| {
        if let Item::Metadata { name, .. } = item {
            names.push(name.to_string());
        }
    });
    assert_eq!(names, [METADATA_NAME]);
    assert_eq!(r.skipped_bytes, 9);
    assert!(r.damaged() && r.truncated && !r.footer);
}

fn count_messages(buf: &[u8]) -> u64 {
    ChunkFlattener::new_with_options(buf, Options::IgnoreEndMagic.into())
        .unwrap()
        .map_while(|r| r.ok())
        .filter(|r| matches!(r, Record::Message { .. }))
        .count() as u64
}
