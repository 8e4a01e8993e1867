//! Damaged and hostile episode logs: `read_episode`, `read_log_images`, `relabel` and every
//! subcommand that reads a log (`eval`, `label`, `replay`, `export`, `dataset`) must never
//! panic, hang or allocate from a length field, must report each bad file by name, and must keep every message of every chunk the damage did not touch.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use tacfilm::log::{
    decode_logged_image, read_episode, read_log_images, relabel, ActionRecord, EpisodeLog,
    EpisodeMeta, ImageBytes, Label, ObservationRecord, TimingRecord,
};

mod damaged_chunks;
use damaged_chunks::{chunk_messages, chunk_recs};
mod mcap_bytes;
use mcap_bytes::*;

// ---------------------------------------------------------------------------------------------
// Per-thread allocation accounting: the largest single request and the peak of live bytes.

struct Counting;

thread_local! {
    static BIGGEST: Cell<usize> = const { Cell::new(0) };
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

fn note_alloc(n: usize) {
    let _ = BIGGEST.try_with(|b| b.set(b.get().max(n)));
    let _ = LIVE.try_with(|l| {
        let v = l.get().saturating_add(n as isize);
        l.set(v);
        let _ = PEAK.try_with(|p| p.set(p.get().max(v)));
    });
}

fn note_free(n: usize) {
    let _ = LIVE.try_with(|l| l.set(l.get().saturating_sub(n as isize)));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_alloc(layout.size());
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_alloc(layout.size());
        System.alloc_zeroed(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note_free(layout.size());
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_free(layout.size());
        note_alloc(new_size);
        System.realloc(ptr, layout, new_size)
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Runs `f` and returns (its result, the largest single allocation, the peak of live bytes
/// above the start) on this thread.
fn measured<T>(f: impl FnOnce() -> T) -> (T, usize, usize) {
    BIGGEST.with(|b| b.set(0));
    let start = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(start));
    let r = f();
    let biggest = BIGGEST.with(|b| b.get());
    let peak = PEAK.with(|p| p.get()) - start;
    (r, biggest, peak.max(0) as usize)
}

// ---------------------------------------------------------------------------------------------
// Helpers.

struct TempDir(PathBuf);
impl TempDir {
    fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("tacfilm-hostile-{name}-{}", std::process::id()));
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

const T0: u64 = 1_700_000_000_000_000_000;
/// 4 Hz: the writer closes a chunk every second of log time, so a chunk holds about 4 steps.
const STEP_NS: u64 = 250_000_000;

fn meta(method: &str) -> EpisodeMeta {
    EpisodeMeta {
        task: "peg".into(),
        method: method.into(),
        hz: 4.0,
        started_unix_ns: T0,
        ..Default::default()
    }
}

fn obs(step: u64) -> ObservationRecord {
    ObservationRecord {
        step,
        q: [0.1 * step as f64; 7],
        dq: [0.0; 7],
        ee_pose: [0.0; 16],
        wrench: [1.0, 2.0, step as f64, 0.0, 0.0, 0.0],
        gripper_width: 0.02,
        gripper_closed: true,
    }
}

/// Writes `steps` steps (7 messages each) and, when `finish`, a label and the footer. Without
/// `finish` the file is what a `kill -9` after the last step leaves. Returns the file's bytes.
fn write_log(path: &Path, method: &str, steps: u64, finish: bool) -> Vec<u8> {
    let mut log = EpisodeLog::create(path, &meta(method)).unwrap();
    for step in 0..steps {
        let t = T0 + step * STEP_NS;
        log.observation(t, &obs(step)).unwrap();
        log.action(
            t,
            &ActionRecord {
                step,
                chunk: step / 8,
                index_in_chunk: (step % 8) as u32,
                action: vec![0.0; 7],
                target_pose: [0.0; 16],
                gripper: 1.0,
                held: false,
            },
        )
        .unwrap();
        log.timing(
            t,
            &TimingRecord {
                step,
                period_ms: 250.0,
                obs_to_cmd_ms: 2.0,
                inference_ms: None,
                missed_ticks: 0,
            },
        )
        .unwrap();
        log.image("/digit", t, "digit", "png", &[0x89, b'P', step as u8])
            .unwrap();
    }
    if finish {
        log.label(
            T0 + steps * STEP_NS,
            &Label {
                success: true,
                direct: false,
                note: String::new(),
            },
        )
        .unwrap();
        log.finish().unwrap();
    } else {
        log.flush().unwrap();
        let at_kill = std::fs::read(path).unwrap();
        log.finish().unwrap();
        std::fs::write(path, &at_kill).unwrap();
    }
    std::fs::read(path).unwrap()
}

/// A top-level record of an undamaged file: its byte range and, for chunks, how many messages
/// it holds.
struct Rec {
    op: u8,
    start: usize,
    end: usize,
    messages: usize,
}

/// The records of an undamaged file (complete or cut after a whole record), read with the
/// `mcap` crate's own parsers.
fn records(buf: &[u8]) -> Vec<Rec> {
    let mut out = Vec::new();
    let mut pos = mcap::MAGIC.len();
    while pos + 9 <= buf.len() {
        let op = buf[pos];
        let len = u64::from_le_bytes(buf[pos + 1..pos + 9].try_into().unwrap()) as usize;
        let end = pos + 9 + len;
        if end > buf.len() {
            break;
        }
        let mut messages = 0;
        if op == 0x06 {
            let mcap::records::Record::Chunk { header, data } =
                mcap::parse_record(op, &buf[pos + 9..end]).unwrap()
            else {
                unreachable!()
            };
            messages = mcap::read::ChunkReader::new(header, &data)
                .unwrap()
                .map(|r| r.unwrap())
                .filter(|r| matches!(r, mcap::records::Record::Message { .. }))
                .count();
        }
        out.push(Rec {
            op,
            start: pos,
            end,
            messages,
        });
        if op == 0x02 {
            break;
        }
        pos = end;
    }
    out
}

/// Messages of the chunks that do not overlap `damage` (a byte range of the original file).
fn undamaged_messages(recs: &[Rec], damage: std::ops::Range<usize>) -> usize {
    recs.iter()
        .filter(|r| r.op == 0x06 && (r.end <= damage.start || r.start >= damage.end))
        .map(|r| r.messages)
        .sum()
}

/// Every message of a file, read strictly by the `mcap` crate (which fails on any damage), and
/// once more through the summary-aware stream that other tools use.
fn strict_message_count(buf: &[u8]) -> usize {
    let n = mcap::read::ChunkFlattener::new(buf)
        .unwrap()
        .map(|r| r.expect("the rewritten log reads without error"))
        .filter(|r| matches!(r, mcap::records::Record::Message { .. }))
        .count();
    let mut m = 0;
    for msg in mcap::MessageStream::new(buf).unwrap() {
        msg.expect("every message has its channel");
        m += 1;
    }
    assert_eq!(n, m);
    n
}

/// Runs `f` on another thread; panics if it takes longer than `secs` (a hang).
fn within<T: Send + 'static>(secs: u64, what: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)));
    });
    match rx.recv_timeout(Duration::from_secs(secs)) {
        Ok(Ok(v)) => v,
        Ok(Err(p)) => std::panic::resume_unwind(p),
        Err(_) => panic!("{what}: still running after {secs} s"),
    }
}

/// Runs the binary with a 4 GiB address-space limit and a wall-clock limit.
fn tacfilm(args: &[&str], secs: u64) -> std::process::Output {
    let mut child = Command::new("sh")
        .arg("-c")
        .arg("ulimit -v 4194304; exec \"$@\"")
        .arg("sh")
        .arg(env!("CARGO_BIN_EXE_tacfilm"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if t.elapsed() > Duration::from_secs(secs) {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!(
                "tacfilm {args:?} still running after {secs} s; stderr:\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn assert_no_crash(out: &std::process::Output, what: &str) {
    use std::os::unix::process::ExitStatusExt;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.signal().is_none(),
        "{what}: killed by signal {:?}; stderr:\n{stderr}",
        out.status.signal()
    );
    assert!(!stderr.contains("panicked"), "{what}: panicked:\n{stderr}");
}

// ---------------------------------------------------------------------------------------------
// Corrupt length fields.

/// Every hand-built hostile file reads as an error naming it or as a partial episode, never a
/// panic or an abort, and no length field makes the reader allocate more than the file size
/// plus a small constant. Relabelling either refuses (leaving the file as it was) or writes a
/// log the `mcap` crate reads without error.
#[test]
fn hostile_length_fields_are_errors_not_panics_or_huge_allocations() {
    let dir = TempDir::new("lengths");
    for (name, bytes) in crafted_good() {
        let p = dir.0.join(name);
        std::fs::write(&p, &bytes).unwrap();
        let ep = read_episode(&p).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert_eq!(ep.observations.len(), 1, "{name}");
        assert_eq!(ep.observations[0].1, obs(0), "{name}");
    }
    for (name, bytes) in crafted_hostile() {
        let p = dir.0.join(name);
        std::fs::write(&p, &bytes).unwrap();
        let (r, biggest, peak) = measured(|| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read_episode(&p)))
        });
        let r = r.unwrap_or_else(|_| panic!("{name}: read_episode panicked"));
        if let Err(e) = &r {
            assert!(
                format!("{e:#}").contains(name),
                "{name}: error {e:#} does not name the file"
            );
        }
        let limit = bytes.len() + (4 << 20);
        assert!(
            biggest <= limit,
            "{name}: one allocation of {biggest} bytes"
        );
        assert!(peak <= 2 * limit, "{name}: {peak} bytes live at once");

        let (r, biggest, _) = measured(|| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                relabel(&p, &Label::default())
            }))
        });
        let r = r.unwrap_or_else(|_| panic!("{name}: relabel panicked"));
        assert!(
            biggest <= limit + (8 << 20),
            "{name}: relabel allocated {biggest} bytes"
        );
        match r {
            Ok(()) => {
                let after = std::fs::read(&p).unwrap();
                strict_message_count(&after);
                let ep = read_episode(&p).unwrap();
                assert!(ep.complete, "{name}: relabelled log is not complete");
                assert_eq!(ep.label, Some(Label::default()), "{name}");
            }
            Err(e) => {
                assert!(format!("{e:#}").contains(name), "{name}: {e:#}");
                assert_eq!(
                    std::fs::read(&p).unwrap(),
                    bytes,
                    "{name}: changed on error"
                );
            }
        }
    }
}

/// `tacfilm eval DIR` over a good log, every hostile file, a FIFO, `/dev/zero`, an empty file
/// and a directory named `*.mcap`: it finishes, names each bad file on stderr, exits 1 and still
/// reports the good log. `tacfilm label` on each bad file neither crashes nor hangs, and leaves
/// the file as it was when it refuses.
#[test]
fn eval_and_label_report_each_hostile_file_and_go_on() {
    let dir = TempDir::new("cli");
    write_log(&dir.0.join("good.mcap"), "good", 8, true);
    let mut bad: Vec<PathBuf> = Vec::new();
    for (name, bytes) in crafted_hostile() {
        let p = dir.0.join(name);
        std::fs::write(&p, &bytes).unwrap();
        bad.push(p);
    }
    let fifo = dir.0.join("fifo.mcap");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
    bad.push(fifo);
    let zero = dir.0.join("zero.mcap");
    std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
    bad.push(zero);
    std::fs::create_dir(dir.0.join("dir.mcap")).unwrap();

    let out = tacfilm(&["eval", "--json", dir.0.to_str().unwrap()], 120);
    assert_no_crash(&out, "eval");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr:\n{stderr}");
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    let good = rows["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["method"] == "good")
        .expect("the good log is in the table");
    assert_eq!(good["episodes"], 1);
    for p in &bad {
        assert!(
            stderr.contains(p.to_str().unwrap()),
            "{} not named on stderr:\n{stderr}",
            p.display()
        );
    }

    for p in bad.iter().chain([&dir.0.join("dir.mcap")]) {
        let before = std::fs::symlink_metadata(p)
            .unwrap()
            .file_type()
            .is_file()
            .then(|| std::fs::read(p).unwrap());
        let out = tacfilm(&["label", p.to_str().unwrap(), "--fail"], 60);
        assert_no_crash(&out, &format!("label {}", p.display()));
        let stderr = String::from_utf8_lossy(&out.stderr);
        if out.status.success() {
            let after = std::fs::read(p).unwrap();
            strict_message_count(&after);
        } else {
            assert!(stderr.contains(p.to_str().unwrap()), "{stderr}");
            if let Some(before) = before {
                assert_eq!(std::fs::read(p).unwrap(), before, "{} changed", p.display());
            }
        }
    }
}

/// A FIFO, a character device and a directory are refused at once rather than read.
#[test]
fn non_regular_files_are_refused() {
    let dir = TempDir::new("nonregular");
    let fifo = dir.0.join("fifo.mcap");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
    let sub = dir.0.join("dir.mcap");
    std::fs::create_dir(&sub).unwrap();
    for p in [fifo, sub] {
        let q = p.clone();
        let e = within(20, &p.display().to_string(), move || read_episode(&q))
            .expect_err("a non-regular file reads as an error");
        assert!(format!("{e:#}").contains(p.to_str().unwrap()), "{e:#}");
        let q = p.clone();
        assert!(within(20, "relabel", move || relabel(&q, &Label::default())).is_err());
    }
}

// ---------------------------------------------------------------------------------------------
// Symlink loops.

/// A self-link and a two-link loop under the directory: `tacfilm eval` finishes and counts the
/// one log once, also when it is named twice on the command line.
#[test]
fn eval_counts_each_log_once_through_symlink_loops() {
    let dir = TempDir::new("loops");
    write_log(&dir.0.join("ep.mcap"), "once", 4, true);
    std::os::unix::fs::symlink(".", dir.0.join("self")).unwrap();
    std::fs::create_dir(dir.0.join("a")).unwrap();
    std::fs::create_dir(dir.0.join("b")).unwrap();
    std::os::unix::fs::symlink("../b", dir.0.join("a/to_b")).unwrap();
    std::os::unix::fs::symlink("../a", dir.0.join("b/to_a")).unwrap();
    std::os::unix::fs::symlink("../ep.mcap", dir.0.join("a/link.mcap")).unwrap();
    let d = dir.0.to_str().unwrap().to_string();
    let ep = dir.0.join("ep.mcap").to_str().unwrap().to_string();
    for args in [
        vec!["eval", "--json", &d],
        vec!["eval", "--json", &d, &ep, &d],
    ] {
        let out = tacfilm(&args, 60);
        assert_no_crash(&out, "eval");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(0), "{stderr}");
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let rows = report["rows"].as_array().unwrap();
        assert_eq!(rows.len(), 1, "{rows:?}");
        assert_eq!(rows[0]["episodes"], 1, "{args:?}: {rows:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// One bounded read path: the image readers (replay, export, dataset) share the episode
// reader's scan.

/// Every hand-built hostile file read for its images: an error naming the file or a partial
/// result, never a panic, within the same allocation bounds as `read_episode`.
#[test]
fn image_reads_share_the_bounded_scan() {
    let dir = TempDir::new("images");
    for (name, bytes) in crafted_hostile() {
        let p = dir.0.join(name);
        std::fs::write(&p, &bytes).unwrap();
        let (r, biggest, peak) = measured(|| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                read_log_images(&p, None, ImageBytes::Keep)
            }))
        });
        let r = r.unwrap_or_else(|_| panic!("{name}: read_log_images panicked"));
        if let Err(e) = &r {
            assert!(format!("{e:#}").contains(name), "{name}: {e:#}");
        }
        let limit = bytes.len() + (4 << 20);
        assert!(
            biggest <= limit,
            "{name}: one allocation of {biggest} bytes"
        );
        assert!(peak <= 2 * limit, "{name}: {peak} bytes live at once");
    }
    // A FIFO is refused by kind, at once.
    let fifo = dir.0.join("fifo.mcap");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
    let q = fifo.clone();
    let e = within(20, "fifo", move || {
        read_log_images(&q, None, ImageBytes::Drop)
    })
    .expect_err("a FIFO is refused");
    assert!(format!("{e:#}").contains("not a regular file"), "{e:#}");

    // A flipped byte in a chunk: the images of every other chunk, the same count per topic as
    // the episode reader finds, and the same damage report.
    let path = dir.0.join("flip.mcap");
    let full = write_log(&path, "m", 40, true);
    let recs = records(&full);
    let victim = chunk_recs(&recs)[1];
    let mut bad = full.clone();
    bad[(victim.start + victim.end) / 2] ^= 0x10;
    std::fs::write(&path, &bad).unwrap();
    let ep = read_episode(&path).unwrap();
    let images = read_log_images(&path, None, ImageBytes::Keep).unwrap();
    let lost = chunk_messages(&full, victim)
        .iter()
        .filter(|(t, _)| t == "/digit")
        .count();
    assert!(lost > 0);
    assert_eq!(images.on("/digit").len(), 40 - lost);
    assert_eq!(ep.images.get("/digit"), Some(&images.on("/digit").len()));
    assert_eq!(images.report.damaged_chunks, ep.report.damaged_chunks);
    assert!(images.report.damaged());
    // The bytes are the ones written, in log order.
    let digit = images.on("/digit");
    assert!(digit.windows(2).all(|w| w[0].t_ns < w[1].t_ns));
    for im in digit {
        let step = (im.t_ns - T0) / STEP_NS;
        assert_eq!(im.bytes, [0x89, b'P', step as u8], "step {step}");
        assert_eq!(im.format, "png");
    }
    // A message that claims to be an image but is not is an error inside a CRC-checked chunk
    // (the writer wrote something else) and names the file and the topic.
    let mut r = schema_record(1, b"foxglove.CompressedImage");
    r.extend(channel_record(1, 1, b"/camera/third_person"));
    r.extend(message_record(
        1,
        T0,
        b"{\"format\":\"png\",\"data\":\"***\"}",
    ));
    let p = dir.0.join("not_base64.mcap");
    std::fs::write(&p, file(&[chunk("zstd", &r, None)])).unwrap();
    let e = read_log_images(&p, None, ImageBytes::Keep).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("not_base64.mcap") && msg.contains("/camera/third_person"),
        "{msg}"
    );
    // A PNG header claiming a 100000 × 100000 image is refused before its pixels exist.
    let mut png = Vec::new();
    image::RgbImage::new(4, 4)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    let (r, biggest, _) = measured(|| decode_logged_image(&png, "huge.png"));
    let e = r.unwrap_err();
    assert!(format!("{e:#}").contains("huge.png"), "{e:#}");
    assert!(biggest < 64 << 20, "{biggest} bytes allocated");
}

/// A recorded session's log, damaged (a flipped byte in a chunk, a cut tail) or replaced by
/// each hostile file: `replay`, `export --format lerobot` and `dataset info|check` neither
/// crash nor hang, and when they refuse, they name the file; `replay` and `export` in one
/// `error:` line, the last, after nothing but warnings.
#[test]
fn replay_export_and_dataset_refuse_damaged_logs_cleanly() {
    let dir = TempDir::new("subcommands");
    let logs = dir.0.join("logs");
    let out = tacfilm(
        &[
            "record",
            "--teleop",
            "scripted",
            "--episodes",
            "1",
            "--task",
            "peg",
            "--max-seconds",
            "1",
            "--label",
            "y",
            "--out",
            logs.to_str().unwrap(),
        ],
        120,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let log = std::fs::read_dir(&logs)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "mcap"))
        .expect("record wrote a log");
    let full = std::fs::read(&log).unwrap();
    let recs = records(&full);
    let chunks = chunk_recs(&recs);
    assert!(chunks.len() >= 2, "{} chunks", chunks.len());
    let mut cases: Vec<(String, Vec<u8>)> = Vec::new();
    let mut flipped = full.clone();
    flipped[(chunks[1].start + chunks[1].end) / 2] ^= 0x10;
    cases.push(("flipped.mcap".into(), flipped));
    cases.push(("cut.mcap".into(), full[..chunks[1].end - 7].to_vec()));
    for (name, bytes) in crafted_hostile() {
        cases.push((name.to_string(), bytes));
    }
    let bad = dir.0.join("bad");
    std::fs::create_dir(&bad).unwrap();
    for (i, (name, bytes)) in cases.iter().enumerate() {
        let p = bad.join(name);
        std::fs::write(&p, bytes).unwrap();
        let ps = p.to_str().unwrap();
        let ds = dir.0.join(format!("ds-{i}"));
        let runs: [Vec<&str>; 4] = [
            vec![
                "replay",
                ps,
                "--random-weights",
                "tiny-tacfilm",
                "--device",
                "cpu",
            ],
            vec![
                "export",
                ps,
                "--format",
                "lerobot",
                "--out",
                ds.to_str().unwrap(),
            ],
            vec!["dataset", "info", ps],
            vec!["dataset", "check", ps],
        ];
        for args in runs {
            let out = tacfilm(&args, 120);
            let what = format!("{name}: tacfilm {}", args[..2].join(" "));
            assert_no_crash(&out, &what);
            // Refusals name the file: on stderr, or in `dataset check`'s report on stdout.
            let said = format!(
                "{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
            if !out.status.success() {
                assert!(said.contains(name.as_str()), "{what}: {said}");
                if args[0] == "dataset" {
                    continue; // `dataset check` reports its problems on stdout (exit status 1)
                }
                // One error line, last, naming the file; whatever came before it is a warning.
                let stderr = String::from_utf8_lossy(&out.stderr);
                let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
                let errors = lines.iter().filter(|l| l.starts_with("error:")).count();
                assert!(
                    errors == 1
                        && lines
                            .last()
                            .is_some_and(|l| l.starts_with("error:") && l.contains(name.as_str()))
                        && lines
                            .iter()
                            .all(|l| l.starts_with("error:") || l.starts_with("warning:")),
                    "{what}: not one error line:\n{stderr}"
                );
            }
        }
        std::fs::remove_file(&p).unwrap();
    }
}

/// Frames are checked against the memory budget from their headers before any is decoded: a
/// log of 40 camera frames of 640×480 (37 MB decoded from a few KB of PNG) is refused under a
/// 4 MiB budget by `export`, naming the log and the topic; under no budget it exports.
#[test]
fn decoding_a_logs_frames_is_checked_against_the_memory_budget() {
    let dir = std::env::temp_dir().join(format!("tacfilm-frames-budget-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("logs")).unwrap();
    let path = dir.join("logs/episode_000.mcap");
    let mut png = Vec::new();
    image::RgbImage::from_pixel(640, 480, image::Rgb([90, 120, 150]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let mut log = EpisodeLog::create(&path, &meta("vision")).unwrap();
    for step in 0..40 {
        let t = T0 + step * STEP_NS;
        log.image(
            "/camera/third_person",
            t,
            "camera/third_person",
            "png",
            &png,
        )
        .unwrap();
        log.observation(t, &obs(step)).unwrap();
        log.action(
            t,
            &ActionRecord {
                step,
                chunk: 0,
                index_in_chunk: 0,
                action: vec![0.0; 7],
                target_pose: [0.0; 16],
                gripper: 1.0,
                held: false,
            },
        )
        .unwrap();
    }
    log.finish().unwrap();
    let export = |budget: &str, out: &str| {
        Command::new(env!("CARGO_BIN_EXE_tacfilm"))
            .env("TACFILM_MEMORY_BUDGET", budget)
            .args(["export", dir.join("logs").to_str().unwrap()])
            .args(["--format", "lerobot", "--out"])
            .arg(dir.join(out))
            .output()
            .unwrap()
    };
    let o = export("4M", "small");
    let e = String::from_utf8_lossy(&o.stderr);
    assert_no_crash(&o, "export under a 4 MiB budget");
    assert!(!o.status.success(), "{e}");
    assert!(
        e.contains(
            "episode_000.mcap: decoding the 40 images on /camera/third_person would take 35 MiB"
        ) && e.contains("the memory budget is 4.0 MiB"),
        "{e}"
    );
    let o = export("unlimited", "big");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let _ = std::fs::remove_dir_all(&dir);
}
