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
// Hand-built MCAP pieces.

fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

fn xxh32(data: &[u8], seed: u32) -> u32 {
    const P1: u32 = 2_654_435_761;
    const P2: u32 = 2_246_822_519;
    const P3: u32 = 3_266_489_917;
    const P4: u32 = 668_265_263;
    const P5: u32 = 374_761_393;
    let rd = |i: usize| u32::from_le_bytes(data[i..i + 4].try_into().unwrap());
    let n = data.len();
    let mut i = 0;
    let mut h = if n >= 16 {
        let mut v = [
            seed.wrapping_add(P1).wrapping_add(P2),
            seed.wrapping_add(P2),
            seed,
            seed.wrapping_sub(P1),
        ];
        while i + 16 <= n {
            for x in v.iter_mut() {
                *x = x
                    .wrapping_add(rd(i).wrapping_mul(P2))
                    .rotate_left(13)
                    .wrapping_mul(P1);
                i += 4;
            }
        }
        v[0].rotate_left(1)
            .wrapping_add(v[1].rotate_left(7))
            .wrapping_add(v[2].rotate_left(12))
            .wrapping_add(v[3].rotate_left(18))
    } else {
        seed.wrapping_add(P5)
    };
    h = h.wrapping_add(n as u32);
    while i + 4 <= n {
        h = h
            .wrapping_add(rd(i).wrapping_mul(P3))
            .rotate_left(17)
            .wrapping_mul(P4);
        i += 4;
    }
    while i < n {
        h = h
            .wrapping_add((data[i] as u32).wrapping_mul(P5))
            .rotate_left(11)
            .wrapping_mul(P1);
        i += 1;
    }
    h ^= h >> 15;
    h = h.wrapping_mul(P2);
    h ^= h >> 13;
    h = h.wrapping_mul(P3);
    h ^= h >> 16;
    h
}

/// A zstd frame holding `data` as one raw (stored) block.
fn zstd_stored(data: &[u8]) -> Vec<u8> {
    assert!(data.len() < 256 + 65536);
    let mut f = vec![0x28, 0xB5, 0x2F, 0xFD];
    if data.len() < 256 {
        f.push(0x20); // single segment, 1-byte content size
        f.push(data.len() as u8);
    } else {
        f.push(0x60); // single segment, 2-byte content size (minus 256)
        f.extend_from_slice(&((data.len() - 256) as u16).to_le_bytes());
    }
    let block = ((data.len() as u32) << 3) | 1; // raw, last block
    f.extend_from_slice(&block.to_le_bytes()[..3]);
    f.extend_from_slice(data);
    f
}

/// An lz4 frame holding `data` as one uncompressed block.
fn lz4_stored(data: &[u8]) -> Vec<u8> {
    let mut f = vec![0x04, 0x22, 0x4D, 0x18];
    let (flg, bd) = (0x60u8, 0x40u8); // version 1, independent blocks; 64 KiB blocks
    f.extend_from_slice(&[flg, bd, (xxh32(&[flg, bd], 0) >> 8) as u8]);
    f.extend_from_slice(&(data.len() as u32 | 0x8000_0000).to_le_bytes());
    f.extend_from_slice(data);
    f.extend_from_slice(&0u32.to_le_bytes());
    f
}

fn record(op: u8, body: &[u8]) -> Vec<u8> {
    let mut r = vec![op];
    r.extend_from_slice(&(body.len() as u64).to_le_bytes());
    r.extend_from_slice(body);
    r
}

fn string(s: &[u8]) -> Vec<u8> {
    let mut v = (s.len() as u32).to_le_bytes().to_vec();
    v.extend_from_slice(s);
    v
}

fn header_record() -> Vec<u8> {
    let mut b = string(b"");
    b.extend(string(b"hostile"));
    record(0x01, &b)
}

fn schema_record(id: u16, name: &[u8]) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    b.extend(string(name));
    b.extend(string(b"jsonschema"));
    b.extend(string(b"{}"));
    record(0x03, &b)
}

fn channel_record(id: u16, schema: u16, topic: &[u8]) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    b.extend_from_slice(&schema.to_le_bytes());
    b.extend(string(topic));
    b.extend(string(b"json"));
    b.extend_from_slice(&0u32.to_le_bytes()); // empty metadata map
    record(0x04, &b)
}

fn message_record(channel: u16, t: u64, data: &[u8]) -> Vec<u8> {
    let mut b = channel.to_le_bytes().to_vec();
    b.extend_from_slice(&0u32.to_le_bytes());
    b.extend_from_slice(&t.to_le_bytes());
    b.extend_from_slice(&t.to_le_bytes());
    b.extend_from_slice(data);
    record(0x05, &b)
}

/// Schema, channel and one `/observation` message: what a chunk of a real log holds.
fn good_records() -> Vec<u8> {
    let mut r = schema_record(1, b"tacfilm.Observation");
    r.extend(channel_record(1, 1, b"/observation"));
    r.extend(message_record(1, T0, &serde_json::to_vec(&obs(0)).unwrap()));
    r
}

/// A chunk record over `records`; `uncompressed` overrides the declared uncompressed size.
fn chunk(compression: &str, records: &[u8], uncompressed: Option<u64>) -> Vec<u8> {
    let data = match compression {
        "" => records.to_vec(),
        "zstd" => zstd_stored(records),
        "lz4" => lz4_stored(records),
        _ => unreachable!(),
    };
    let mut b = T0.to_le_bytes().to_vec();
    b.extend_from_slice(&T0.to_le_bytes());
    b.extend_from_slice(&uncompressed.unwrap_or(records.len() as u64).to_le_bytes());
    b.extend_from_slice(&crc32(records).to_le_bytes());
    b.extend(string(compression.as_bytes()));
    b.extend_from_slice(&(data.len() as u64).to_le_bytes());
    b.extend(data);
    record(0x06, &b)
}

fn file(parts: &[Vec<u8>]) -> Vec<u8> {
    let mut f = mcap::MAGIC.to_vec();
    f.extend(header_record());
    for p in parts {
        f.extend_from_slice(p);
    }
    f
}

/// A record header claiming `len` bytes, followed by a little data.
fn claim(op: u8, len: u64) -> Vec<u8> {
    let mut r = vec![op];
    r.extend_from_slice(&len.to_le_bytes());
    r.extend_from_slice(&[0x5a; 40]);
    r
}

/// Files that read back as one observation: they check the hand-built chunks are valid, so
/// that the hostile variants below test what they say.
fn crafted_good() -> Vec<(&'static str, Vec<u8>)> {
    vec![
        ("plain_ok.mcap", file(&[chunk("", &good_records(), None)])),
        (
            "zstd_ok.mcap",
            file(&[chunk("zstd", &good_records(), None)]),
        ),
        ("lz4_ok.mcap", file(&[chunk("lz4", &good_records(), None)])),
    ]
}

/// Hand-built files with absurd length fields.
fn crafted_hostile() -> Vec<(&'static str, Vec<u8>)> {
    let huge_inner = |op: u8| {
        let mut r = schema_record(1, b"tacfilm.Observation");
        r.extend(channel_record(1, 1, b"/observation"));
        r.push(op);
        r.extend_from_slice(&7_000_000_000_000_000_000u64.to_le_bytes());
        r.extend_from_slice(&[0x11; 16]);
        r
    };
    let mut huge_string = 1u16.to_le_bytes().to_vec();
    huge_string.extend_from_slice(&u32::MAX.to_le_bytes());
    huge_string.extend_from_slice(b"tacfilm");
    let mut huge_map = string(b"episode");
    huge_map.extend_from_slice(&u32::MAX.to_le_bytes());
    huge_map.extend_from_slice(&[7; 12]);
    // An attachment whose body stops right after its data length: no room for the CRC.
    let mut short_attachment = 0u64.to_le_bytes().to_vec();
    short_attachment.extend_from_slice(&0u64.to_le_bytes());
    short_attachment.extend(string(b"a"));
    short_attachment.extend(string(b"b"));
    short_attachment.extend_from_slice(&0u64.to_le_bytes());
    let mut huge_attachment = 0u64.to_le_bytes().to_vec();
    huge_attachment.extend_from_slice(&0u64.to_le_bytes());
    huge_attachment.extend(string(b"a"));
    huge_attachment.extend(string(b"b"));
    huge_attachment.extend_from_slice(&u64::MAX.to_le_bytes());
    huge_attachment.extend_from_slice(&[0; 8]);
    let mut garbage = mcap::MAGIC.to_vec();
    let mut x = 0x2545_F491_4F6C_DD1Du64;
    for _ in 0..4096 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        garbage.push(x as u8);
    }
    vec![
        ("huge_chunk_len.mcap", file(&[claim(0x06, u64::MAX - 8)])),
        (
            "huge_record_len.mcap",
            file(&[claim(0x0C, 0x7fff_ffff_ffff_fff0)]),
        ),
        ("huge_max_len.mcap", file(&[claim(0x03, u64::MAX)])),
        (
            "huge_uncompressed_zstd.mcap",
            file(&[chunk(
                "zstd",
                &good_records(),
                Some(7_000_000_000_000_000_000),
            )]),
        ),
        (
            "huge_uncompressed_lz4.mcap",
            file(&[chunk("lz4", &good_records(), Some(u64::MAX))]),
        ),
        (
            "huge_uncompressed_plain.mcap",
            file(&[chunk("", &good_records(), Some(1 << 62))]),
        ),
        (
            "huge_inner_zstd.mcap",
            file(&[chunk("zstd", &huge_inner(0x05), None)]),
        ),
        (
            "huge_inner_lz4.mcap",
            file(&[chunk("lz4", &huge_inner(0x05), None)]),
        ),
        (
            "huge_inner_plain.mcap",
            file(&[chunk("", &huge_inner(0x04), None)]),
        ),
        (
            "huge_string.mcap",
            file(&[chunk("", &record(0x03, &huge_string), None)]),
        ),
        ("huge_map.mcap", file(&[record(0x0C, &huge_map)])),
        (
            "short_attachment.mcap",
            file(&[record(0x09, &short_attachment)]),
        ),
        (
            "huge_attachment.mcap",
            file(&[record(0x09, &huge_attachment)]),
        ),
        ("garbage.mcap", garbage),
        ("magic_only.mcap", mcap::MAGIC.to_vec()),
        ("empty.mcap", Vec::new()),
    ]
}

// ---------------------------------------------------------------------------------------------
// Issue item 5: corrupt length fields.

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
// Issue item 6: a damaged chunk costs that chunk only.

/// (topic, log time) of every message in chunk `rec` of the undamaged file `full`.
fn chunk_messages(full: &[u8], rec: &Rec) -> Vec<(String, u64)> {
    let mut topics = std::collections::HashMap::new();
    for r in mcap::read::ChunkFlattener::new_with_options(
        full,
        mcap::read::Options::IgnoreEndMagic.into(),
    )
    .unwrap()
    .map_while(|r| r.ok())
    {
        if let mcap::records::Record::Channel(c) = r {
            topics.insert(c.id, c.topic);
        }
    }
    let mcap::records::Record::Chunk { header, data } =
        mcap::parse_record(0x06, &full[rec.start + 9..rec.end]).unwrap()
    else {
        unreachable!()
    };
    mcap::read::ChunkReader::new(header, &data)
        .unwrap()
        .map(|r| r.unwrap())
        .filter_map(|r| match r {
            mcap::records::Record::Message { header, .. } => {
                Some((topics[&header.channel_id].clone(), header.log_time))
            }
            _ => None,
        })
        .collect()
}

/// The `mcap` crate decodes the chunk record `rec` and finds its CRC right.
fn chunk_is_intact(rec: &[u8]) -> bool {
    let Ok(mcap::records::Record::Chunk { header, data }) = mcap::parse_record(0x06, &rec[9..])
    else {
        return false;
    };
    mcap::read::ChunkReader::new(header, &data).is_ok_and(|r| r.into_iter().all(|r| r.is_ok()))
}

fn chunk_recs(recs: &[Rec]) -> Vec<&Rec> {
    recs.iter().filter(|r| r.op == 0x06).collect()
}

/// One flipped byte inside the first chunk with observations: `read_episode` keeps every
/// observation of the other chunks, and `tacfilm label` rewrites a complete log that keeps every
/// message of every undamaged chunk, says the log was damaged, and is read by the `mcap` crate
/// without error. Checked on a complete log (channels also in the summary) and a killed one
/// (a later chunk is damaged, so the channels' own chunk survives).
#[test]
fn a_flipped_byte_costs_only_its_chunk() {
    let dir = TempDir::new("flip");
    for finish in [true, false] {
        let path = dir.0.join(format!("ep-{finish}.mcap"));
        let full = write_log(&path, "m", 40, finish);
        let full_ep = read_episode(&path).unwrap();
        assert_eq!(full_ep.observations.len(), 40);
        let recs = records(&full);
        let chunks = chunk_recs(&recs);
        assert!(chunks.len() >= 10, "{} chunks", chunks.len());
        // chunks[0] holds only /episode; chunks[1] defines the other channels.
        let victim = if finish { chunks[1] } else { chunks[2] };
        let at = (victim.start + victim.end) / 2;
        let mut bad = full.clone();
        bad[at] ^= 0x10;
        std::fs::write(&path, &bad).unwrap();

        let ep = read_episode(&path).unwrap();
        assert!(!ep.complete);
        // What the damaged chunk held, per topic; everything else is there, in order.
        let lost = chunk_messages(&full, victim);
        assert!(lost.len() >= 20, "{} messages in the chunk", lost.len());
        let lost_on = |topic: &str| lost.iter().filter(|(t, _)| t == topic).count();
        let lost_obs: Vec<u64> = lost
            .iter()
            .filter(|(t, _)| t == "/observation")
            .map(|(_, time)| *time)
            .collect();
        assert!(!lost_obs.is_empty());
        let want: Vec<_> = full_ep
            .observations
            .iter()
            .filter(|(t, _)| !lost_obs.contains(t))
            .cloned()
            .collect();
        assert_eq!(ep.observations, want, "finish={finish}");
        assert_eq!(ep.actions.len(), 40 - lost_on("/action"));
        assert_eq!(ep.timings.len(), 40 - lost_on("/timing"));
        assert_eq!(ep.images.get("/digit"), Some(&(40 - lost_on("/digit"))));
        assert_eq!(ep.meta, full_ep.meta);

        let out = tacfilm(&["label", path.to_str().unwrap(), "--direct"], 60);
        assert_no_crash(&out, "label");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{stderr}");
        assert!(stderr.contains("damaged"), "{stderr}");
        let after = std::fs::read(&path).unwrap();
        let n = strict_message_count(&after);
        let want_n = undamaged_messages(&recs, at..at + 1) + 1;
        assert!(
            n >= want_n,
            "finish={finish}: {n} messages kept, {want_n} recoverable"
        );
        let ep2 = read_episode(&path).unwrap();
        assert!(ep2.complete);
        assert_eq!(ep2.observations, ep.observations);
        assert!(ep2.label.unwrap().direct);
        // No temp file left behind.
        let names: Vec<_> = std::fs::read_dir(&dir.0).unwrap().collect();
        assert_eq!(names.len(), 1, "{names:?}");
        std::fs::remove_file(&path).unwrap();
    }
}

/// Deterministic damage of every kind at many places (bit flips, 8 bytes of 0xff over a length,
/// zeroed runs, truncations, appended garbage), on a complete and a killed log: reading never
/// panics, and relabelling either refuses without touching the file (only when the leading
/// magic is hit) or writes a log the `mcap` crate reads whole that holds at least every message
/// of every chunk the damage did not touch, plus the label.
#[test]
fn relabel_keeps_every_undamaged_chunk_under_random_damage() {
    let dir = TempDir::new("fuzz");
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    let mut rnd = move |n: usize| {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x % n as u64) as usize
    };
    let mut cases = 0;
    for finish in [true, false] {
        let src = dir.0.join(format!("src-{finish}.mcap"));
        let full = write_log(&src, "m", 40, finish);
        let recs = records(&full);
        let n = full.len();
        // Places worth hitting: every record's opcode, length and first body bytes, plus
        // random offsets.
        let mut spots: Vec<usize> = Vec::new();
        for r in &recs {
            spots.extend([r.start, r.start + 1, r.start + 5, r.start + 8, r.start + 9]);
            spots.extend([r.start + 30, r.start + 40, (r.start + r.end) / 2, r.end - 1]);
        }
        for _ in 0..40 {
            spots.push(8 + rnd(n - 8));
        }
        spots.retain(|&s| s < n);
        let mut muts: Vec<(String, Vec<u8>, std::ops::Range<usize>)> = Vec::new();
        for (i, &s) in spots.iter().enumerate() {
            let mut b = full.clone();
            b[s] ^= 1 << (i % 8);
            muts.push((format!("flip@{s}"), b, s..s + 1));
        }
        for r in recs.iter().step_by(2) {
            let mut b = full.clone();
            let end = (r.start + 9).min(n);
            b[r.start + 1..end].fill(0xff);
            muts.push((format!("len-ff@{}", r.start), b, r.start..end));
        }
        for _ in 0..10 {
            let s = 8 + rnd(n - 72);
            let mut b = full.clone();
            b[s..s + 64].fill(0);
            muts.push((format!("zero@{s}"), b, s..s + 64));
        }
        for _ in 0..15 {
            let cut = rnd(n);
            muts.push((format!("cut@{cut}"), full[..cut].to_vec(), cut..usize::MAX));
        }
        for k in [1usize, 9, 100, 5000] {
            let mut b = full.clone();
            for _ in 0..k {
                b.push(rnd(256) as u8);
            }
            muts.push((format!("append{k}"), b, n..usize::MAX));
        }

        for (what, bytes, damage) in muts {
            cases += 1;
            let p = dir.0.join("victim.mcap");
            std::fs::write(&p, &bytes).unwrap();
            let what = format!("finish={finish} {what}");
            if std::env::var("HOSTILE_DUMP").is_ok_and(|w| what.ends_with(&w)) {
                std::fs::write("/tmp/hostile_dump.mcap", &bytes).unwrap();
                std::fs::write("/tmp/hostile_orig.mcap", &full).unwrap();
            }
            let read = std::panic::catch_unwind(|| read_episode(&p))
                .unwrap_or_else(|_| panic!("{what}: read_episode panicked"));
            let r = std::panic::catch_unwind(|| relabel(&p, &Label::default()))
                .unwrap_or_else(|_| panic!("{what}: relabel panicked"));
            match r {
                Ok(()) => {
                    let after = std::fs::read(&p).unwrap();
                    let got = strict_message_count(&after);
                    let want = undamaged_messages(&recs, damage.clone()) + 1;
                    assert!(
                        got >= want,
                        "{what}: {got} messages kept, {want} recoverable"
                    );
                    let ep = read_episode(&p).unwrap_or_else(|e| panic!("{what}: {e:#}"));
                    assert!(ep.complete, "{what}");
                    if let Ok(before) = read {
                        assert_eq!(ep.observations, before.observations, "{what}");
                    }
                }
                Err(e) => {
                    assert!(damage.start < 8, "{what}: relabel refused: {e:#}");
                    assert_eq!(
                        std::fs::read(&p).unwrap(),
                        bytes,
                        "{what}: changed on error"
                    );
                }
            }
        }
    }
    assert!(cases > 300, "{cases} cases");
}

/// A log written with lz4 chunks (and one with uncompressed chunks) by the `mcap` crate itself:
/// a flipped byte in one chunk costs that chunk only.
#[test]
fn lz4_and_uncompressed_chunks_recover_per_chunk() {
    let dir = TempDir::new("lz4");
    for compression in [Some(mcap::Compression::Lz4), None] {
        let path = dir.0.join("x.mcap");
        let _ = std::fs::remove_file(&path);
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(2048))
            .create(std::io::BufWriter::new(
                std::fs::File::create(&path).unwrap(),
            ))
            .unwrap();
        let s = w
            .add_schema("tacfilm.Observation", "jsonschema", b"{}")
            .unwrap();
        let c = w
            .add_channel(s, "/observation", "json", &Default::default())
            .unwrap();
        for step in 0..200u64 {
            let header = mcap::records::MessageHeader {
                channel_id: c,
                sequence: step as u32,
                log_time: T0 + step * STEP_NS,
                publish_time: T0 + step * STEP_NS,
            };
            w.write_to_known_channel(&header, &serde_json::to_vec(&obs(step)).unwrap())
                .unwrap();
        }
        w.finish().unwrap();
        drop(w);
        let full = std::fs::read(&path).unwrap();
        let recs = records(&full);
        let chunks = chunk_recs(&recs);
        assert!(
            chunks.len() >= 5,
            "{compression:?}: {} chunks",
            chunks.len()
        );
        let victim = chunks[0];
        // A flip that the chunk's CRC catches (in repetitive data a flipped lz4 match offset
        // can decode to the very same bytes).
        let bad = (victim.start + 80..victim.end)
            .map(|at| {
                let mut bad = full.clone();
                bad[at] ^= 0x04;
                bad
            })
            .find(|bad| !chunk_is_intact(&bad[victim.start..victim.end]))
            .unwrap();
        std::fs::write(&path, &bad).unwrap();
        let ep = read_episode(&path).unwrap();
        assert_eq!(
            ep.observations.len(),
            200 - victim.messages,
            "{compression:?}"
        );
        relabel(&path, &Label::default()).unwrap();
        let got = strict_message_count(&std::fs::read(&path).unwrap());
        assert_eq!(got, 200 - victim.messages + 1, "{compression:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Issue item 8b: symlink loops.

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
/// crash nor hang, and when they refuse, they name the file.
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
