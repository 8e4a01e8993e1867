//! The closed loop: observe → infer a chunk → execute its actions at the control rate, with
//! the next chunk inferred while the current one executes, every step checked by the safety
//! guard, and everything logged. The arm is left stopped on every exit path.

pub mod lockstep;
pub mod safety;
pub mod schedule;
pub mod setup;
pub mod touch;
pub mod worker;

use crate::io::{
    matmul3, pose_from, pose_rotation, pose_translation, rpy_matrix, Camera, Pose, Robot,
    RobotState, TactileSensor,
};
use crate::log::{
    ActionRecord, ChunkRecord, EpisodeLog, FilmNorm, FilmRecord, ObservationRecord, SafetyEvent,
    TactilePairRecord, TimingRecord,
};
use crate::model::StepInputs;
use anyhow::Result;
use safety::{SafetyGuard, Verdict};
use schedule::{ChunkScheduler, Delivery};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::TryRecvError;
use std::sync::Arc;
use std::time::{Duration, Instant};
pub use worker::{spawn_worker, DeviceChoice, Request, Response, Worker};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionSpace {
    /// `[dx, dy, dz, droll, dpitch, dyaw, gripper]` relative to the measured pose (OFT/LIBERO).
    EeDelta,
    /// `[x, y, z, roll, pitch, yaw, gripper]` in the base frame.
    EeAbs,
}

#[derive(Clone, Debug)]
pub struct LoopConfig {
    pub hz: f64,
    /// Actions of each chunk to execute before switching to the next (default: all of it).
    pub execute_steps: Option<usize>,
    pub max_seconds: f64,
    pub action_space: ActionSpace,
    /// Tower image size and tactile settings the inputs are prepared for.
    pub img_size: usize,
    /// The 0.9-area centre crop on camera images (a policy trained with augmentation).
    pub center_crop: bool,
    /// The tactile encoder the frames are prepared for (its kind picks the transform).
    pub tactile_encoder: Option<crate::checkpoint::config::VitConfig>,
    pub frame_stride: usize,
    pub proprio_dim: usize,
    pub num_images: usize,
    pub prompt_ids: Vec<u32>,
    /// What touch the policy is given (`run --touch`): the sensor's own, none, or another
    /// episode's. The log and the guard see the sensor's frames either way.
    pub touch: touch::TouchFeed,
}

impl LoopConfig {
    /// A loop that runs no policy (a teleoperated recording, tests): the devices, the guard and
    /// the log only.
    pub fn without_policy(hz: f64, max_seconds: f64, frame_stride: usize) -> LoopConfig {
        LoopConfig {
            hz,
            execute_steps: None,
            max_seconds,
            action_space: ActionSpace::EeDelta,
            img_size: 224,
            center_crop: false,
            tactile_encoder: None,
            frame_stride,
            proprio_dim: 0,
            num_images: 1,
            prompt_ids: Vec::new(),
            touch: touch::TouchFeed::Own,
        }
    }
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
    pub n: usize,
}

pub fn percentiles(v: &[f64]) -> Percentiles {
    if v.is_empty() {
        return Percentiles::default();
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let at = |q: f64| s[((s.len() as f64 * q).ceil() as usize).clamp(1, s.len()) - 1];
    Percentiles {
        p50: at(0.5),
        p99: at(0.99),
        max: *s.last().unwrap(),
        n: s.len(),
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct RunSummary {
    pub steps: u64,
    pub chunks: u64,
    pub seconds: f64,
    pub stop_reason: String,
    /// A stop the safety guard or a fault caused (as opposed to time or operator).
    pub fault: bool,
    pub period_ms: Percentiles,
    pub obs_to_cmd_ms: Percentiles,
    pub inference_ms: Percentiles,
    pub holds: u64,
    pub clamps: u64,
    /// Control ticks missed because a step overran its period (never in lockstep).
    pub missed_deadlines: u64,
}

/// Leaves the arm stopped however the loop ends (errors and panics included).
struct StopGuard<'a>(&'a mut dyn Robot);

impl Drop for StopGuard<'_> {
    fn drop(&mut self) {
        let _ = self.0.stop();
    }
}

/// The end-effector target one action asks for.
pub fn action_target(space: ActionSpace, state: &RobotState, a: &[f32]) -> (Pose, f64) {
    let g = |i: usize| a.get(i).copied().unwrap_or(0.0) as f64;
    let gripper = a
        .last()
        .map_or(0.0, |&v| ((v as f64 + 1.0) / 2.0).clamp(0.0, 1.0));
    match space {
        ActionSpace::EeDelta => {
            let t = pose_translation(&state.o_t_ee);
            let r = matmul3(&rpy_matrix(g(3), g(4), g(5)), &pose_rotation(&state.o_t_ee));
            (
                pose_from(r, [t[0] + g(0), t[1] + g(1), t[2] + g(2)]),
                gripper,
            )
        }
        ActionSpace::EeAbs => (
            pose_from(rpy_matrix(g(3), g(4), g(5)), [g(0), g(1), g(2)]),
            gripper,
        ),
    }
}

fn png(img: &image::RgbImage) -> Vec<u8> {
    use image::ImageEncoder as _;
    let mut out = Vec::new();
    // Fast settings: a 60 fps sensor stream is encoded as it arrives (on the log thread).
    let _ = image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::Rgb8,
    );
    out
}

fn jpeg(img: &image::RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    let _ = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85).encode_image(img);
    out
}

pub struct Devices<'a> {
    pub robot: &'a mut dyn Robot,
    pub camera: &'a mut dyn Camera,
    pub wrist: Option<&'a mut dyn Camera>,
    pub tactile: Option<&'a mut dyn TactileSensor>,
}

pub use crate::io::teleop::{ScriptedTeleop, SpaceMouseTeleop, Teleop};

/// One piece of logging work, run on the log thread in the order it was sent.
type LogJob = Box<dyn FnOnce(&mut EpisodeLog) -> Result<()> + Send>;

/// The control thread's end of the log thread: encoding images, serialising, compressing and
/// writing all happen there, so the loop's period does not depend on them.
struct LogLink {
    tx: std::sync::mpsc::Sender<LogJob>,
    failed: Arc<AtomicBool>,
}

impl LogLink {
    fn send(&self, job: impl FnOnce(&mut EpisodeLog) -> Result<()> + Send + 'static) {
        // After a write error the log thread is gone; the loop sees `failed` and ends.
        let _ = self.tx.send(Box::new(job));
    }

    fn failed(&self) -> bool {
        self.failed.load(Ordering::SeqCst)
    }

    /// A frame as received when it arrived as JPEG, else encoded (on the log thread): `jpeg`
    /// for cameras, PNG (lossless) for touch, whose pairs must replay exactly.
    fn frame(&self, topic: &'static str, f: &crate::io::Frame, lossless: bool, seq: bool) {
        let (t, seq, jpeg_in, rgb) = (
            f.t_ns,
            seq.then_some(f.seq),
            f.jpeg.clone(),
            f.jpeg.is_none().then(|| f.rgb.clone()),
        );
        self.send(move |log| {
            let id = topic.trim_start_matches('/');
            match (jpeg_in, rgb) {
                (Some(j), _) => log.image_seq(topic, t, id, "jpeg", &j, seq),
                (None, Some(rgb)) if lossless => {
                    log.image_seq(topic, t, id, "png", &png(&rgb), seq)
                }
                (None, Some(rgb)) => log.image_seq(topic, t, id, "jpeg", &jpeg(&rgb), seq),
                (None, None) => Ok(()),
            }
        });
    }
}

/// Logs one intervention of the guard (or of the loop) with its reason.
fn safety_event(log: &LogLink, now: u64, step: u64, kind: &str, reason: &str) {
    let e = SafetyEvent {
        step,
        kind: kind.into(),
        reason: reason.into(),
    };
    log.send(move |l| l.safety(now, &e));
}

/// Run one episode. `clock` is the monotonic ns clock the devices share.
///
/// Everything logged goes through a log thread (images are encoded there), which is drained
/// before this returns; the arm is stopped before that wait. A write error ends the episode
/// and is returned.
#[allow(clippy::too_many_arguments)]
pub fn run_episode(
    cfg: &LoopConfig,
    dev: Devices<'_>,
    worker: Option<&Worker>,
    teleop: Option<&mut dyn Teleop>,
    guard: &SafetyGuard,
    log: &mut EpisodeLog,
    clock: &dyn Fn() -> u64,
    interrupted: &Arc<AtomicBool>,
) -> Result<RunSummary> {
    let failed = Arc::new(AtomicBool::new(false));
    let (result, written) = std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::channel::<LogJob>();
        let flag = failed.clone();
        let log_ref = &mut *log;
        let writer = std::thread::Builder::new()
            .name("tacfilm-log".into())
            .spawn_scoped(scope, move || -> Result<()> {
                for job in rx {
                    if let Err(e) = job(log_ref) {
                        flag.store(true, Ordering::SeqCst);
                        return Err(e);
                    }
                }
                Ok(())
            });
        let writer = match writer {
            Ok(w) => w,
            Err(e) => return (Err(anyhow::anyhow!("starting the log thread: {e}")), Ok(())),
        };
        let link = LogLink {
            tx,
            failed: failed.clone(),
        };
        let result = episode_loop(cfg, dev, worker, teleop, guard, &link, clock, interrupted);
        drop(link);
        let written = writer
            .join()
            .unwrap_or_else(|_| Err(anyhow::anyhow!("the log thread panicked")));
        (result, written)
    });
    written?;
    let summary = result?;
    safety_event_now(
        log,
        clock(),
        summary.steps,
        &format!("episode end: {}", summary.stop_reason),
    )?;
    Ok(summary)
}

fn safety_event_now(log: &mut EpisodeLog, now: u64, step: u64, reason: &str) -> Result<()> {
    log.safety(
        now,
        &SafetyEvent {
            step,
            kind: "stop".into(),
            reason: reason.into(),
        },
    )
}

#[allow(clippy::too_many_arguments)]
fn episode_loop(
    cfg: &LoopConfig,
    dev: Devices<'_>,
    worker: Option<&Worker>,
    mut teleop: Option<&mut dyn Teleop>,
    guard: &SafetyGuard,
    log: &LogLink,
    clock: &dyn Fn() -> u64,
    interrupted: &Arc<AtomicBool>,
) -> Result<RunSummary> {
    let Devices {
        robot,
        camera,
        mut wrist,
        mut tactile,
    } = dev;
    let robot = StopGuard(robot);
    // The tactile background, so a replay of this log can subtract it as the run did.
    if let Some(t) = tactile.as_mut() {
        t.start_episode();
    }
    if let Some(bg) = tactile.as_ref().and_then(|t| t.background()) {
        let (t, bg) = (clock(), bg.clone());
        log.send(move |l| l.image("/tactile/background", t, "tactile", "png", &png(&bg)));
    }
    let period = Duration::from_secs_f64(1.0 / cfg.hz);
    // A lockstep simulator: no pacing, the time limit in simulated time, the policy's latency
    // accounted in simulated time.
    let lockstep = robot.0.lockstep();
    let mut inbox = lockstep.map(|l| lockstep::Inbox::new(l.latency_ms));
    let start_ns = clock();
    let t0 = Instant::now();
    let mut next_tick = t0;
    let (mut steps, mut holds, mut clamps, mut missed) = (0u64, 0u64, 0u64, 0u64);
    let (mut periods, mut latencies, mut inference) = (Vec::new(), Vec::new(), Vec::new());
    let mut last_step_ns: Option<u64> = None;
    let mut schedule = ChunkScheduler::new(cfg.hz, cfg.execute_steps);
    let mut last_image_seq = [0u64; 2];
    // The newest tactile frame logged: every frame of the sensor's stream goes to the log once.
    let mut last_tactile_seq = 0u64;
    let (stop_reason, fault) = loop {
        // Keep the rate: sleep to the next tick; if late, skip ahead rather than bunch up.
        // The wait is sliced so that Ctrl-C ends even a slow loop's period at once.
        while lockstep.is_none() {
            let now_i = Instant::now();
            if next_tick <= now_i || interrupted.load(Ordering::SeqCst) {
                break;
            }
            std::thread::sleep((next_tick - now_i).min(Duration::from_millis(10)));
        }
        next_tick += period;
        // Late by a whole period or more: those ticks are missed deadlines, counted and
        // logged with the step; the next tick is set from now rather than bunching up.
        let mut missed_ticks = 0u64;
        let late = Instant::now();
        if next_tick < late && lockstep.is_none() {
            missed_ticks = ((late - next_tick).as_secs_f64() / period.as_secs_f64()) as u64 + 1;
            next_tick = late + period;
        }
        missed += missed_ticks;
        let now = clock();
        let step_wall = Instant::now();
        if log.failed() {
            break ("the episode log could not be written".to_string(), true);
        }
        if interrupted.load(Ordering::SeqCst) {
            break ("operator interrupt (Ctrl-C)".to_string(), false);
        }
        let elapsed_s = match lockstep {
            Some(_) => now.saturating_sub(start_ns) as f64 / 1e9,
            None => t0.elapsed().as_secs_f64(),
        };
        if elapsed_s >= cfg.max_seconds {
            break (
                format!("time limit of {} s reached", cfg.max_seconds),
                false,
            );
        }
        if let Some(prev) = last_step_ns {
            periods.push((now - prev) as f64 / 1e6);
        }
        last_step_ns = Some(now);

        // Observe.
        let state = match robot.0.read() {
            Ok(s) => s,
            Err(e) => break (format!("robot error: {e:#}"), true),
        };
        if let Some(why) = robot.0.finished() {
            break (why, false);
        }
        // Force and a state that cannot be trusted stop the arm at every step, whatever the
        // action state (waiting for a chunk, an overrun and a stale sensor included).
        if let Some(why) = guard.state_fault(&state) {
            safety_event(log, now, steps, "stop", &why);
            break (why, true);
        }
        let cam = camera.latest(now)?;
        let wr = match wrist.as_mut() {
            Some(w) => w.latest(now)?,
            None => None,
        };
        let tac = match tactile.as_mut() {
            Some(t) => t.pair(now, cfg.frame_stride)?,
            None => None,
        };
        for (slot, topic, frame) in [
            (0, "/camera/third_person", cam.as_ref()),
            (1, "/camera/wrist", wr.as_ref()),
        ] {
            if let Some(f) = frame {
                if f.seq != last_image_seq[slot] {
                    last_image_seq[slot] = f.seq;
                    log.frame(topic, f, false, false);
                }
            }
        }
        if let Some(t) = tactile.as_mut() {
            // The sensor's whole stream since the last step; a source without history gives
            // the pair's own frames.
            let mut fresh = t.frames_after(last_tactile_seq);
            if fresh.is_empty() {
                if let Some((cur, prev)) = &tac {
                    fresh = [prev, cur]
                        .into_iter()
                        .filter(|f| f.seq > last_tactile_seq)
                        .cloned()
                        .collect();
                    fresh.dedup_by_key(|f| f.seq);
                }
            }
            for f in &fresh {
                if f.seq > last_tactile_seq {
                    last_tactile_seq = f.seq;
                    log.frame(crate::log::topics::TACTILE, f, true, true);
                }
            }
        }
        if let Some((cur, prev)) = &tac {
            let p = TactilePairRecord {
                step: steps,
                seq: cur.seq,
                prev_seq: prev.seq,
                t_ns: cur.t_ns,
                prev_t_ns: prev.t_ns,
            };
            log.send(move |l| l.tactile_pair(now, &p));
        }
        let obs = ObservationRecord {
            step: steps,
            q: state.q,
            dq: state.dq,
            ee_pose: state.o_t_ee,
            wrench: state.o_f_ext_hat_k,
            gripper_width: state.gripper_width,
            gripper_closed: state.gripper_closed,
        };
        log.send(move |l| l.observation(now, &obs));
        // The oldest of the newest frames the policy needs decides staleness.
        let mut newest_age_ms = 0.0f64;
        let needs = [
            Some(cam.as_ref().map(|f| f.t_ns)),
            (cfg.num_images > 1).then(|| wr.as_ref().map(|f| f.t_ns)),
            tactile.as_ref().map(|_| tac.as_ref().map(|p| p.0.t_ns)),
        ];
        for n in needs.into_iter().flatten() {
            newest_age_ms = newest_age_ms.max(match n {
                Some(t) => now.saturating_sub(t) as f64 / 1e6,
                None => f64::INFINITY,
            });
        }

        // Collect a finished chunk (a teleoperated episode has no policy).
        if let Some(op) = teleop.as_mut() {
            schedule.teleop(op.action(steps)?);
        }
        let polled = match (worker, inbox.as_mut()) {
            (Some(w), Some(ib)) => ib.poll(w, now),
            (Some(w), None) => w.rx.try_recv(),
            (None, _) => Err(TryRecvError::Empty),
        };
        match polled {
            Ok(resp) => {
                inference.push(resp.inference_ms);
                let (chunk, film) = match resp.result {
                    Ok(r) if !r.0.actions.is_empty() => r,
                    Ok(_) => break ("the policy returned an empty action chunk".into(), true),
                    Err(e) => {
                        let why = format!("inference failed: {e:#}");
                        safety_event(log, now, steps, "stop", &why);
                        break (why, true);
                    }
                };
                let rec = ChunkRecord {
                    chunk: resp.chunk,
                    step: steps,
                    normalized: chunk
                        .normalized
                        .iter()
                        .map(|r| r.iter().map(|&v| v as f64).collect())
                        .collect(),
                    actions: chunk
                        .actions
                        .iter()
                        .map(|r| r.iter().map(|&v| v as f64).collect())
                        .collect(),
                    inference_ms: resp.inference_ms,
                };
                log.send(move |l| l.chunk(now, &rec));
                if let Some(f) = film {
                    let towers = f
                        .iter()
                        .map(|t| {
                            t.iter()
                                .map(|n| FilmNorm {
                                    block: n.block as u32,
                                    gamma_l2: n.gamma_l2,
                                    beta_l2: n.beta_l2,
                                })
                                .collect()
                        })
                        .collect();
                    let rec = FilmRecord {
                        chunk: resp.chunk,
                        towers,
                    };
                    log.send(move |l| l.film(now, &rec));
                }
                if let Delivery::Discarded(why) =
                    schedule.deliver(resp.chunk, chunk.actions, resp.inference_ms)
                {
                    safety_event(log, now, steps, "discard", &why);
                }
            }
            Err(TryRecvError::Empty) => {}
            Err(TryRecvError::Disconnected) => break ("inference worker exited".to_string(), true),
        }
        // Start the next inference early enough to arrive when the current chunk runs out.
        schedule.switch_if_done();
        if let (Some(worker), true) = (worker, schedule.wants_request()) {
            if let (Some(c), true) = (&cam, newest_age_ms.is_finite()) {
                let mut images = vec![crate::preprocess::camera_image(
                    &c.rgb,
                    cfg.img_size,
                    cfg.center_crop,
                )?];
                if cfg.num_images > 1 {
                    if let Some(w) = &wr {
                        images.push(crate::preprocess::camera_image(
                            &w.rgb,
                            cfg.img_size,
                            cfg.center_crop,
                        )?);
                    }
                }
                let tactile_in = match (&tac, &cfg.tactile_encoder, tactile.as_ref()) {
                    (Some((cur, prev)), Some(enc), Some(t)) => Some(cfg.touch.encoder_input(
                        enc,
                        steps,
                        &cur.rgb,
                        &prev.rgb,
                        t.background(),
                    )?),
                    _ => None,
                };
                let inputs = StepInputs {
                    images,
                    tactile: tactile_in,
                    proprio: (cfg.proprio_dim > 0).then(|| state.proprio(cfg.proprio_dim)),
                    prompt_ids: cfg.prompt_ids.clone(),
                };
                let chunk = schedule.requested();
                if worker.tx.send(Request { chunk, inputs }).is_err() {
                    break ("inference worker exited".to_string(), true);
                }
                if let Some(ib) = inbox.as_mut() {
                    ib.sent(now);
                }
            }
        }

        // Act. After a missed deadline the actions due at the missed ticks were planned for
        // times already past: they are dropped, and this step holds rather than drive the arm
        // on a plan that is late; the chunk's next action runs at the next tick.
        let next = if missed_ticks > 0 {
            for _ in 0..missed_ticks {
                let _ = schedule.next_action();
            }
            Err(format!(
                "missed deadline: the step started {missed_ticks} tick(s) late"
            ))
        } else {
            schedule
                .next_action()
                .map_err(|idle| idle.reason().to_string())
        };
        let (action, verdict) = match next {
            Ok(a) => {
                let (target, gripper) = action_target(cfg.action_space, &state, &a.action);
                let verdict = guard.check(&state, &target, newest_age_ms);
                (Some((a, gripper)), verdict)
            }
            Err(why) => (None, guard.hold(&state, why)),
        };
        let gripper = match &action {
            Some((_, g)) => *g,
            None if state.gripper_closed => 1.0,
            None => 0.0,
        };
        let held = !matches!(verdict, Verdict::Execute { .. });
        let result = match &verdict {
            Verdict::Execute { target, clamped } => {
                if let Some(why) = clamped {
                    clamps += 1;
                    safety_event(log, now, steps, "clamp", why);
                }
                robot.0.command(target, gripper)
            }
            Verdict::Hold(why) => {
                holds += 1;
                safety_event(log, now, steps, "hold", why);
                robot.0.hold()
            }
            Verdict::Stop(why) => {
                safety_event(log, now, steps, "stop", why);
                break (why.clone(), true);
            }
        };
        let cmd_target = match &verdict {
            Verdict::Execute { target, .. } => *target,
            _ => state.o_t_ee,
        };
        let rec = ActionRecord {
            step: steps,
            chunk: action.as_ref().map_or(u64::MAX, |(a, _)| a.chunk),
            index_in_chunk: action.as_ref().map_or(0, |(a, _)| a.index as u32),
            action: action.as_ref().map_or_else(Vec::new, |(a, _)| {
                a.action.iter().map(|&v| v as f64).collect()
            }),
            target_pose: cmd_target,
            gripper,
            held,
        };
        log.send(move |l| l.action(now, &rec));
        if let Err(e) = result {
            break (format!("robot error: {e:#}"), true);
        }
        // In lockstep the command itself advances the clock a period: the wall time is the
        // step's cost.
        let lat = match lockstep {
            Some(_) => step_wall.elapsed().as_secs_f64() * 1e3,
            None => (clock() - now) as f64 / 1e6,
        };
        latencies.push(lat);
        let rec = TimingRecord {
            step: steps,
            period_ms: periods.last().copied().unwrap_or(0.0),
            obs_to_cmd_ms: lat,
            inference_ms: None,
            missed_ticks,
        };
        log.send(move |l| l.timing(now, &rec));
        steps += 1;
    };
    let _ = robot.0.stop();
    drop(robot);
    Ok(RunSummary {
        steps,
        chunks: schedule.chunks_started(),
        seconds: t0.elapsed().as_secs_f64(),
        stop_reason,
        fault,
        period_ms: percentiles(&periods),
        obs_to_cmd_ms: percentiles(&latencies),
        inference_ms: percentiles(&inference),
        holds,
        clamps,
        missed_deadlines: missed,
    })
}
