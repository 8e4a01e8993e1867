//! Bad checkpoints give one clear line on stderr and a non-zero exit, never a panic.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn fixture() -> PathBuf {
    fixture_named("film_pre_all")
}

fn fixture_named(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A private copy of a fixture checkpoint to break.
fn copy_fixture(tag: &str) -> PathBuf {
    copy_fixture_from(&fixture(), tag)
}

fn copy_fixture_from(src: &Path, tag: &str) -> PathBuf {
    let dst = std::env::temp_dir().join(format!("tacfilm-bad-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(src).unwrap().flatten() {
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    dst
}

/// Run `tacfilm infer` on the CPU and return the error line.
fn infer_error(dir: &Path) -> String {
    infer_error_within(dir, Duration::from_secs(120))
}

/// [`infer_error`], failing (instead of hanging) if the run takes longer than `limit`.
fn infer_error_within(dir: &Path, limit: Duration) -> String {
    infer_error_with(dir, &[], limit)
}

/// [`infer_error_within`] with environment variables set.
fn infer_error_with(dir: &Path, env: &[(&str, &str)], limit: Duration) -> String {
    let mut child = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .envs(env.iter().copied())
        .args(["infer", dir.to_str().unwrap(), "--device", "cpu", "--image"])
        .arg(dir.join("image0.png"))
        .arg("--image")
        .arg(dir.join("image1.png"))
        .args([
            "--tactile",
            dir.join("tactile.png").to_str().unwrap(),
            "--tactile-prev",
            dir.join("tactile_prev.png").to_str().unwrap(),
        ])
        .args(["--proprio", "0.1,0.2,0.3,0.4,0.5"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("tacfilm infer on {} hung for {limit:?}", dir.display());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "a broken checkpoint ran: {stderr}");
    assert_ne!(out.status.code(), Some(101), "panicked: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected a one-line error, got:\n{stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    let _ = std::fs::remove_dir_all(dir);
    lines[0].to_string()
}

#[test]
fn the_intact_fixture_runs() {
    let dir = copy_fixture("intact");
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(["infer", dir.to_str().unwrap(), "--device", "cpu", "--json"])
        .args([
            "--image",
            dir.join("image0.png").to_str().unwrap(),
            "--image",
            dir.join("image1.png").to_str().unwrap(),
        ])
        .args([
            "--tactile",
            dir.join("tactile.png").to_str().unwrap(),
            "--tactile-prev",
            dir.join("tactile_prev.png").to_str().unwrap(),
        ])
        .args([
            "--proprio",
            "0.1,0.2,0.3,0.4,0.5",
            "--prompt",
            "insert the peg",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["actions"].as_array().unwrap().len(), 4);
    assert_eq!(v["normalized_actions"][0].as_array().unwrap().len(), 3);
    assert!(v["fusion"].as_str().unwrap().starts_with("film"));
    assert!(v["timing_ms"]["step_ms"].as_f64().unwrap() > 0.0);
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn what_a_checkpoint_would_cost_is_checked_against_the_memory_budget_first() {
    let limit = Duration::from_secs(120);
    let budget = |v: &str| [("TACFILM_MEMORY_BUDGET", v.to_string())];
    let run = |tag: &str, v: &str| {
        let b = budget(v);
        infer_error_with(&copy_fixture(tag), &[(b[0].0, b[0].1.as_str())], limit)
    };
    // Under the action head's archive (94 KB): refused as that archive is opened.
    let e = run("budget-pt", "16k");
    assert!(
        e.contains("action_head--100_checkpoint.pt")
            && e.contains("reading this archive's tensors would take")
            && e.contains("the memory budget is 16 KiB (set by TACFILM_MEMORY_BUDGET)"),
        "{e}"
    );
    // Over every file on its own, under the weights together (≈ 1.3 MB): refused by the load's
    // planning pass, before the first tensor is read.
    let e = run("budget-load", "200k");
    assert!(
        e.contains("loading this policy: its weights, kept in host memory by this backend")
            && e.contains("the memory budget is 200 KiB")
            && e.contains("TACFILM_MEMORY_BUDGET=2M"),
        "{e}"
    );
    // A budget that is not a size is an error, not ignored.
    let e = run("budget-bad", "lots");
    assert!(
        e.contains("TACFILM_MEMORY_BUDGET") && e.contains("\"lots\" is not a size"),
        "{e}"
    );
    // Random weights of the real 7B shapes: the claim (≈ 15 GB in bf16) is refused in the
    // planning pass, without generating a value, well within the time a real load would take.
    let start = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .env("TACFILM_MEMORY_BUDGET", "8G")
        .args([
            "infer",
            "--random-weights",
            "openvla-7b-sparsh",
            "--device",
            "cpu",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && out.status.code() != Some(101),
        "{e}"
    );
    assert!(
        e.contains("loading this policy") && e.contains("the memory budget is 8.0 GiB"),
        "{e}"
    );
    assert!(
        start.elapsed() < Duration::from_secs(30),
        "{:?}",
        start.elapsed()
    );
}

#[test]
fn a_truncated_shard_is_reported() {
    let dir = copy_fixture("truncated");
    let shard = dir.join("model-00002-of-00002.safetensors");
    let len = std::fs::metadata(&shard).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&shard)
        .unwrap()
        .set_len(len / 2)
        .unwrap();
    let e = infer_error(&dir);
    assert!(
        e.contains("model-00002-of-00002.safetensors") && e.contains("truncated or corrupt"),
        "{e}"
    );
}

fn rewrite_safetensors(path: &Path, edit: impl Fn(&str, &[usize]) -> Option<Vec<usize>>) {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut kept: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, view) in st.tensors() {
        if let Some(shape) = edit(&name, view.shape()) {
            let n: usize = shape.iter().product();
            let es = view.data().len() / view.shape().iter().product::<usize>().max(1);
            let mut data = view.data().to_vec();
            data.resize(n * es, 0);
            kept.push((name.to_string(), view.dtype(), shape, data));
        }
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = kept
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    let out = safetensors::serialize(views, None).unwrap();
    std::fs::write(path, out).unwrap();
}

#[test]
fn a_missing_key_is_named() {
    let dir = copy_fixture("missing");
    let key = "language_model.model.layers.1.mlp.down_proj.weight";
    rewrite_safetensors(&dir.join("model-00002-of-00002.safetensors"), |n, s| {
        (n != key).then(|| s.to_vec())
    });
    let e = infer_error(&dir);
    assert!(e.contains(&format!("missing weight `{key}`")), "{e}");
}

#[test]
fn a_wrong_shape_is_named() {
    let dir = copy_fixture("shape");
    let key = "projector.fc3.weight";
    rewrite_safetensors(&dir.join("model-00001-of-00002.safetensors"), |n, s| {
        Some(if n == key {
            vec![s[0], s[1] - 1]
        } else {
            s.to_vec()
        })
    });
    let e = infer_error(&dir);
    assert!(
        e.contains(key) && e.contains("has shape [64, 63], expected [64, 64]"),
        "{e}"
    );
}

#[test]
fn a_config_that_contradicts_the_weights_is_reported() {
    let dir = copy_fixture("config");
    let path = dir.join("tacfilm.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    v["vision_towers"][0]["embed_dim"] = serde_json::json!(48);
    std::fs::write(&path, v.to_string()).unwrap();
    let e = infer_error(&dir);
    assert!(
        e.contains("expected") && e.contains("vision_backbone.featurizer"),
        "{e}"
    );
}

#[test]
fn a_pickle_that_wants_to_run_code_is_refused() {
    let dir = copy_fixture("pickle");
    let head = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .find(|e| e.file_name().to_string_lossy().starts_with("action_head--"))
        .unwrap()
        .path();
    // data.pkl: posix.system("touch <marker>") via GLOBAL + REDUCE, as a malicious checkpoint would.
    let marker = dir.join("pwned");
    let cmd = format!("touch {}", marker.display());
    let mut pkl = vec![0x80, 2];
    pkl.extend_from_slice(b"cposix\nsystem\n");
    pkl.push(b'X');
    pkl.extend_from_slice(&(cmd.len() as u32).to_le_bytes());
    pkl.extend_from_slice(cmd.as_bytes());
    pkl.extend_from_slice(&[0x85, b'R', b'.']);
    let file = std::fs::File::create(&head).unwrap();
    let mut zip = zip::ZipWriter::new(file);
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file("archive/data.pkl", opts).unwrap();
    zip.write_all(&pkl).unwrap();
    zip.start_file("archive/byteorder", opts).unwrap();
    zip.write_all(b"little").unwrap();
    zip.finish().unwrap();
    let marker_path = marker.clone();
    let e = infer_error(&dir);
    assert!(
        e.contains("posix.system") || e.contains("posix system"),
        "{e}"
    );
    assert!(!marker_path.exists(), "the pickle's code ran");
}

/// Overwrite element `at` of tensor `key` in a safetensors file with `bits` (little-endian).
fn poke_safetensors(path: &Path, key: &str, at: usize, bits: &[u8]) {
    let mut bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let start = header[key]["data_offsets"][0].as_u64().unwrap() as usize;
    let pos = 8 + n + start + at * bits.len();
    bytes[pos..pos + bits.len()].copy_from_slice(bits);
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_nan_weight_is_refused_with_file_and_tensor() {
    let dir = copy_fixture("nan");
    let key = "projector.fc3.weight";
    poke_safetensors(
        &dir.join("model-00001-of-00002.safetensors"),
        key,
        17,
        &f32::NAN.to_le_bytes(),
    );
    let e = infer_error(&dir);
    assert!(
        e.contains("model-00001-of-00002.safetensors")
            && e.contains(&format!("`{key}`"))
            && e.contains("NaN"),
        "{e}"
    );
}

#[test]
fn an_inf_in_a_bf16_weight_is_refused() {
    let dir = copy_fixture_from(&fixture_named("film_pre_all_bf16"), "inf-bf16");
    let key = "language_model.model.layers.0.mlp.down_proj.weight";
    poke_safetensors(
        &dir.join("model-00001-of-00002.safetensors"),
        key,
        5,
        &0xff80u16.to_le_bytes(),
    );
    let e = infer_error(&dir);
    assert!(
        e.contains("model-00001-of-00002.safetensors")
            && e.contains(&format!("`{key}`"))
            && e.contains("-Inf"),
        "{e}"
    );
}

#[test]
fn a_nan_in_a_pt_weight_is_refused() {
    let dir = copy_fixture("nan-pt");
    let head = dir.join("action_head--100_checkpoint.pt");
    let mut bytes = std::fs::read(&head).unwrap();
    // Every storage of the action head filled with 0xff: NaN in f32, f16 and bf16 alike. The
    // zip's checksums are rewritten by copying through a writer.
    let mut src = zip::ZipArchive::new(std::io::Cursor::new(bytes.clone())).unwrap();
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for i in 0..src.len() {
        let mut f = src.by_index(i).unwrap();
        let name = f.name().to_string();
        let mut data = Vec::new();
        std::io::Read::read_to_end(&mut f, &mut data).unwrap();
        if name.contains("/data/") {
            data.fill(0xff);
        }
        w.start_file(name, opts).unwrap();
        w.write_all(&data).unwrap();
    }
    bytes = w.finish().unwrap().into_inner();
    std::fs::write(&head, bytes).unwrap();
    let e = infer_error(&dir);
    assert!(
        e.contains("action_head--100_checkpoint.pt")
            && e.contains("`action_head.")
            && e.contains("NaN"),
        "{e}"
    );
}

/// Point the weight_map entry of `key` (or of every key, for `None`) at `target`.
fn edit_index(dir: &Path, key: Option<&str>, target: &str) {
    let path = dir.join("model.safetensors.index.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for (k, val) in v["weight_map"].as_object_mut().unwrap() {
        if key.is_none_or(|key| key == k) {
            *val = serde_json::json!(target);
        }
    }
    std::fs::write(&path, v.to_string()).unwrap();
}

const FC3: &str = "projector.fc3.weight";

#[test]
fn an_index_entry_naming_dev_zero_is_refused() {
    let dir = copy_fixture("dev-zero");
    edit_index(&dir, Some(FC3), "/dev/zero");
    let e = infer_error_within(&dir, Duration::from_secs(30));
    assert!(
        e.contains("model.safetensors.index.json") && e.contains("/dev/zero"),
        "{e}"
    );
}

#[test]
fn an_index_entry_escaping_the_directory_is_refused() {
    // A valid shard, but in another directory reached through `..`.
    let dir = copy_fixture("dotdot");
    let other = copy_fixture("dotdot-other");
    let name = other.file_name().unwrap().to_str().unwrap().to_string();
    edit_index(
        &dir,
        None,
        &format!("../{name}/model-00001-of-00002.safetensors"),
    );
    let e = infer_error(&dir);
    let _ = std::fs::remove_dir_all(&other);
    assert!(
        e.contains("model.safetensors.index.json") && e.contains("outside"),
        "{e}"
    );
}

#[test]
fn a_shard_symlinked_out_of_the_directory_is_refused() {
    let dir = copy_fixture("symlink");
    let other = copy_fixture("symlink-other");
    let shard = dir.join("model-00002-of-00002.safetensors");
    std::fs::remove_file(&shard).unwrap();
    std::os::unix::fs::symlink(other.join("model-00002-of-00002.safetensors"), &shard).unwrap();
    let e = infer_error(&dir);
    let _ = std::fs::remove_dir_all(&other);
    assert!(
        e.contains("model-00002-of-00002.safetensors") && e.contains("outside"),
        "{e}"
    );
}

#[test]
fn a_symlink_inside_the_directory_is_followed() {
    // Hugging Face caches link snapshot files to blobs; links that stay inside are fine.
    let dir = copy_fixture("symlink-inside");
    std::fs::create_dir(dir.join("blobs")).unwrap();
    let shard = dir.join("model-00002-of-00002.safetensors");
    std::fs::rename(&shard, dir.join("blobs/abc123")).unwrap();
    std::os::unix::fs::symlink("blobs/abc123", &shard).unwrap();
    let files = tacfilm::checkpoint::CheckpointFiles::find(&dir).unwrap();
    files.load_store().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
}

#[test]
fn a_fifo_shard_is_refused_without_blocking() {
    let dir = copy_fixture("fifo");
    mkfifo(&dir.join("model-00003-of-00002.safetensors"));
    edit_index(&dir, Some(FC3), "model-00003-of-00002.safetensors");
    let e = infer_error_within(&dir, Duration::from_secs(30));
    assert!(
        e.contains("model-00003-of-00002.safetensors") && e.contains("not a regular file"),
        "{e}"
    );
}

#[test]
fn a_fifo_component_is_refused_without_blocking() {
    let dir = copy_fixture("fifo-pt");
    // The newest step wins, so this is the projector the finder picks.
    mkfifo(&dir.join("proprio_projector--200_checkpoint.pt"));
    let e = infer_error_within(&dir, Duration::from_secs(30));
    assert!(
        e.contains("proprio_projector--200_checkpoint.pt") && e.contains("not a regular file"),
        "{e}"
    );
}

#[test]
fn index_read_errors_name_the_index() {
    let dir = copy_fixture("index-utf8");
    std::fs::write(
        dir.join("model.safetensors.index.json"),
        b"{\"weight_map\": \xff}",
    )
    .unwrap();
    let e = infer_error(&dir);
    assert!(e.contains("model.safetensors.index.json"), "{e}");
}

/// A safetensors file from a raw header and data section.
fn raw_safetensors(path: &Path, header: &str, header_len: Option<u64>, data: &[u8]) {
    let mut b = header_len
        .unwrap_or(header.len() as u64)
        .to_le_bytes()
        .to_vec();
    b.extend_from_slice(header.as_bytes());
    b.extend_from_slice(data);
    std::fs::write(path, b).unwrap();
}

#[test]
fn hostile_safetensors_headers_are_reported() {
    let dir = std::env::temp_dir().join(format!("tacfilm-bad-st-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("fusion.safetensors");
    let t = |offsets: &str, shape: &str| {
        format!(r#"{{"a":{{"dtype":"F32","shape":{shape},"data_offsets":{offsets}}}}}"#)
    };
    let two = |a: &str, b: &str| {
        format!(
            r#"{{"a":{{"dtype":"F32","shape":[2],"data_offsets":{a}}},"b":{{"dtype":"F32","shape":[2],"data_offsets":{b}}}}}"#
        )
    };
    let cases: Vec<(String, Option<u64>, usize)> = vec![
        // header length larger than the file
        (t("[0,8]", "[2]"), Some(1 << 40), 8),
        (t("[0,8]", "[2]"), Some(u64::MAX), 8),
        // data offsets past the end
        (t("[0,800]", "[200]"), None, 8),
        (t("[8,16]", "[2]"), None, 8),
        // overlapping ranges, and a gap between two
        (two("[0,8]", "[4,12]"), None, 12),
        (two("[0,8]", "[12,20]"), None, 20),
        // a shape whose byte count overflows
        (
            t("[0,8]", "[4611686018427387904,4611686018427387904]"),
            None,
            8,
        ),
        (t("[0,8]", "[4611686018427387904]"), None, 8),
        // truncated header
        (t("[0,8]", "[2]")[..20].to_string(), None, 0),
    ];
    for (header, len, data) in cases {
        raw_safetensors(&path, &header, len, &vec![0u8; data]);
        let mut s = tacfilm::checkpoint::WeightStore::new();
        let e = format!("{:#}", s.add_safetensors(&path, "").unwrap_err());
        assert!(
            e.contains("fusion.safetensors") && !e.contains('\n'),
            "{header}: {e}"
        );
    }
    // Shorter than the 8-byte length, and empty.
    for len in [0, 5] {
        std::fs::write(&path, vec![1u8; len]).unwrap();
        let mut s = tacfilm::checkpoint::WeightStore::new();
        let e = format!("{:#}", s.add_safetensors(&path, "").unwrap_err());
        assert!(e.contains("fusion.safetensors"), "{e}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
