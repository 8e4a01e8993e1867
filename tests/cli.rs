//! The command line as a user runs it.

use std::process::Command;

fn tacfilm(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(args)
        .output()
        .expect("run tacfilm")
}

fn ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

#[test]
fn info_json_lists_adapters_with_features_and_limits() {
    let out = tacfilm(&["info", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("info --json is JSON");
    let adapters = v["adapters"].as_array().expect("adapters array");
    if adapters.is_empty() {
        assert!(!ci(), "CI=true and no adapter listed");
        return;
    }
    for a in adapters {
        for key in [
            "name",
            "backend",
            "device_type",
            "driver",
            "features",
            "limits",
        ] {
            assert!(a.get(key).is_some(), "adapter entry lacks {key}: {a}");
        }
        assert!(
            a["limits"]["max_storage_buffer_binding_size"]
                .as_u64()
                .unwrap()
                > 0
        );
    }
}

#[test]
fn parity_json_has_the_documented_shape() {
    let out = tacfilm(&["parity", "--json", "--op", "rope"]);
    if !out.status.success()
        && !ci()
        && String::from_utf8_lossy(&out.stderr).contains("no GPU adapter")
    {
        eprintln!("SKIPPED: no adapter");
        return;
    }
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("parity --json is JSON");
    assert!(v["adapter"]["name"].is_string());
    assert_eq!(v["passed"], serde_json::Value::Bool(true));
    let cases = v["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 4, "the four rope cases of parity::cases");
    for c in cases {
        for key in ["op", "dtype", "shape", "nmse", "max_abs", "pass"] {
            assert!(c.get(key).is_some(), "case lacks {key}: {c}");
        }
        assert_eq!(c["op"], "rope");
    }
}

#[test]
fn an_unknown_adapter_is_a_one_line_error() {
    let out = tacfilm(&["parity", "--adapter", "no-such-gpu-anywhere"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let last = err.lines().last().unwrap_or("");
    assert!(last.starts_with("error: no adapter matches"), "{err}");
}

#[test]
fn inspect_json_describes_a_checkpoint() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/film_pre_all");
    let out = tacfilm(&["inspect", dir, "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["fusion"], "film (pre_attn)");
    assert_eq!(
        (
            v["chunk"].as_u64(),
            v["action_dim"].as_u64(),
            v["num_images"].as_u64()
        ),
        (Some(4), Some(3), Some(2))
    );
    assert_eq!(v["towers"][0]["prefix_tokens"], 5);
    assert_eq!(v["film_blocks"][0].as_array().unwrap().len(), 3);
    let comps: Vec<&str> = v["components"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["component"].as_str().unwrap())
        .collect();
    for c in [
        "featurizer",
        "fused_featurizer",
        "projector",
        "language_model",
        "action_head",
        "tactile_encoder",
        "fusion.film",
    ] {
        assert!(comps.contains(&c), "{c} missing from {comps:?}");
    }
    let lm = v["components"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["component"] == "language_model")
        .unwrap();
    assert!(lm["params"].as_u64().unwrap() > 100_000);
    let out = tacfilm(&[
        "inspect",
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/oftplus_langfilm"
        ),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["fusion"].as_str().unwrap().starts_with("language_film"));
}

#[test]
fn bad_images_are_one_line_errors_naming_the_file() {
    let dir = std::env::temp_dir().join(format!("tacfilm-cli-img-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("truncated.jpg");
    std::fs::write(&bad, b"\xff\xd8\xff\xe0garbage").unwrap();
    // A valid PNG header of 70000 × 1 px: wider than a JPEG can hold.
    let wide = dir.join("wide.png");
    let chunk = |t: &[u8], d: &[u8]| {
        let mut c = (d.len() as u32).to_be_bytes().to_vec();
        c.extend(t);
        c.extend(d);
        let mut crc = !0u32;
        for &b in t.iter().chain(d) {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        c.extend((!crc).to_be_bytes());
        c
    };
    let mut ihdr = 70000u32.to_be_bytes().to_vec();
    ihdr.extend(1u32.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(chunk(b"IHDR", &ihdr));
    std::fs::write(&wide, png).unwrap();
    for (path, expect) in [(&bad, "Jpeg"), (&wide, "16384 px")] {
        let out = tacfilm(&[
            "infer",
            "--random-weights",
            "tiny-tacfilm",
            "--device",
            "cpu",
            "--image",
            path.to_str().unwrap(),
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "{err}");
        assert!(
            lines[0].contains(path.to_str().unwrap()) && lines[0].contains(expect),
            "{err}"
        );
    }
}
