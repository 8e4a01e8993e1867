//! Bad checkpoints give one clear line on stderr and a non-zero exit, never a panic.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/film_pre_all")
}

/// A private copy of a fixture checkpoint to break.
fn copy_fixture(tag: &str) -> PathBuf {
    let dst = std::env::temp_dir().join(format!("tacfilm-bad-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(fixture()).unwrap().flatten() {
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    dst
}

/// Run `tacfilm infer` on the CPU and return the error line.
fn infer_error(dir: &Path) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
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
        .output()
        .unwrap();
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
