//! What names a checkpoint: its content hash (the one every log records) and a Hugging Face
//! repo id resolved from the local hub cache.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::checkpoint::hub::{Cache, RepoId};
use tacfilm::load::{checkpoint_hash, checkpoint_manifest, Checkpoint};

/// The content hash of tests/fixtures/film_pre_all. Pinned: a change of toolchain, platform
/// or dependency must not change it (only a change of the fixture's files may). It is the
/// SHA-256 of the manifest's lines, each ended by a newline; the same value comes out of
/// Python's hashlib over the same lines.
const FILM_PRE_ALL_HASH: &str =
    "sha256:00f20d7f9536f9b856edd607de7357a09ab82087e5460b79c98eda8ec296d959";

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A private directory, removed when dropped.
struct Dir(PathBuf);

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn fresh_dir(tag: &str) -> Dir {
    static N: AtomicUsize = AtomicUsize::new(0);
    let d = std::env::temp_dir().join(format!(
        "tacfilm-ckid-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    Dir(d)
}

fn copy_fixture(name: &str, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(fixture(name)).unwrap().flatten() {
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
}

fn open(dir: &Path) -> Checkpoint {
    Checkpoint::open(dir, &ConfigOverrides::default())
        .unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()))
}

fn hash_of(dir: &Path) -> String {
    checkpoint_hash(&open(dir))
}

// ---- the content hash ----

#[test]
fn the_hash_of_a_fixture_is_pinned_and_the_same_wherever_it_lies() {
    let h = hash_of(&fixture("film_pre_all"));
    assert_eq!(h, FILM_PRE_ALL_HASH);
    assert_eq!(hash_of(&fixture("film_pre_all")), h, "the same dir twice");
    let d = fresh_dir("copy");
    copy_fixture("film_pre_all", &d.0);
    assert_eq!(hash_of(&d.0), h, "a copy elsewhere");
}

#[test]
fn the_manifest_covers_every_file_the_runtime_reads() {
    let lines = checkpoint_manifest(&open(&fixture("film_pre_all"))).unwrap();
    let roles: Vec<&str> = lines[1..]
        .iter()
        .map(|l| l.split(' ').next().unwrap())
        .collect();
    assert_eq!(
        roles,
        [
            "config",
            "tacfilm",
            "statistics",
            "index",
            "shard",
            "shard",
            "action_head",
            "proprio_projector",
            "tactile_encoder",
            "fusion",
            "tokenizer"
        ]
    );
    // Small files are hashed whole: `<role> <name> <bytes> sha256:<hex>`.
    let tac = std::fs::metadata(fixture("film_pre_all").join("tacfilm.json"))
        .unwrap()
        .len();
    assert!(
        lines[2].starts_with(&format!("tacfilm tacfilm.json {tac} sha256:")),
        "{}",
        lines[2]
    );
    // Fixtures of another fusion hash differently.
    assert_ne!(
        hash_of(&fixture("film_pre_all")),
        hash_of(&fixture("film_pre_all_bf16"))
    );
}

/// CRC-32 (IEEE), as zip stores it.
fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xEDB8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// Flips one low mantissa bit in a tensor of the `.pt` zip at `path` and fixes the member's
/// CRC (central directory and data descriptor), so that the file still loads.
fn flip_a_weight(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let (start, len, central, crc) = {
        let mut z = zip::ZipArchive::new(Cursor::new(&bytes)).unwrap();
        let i = (0..z.len())
            .find(|&i| {
                let f = z.by_index_raw(i).unwrap();
                f.name().contains("/data/") && f.size() >= 64
            })
            .expect("a tensor member");
        let f = z.by_index_raw(i).unwrap();
        assert_eq!(f.compression(), zip::CompressionMethod::Stored);
        (
            f.data_start() as usize,
            f.size() as usize,
            f.central_header_start() as usize,
            f.crc32(),
        )
    };
    assert_eq!(crc32(&bytes[start..start + len]), crc);
    // Byte 4 is the low byte of an f32 (element 1) or of a bf16 (element 2): mantissa bits.
    bytes[start + 4] ^= 1;
    let new = crc32(&bytes[start..start + len]).to_le_bytes();
    bytes[central + 16..central + 20].copy_from_slice(&new);
    // Written after the data, with or without its signature.
    let d = start + len;
    let sig = u32::from_le_bytes(bytes[d..d + 4].try_into().unwrap()) == 0x0807_4b50;
    let d = if sig { d + 4 } else { d };
    if u32::from_le_bytes(bytes[d..d + 4].try_into().unwrap()) == crc {
        bytes[d..d + 4].copy_from_slice(&new);
    }
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn two_checkpoints_that_differ_in_one_weight_of_a_head_hash_differently() {
    let a = fresh_dir("a");
    let b = fresh_dir("b");
    copy_fixture("film_pre_all", &a.0);
    copy_fixture("film_pre_all", &b.0);
    let head = std::fs::read_dir(&b.0)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            let n = p.file_name().unwrap().to_str().unwrap();
            n.starts_with("action_head--") && n.ends_with(".pt")
        })
        .unwrap();
    flip_a_weight(&head);
    let (ha, hb) = (hash_of(&a.0), hash_of(&b.0));
    assert_ne!(ha, hb, "one weight of the action head differs");
    assert_eq!(ha, FILM_PRE_ALL_HASH);
}

#[test]
fn a_changed_statistic_or_config_changes_the_hash() {
    let d = fresh_dir("stats");
    copy_fixture("film_pre_all", &d.0);
    let base = hash_of(&d.0);
    let p = d.0.join("dataset_statistics.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let q99 = v["peg_insertion"]["action"]["q99"][0].as_f64().unwrap();
    v["peg_insertion"]["action"]["q99"][0] = serde_json::json!(q99 * 1.001);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    let stats = hash_of(&d.0);
    assert_ne!(stats, base);
    // tacfilm.json: the same values written otherwise are other bytes, so another hash.
    let t = d.0.join("tacfilm.json");
    let text = std::fs::read_to_string(&t).unwrap();
    std::fs::write(&t, format!("{text}\n")).unwrap();
    assert_ne!(hash_of(&d.0), stats);
}

// ---- Hugging Face repo ids ----

const COMMIT_A: &str = "0123456789abcdef0123456789abcdef01234567";
const COMMIT_B: &str = "89abcdef0123456789abcdef0123456789abcdef";

/// `hub/models--{org}--{name}` as huggingface_hub writes it: the files in `blobs/`, each
/// snapshot a directory of relative links to them, `refs/*` holding commit hashes.
fn add_model(hub: &Path, org: &str, name: &str, snapshots: &[(&str, &str)], refs: &[(&str, &str)]) {
    let repo = hub.join(format!("models--{org}--{name}"));
    std::fs::create_dir_all(repo.join("blobs")).unwrap();
    for (commit, fx) in snapshots {
        let snap = repo.join("snapshots").join(commit);
        std::fs::create_dir_all(&snap).unwrap();
        for e in std::fs::read_dir(fixture(fx)).unwrap().flatten() {
            let blob = format!("{fx}-{}", e.file_name().to_str().unwrap());
            std::fs::copy(e.path(), repo.join("blobs").join(&blob)).unwrap();
            std::os::unix::fs::symlink(
                Path::new("../../blobs").join(&blob),
                snap.join(e.file_name()),
            )
            .unwrap();
        }
    }
    for (r, commit) in refs {
        let p = repo.join("refs").join(r);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, commit).unwrap();
    }
}

/// A fake HF_HOME with `acme/tiny-policy` (main = film_pre_all, v2 = concat_pooled).
fn hf_home() -> Dir {
    let home = fresh_dir("hf");
    add_model(
        &home.0.join("hub"),
        "acme",
        "tiny-policy",
        &[(COMMIT_A, "film_pre_all"), (COMMIT_B, "concat_pooled")],
        &[("main", COMMIT_A), ("v2", &format!("{COMMIT_B}\n"))],
    );
    home
}

/// `tacfilm inspect <arg> --json` run in `cwd` with `env` (and no other HF variable).
fn inspect(arg: &str, cwd: &Path, env: &[(&str, &Path)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_tacfilm"));
    c.args(["inspect", arg, "--json"]).current_dir(cwd);
    for k in ["HF_HUB_CACHE", "HF_HOME", "XDG_CACHE_HOME"] {
        c.env_remove(k);
    }
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

fn fusion_of(out: &Output) -> String {
    assert!(
        out.status.success(),
        "exit {:?}: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["fusion"].as_str().unwrap().to_string()
}

/// The one error line of a failed run.
fn error_of(out: &Output) -> String {
    assert!(!out.status.success());
    assert_ne!(out.status.code(), Some(101), "panicked");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    lines[0].to_string()
}

#[test]
fn a_repo_id_opens_its_snapshot_from_the_local_cache() {
    let home = hf_home();
    let cwd = fresh_dir("cwd");
    let env = [("HF_HOME", home.0.as_path())];
    let out = inspect("acme/tiny-policy", &cwd.0, &env);
    assert_eq!(fusion_of(&out), "film (pre_attn)");
    let out = inspect("acme/tiny-policy@v2", &cwd.0, &env);
    assert_eq!(fusion_of(&out), "concat (pooled)");
    let out = inspect(&format!("acme/tiny-policy@{COMMIT_B}"), &cwd.0, &env);
    assert_eq!(fusion_of(&out), "concat (pooled)");
    // HF_HUB_CACHE names the hub directory itself and wins over HF_HOME.
    let other = fresh_dir("hubcache");
    add_model(
        &other.0,
        "acme",
        "tiny-policy",
        &[(COMMIT_A, "cross_attn")],
        &[("main", COMMIT_A)],
    );
    let env2 = [
        ("HF_HOME", home.0.as_path()),
        ("HF_HUB_CACHE", other.0.as_path()),
    ];
    assert_eq!(
        fusion_of(&inspect("acme/tiny-policy", &cwd.0, &env2)),
        "cross_attn"
    );
}

#[test]
fn a_path_on_disk_wins_over_a_repo_id() {
    let home = hf_home();
    let cwd = fresh_dir("cwd");
    copy_fixture("cross_attn", &cwd.0.join("acme/tiny-policy"));
    let out = inspect("acme/tiny-policy", &cwd.0, &[("HF_HOME", home.0.as_path())]);
    assert_eq!(fusion_of(&out), "cross_attn");
}

#[test]
fn a_repo_id_not_in_the_cache_is_refused_naming_where_it_looked() {
    let home = hf_home();
    let cwd = fresh_dir("cwd");
    let env = [("HF_HOME", home.0.as_path())];
    let hub = home.0.join("hub");
    let e = error_of(&inspect("acme/absent", &cwd.0, &env));
    assert!(
        e.contains("acme/absent") && e.contains(hub.to_str().unwrap()),
        "{e}"
    );
    assert!(e.contains("models--acme--absent"), "{e}");
    let e = error_of(&inspect("acme/tiny-policy@v3", &cwd.0, &env));
    assert!(
        e.contains("\"v3\"") && e.contains(hub.to_str().unwrap()) && e.contains("main, v2"),
        "{e}"
    );
    // A ref naming a snapshot that is not there, and a ref that is not a commit.
    let repo = hub.join("models--acme--tiny-policy");
    std::fs::write(repo.join("refs/gone"), "f".repeat(40)).unwrap();
    let e = error_of(&inspect("acme/tiny-policy@gone", &cwd.0, &env));
    assert!(
        e.contains(&"f".repeat(40)) && e.contains("not in the cache"),
        "{e}"
    );
    std::fs::write(repo.join("refs/bad"), "../../../etc").unwrap();
    let e = error_of(&inspect("acme/tiny-policy@bad", &cwd.0, &env));
    assert!(e.contains("not a commit hash"), "{e}");
}

#[test]
fn a_snapshot_of_blob_links_hashes_as_the_plain_directory() {
    let home = hf_home();
    let cache = Cache {
        dir: home.0.join("hub"),
        from: "$HF_HOME/hub",
    };
    let snap = RepoId::parse("acme/tiny-policy")
        .unwrap()
        .snapshot(&cache)
        .unwrap();
    assert!(snap.ends_with(format!("snapshots/{COMMIT_A}")));
    assert_eq!(hash_of(&snap), FILM_PRE_ALL_HASH);
}
