//! Property tests over every reader of untrusted bytes: the MCAP scanner (episodes and images),
//! PyTorch pickles, safetensors, the checkpoint config parser and LeRobot metadata. Each case
//! mutates a valid file (flipped and overwritten bytes, length fields set to absurd values,
//! cuts, insertions, copied spans) or a valid JSON document (any value replaced by a hostile
//! one), and the reader must return, without a panic and quickly, either a result or an error.
//!
//! The default run tries a few thousand cases in all; `cargo test --release --test fuzz --
//! --ignored` runs each target fifty times longer. A failure is shrunk by proptest to a small
//! input; keep it as a file under `tests/fixtures/hostile/` (see `hostile_fixtures_are_refused`).

use proptest::prelude::*;
use proptest::test_runner::{Config, TestCaseError, TestRunner};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tacfilm::checkpoint::config::{ConfigOverrides, PolicyConfig};
use tacfilm::log::{read_episode, read_log_images, ActionRecord, EpisodeLog, EpisodeMeta};
use tacfilm::log::{ImageBytes, ObservationRecord};

/// How long one case may take before it counts as a hang.
const CASE_LIMIT: Duration = Duration::from_secs(5);

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tacfilm-fuzz-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn runner(cases: u32) -> TestRunner {
    TestRunner::new(Config {
        cases,
        failure_persistence: None,
        // Deterministic: the same cases on every run, so CI is reproducible.
        rng_algorithm: proptest::test_runner::RngAlgorithm::ChaCha,
        ..Config::default()
    })
}

// ---------------------------------------------------------------------------------------------
// Byte mutations.

#[derive(Clone, Debug)]
enum Mutation {
    /// XOR the byte at this position (modulo the length) with a non-zero mask.
    Flip(usize, u8),
    /// Overwrite 8 bytes with a little-endian u64 (a length field set to an absurd value).
    Length(usize, u64),
    /// Cut the file here.
    Cut(usize),
    /// Insert bytes here.
    Insert(usize, Vec<u8>),
    /// Copy `len` bytes from one place over another.
    Copy(usize, usize, usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let lengths = prop_oneof![
        Just(0u64),
        Just(1),
        Just(u64::MAX),
        Just(u64::MAX - 8),
        Just(1 << 32),
        Just(1 << 62),
        any::<u64>(),
        0u64..4096,
    ];
    prop_oneof![
        4 => (any::<usize>(), 1u8..=255).prop_map(|(p, m)| Mutation::Flip(p, m)),
        2 => (any::<usize>(), lengths).prop_map(|(p, v)| Mutation::Length(p, v)),
        1 => any::<usize>().prop_map(Mutation::Cut),
        1 => (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..32))
            .prop_map(|(p, b)| Mutation::Insert(p, b)),
        1 => (any::<usize>(), any::<usize>(), 1usize..256)
            .prop_map(|(a, b, n)| Mutation::Copy(a, b, n)),
    ]
}

fn mutations() -> impl Strategy<Value = Vec<Mutation>> {
    proptest::collection::vec(mutation(), 1..6)
}

/// Applies `muts` to `base`; positions are taken modulo the length at the time, and only
/// positions at or after `from` are touched (to aim at a header, or past a magic).
fn apply(base: &[u8], muts: &[Mutation], from: usize) -> Vec<u8> {
    let mut b = base.to_vec();
    for m in muts {
        if b.len() <= from {
            break;
        }
        let at = |p: usize, len: usize| from + p % (len - from);
        match m {
            Mutation::Flip(p, x) => {
                let i = at(*p, b.len());
                b[i] ^= x;
            }
            Mutation::Length(p, v) => {
                let i = at(*p, b.len());
                for (k, byte) in v.to_le_bytes().iter().enumerate() {
                    if let Some(slot) = b.get_mut(i + k) {
                        *slot = *byte;
                    }
                }
            }
            Mutation::Cut(p) => {
                let i = at(*p, b.len());
                b.truncate(i);
            }
            Mutation::Insert(p, bytes) => {
                let i = at(*p, b.len());
                b.splice(i..i, bytes.iter().copied());
            }
            Mutation::Copy(src, dst, n) => {
                let (s, d) = (at(*src, b.len()), at(*dst, b.len()));
                let n = (*n).min(b.len() - s).min(b.len() - d);
                let span = b[s..s + n].to_vec();
                b[d..d + n].copy_from_slice(&span);
            }
        }
    }
    b
}

/// How the cases of one target ended: both kinds must occur, or the mutations never reached
/// the part of the reader they are meant for.
#[derive(Default)]
struct Tally {
    ok: std::cell::Cell<u32>,
    err: std::cell::Cell<u32>,
}

impl Tally {
    fn add<T, E>(&self, r: &Result<T, E>) {
        let c = if r.is_ok() { &self.ok } else { &self.err };
        c.set(c.get() + 1);
    }

    fn check(&self, what: &str) {
        let (ok, err) = (self.ok.get(), self.err.get());
        eprintln!("{what}: {ok} read, {err} refused");
        assert!(ok > 0 && err > 0, "{what}: {ok} read, {err} refused");
    }
}

/// Runs `f`, failing the case when it takes longer than [`CASE_LIMIT`].
fn timed<T>(what: &str, f: impl FnOnce() -> T) -> Result<T, TestCaseError> {
    let t = Instant::now();
    let r = f();
    if t.elapsed() > CASE_LIMIT {
        return Err(TestCaseError::fail(format!(
            "{what}: {:.1} s (a hang)",
            t.elapsed().as_secs_f64()
        )));
    }
    Ok(r)
}

// ---------------------------------------------------------------------------------------------
// JSON mutations.

/// A hostile JSON value: the sizes and numbers a config or metadata file should never hold.
fn hostile_value() -> impl Strategy<Value = serde_json::Value> {
    use serde_json::json;
    prop_oneof![
        Just(json!(0)),
        Just(json!(-1)),
        Just(json!(1_000_000_000u64)),
        Just(json!(u64::MAX)),
        Just(json!(i64::MIN)),
        Just(json!(1e308)),
        Just(json!(-1e308)),
        Just(json!(0.5)),
        Just(json!(null)),
        Just(json!(true)),
        Just(json!("")),
        Just(json!("../../etc/passwd")),
        Just(json!("/abs/path")),
        Just(json!([])),
        Just(json!({})),
        Just(json!([1_000_000_000u64, 1_000_000_000u64])),
        any::<i64>().prop_map(|v| json!(v)),
    ]
}

/// Every path (object keys, array indices) to a value in `v`.
fn paths(v: &serde_json::Value, at: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    out.push(at.clone());
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                at.push(k.clone());
                paths(x, at, out);
                at.pop();
            }
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate().take(8) {
                at.push(i.to_string());
                paths(x, at, out);
                at.pop();
            }
        }
        _ => {}
    }
}

fn replace_at(v: &mut serde_json::Value, path: &[String], new: serde_json::Value) {
    let mut cur = v;
    for k in path {
        cur = match cur {
            serde_json::Value::Object(m) => m.get_mut(k).unwrap(),
            serde_json::Value::Array(a) => &mut a[k.parse::<usize>().unwrap()],
            _ => unreachable!(),
        };
    }
    *cur = new;
}

/// `base` with up to three of its values (picked by index into its paths) replaced.
fn mutate_json(
    base: &serde_json::Value,
    picks: &[(usize, serde_json::Value)],
) -> serde_json::Value {
    let mut v = base.clone();
    for (i, new) in picks {
        let mut all = Vec::new();
        paths(&v, &mut Vec::new(), &mut all);
        let p = &all[i % all.len()];
        replace_at(&mut v, p, new.clone());
    }
    v
}

fn json_picks() -> impl Strategy<Value = Vec<(usize, serde_json::Value)>> {
    proptest::collection::vec((any::<usize>(), hostile_value()), 1..4)
}

// ---------------------------------------------------------------------------------------------
// Targets.

/// A small complete log: observations, actions and PNG images, several chunks.
fn sample_log(path: &Path) -> Vec<u8> {
    let meta = EpisodeMeta {
        task: "peg".into(),
        hz: 4.0,
        started_unix_ns: 1,
        ..Default::default()
    };
    let mut log = EpisodeLog::create(path, &meta).unwrap();
    let mut png = Vec::new();
    image::RgbImage::from_pixel(4, 3, image::Rgb([10, 20, 30]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    for step in 0..12u64 {
        let t = 1 + step * 250_000_000;
        log.observation(
            t,
            &ObservationRecord {
                step,
                q: [0.0; 7],
                dq: [0.0; 7],
                ee_pose: [0.0; 16],
                wrench: [0.0; 6],
                gripper_width: 0.02,
                gripper_closed: false,
            },
        )
        .unwrap();
        log.action(
            t,
            &ActionRecord {
                step,
                chunk: 0,
                index_in_chunk: step as u32,
                action: vec![0.0; 7],
                target_pose: [0.0; 16],
                gripper: 1.0,
                held: false,
            },
        )
        .unwrap();
        log.image("/camera/third_person", t, "cam", "png", &png)
            .unwrap();
    }
    log.finish().unwrap();
    std::fs::read(path).unwrap()
}

fn mcap_target(cases: u32) {
    let dir = tmp("mcap");
    let base = sample_log(&dir.join("base.mcap"));
    let p = dir.join("case.mcap");
    let tally = Tally::default();
    runner(cases)
        .run(&mutations(), |muts| {
            let bytes = apply(&base, &muts, mcap::MAGIC.len());
            std::fs::write(&p, &bytes).unwrap();
            let ep = timed("read_episode", || read_episode(&p))?;
            // Read whole or not: a damage report counts as a refusal of part of the file.
            tally.add(&ep.as_ref().map_err(|_| ()).and_then(|e| {
                if e.complete {
                    Ok(())
                } else {
                    Err(())
                }
            }));
            let images = timed("read_log_images", || {
                read_log_images(&p, None, ImageBytes::Keep)
            })?;
            // Both readers walk the same scan: they agree on what the file holds.
            if let (Ok(ep), Ok(images)) = (&ep, &images) {
                for (topic, n) in &ep.images {
                    prop_assert_eq!(images.on(topic).len(), *n, "{}", topic);
                }
            }
            if let Err(e) = ep {
                prop_assert!(format!("{e:#}").contains("case.mcap"), "{e:#}");
            }
            Ok(())
        })
        .unwrap();
    tally.check("mcap");
}

/// The fixture's archive rebuilt with its pickle replaced by `pickle` (stored entries).
fn with_pickle(fixture: &[u8], pickle: &[u8]) -> Vec<u8> {
    use std::io::{Read, Write};
    let mut zin = zip::ZipArchive::new(std::io::Cursor::new(fixture)).unwrap();
    let mut out = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for i in 0..zin.len() {
        let mut f = zin.by_index(i).unwrap();
        let name = f.name().to_string();
        let mut data = Vec::new();
        f.read_to_end(&mut data).unwrap();
        out.start_file(name.as_str(), opts).unwrap();
        if name.ends_with("data.pkl") {
            out.write_all(pickle).unwrap();
        } else {
            out.write_all(&data).unwrap();
        }
    }
    out.finish().unwrap().into_inner()
}

fn pickle_of(fixture: &[u8]) -> Vec<u8> {
    use std::io::Read;
    let mut zin = zip::ZipArchive::new(std::io::Cursor::new(fixture)).unwrap();
    let name = zin
        .file_names()
        .find(|n| n.ends_with("data.pkl"))
        .unwrap()
        .to_string();
    let mut data = Vec::new();
    zin.by_name(&name).unwrap().read_to_end(&mut data).unwrap();
    data
}

fn pickle_target(cases: u32) {
    let fixture = std::fs::read("tests/fixtures/pt/nested.pt").unwrap();
    let pickle = pickle_of(&fixture);
    assert!(tacfilm::checkpoint::pt::read_pt_bytes(&fixture, "nested.pt").is_ok());
    let tally = Tally::default();
    runner(cases)
        .run(&(mutations(), any::<bool>()), |(muts, whole)| {
            // Half the cases mutate the pickle inside a well-formed archive, half the archive.
            let bytes = if whole {
                apply(&fixture, &muts, 0)
            } else {
                with_pickle(&fixture, &apply(&pickle, &muts, 0))
            };
            let r = timed("read_pt_bytes", || {
                tacfilm::checkpoint::pt::read_pt_bytes(&bytes, "case.pt")
            })?;
            tally.add(&r);
            if let Err(e) = r {
                let e = format!("{e:#}");
                prop_assert!(e.starts_with("case.pt") && !e.contains('\n'), "{e}");
            }
            Ok(())
        })
        .unwrap();
    tally.check("pickle");
}

/// A small safetensors file: two tensors.
fn sample_safetensors() -> Vec<u8> {
    let a: Vec<u8> = (0..24u8).collect();
    let b: Vec<u8> = (0..8u8).collect();
    let views = vec![
        (
            "a.weight".to_string(),
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2, 3], &a).unwrap(),
        ),
        (
            "b.bias".to_string(),
            safetensors::tensor::TensorView::new(safetensors::Dtype::F16, vec![4], &b).unwrap(),
        ),
    ];
    safetensors::serialize(views, None).unwrap()
}

fn safetensors_target(cases: u32) {
    let dir = tmp("st");
    let base = sample_safetensors();
    let header_len = 8 + u64::from_le_bytes(base[..8].try_into().unwrap()) as usize;
    let p = dir.join("case.safetensors");
    let tally = Tally::default();
    runner(cases)
        .run(&(mutations(), any::<bool>()), |(muts, header)| {
            // Most damage that matters is in the header: aim half the cases there.
            let bytes = if header {
                let mut h = apply(&base[..header_len], &muts, 0);
                h.extend_from_slice(&base[header_len..]);
                h
            } else {
                apply(&base, &muts, 0)
            };
            std::fs::write(&p, &bytes).unwrap();
            let r = timed("add_safetensors", || {
                tacfilm::checkpoint::store::WeightStore::new().add_safetensors(&p, "")
            })?;
            tally.add(&r);
            if let Err(e) = r {
                prop_assert!(format!("{e:#}").contains("case.safetensors"), "{e:#}");
            }
            Ok(())
        })
        .unwrap();
    tally.check("safetensors");
}

fn config_target(cases: u32) {
    let fixture = Path::new("tests/fixtures/film_pre_all");
    let files = ["config.json", "tacfilm.json", "dataset_statistics.json"];
    let bases: Vec<serde_json::Value> = files
        .iter()
        .map(|f| serde_json::from_slice(&std::fs::read(fixture.join(f)).unwrap()).unwrap())
        .collect();
    let dir = tmp("config");
    for (f, v) in files.iter().zip(&bases) {
        std::fs::write(dir.join(f), serde_json::to_vec(v).unwrap()).unwrap();
    }
    PolicyConfig::load(&dir, &ConfigOverrides::default()).expect("the fixture's config loads");
    let tally = Tally::default();
    runner(cases)
        .run(&(0usize..files.len(), json_picks()), |(which, picks)| {
            let v = mutate_json(&bases[which], &picks);
            std::fs::write(dir.join(files[which]), serde_json::to_vec(&v).unwrap()).unwrap();
            let r = timed("PolicyConfig::load", || {
                PolicyConfig::load(&dir, &ConfigOverrides::default())
            })?;
            tally.add(&r);
            std::fs::write(
                dir.join(files[which]),
                serde_json::to_vec(&bases[which]).unwrap(),
            )
            .unwrap();
            if let Ok(cfg) = r {
                // What loads is a policy whose size the limits keep within reason.
                prop_assert!(cfg.validate().is_ok());
            }
            Ok(())
        })
        .unwrap();
    tally.check("config");
}

/// A LeRobot dataset exported from a short recorded session.
fn sample_dataset(dir: &Path) -> PathBuf {
    let logs = dir.join("logs");
    let ds = dir.join("ds");
    let run = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_tacfilm"))
            .args(args)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run(&[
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
    ]);
    run(&[
        "export",
        logs.to_str().unwrap(),
        "--format",
        "lerobot",
        "--out",
        ds.to_str().unwrap(),
    ]);
    ds
}

fn lerobot_target(cases: u32) {
    use tacfilm::dataset::lerobot as lr;
    let dir = tmp("lerobot");
    let ds = sample_dataset(&dir);
    lr::Dataset::open(&ds).expect("the exported dataset opens");
    let info_path = ds.join(lr::INFO_PATH);
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&info_path).unwrap()).unwrap();
    let episodes_path = ds.join("meta/episodes/chunk-000/file-000.parquet");
    let episodes = std::fs::read(&episodes_path).unwrap();
    let tally = Tally::default();
    runner(cases)
        .run(
            &(json_picks(), mutations(), any::<bool>()),
            |(picks, muts, json)| {
                // Half the cases change info.json's values, half damage meta/episodes' parquet.
                if json {
                    let v = mutate_json(&info, &picks);
                    std::fs::write(&info_path, serde_json::to_vec(&v).unwrap()).unwrap();
                } else {
                    std::fs::write(&episodes_path, apply(&episodes, &muts, 0)).unwrap();
                }
                let r = timed("Dataset::open", || lr::Dataset::open(&ds))?;
                tally.add(&r);
                // A dependency's panic, caught: keep the input for tests/fixtures/hostile/.
                if let (Err(e), Ok(dump)) = (&r, std::env::var("TACFILM_FUZZ_DUMP")) {
                    if format!("{e:#}").contains("the reader panicked") && !json {
                        let _ = std::fs::copy(
                            &episodes_path,
                            Path::new(&dump).join("episodes.parquet"),
                        );
                    }
                }
                std::fs::write(&info_path, serde_json::to_vec(&info).unwrap()).unwrap();
                std::fs::write(&episodes_path, &episodes).unwrap();
                if let Ok(d) = r {
                    // What opens reads back: every episode's frames, or an error.
                    let _ = timed("for_each_episode", || {
                        d.for_each_episode(None, |_, _| Ok(()))
                    })?;
                }
                Ok(())
            },
        )
        .unwrap();
    tally.check("lerobot");
}

// ---------------------------------------------------------------------------------------------
// The default run: a few thousand cases in all.

#[test]
fn mcap_scanner_survives_mutated_logs() {
    mcap_target(1500);
}

#[test]
fn pickle_reader_survives_mutated_checkpoints() {
    pickle_target(1500);
}

#[test]
fn safetensors_reader_survives_mutated_files() {
    safetensors_target(1500);
}

#[test]
fn config_parser_survives_hostile_values() {
    config_target(500);
}

#[test]
fn lerobot_metadata_survives_hostile_values() {
    lerobot_target(300);
}

// The long run: `cargo test --release --test fuzz -- --ignored`.

#[test]
#[ignore]
fn long_mcap() {
    mcap_target(75_000);
}

#[test]
#[ignore]
fn long_pickle() {
    pickle_target(75_000);
}

#[test]
#[ignore]
fn long_safetensors() {
    safetensors_target(75_000);
}

#[test]
#[ignore]
fn long_config() {
    config_target(25_000);
}

#[test]
#[ignore]
fn long_lerobot() {
    lerobot_target(15_000);
}

// ---------------------------------------------------------------------------------------------
// What the fuzzing found, kept: every file under tests/fixtures/hostile/ fed to every reader
// and subcommand that would read it.

fn hostile(ext: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir("tests/fixtures/hostile")
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == ext))
        .collect();
    v.sort();
    v
}

/// Runs the binary on `args`: it must not crash or panic, and a refusal must name `name`.
fn refuses_cleanly(args: &[&str], name: &str) {
    use std::os::unix::process::ExitStatusExt;
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(args)
        .output()
        .unwrap();
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.signal().is_none(), "{args:?}: killed: {said}");
    assert!(!said.contains("panicked at"), "{args:?}: {said}");
    if !o.status.success() {
        assert!(said.contains(name), "{args:?}: {said}");
    }
}

#[test]
fn hostile_fixtures_are_refused() {
    let logs = hostile("mcap");
    let parquets = hostile("parquet");
    assert!(!logs.is_empty() && !parquets.is_empty());
    let dir = tmp("hostile");
    // Logs: every reader agrees, and every subcommand that takes an episode copes.
    for p in &logs {
        let name = p.file_name().unwrap().to_str().unwrap();
        let ep = read_episode(p);
        let images = read_log_images(p, None, ImageBytes::Keep);
        if let (Ok(ep), Ok(images)) = (&ep, &images) {
            for (topic, n) in &ep.images {
                assert_eq!(images.on(topic).len(), *n, "{name} {topic}");
            }
        }
        let ps = p.to_str().unwrap();
        let out = dir.join(format!("{name}-ds"));
        for args in [
            vec!["eval", ps],
            vec!["dataset", "info", ps],
            vec!["dataset", "check", ps],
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
                out.to_str().unwrap(),
            ],
        ] {
            refuses_cleanly(&args, name);
        }
    }
    // meta/episodes files: in an otherwise good dataset, open and import refuse them.
    let ds = sample_dataset(&dir);
    let target = ds.join("meta/episodes/chunk-000/file-000.parquet");
    for p in &parquets {
        std::fs::copy(p, &target).unwrap();
        let e = tacfilm::dataset::lerobot::Dataset::open(&ds)
            .err()
            .unwrap_or_else(|| panic!("{}: opened", p.display()));
        assert!(format!("{e:#}").contains("file-000.parquet"), "{e:#}");
        let out = dir.join("imported");
        refuses_cleanly(
            &[
                "import",
                ds.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            "file-000.parquet",
        );
        assert!(!out.exists());
    }
}
