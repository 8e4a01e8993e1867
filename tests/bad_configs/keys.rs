//! Unknown and missing keys of tacfilm.json (strict) and of the OpenVLA files (lenient), and
//! the CLI refusing bad values.

use super::*;

/// Edit a copy of `fixture_name`'s tacfilm.json, load, and return the one-line error.
pub(crate) fn tacfilm_refused(fixture_name: &str, f: impl FnOnce(&mut Value)) -> String {
    let d = json_copy(fixture_name);
    edit(&d.0, TAC, f);
    load_err(&d.0)
}

#[test]
pub(crate) fn a_misspelt_key_is_refused_naming_it_where_it_is_and_the_keys_allowed() {
    let e = tacfilm_refused("film_post_mlp", |v| {
        let film = v["film"].as_object_mut().unwrap();
        let p = film.remove("placement").unwrap();
        film.insert("placment".into(), p);
    });
    assert_eq!(
        e,
        "tacfilm.json: unknown field \"placment\" at film (expected one of placement, blocks, \
         hidden_dim)"
    );
    let e = tacfilm_refused("film_pre_all", |v| v["fusoin"] = json!("film"));
    assert!(
        e.starts_with("tacfilm.json: unknown field \"fusoin\" at the top level (expected one of ")
            && e.contains("num_actions_chunk"),
        "{e}"
    );
    let cases: &[(&str, &str, &str)] = &[
        ("film_pre_all", "/vision_towers/1", "vision_towers[1]"),
        ("film_pre_all", "/tactile_encoder", "tactile_encoder"),
        ("concat_patches", "/concat", "concat"),
        ("cross_attn", "/cross_attn", "cross_attn"),
    ];
    for (fx, ptr, at) in cases {
        let e = tacfilm_refused(fx, |v| {
            v.pointer_mut(ptr).unwrap()["mlp_hiden"] = json!(64);
        });
        assert!(
            e.starts_with(&format!(
                "tacfilm.json: unknown field \"mlp_hiden\" at {at} (expected "
            )),
            "{fx}{ptr}: {e}"
        );
    }
    // The tower names under film.blocks are checked too.
    let e = tacfilm_refused("film_pre_all", |v| {
        v["film"]["blocks"]["featurzer"] = json!([0])
    });
    assert!(e.contains("film.blocks") && e.contains("featurzer"), "{e}");
}

#[test]
pub(crate) fn a_misspelt_key_never_runs_the_default() {
    // `placment: post_attn` must not load as the default pre_attn.
    let d = json_copy("film_post_mlp");
    edit(&d.0, TAC, |v| v["film"]["placment"] = json!("post_attn"));
    assert!(load(&d.0).is_err());
    // Nor a misspelt optional top-level key (`proprio_dims` would leave proprio off).
    let d = json_copy("film_pre_all");
    edit(&d.0, TAC, |v| v["proprio_dims"] = json!(5));
    assert!(load_err(&d.0).contains("\"proprio_dims\""));
}

#[test]
pub(crate) fn required_keys_are_named_when_missing() {
    let e = tacfilm_refused("film_pre_all", |v| {
        v.as_object_mut().unwrap().remove("num_actions_chunk");
    });
    assert_eq!(e, "tacfilm.json: `num_actions_chunk` is missing");
    let e = tacfilm_refused("film_pre_all", |v| {
        v["vision_towers"][0]
            .as_object_mut()
            .unwrap()
            .remove("depth");
    });
    assert_eq!(e, "tacfilm.json: `vision_towers[0].depth` is missing");
    let e = tacfilm_refused("film_pre_all", |v| {
        v["tactile_encoder"]
            .as_object_mut()
            .unwrap()
            .remove("img_size");
    });
    assert_eq!(e, "tacfilm.json: `tactile_encoder.img_size` is missing");
}

#[test]
pub(crate) fn sections_must_be_objects_not_lists_read_in_order() {
    let e = tacfilm_refused("cross_attn", |v| v["cross_attn"] = json!([2, 2, 2.0]));
    assert_eq!(e, "tacfilm.json: cross_attn = [2,2,2.0] is not an object");
    let e = tacfilm_refused("film_pre_all", |v| v["vision_towers"][1] = json!(7));
    assert_eq!(e, "tacfilm.json: vision_towers[1] = 7 is not an object");
    let e = tacfilm_refused("film_pre_all", |v| v["tactile_encoder"] = Value::Null);
    assert_eq!(e, "tacfilm.json: tactile_encoder = null is not an object");
    let e = tacfilm_refused("film_pre_all", |v| *v = json!([1, 2]));
    assert_eq!(e, "tacfilm.json is not a JSON object");
}

#[test]
pub(crate) fn every_documented_key_is_accepted() {
    // The schema's example: all three fusion sections may be present whichever is used, and
    // every optional key may be written out at its default.
    let d = json_copy("film_pre_all");
    edit(&d.0, TAC, |v| {
        v["concat"] = json!({"tokens": "pooled", "hidden_dim": 4096});
        v["cross_attn"] = json!({"num_blocks": 6, "num_heads": 17, "mlp_ratio": 4.0});
    });
    let c = load(&d.0).unwrap_or_else(|e| panic!("{e:#}"));
    assert_eq!(c.fusion.name(), "film (pre_attn)");
    // T3's input statistics belong to kind "t3" only: on Sparsh they are refused, not ignored.
    let e = tacfilm_refused("film_pre_all", |v| {
        v["tactile_encoder"]["img_mean"] = json!([0.485, 0.456, 0.406])
    });
    assert!(e.contains("tactile_encoder.img_mean"), "{e}");
}

#[test]
pub(crate) fn keys_of_openvla_files_stay_lenient() {
    // config.json and dataset_statistics.json are OpenVLA-OFT's formats: keys this runtime
    // does not read (HF adds new ones with each release) are passed over.
    let d = json_copy("film_pre_all");
    edit(&d.0, CFG, |v| {
        v["transformers_version"] = json!("4.99.0");
        v["text_config"]["attention_bias"] = json!(false);
    });
    edit(&d.0, STATS, |v| {
        v["peg_insertion"]["action"]["p50"] = json!([0, 0, 0])
    });
    load(&d.0).unwrap_or_else(|e| panic!("{e:#}"));
}

#[test]
pub(crate) fn a_misspelt_safety_limit_is_refused_naming_the_file() {
    let d = fresh_dir("safety");
    let path = d.join("limits.toml");
    std::fs::write(&path, "max_force = 20.0\nmax_sped = 0.2\n").unwrap();
    let e = tacfilm::control::safety::SafetyLimits::from_toml_file(&path).unwrap_err();
    let e = format!("{e:#}");
    assert!(e.contains(path.to_str().unwrap()), "{e}");
    assert!(e.contains("max_sped") && e.contains("max_speed"), "{e}");
    // The same file spelt right loads.
    std::fs::write(&path, "max_force = 20.0\nmax_speed = 0.2\n").unwrap();
    let l = tacfilm::control::safety::SafetyLimits::from_toml_file(&path).unwrap();
    assert_eq!((l.max_force, l.max_speed), (20.0, 0.2));
    let _ = std::fs::remove_dir_all(&d);
}

// ---- the command line ----

/// `tacfilm infer` on a copy of film_pre_all with `f` applied: must exit 1 with one line.
pub(crate) fn infer_refuses(tag: &str, f: impl FnOnce(&Path)) -> String {
    let d = full_copy("film_pre_all");
    f(&d.0);
    let p = |n: &str| d.0.join(n).to_str().unwrap().to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_tacfilm"))
        .args(["infer", d.0.to_str().unwrap(), "--device", "cpu", "--json"])
        .args(["--image", &p("image0.png"), "--image", &p("image1.png")])
        .args([
            "--tactile",
            &p("tactile.png"),
            "--tactile-prev",
            &p("tactile_prev.png"),
        ])
        .args([
            "--proprio",
            "0.1,0.2,0.3,0.4,0.5",
            "--prompt",
            "insert the peg",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        !out.status.success(),
        "{tag}: ran with exit 0: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert_ne!(out.status.code(), Some(101), "{tag}: panicked: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{tag}: expected one line, got:\n{stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    lines[0].to_string()
}

#[test]
pub(crate) fn the_cli_refuses_bad_values_instead_of_acting_on_them() {
    let e = infer_refuses("q99", |d| {
        edit(d, STATS, |v| {
            v["peg_insertion"]["action"]["q99"][0] = json!(1e39)
        })
    });
    assert!(
        e.contains("dataset_statistics.json") && e.contains("action.q99[0]"),
        "{e}"
    );
    let e = infer_refuses("flip", |d| {
        edit(d, STATS, |v| {
            let a = &mut v["peg_insertion"]["action"];
            let (lo, hi) = (a["q01"][1].clone(), a["q99"][1].clone());
            a["q01"][1] = hi;
            a["q99"][1] = lo;
        })
    });
    assert!(
        e.contains("dataset_statistics.json") && e.contains("action.q01[1]"),
        "{e}"
    );
    let e = infer_refuses("eps", |d| {
        edit(d, CFG, |v| v["text_config"]["rms_norm_eps"] = json!(-1e-6))
    });
    assert!(
        e.contains("config.json") && e.contains("text_config.rms_norm_eps"),
        "{e}"
    );
    let e = infer_refuses("theta", |d| {
        edit(d, CFG, |v| v["text_config"]["rope_theta"] = json!(0))
    });
    assert!(
        e.contains("config.json") && e.contains("text_config.rope_theta"),
        "{e}"
    );
    let e = infer_refuses("heads", |d| {
        edit(d, CFG, |v| {
            v["text_config"]["num_attention_heads"] = json!(0)
        })
    });
    assert!(
        e.contains("config.json") && e.contains("num_attention_heads"),
        "{e}"
    );
    let e = infer_refuses("patch", |d| {
        edit(d, TAC, |v| v["tactile_encoder"]["patch_size"] = json!(0))
    });
    assert!(
        e.contains("tacfilm.json") && e.contains("tactile_encoder.patch_size"),
        "{e}"
    );
    let e = infer_refuses("typo", |d| {
        edit(d, TAC, |v| {
            let film = v["film"].as_object_mut().unwrap();
            let p = film.remove("placement").unwrap();
            film.insert("placment".into(), p);
        })
    });
    assert!(
        e.contains("tacfilm.json: unknown field \"placment\" at film"),
        "{e}"
    );
    let e = infer_refuses("chunk", |d| {
        edit(d, TAC, |v| v["num_actions_chunk"] = json!(u64::MAX))
    });
    assert!(
        e.contains("tacfilm.json") && e.contains("num_actions_chunk"),
        "{e}"
    );
}
