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
    let out = tacfilm(&["parity", "--json", "--op", "rope", "--only", "forward"]);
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
    assert_eq!(v["backward_cases"].as_array().map(Vec::len), Some(0));
}

/// The backward cases: every gradient an op returns is judged on its own, and the exit status
/// is the verdict (whether or not this build's backward kernels pass).
#[test]
fn parity_json_lists_every_gradient_of_the_backward_cases() {
    let out = tacfilm(&[
        "parity",
        "--json",
        "--only",
        "backward",
        "--op",
        "film_backward",
    ]);
    if !out.status.success()
        && !ci()
        && String::from_utf8_lossy(&out.stderr).contains("no GPU adapter")
    {
        eprintln!("SKIPPED: no adapter");
        return;
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "parity --json is JSON ({e}): {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    assert_eq!(v["cases"].as_array().map(Vec::len), Some(0));
    let cases = v["backward_cases"].as_array().unwrap();
    assert!(!cases.is_empty());
    let passed = v["passed"].as_bool().unwrap();
    assert_eq!(
        out.status.success(),
        passed,
        "exit status and verdict differ"
    );
    for c in cases {
        for key in ["op", "dtype", "shape", "nmse", "max_abs", "pass", "outputs"] {
            assert!(c.get(key).is_some(), "case lacks {key}: {c}");
        }
        // `--op` keeps every op whose name contains it: layernorm_film_backward too.
        assert!(c["op"].as_str().unwrap().ends_with("film_backward"), "{c}");
        if c["op"] == "film_backward" && c["pass"] == serde_json::Value::Bool(true) {
            let names: Vec<&str> = c["outputs"]
                .as_array()
                .unwrap()
                .iter()
                .map(|o| o["name"].as_str().unwrap())
                .collect();
            assert_eq!(names, ["dx", "dgamma", "dbeta"]);
        }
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
    for (path, expect) in [(&bad, "JPEG stream cut short"), (&wide, "16384 px")] {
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

fn tmpdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("tacfilm-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn sim_run(extra: &[&str]) -> std::process::Output {
    let mut args = vec!["run", "--random-weights", "tiny-tacfilm", "--device", "cpu"];
    args.extend(extra);
    tacfilm(&args)
}

#[test]
fn choice_flags_are_checked_when_parsed() {
    for (args, expect) in [
        (
            &["run", "--device", "gpuu"][..],
            "possible values: gpu, cpu",
        ),
        (&["run", "--action-space", "joint"], "ee_delta"),
        (&["infer", "--device", "tpu"], "possible values: gpu, cpu"),
        (&["run", "--backend", "cuda"], "vulkan"),
        (&["run", "--label", "maybe"], "success"),
    ] {
        let out = tacfilm(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(expect), "{args:?}: {err}");
    }
    // The environment variables are clap's, so --help names them.
    let help = String::from_utf8_lossy(&tacfilm(&["run", "--help"]).stdout).to_string();
    assert!(
        help.contains("TACFILM_ADAPTER") && help.contains("TACFILM_BACKEND"),
        "{help}"
    );
}

#[test]
fn an_existing_log_fails_before_anything_loads_or_connects() {
    let d = tmpdir("exists");
    let log = d.join("taken.mcap");
    std::fs::write(&log, b"an earlier episode").unwrap();
    // A 7B random model would take minutes to build: the refusal must come first.
    let out = tacfilm(&[
        "run",
        "--random-weights",
        "openvla-7b-sparsh",
        "--device",
        "cpu",
        "--robot",
        "franka://127.0.0.9",
        "--log",
        log.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("exists already") && !err.contains("policy ready"),
        "{err}"
    );
    assert!(!err.contains("127.0.0.9"), "{err}");
    assert_eq!(std::fs::read(&log).unwrap(), b"an earlier episode");
    let missing = d.join("no/such/folder/x.mcap");
    let out = sim_run(&["--log", missing.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("does not exist"),
        "{err}"
    );
}

#[test]
fn a_run_configuration_file_sets_flags_strictly_and_the_command_line_wins() {
    let d = tmpdir("runconf");
    let conf = d.join("setup.toml");
    std::fs::write(
        &conf,
        "robot = \"sim\"\nmax_seconds = 30\nlabel = \"direct\"\ntask = \"peg-2mm\"\njson = true\n",
    )
    .unwrap();
    let log = d.join("ep.mcap");
    let out = sim_run(&[
        "--config",
        conf.to_str().unwrap(),
        "--max-seconds",
        "1",
        "--log",
        log.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["summary"]["seconds"].as_f64().unwrap() < 5.0, "{v}");
    assert_eq!(v["label"], "direct", "{v}");
    let ep = tacfilm::log::read_episode(&log).unwrap();
    assert_eq!(ep.meta.unwrap().task, "peg-2mm");
    assert!(ep.label.unwrap().direct);
    // A typo'd key is refused with the file and the key named, before anything runs.
    std::fs::write(&conf, "max_secnds = 30\n").unwrap();
    let out = sim_run(&["--config", conf.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("setup.toml") && err.contains("max_secnds"),
        "{err}"
    );
    std::fs::write(&conf, "override_envelope = \"yes\"\n").unwrap();
    let out = sim_run(&["--config", conf.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("override_envelope"),
        "{err}"
    );
}

#[test]
fn record_takes_only_its_own_flags() {
    let help = String::from_utf8_lossy(&tacfilm(&["record", "--help"]).stdout).to_string();
    assert!(help.contains("--teleop"), "{help}");
    for flag in [
        "--random-weights",
        "--device",
        "--execute-steps",
        "--adapter",
    ] {
        assert!(!help.contains(flag), "record --help lists {flag}");
    }
    let out = tacfilm(&["record", "--random-weights", "tiny-tacfilm"]);
    assert_eq!(out.status.code(), Some(2));
    let help = String::from_utf8_lossy(&tacfilm(&["run", "--help"]).stdout).to_string();
    assert!(!help.contains("--teleop"), "run --help lists --teleop");
}

#[test]
fn json_summaries_from_record_demo_and_label() {
    let d = tmpdir("json");
    let log = d.join("rec.mcap");
    let out = tacfilm(&[
        "record",
        "--teleop",
        "scripted",
        "--max-seconds",
        "1",
        "--label",
        "y",
        "--json",
        "--log",
        log.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["summary"]["steps"].as_u64().unwrap() > 0, "{v}");
    assert_eq!(v["label"], "success");
    let out = tacfilm(&["label", log.to_str().unwrap(), "fail", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (v["outcome"].as_str(), v["success"].as_bool()),
        (Some("fail"), Some(false))
    );
    assert!(
        !tacfilm::log::read_episode(&log)
            .unwrap()
            .label
            .unwrap()
            .success
    );
    // The old flag spelling still works.
    let out = tacfilm(&["label", log.to_str().unwrap(), "--direct"]);
    assert!(out.status.success());
    assert!(
        tacfilm::log::read_episode(&log)
            .unwrap()
            .label
            .unwrap()
            .direct
    );
    let demo_log = d.join("demo.mcap");
    let out = tacfilm(&[
        "demo",
        "--seconds",
        "1",
        "--device",
        "cpu",
        "--json",
        "--log",
        demo_log.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        v["summary"]["period_ms"]["p50"].as_f64().unwrap() > 0.0,
        "{v}"
    );
}

#[test]
fn completions_and_man_pages_generate() {
    for shell in ["bash", "zsh", "fish"] {
        let out = tacfilm(&["completions", shell]);
        assert!(out.status.success(), "{shell}");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.contains("tacfilm") && text.contains("override-envelope"),
            "{shell}"
        );
    }
    let d = tmpdir("man");
    let out = tacfilm(&["man", "--out", d.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let page = std::fs::read_to_string(d.join("tacfilm-run.1")).unwrap();
    assert!(
        page.contains(".TH") && page.contains("max\\-force"),
        "{page}"
    );
    assert!(d.join("tacfilm.1").exists());
}

#[test]
fn verbosity_flags_reach_the_logger() {
    // -q and -v are global: accepted after the subcommand too; -q and -v together are refused.
    let stderr = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
            .args(args)
            .env_remove("RUST_LOG")
            .output()
            .unwrap();
        assert!(out.status.success(), "{args:?}");
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    // wgpu logs its adapter enumeration at debug: seen with -vv, not by default or with -q.
    assert!(stderr(&["info", "-vv"]).contains("DEBUG"));
    assert!(!stderr(&["info"]).contains("DEBUG"));
    assert!(!stderr(&["-q", "info"]).contains("DEBUG"));
    assert_eq!(tacfilm(&["info", "-q", "-v"]).status.code(), Some(2));
}

/// The subcommands `tacfilm --help` lists (without `help`).
fn subcommands() -> Vec<String> {
    let help = String::from_utf8_lossy(&tacfilm(&["--help"]).stdout).to_string();
    section(&help, "Commands")
        .iter()
        .filter(|l| l.starts_with("  ") && !l.starts_with("   "))
        .filter_map(|l| l.split_whitespace().next().map(String::from))
        .filter(|c| c != "help")
        .collect()
}

/// The lines of a help text's section (`Options:`, `Examples:`, ...), up to the next heading.
fn section<'a>(help: &'a str, heading: &str) -> Vec<&'a str> {
    let is_heading = |l: &str| !l.is_empty() && !l.starts_with(' ') && l.ends_with(':');
    help.lines()
        .skip_while(|l| *l != format!("{heading}:"))
        .skip(1)
        .take_while(|l| !is_heading(l))
        .collect()
}

/// Each argument of a help text (`--robot <ROBOT>`, `[CKPT]`, ...) and its description: the
/// text after it on the same line, or on the next, deeper-indented one. clap's own notes
/// (`[default: ...]`, `[env: ...]`, `[possible values: ...]`) are not descriptions.
fn described_args(help: &str) -> Vec<(String, String)> {
    let indent = |l: &str| l.len() - l.trim_start().len();
    let mut out = Vec::new();
    for heading in ["Arguments", "Options"] {
        let lines = section(help, heading);
        for (i, line) in lines.iter().enumerate() {
            let t = line.trim_start();
            if indent(line) > 6 || !(t.starts_with('-') || t.starts_with('[') || t.starts_with('<'))
            {
                continue;
            }
            let (spec, same) = t.split_once("  ").unwrap_or((t, ""));
            let next = lines
                .get(i + 1)
                .filter(|n| indent(n) > 6)
                .map_or("", |n| n.trim());
            let desc = [same.trim(), next]
                .into_iter()
                .find(|d| !d.is_empty() && !d.starts_with('['))
                .unwrap_or("");
            out.push((spec.to_string(), desc.to_string()));
        }
    }
    out
}

/// The `--long` flags of a help text's Options section.
fn long_flags(help: &str) -> std::collections::BTreeSet<String> {
    described_args(help)
        .iter()
        .flat_map(|(spec, _)| {
            spec.split([' ', ','])
                .filter(|w| w.starts_with("--"))
                .map(|w| w.trim_end_matches("...").to_string())
                .collect::<Vec<_>>()
        })
        .collect()
}

/// The example invocations of a help text: the `tacfilm ...` lines of its Examples section,
/// with `\` continuation lines joined.
fn examples(help: &str) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut continued = false;
    for line in section(help, "Examples") {
        let t = line.trim();
        let (body, more) = match t.strip_suffix('\\') {
            Some(b) => (b.trim_end(), true),
            None => (t, false),
        };
        if continued {
            let last = out.last_mut().unwrap();
            last.push(' ');
            last.push_str(body);
        } else if body.starts_with("tacfilm ") {
            out.push(body.to_string());
        }
        continued = more && (continued || body.starts_with("tacfilm "));
    }
    out
}

#[test]
fn every_command_documents_every_flag_and_shows_working_examples() {
    let commands = subcommands();
    for c in [
        "info",
        "inspect",
        "infer",
        "run",
        "record",
        "demo",
        "eval",
        "label",
        "replay",
        "bench",
        "completions",
        "man",
        "parity",
    ] {
        assert!(
            commands.iter().any(|x| x == c),
            "--help lacks {c}: {commands:?}"
        );
    }
    let mut flags_of = std::collections::BTreeMap::new();
    let mut helps = Vec::new();
    for c in &commands {
        for h in ["-h", "--help"] {
            let out = tacfilm(&[c.as_str(), h]);
            assert!(out.status.success(), "{c} {h}");
            let help = String::from_utf8_lossy(&out.stdout).to_string();
            let args = described_args(&help);
            assert!(
                args.iter().any(|(s, _)| s.starts_with("-h, --help")),
                "{c} {h}: {help}"
            );
            for (spec, desc) in &args {
                assert!(
                    !desc.is_empty(),
                    "{c} {h}: {spec} has no description:\n{help}"
                );
            }
            assert!(
                !examples(&help).is_empty(),
                "{c} {h}: no `tacfilm {c} ...` under Examples:\n{help}"
            );
            if h == "--help" {
                flags_of.insert(c.clone(), long_flags(&help));
                helps.push((c.clone(), help));
            }
        }
    }
    let top = String::from_utf8_lossy(&tacfilm(&["--help"]).stdout).to_string();
    helps.push((String::new(), top));
    for (c, help) in &helps {
        for ex in examples(help) {
            let words: Vec<&str> = ex.split_whitespace().collect();
            let cmd = words[1];
            assert!(c.is_empty() || cmd == c, "{c}'s example runs {cmd}: {ex}");
            let flags = &flags_of[cmd];
            for w in &words[2..] {
                if let Some(flag) = w.strip_prefix("--").map(|f| f.split('=').next().unwrap()) {
                    assert!(
                        flags.contains(&format!("--{flag}")),
                        "{ex}: {cmd} has no --{flag} ({flags:?})"
                    );
                }
            }
        }
    }
}
