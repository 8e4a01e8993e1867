//! Full-rate touch in the log: every frame the sensor delivered is on `/tactile` with its own
//! timestamp and sequence number, and the pair the loop used at each step comes back from the
//! log byte for byte (offline, in training's reader, and through the replay sensor).

use image::RgbImage;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use tacfilm::control::{self, safety, LoopConfig, ScriptedTeleop};
use tacfilm::io::replay::{PairSource, ReplayTactile, TactileLog};
use tacfilm::io::sim::{SimConfig, SimRobot, SyntheticCamera, SyntheticTactile};
use tacfilm::io::{Frame, TactileSensor};
use tacfilm::log::{read_episode, EpisodeLog, EpisodeMeta};

/// The synthetic DIGIT, remembering every pair it handed the loop.
struct Recording {
    inner: SyntheticTactile,
    pairs: Arc<Mutex<Vec<(Frame, Frame)>>>,
}

impl TactileSensor for Recording {
    fn describe(&self) -> String {
        self.inner.describe()
    }
    fn background(&self) -> Option<&RgbImage> {
        self.inner.background()
    }
    fn pair(&mut self, now_ns: u64, stride: usize) -> anyhow::Result<Option<(Frame, Frame)>> {
        let p = self.inner.pair(now_ns, stride)?;
        if let Some(p) = &p {
            self.pairs.lock().unwrap().push(p.clone());
        }
        Ok(p)
    }
    fn frames_after(&mut self, after: u64) -> Vec<Frame> {
        self.inner.frames_after(after)
    }
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tacfilm-tactile-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    let _ = std::fs::remove_file(&p);
    p
}

#[test]
fn the_log_holds_the_sensor_stream_and_each_steps_exact_pair() {
    let path = tmp("stream.mcap");
    let clock = tacfilm::io::clock::run_clock();
    let mut robot = SimRobot::new(SimConfig::default(), clock.clone());
    let world = robot.world.clone();
    let mut camera = SyntheticCamera::new(world.clone(), 64, 30.0, false);
    let pairs = Arc::new(Mutex::new(Vec::new()));
    let mut touch = Recording {
        inner: SyntheticTactile::new(world, 60.0),
        pairs: pairs.clone(),
    };
    let stride = 5;
    let cfg = LoopConfig::without_policy(10.0, 2.0, stride);
    let guard = safety::SafetyGuard::new(safety::SafetyLimits::default(), 10.0, false).unwrap();
    let mut log = EpisodeLog::create(&path, &EpisodeMeta::default()).unwrap();
    let mut teleop = ScriptedTeleop;
    let c = clock.clone();
    let summary = control::run_episode(
        &cfg,
        control::Devices {
            robot: &mut robot,
            camera: &mut camera,
            wrist: None,
            tactile: Some(&mut touch),
        },
        None,
        Some(&mut teleop),
        &guard,
        &mut log,
        &move || c(),
        &Arc::new(AtomicBool::new(false)),
    )
    .unwrap();
    log.finish().unwrap();
    assert!(summary.steps >= 15, "{} steps", summary.steps);

    let ep = read_episode(&path).unwrap();
    assert!(ep.complete);
    let live = pairs.lock().unwrap().clone();
    assert_eq!(
        ep.tactile_pairs.len(),
        live.len(),
        "one /tactile/pair per step"
    );
    let tl = TactileLog::open(&path, &ep.tactile_pairs).unwrap();
    assert_eq!(tl.source(), PairSource::Logged);
    // The sensor's whole stream: consecutive sequence numbers at its own ~60 fps.
    let seqs: Vec<u64> = tl.frames.iter().map(|f| f.seq.unwrap()).collect();
    assert_eq!(seqs[0], 1);
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
    let newest = live.last().unwrap().0.seq;
    assert!(*seqs.last().unwrap() >= newest);
    assert!(
        tl.frames.len() as u64 >= 5 * summary.steps,
        "{} frames for {} steps: not the full stream",
        tl.frames.len(),
        summary.steps
    );
    let gaps: Vec<u64> = tl
        .frames
        .windows(2)
        .map(|w| w[1].t_ns - w[0].t_ns)
        .collect();
    assert!(
        gaps.iter().all(|&g| (16_000_000..17_500_000).contains(&g)),
        "{gaps:?}"
    );

    // Offline (replay, training): the pair of every step, byte for byte.
    for (obs_t, o) in &ep.observations {
        let (cur_live, prev_live) = &live[o.step as usize];
        let (cur, prev) = tl.pair(o.step, *obs_t, stride).unwrap();
        assert_eq!(
            cur.as_raw(),
            cur_live.rgb.as_raw(),
            "step {}: current frame",
            o.step
        );
        assert_eq!(
            prev.as_raw(),
            prev_live.rgb.as_raw(),
            "step {}: earlier frame",
            o.step
        );
        let f = tl.by_seq(cur_live.seq).unwrap();
        assert_eq!(f.t_ns, cur_live.t_ns, "the sensor's timestamp");
    }
    // A log whose pairs name earlier frames that are not on /tactile (a sensor that dropped
    // them): Sparsh's input needs them and is refused, naming the frame; T3 reads the current
    // frame alone (model.md §3), so the same log trains and replays a T3 policy.
    let broken: Vec<_> = ep
        .tactile_pairs
        .iter()
        .map(|(t, r)| {
            let mut r = r.clone();
            r.prev_seq += 1_000_000;
            (*t, r)
        })
        .collect();
    let tb = TactileLog::open(&path, &broken).unwrap();
    let sparsh = tacfilm::checkpoint::config::PolicyConfig::named("tiny-tacfilm")
        .unwrap()
        .tactile
        .expect("tiny-tacfilm has touch");
    let mut t3 = sparsh.clone();
    t3.tactile = Some(tacfilm::checkpoint::config::TactileKind::T3);
    let (obs_t, o) = &ep.observations[ep.observations.len() - 1];
    let e = tb
        .frames_for(&sparsh, o.step, *obs_t, stride)
        .unwrap_err()
        .to_string();
    assert!(e.contains("is not in /tactile"), "{e}");
    let (cur, also) = tb.frames_for(&t3, o.step, *obs_t, stride).unwrap();
    assert_eq!(cur.as_raw(), live[o.step as usize].0.rgb.as_raw());
    assert_eq!(also.as_raw(), cur.as_raw());

    // The pairs are stride frames apart once the stream is long enough.
    let (c, p) = &live[live.len() - 1];
    assert_eq!(c.seq - p.seq, stride as u64);

    // The replay sensor: served the same newest frame, it gives the logged pair.
    let mut replay = ReplayTactile::open(&path).unwrap();
    let t0 = tl.frames[0].t_ns;
    let (cur_live, prev_live) = &live[live.len() / 2];
    let (cur, prev) = replay
        .pair(1_000, stride)
        .unwrap()
        .map(|_| {
            replay
                .pair(1_000 + (cur_live.t_ns - t0), stride)
                .unwrap()
                .unwrap()
        })
        .unwrap();
    assert_eq!(cur.seq, cur_live.seq);
    assert_eq!(cur.rgb.as_raw(), cur_live.rgb.as_raw());
    assert_eq!(prev.rgb.as_raw(), prev_live.rgb.as_raw());
    assert_eq!(
        replay.background().unwrap().as_raw(),
        touch.background().unwrap().as_raw()
    );
    std::fs::remove_file(&path).unwrap();
}
