//! `tacfilm bench --quick --json`: structure, and that every fusion mode ran (not timings).

use std::process::Command;

/// `tacfilm ARGS`'s JSON report, the run required to succeed.
fn json_of(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("bench --json is JSON")
}

/// `tacfilm ARGS`'s JSON report from a run that uses the GPU; `None` (the caller skips) where
/// the machine has no adapter, except under `CI=true`, where that fails.
fn json_on_the_adapter(args: &[&str]) -> Option<serde_json::Value> {
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if !out.status.success()
        && stderr.contains("no GPU adapter")
        && !std::env::var("CI").is_ok_and(|v| v == "true")
    {
        eprintln!("SKIPPED: no adapter");
        return None;
    }
    assert!(out.status.success(), "{stderr}");
    Some(serde_json::from_slice(&out.stdout).expect("bench --json is JSON"))
}

#[test]
fn bench_quick_json_runs_every_mode() {
    let Some(v) = json_on_the_adapter(&["bench", "--quick", "--json"]) else {
        return;
    };
    let modes: Vec<&str> = v["modes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["mode"].as_str().unwrap())
        .collect();
    assert_eq!(
        modes,
        [
            "none",
            "film_all",
            "film_early",
            "film_middle",
            "film_late",
            "concat_pooled",
            "concat_patches",
            "cross_attn"
        ]
    );
    for m in v["modes"].as_array().unwrap() {
        let name = m["mode"].as_str().unwrap();
        assert!(
            m["gpu"]["median_ms"].as_f64().unwrap() > 0.0,
            "{name}: no GPU timing"
        );
        assert!(
            m["cpu"]["median_ms"].as_f64().unwrap() > 0.0,
            "{name}: no CPU timing"
        );
        // The CPU rows carry their page faults and the peak resident set.
        assert!(
            m["cpu_memory"]["minor_faults_per_step"].as_f64().unwrap() >= 0.0
                && m["cpu_memory"]["peak_rss_bytes"].as_u64().unwrap() > 0,
            "{name}: no CPU memory figures"
        );
        assert!(
            m["gpu_baseline"]["median_ms"].as_f64().unwrap() > 0.0,
            "{name}: no vision-only timing from the same alternation"
        );
        assert!(m["gpu_overhead_vs_none_pct"].as_f64().is_some());
        assert!(m["gflop"].as_f64().unwrap() > 0.0);
        assert!(m["llm_seq_len"].as_u64().unwrap() > 0);
        assert!(m["peak_device_bytes"].as_u64().unwrap() > 0);
        let stages: Vec<&str> = m["gpu_stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["stage"].as_str().unwrap())
            .collect();
        assert_eq!(
            stages,
            ["tactile", "film", "towers", "projector", "llm", "head"],
            "{name}"
        );
        if name == "none" {
            assert_eq!(m["params_added"].as_u64().unwrap(), 0);
        } else {
            assert!(
                m["params_added"].as_u64().unwrap() > 0,
                "{name} adds no parameters?"
            );
        }
    }
    // Touch-as-tokens lengthens the LLM sequence; FiLM does not.
    let len = |i: usize| v["modes"][i]["llm_seq_len"].as_u64().unwrap();
    assert_eq!(len(1), len(0));
    assert_eq!(len(5), len(0) + 1);
    assert!(len(6) > len(5));
    if v["adapter"]["features"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f == "timestamp_query")
    {
        assert!(
            !v["modes"][0]["kernels"].as_array().unwrap().is_empty(),
            "no per-kernel times"
        );
    }
}

/// `--count-only` at the 7B config: FLOPs, parameters and tokens without a device or weights.
#[test]
fn bench_count_only_counts_the_7b_modes_without_running_them() {
    let v = json_of(&[
        "bench",
        "--count-only",
        "--config",
        "openvla-7b-sparsh",
        "--mode",
        "film_all",
        "--json",
    ]);
    let m = &v["modes"][0];
    assert_eq!(m["mode"], "film_all");
    assert!(m["gpu"].is_null() && m["cpu"].is_null());
    // One 7B step is about 8.7 TFLOP; the vision-only policy is ~7.5 B parameters.
    let gflop = m["gflop"].as_f64().unwrap();
    assert!((8000.0..9500.0).contains(&gflop), "{gflop} GFLOP");
    assert!(m["params"].as_u64().unwrap() > 7_000_000_000);
}

/// `--sweep`: every axis's points on the CPU path, the CSV, the plot and the fits; then two
/// axes on the adapter, with its dispatches per step.
#[test]
fn bench_sweep_writes_points_csv_plot_and_fits() {
    let dir = std::env::temp_dir().join(format!("tacfilm-sweep-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (csv, png) = (dir.join("sweep.csv"), dir.join("sweep.png"));
    let (c, p) = (csv.to_str().unwrap(), png.to_str().unwrap());
    let v = json_of(&[
        "bench",
        "--config",
        "tiny-tacfilm",
        "--reps",
        "1",
        "--json",
        "--sweep",
        "all",
        "--no-gpu",
        "--csv",
        c,
        "--plot",
        p,
    ]);
    let points = v["points"].as_array().unwrap();
    // images 3, tactile tokens 3, chunk 4, FiLM blocks 2 (tiny's towers have 4 blocks), LoRA
    // rank 4, batch 5.
    assert_eq!(points.len(), 21, "{points:?}");
    for p in points {
        assert!(p["backend"].as_str().unwrap().starts_with("cpu"), "{p}");
        assert!(p["step"]["median_ms"].as_f64().unwrap() > 0.0, "{p}");
        assert!(p["gflop"].as_f64().unwrap() > 0.0, "{p}");
        assert!(p["peak_bytes"].as_u64().unwrap() > 1 << 20, "{p}");
    }
    let fits = v["fits"].as_array().unwrap();
    assert_eq!(fits.len(), 6);
    let batch = fits.iter().find(|f| f["axis"] == "batch").unwrap();
    assert!(
        (batch["loglog_flop_slope"].as_f64().unwrap() - 1.0).abs() < 0.02,
        "{batch}"
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 1 + points.len());
    assert!(text.starts_with("axis,value,train,backend,gflop,median_ms"));
    let img = std::fs::read(&png).unwrap();
    assert!(img.starts_with(b"\x89PNG"), "not a PNG");
    std::fs::remove_dir_all(&dir).ok();

    let Some(v) = json_on_the_adapter(&[
        "bench",
        "--config",
        "tiny-tacfilm",
        "--reps",
        "1",
        "--json",
        "--sweep",
        "chunk,lora-rank",
        "--no-cpu",
    ]) else {
        return;
    };
    let points = v["points"].as_array().unwrap();
    assert_eq!(points.len(), 8, "{points:?}");
    for p in points {
        assert!(p["backend"].as_str().unwrap().starts_with("gpu"), "{p}");
        assert!(p["dispatches_per_step"].as_f64().unwrap() > 0.0, "{p}");
    }
}
