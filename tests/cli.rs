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
    assert_eq!(cases.len(), 3);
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
