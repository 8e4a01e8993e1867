//! Corrupt `config.json`, `tacfilm.json` and `dataset_statistics.json` values are refused at
//! load with one line naming the file and the field: never a panic, a hang, a huge allocation,
//! a silently defaulted value, or a plausible action chunk with exit status 0.

use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use tacfilm::checkpoint::config::{ConfigOverrides, PolicyConfig};

mod keys;

const JSON_FILES: [&str; 3] = ["config.json", "tacfilm.json", "dataset_statistics.json"];

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A private checkpoint directory, removed when dropped.
struct Dir(PathBuf);

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn fresh_dir(tag: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dst = std::env::temp_dir().join(format!(
        "tacfilm-badcfg-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst).unwrap();
    dst
}

/// The fixture's JSON files only: all that `PolicyConfig::load` reads.
fn json_copy(name: &str) -> Dir {
    let dst = fresh_dir(name);
    for f in JSON_FILES {
        let src = fixture(name).join(f);
        if src.exists() {
            std::fs::copy(&src, dst.join(f)).unwrap();
        }
    }
    Dir(dst)
}

/// The whole fixture checkpoint, for the command line.
fn full_copy(name: &str) -> Dir {
    let dst = fresh_dir(name);
    for e in std::fs::read_dir(fixture(name)).unwrap().flatten() {
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    Dir(dst)
}

fn read(dir: &Path, file: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join(file)).unwrap()).unwrap()
}

fn edit(dir: &Path, file: &str, f: impl FnOnce(&mut Value)) {
    let mut v = read(dir, file);
    f(&mut v);
    std::fs::write(dir.join(file), v.to_string()).unwrap();
}

fn load(dir: &Path) -> anyhow::Result<PolicyConfig> {
    PolicyConfig::load(dir, &ConfigOverrides::default())
}

/// Loading must fail with a one-line message; returns it.
fn load_err(dir: &Path) -> String {
    match load(dir) {
        Ok(c) => panic!("a corrupt config loaded: {c:?}"),
        Err(e) => {
            let msg = format!("{e:#}");
            assert_eq!(msg.lines().count(), 1, "not one line: {msg}");
            msg
        }
    }
}

/// Set `file`'s field at the JSON pointer `ptr` to `value`, load, and check that the error
/// names the file and every one of `names`.
fn refused(fixture_name: &str, file: &str, ptr: &str, value: Value, names: &[&str]) -> String {
    let d = json_copy(fixture_name);
    edit(&d.0, file, |v| {
        *v.pointer_mut(ptr)
            .unwrap_or_else(|| panic!("{fixture_name}/{file} has no {ptr}")) = value.clone()
    });
    let e = load_err(&d.0);
    assert!(
        e.contains(file),
        "{file}{ptr} = {value}: the error does not name {file}: {e}"
    );
    for n in names {
        assert!(
            e.contains(n),
            "{file}{ptr} = {value}: the error does not name {n}: {e}"
        );
    }
    e
}

/// Values that no numeric field may hold: JSON cannot carry NaN or infinity, so they arrive as
/// strings, `null`, or numbers past f32.
fn not_numbers() -> Vec<Value> {
    vec![
        json!("NaN"),
        json!("inf"),
        Value::Null,
        json!(true),
        json!("7"),
        json!([]),
        json!({}),
    ]
}

const STATS: &str = "dataset_statistics.json";
const TAC: &str = "tacfilm.json";
const CFG: &str = "config.json";

#[test]
fn the_fixtures_still_load() {
    for name in [
        "film_pre_all",
        "film_pre_all_bf16",
        "film_post_mlp",
        "concat_pooled",
        "concat_patches",
        "cross_attn",
        "none_1img",
        "none_noproprio",
        "oftplus_langfilm",
    ] {
        let d = json_copy(name);
        load(&d.0).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    }
    for name in ["tiny-tacfilm", "openvla-7b-sparsh"] {
        PolicyConfig::named(name).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    }
}

// ---- 3c: dataset statistics ----

#[test]
fn nan_inf_and_out_of_range_statistics_are_refused() {
    for side in ["action", "proprio"] {
        for field in ["mean", "std", "q01", "q99", "min", "max"] {
            let mut bad = not_numbers();
            bad.extend([json!(1e39), json!(-1e39), json!(1e7)]);
            for v in bad {
                refused(
                    "film_pre_all",
                    STATS,
                    &format!("/peg_insertion/{side}/{field}/1"),
                    v,
                    &[&format!("{side}.{field}[1]")],
                );
            }
        }
    }
}

#[test]
fn a_bound_of_1e39_is_reported_as_written() {
    let e = refused(
        "film_pre_all",
        STATS,
        "/peg_insertion/action/q99/2",
        json!(1e39),
        &["action.q99[2] = 1e39 "],
    );
    assert!(e.contains("1e6"), "{e}");
}

#[test]
fn inverted_bounds_are_refused() {
    // q01 above q99 would flip the sign of the unnormalised action.
    refused(
        "film_pre_all",
        STATS,
        "/peg_insertion/action/q01/0",
        json!(0.9),
        &["action.q01[0]", "q99[0]"],
    );
    refused(
        "film_pre_all",
        STATS,
        "/peg_insertion/proprio/q99/1",
        json!(-0.5),
        &["proprio.q99[1]"],
    );
    // "bounds" normalisation uses min/max.
    refused(
        "concat_patches",
        STATS,
        "/peg_insertion/action/min/1",
        json!(1.5),
        &["action.min[1]"],
    );
}

#[test]
fn zero_or_negative_std_is_refused() {
    // std = 0 says every sample is equal, which the min < max next to it contradicts.
    refused(
        "film_pre_all",
        STATS,
        "/peg_insertion/action/std/0",
        json!(0.0),
        &["action.std[0]"],
    );
    refused(
        "film_pre_all",
        STATS,
        "/peg_insertion/proprio/std/2",
        json!(-0.25),
        &["proprio.std[2]"],
    );
}

#[test]
fn a_mask_of_the_wrong_length_or_type_is_refused() {
    refused(
        "film_pre_all",
        STATS,
        "/peg_insertion/action/mask",
        json!([true, true]),
        &["action.mask"],
    );
    for v in [json!("yes"), json!(1), Value::Null] {
        refused(
            "film_pre_all",
            STATS,
            "/peg_insertion/action/mask/2",
            v,
            &["action.mask[2]"],
        );
    }
    refused(
        "film_pre_all",
        STATS,
        "/peg_insertion/proprio/mask",
        json!(true),
        &["proprio.mask"],
    );
}

#[test]
fn statistics_of_different_lengths_are_refused() {
    for field in ["mean", "std", "min", "max"] {
        refused(
            "film_pre_all",
            STATS,
            &format!("/peg_insertion/action/{field}"),
            json!([0.0, 0.1]),
            &[&format!("action.{field}")],
        );
    }
}

#[test]
fn norm_stats_in_config_json_are_checked_the_same() {
    let d = json_copy("film_pre_all");
    std::fs::remove_file(d.0.join(STATS)).unwrap();
    edit(&d.0, CFG, |v| {
        v["norm_stats"]["peg_insertion"]["action"]["q99"][0] = json!("NaN")
    });
    let e = load_err(&d.0);
    assert!(
        e.contains("config.json") && e.contains("norm_stats.peg_insertion.action.q99[0]"),
        "{e}"
    );
}

#[test]
fn a_constant_dim_is_handled_without_dividing_by_zero() {
    // q01 == q99 on a normalised dim: the data never moved there. OFT's `+ 1e-8` keeps the
    // division finite, the action comes back as that constant and proprio saturates at ±1.
    let d = json_copy("film_pre_all");
    edit(&d.0, STATS, |v| {
        let a = &mut v["peg_insertion"]["action"];
        a["q01"][1] = json!(0.25);
        a["q99"][1] = json!(0.25);
        let p = &mut v["peg_insertion"]["proprio"];
        p["q01"][0] = json!(0.5);
        p["q99"][0] = json!(0.5);
    });
    let c = load(&d.0).unwrap();
    let a = c.action_bounds.unnormalize(&[0.3, -0.7, 0.1]);
    assert!(a.iter().all(|x| x.is_finite()), "{a:?}");
    assert!((a[1] - 0.25).abs() < 1e-6, "{a:?}");
    let p = c
        .proprio_bounds
        .as_ref()
        .unwrap()
        .normalize(&[0.5, 0.0, 0.0, 0.0, 0.0]);
    assert!(p.iter().all(|x| x.is_finite() && x.abs() <= 1.0), "{p:?}");
    let p = c
        .proprio_bounds
        .as_ref()
        .unwrap()
        .normalize(&[0.75, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(p[0], 1.0);
}

// ---- 3c: float fields of config.json / tacfilm.json ----

#[test]
fn bad_norm_eps_and_rope_theta_are_refused() {
    for field in ["rms_norm_eps", "rope_theta"] {
        let mut bad = not_numbers();
        bad.extend([json!(0), json!(-1e-6), json!(-10000.0), json!(1e39)]);
        for v in bad {
            refused(
                "film_pre_all",
                CFG,
                &format!("/text_config/{field}"),
                v,
                &[&format!("text_config.{field}")],
            );
        }
    }
}

#[test]
fn bad_mlp_ratios_and_pixel_statistics_are_refused() {
    let mut bad = not_numbers();
    bad.extend([json!(0), json!(-4.0), json!(1e39)]);
    for v in &bad {
        refused(
            "film_pre_all",
            TAC,
            "/tactile_encoder/mlp_ratio",
            v.clone(),
            &["tactile_encoder.mlp_ratio"],
        );
        refused(
            "cross_attn",
            TAC,
            "/cross_attn/mlp_ratio",
            v.clone(),
            &["cross_attn.mlp_ratio"],
        );
    }
    // The image is divided by the tower's std.
    for v in not_numbers()
        .into_iter()
        .chain([json!(0), json!(-0.5), json!(1e39)])
    {
        refused(
            "film_pre_all",
            TAC,
            "/vision_towers/1/std/2",
            v,
            &["vision_towers[1].std[2]"],
        );
    }
    for v in not_numbers().into_iter().chain([json!(1e39)]) {
        refused(
            "film_pre_all",
            TAC,
            "/vision_towers/0/mean/0",
            v,
            &["vision_towers[0].mean[0]"],
        );
    }
}

// ---- 4: sizes ----

#[test]
fn zero_heads_and_patch_sizes_are_refused_not_divided_by() {
    let cases: &[(&str, &str, &str, &str)] = &[
        (
            "film_pre_all",
            CFG,
            "/text_config/num_attention_heads",
            "text_config.num_attention_heads",
        ),
        (
            "film_pre_all",
            CFG,
            "/text_config/num_key_value_heads",
            "text_config.num_key_value_heads",
        ),
        (
            "film_pre_all",
            TAC,
            "/vision_towers/0/num_heads",
            "vision_towers[0].num_heads",
        ),
        (
            "film_pre_all",
            TAC,
            "/vision_towers/1/num_heads",
            "vision_towers[1].num_heads",
        ),
        (
            "film_pre_all",
            TAC,
            "/vision_towers/0/patch_size",
            "vision_towers[0].patch_size",
        ),
        (
            "film_pre_all",
            TAC,
            "/tactile_encoder/num_heads",
            "tactile_encoder.num_heads",
        ),
        (
            "film_pre_all",
            TAC,
            "/tactile_encoder/patch_size",
            "tactile_encoder.patch_size",
        ),
        (
            "cross_attn",
            TAC,
            "/cross_attn/num_heads",
            "cross_attn.num_heads",
        ),
    ];
    for (fx, file, ptr, name) in cases {
        refused(fx, file, ptr, json!(0), &[name]);
    }
}

#[test]
fn indivisible_shapes_are_refused() {
    // 64 channels over 5 heads; 4 heads over 3 kv heads.
    refused(
        "film_pre_all",
        CFG,
        "/text_config/num_attention_heads",
        json!(5),
        &["num_attention_heads"],
    );
    refused(
        "film_pre_all",
        CFG,
        "/text_config/num_key_value_heads",
        json!(3),
        &["num_key_value_heads"],
    );
    // More kv heads than heads.
    refused(
        "film_pre_all",
        CFG,
        "/text_config/num_key_value_heads",
        json!(8),
        &["num_key_value_heads"],
    );
    // 64 / 8 heads = 8 is even, 72 / 8 = 9 is odd: RoPE rotates channel pairs.
    let d = json_copy("film_pre_all");
    edit(&d.0, CFG, |v| {
        v["text_config"]["hidden_size"] = json!(72);
        v["text_config"]["num_attention_heads"] = json!(8);
        v["text_config"]["num_key_value_heads"] = json!(8);
    });
    let e = load_err(&d.0);
    assert!(
        e.contains("config.json") && e.contains("head") && e.contains("even"),
        "{e}"
    );
    // 32 channels over 3 heads.
    refused(
        "film_pre_all",
        TAC,
        "/vision_towers/0/num_heads",
        json!(3),
        &["vision_towers[0].num_heads"],
    );
    refused(
        "film_pre_all",
        TAC,
        "/tactile_encoder/num_heads",
        json!(5),
        &["tactile_encoder.num_heads"],
    );
    // 33 pixels in patches of 16.
    refused(
        "film_pre_all",
        TAC,
        "/tactile_encoder/img_size",
        json!(33),
        &["tactile_encoder.img_size"],
    );
    // Both towers 30 px in patches of 14.
    let d = json_copy("film_pre_all");
    edit(&d.0, TAC, |v| {
        v["vision_towers"][0]["img_size"] = json!(30);
        v["vision_towers"][1]["img_size"] = json!(30);
    });
    let e = load_err(&d.0);
    assert!(e.contains("tacfilm.json") && e.contains("img_size"), "{e}");
    // The 32 + 24 = 56 fused channels do not split over 5 heads.
    refused(
        "cross_attn",
        TAC,
        "/cross_attn/num_heads",
        json!(5),
        &["cross_attn.num_heads"],
    );
}

#[test]
fn huge_or_zero_sizes_are_refused_before_anything_is_allocated() {
    // Past u64 wraps nothing: serde reads 2^64 and up as a float, refused as a non-integer.
    let big = [json!(u64::MAX), json!(1u64 << 40)];
    let cases: &[(&str, &str, &str, &[u64])] = &[
        (
            CFG,
            "/text_config/hidden_size",
            "text_config.hidden_size",
            &[0, 100000],
        ),
        (
            CFG,
            "/text_config/num_hidden_layers",
            "text_config.num_hidden_layers",
            &[0, 1025],
        ),
        (
            CFG,
            "/text_config/intermediate_size",
            "text_config.intermediate_size",
            &[0],
        ),
        (
            CFG,
            "/text_config/vocab_size",
            "text_config.vocab_size",
            &[0, 1 << 25],
        ),
        (
            CFG,
            "/text_config/max_position_embeddings",
            "text_config.max_position_embeddings",
            &[0, 1 << 25],
        ),
        (
            TAC,
            "/num_actions_chunk",
            "num_actions_chunk",
            &[0, 1025, 100000],
        ),
        (TAC, "/action_dim", "action_dim", &[0, 65, 100000]),
        (TAC, "/proprio_dim", "proprio_dim", &[1025, 100000]),
        (TAC, "/num_images", "num_images", &[0, 9, 100000]),
        (
            TAC,
            "/vision_towers/0/embed_dim",
            "vision_towers[0].embed_dim",
            &[0, 100000],
        ),
        (
            TAC,
            "/vision_towers/0/depth",
            "vision_towers[0].depth",
            &[0, 1, 1025, 100000],
        ),
        (
            TAC,
            "/vision_towers/1/mlp_hidden",
            "vision_towers[1].mlp_hidden",
            &[0],
        ),
        (
            TAC,
            "/vision_towers/0/reg_tokens",
            "vision_towers[0].reg_tokens",
            &[65, 100000],
        ),
        (
            TAC,
            "/tactile_encoder/embed_dim",
            "tactile_encoder.embed_dim",
            &[0, 100000],
        ),
        (
            TAC,
            "/tactile_encoder/depth",
            "tactile_encoder.depth",
            &[0, 100000],
        ),
        (
            TAC,
            "/tactile_encoder/img_size",
            "tactile_encoder.img_size",
            &[0, 4112, 100000],
        ),
        (
            TAC,
            "/tactile_encoder/in_chans",
            "tactile_encoder.in_chans",
            &[0, 3, 100000],
        ),
        (
            TAC,
            "/tactile_encoder/num_register_tokens",
            "tactile_encoder.num_register_tokens",
            &[65, 100000],
        ),
        (
            TAC,
            "/tactile_encoder/frame_stride",
            "tactile_encoder.frame_stride",
            &[0, 64, 100000],
        ),
        (TAC, "/film/hidden_dim", "film.hidden_dim", &[100000]),
    ];
    for (file, ptr, name, extra) in cases {
        for v in big.iter().cloned().chain(extra.iter().map(|&x| json!(x))) {
            refused("film_pre_all", file, ptr, v, &[name]);
        }
    }
    // Image sizes: both towers must agree, so set both.
    for v in big.iter().chain(&[json!(0), json!(100000)]) {
        let d = json_copy("film_pre_all");
        edit(&d.0, TAC, |t| {
            t["vision_towers"][0]["img_size"] = v.clone();
            t["vision_towers"][1]["img_size"] = v.clone();
        });
        let e = load_err(&d.0);
        assert!(
            e.contains("tacfilm.json") && e.contains("img_size"),
            "{v}: {e}"
        );
    }
    // A FiLM preset over a huge depth would collect every block index.
    let d = json_copy("film_pre_all");
    edit(&d.0, TAC, |t| {
        t["vision_towers"][0]["depth"] = json!(u64::MAX);
        t["film"]["blocks"] = json!("all");
    });
    let e = load_err(&d.0);
    assert!(e.contains("vision_towers[0].depth"), "{e}");
    for (fx, ptr, name) in [
        ("concat_patches", "/concat/hidden_dim", "concat.hidden_dim"),
        (
            "cross_attn",
            "/cross_attn/num_blocks",
            "cross_attn.num_blocks",
        ),
    ] {
        for v in big.iter().cloned().chain([json!(0), json!(100000)]) {
            refused(fx, TAC, ptr, v, &[name]);
        }
    }
    // Sizes each within its bound whose products are not: 1024 steps of 64 values are 65536
    // LLM tokens; 1024 steps over a 65536-wide model are an activation of 2e8 × 3 values.
    let d = json_copy("film_pre_all");
    edit(&d.0, TAC, |t| {
        t["num_actions_chunk"] = json!(1024);
        t["action_dim"] = json!(64);
    });
    let e = load_err(&d.0);
    assert!(
        e.contains("tacfilm.json") && e.contains("num_actions_chunk") && e.contains("1024 × 64"),
        "{e}"
    );
    let d = json_copy("film_pre_all");
    edit(&d.0, TAC, |t| t["num_actions_chunk"] = json!(1024));
    edit(&d.0, CFG, |c| {
        c["text_config"]["hidden_size"] = json!(65536);
        c["text_config"]["num_attention_heads"] = json!(512);
        c["text_config"]["num_key_value_heads"] = json!(512);
    });
    let e = load_err(&d.0);
    assert!(
        e.contains("config.json") && e.contains("hidden_size") && e.contains("num_actions_chunk"),
        "{e}"
    );
    // A vocabulary and width each allowed whose embedding table alone is 2^40 parameters.
    let d = json_copy("film_pre_all");
    edit(&d.0, CFG, |c| {
        c["text_config"]["hidden_size"] = json!(65536);
        c["text_config"]["num_attention_heads"] = json!(512);
        c["text_config"]["num_key_value_heads"] = json!(512);
        c["text_config"]["vocab_size"] = json!(1 << 24);
    });
    let e = load_err(&d.0);
    assert!(e.contains("config.json") && e.contains("parameters"), "{e}");
}

#[test]
fn wrong_json_types_are_refused_not_defaulted() {
    let ints: &[(&str, &str, &str)] = &[
        (
            CFG,
            "/text_config/num_attention_heads",
            "text_config.num_attention_heads",
        ),
        (
            CFG,
            "/text_config/num_key_value_heads",
            "text_config.num_key_value_heads",
        ),
        (CFG, "/text_config/hidden_size", "text_config.hidden_size"),
        (CFG, "/text_config/vocab_size", "text_config.vocab_size"),
        (CFG, "/image_sizes/0", "image_sizes[0]"),
        (TAC, "/proprio_dim", "proprio_dim"),
        (TAC, "/num_images", "num_images"),
        (
            TAC,
            "/vision_towers/0/reg_tokens",
            "vision_towers[0].reg_tokens",
        ),
        (
            TAC,
            "/tactile_encoder/frame_stride",
            "tactile_encoder.frame_stride",
        ),
        (TAC, "/tactile_encoder/in_chans", "tactile_encoder.in_chans"),
        (
            TAC,
            "/tactile_encoder/num_register_tokens",
            "tactile_encoder.num_register_tokens",
        ),
        (TAC, "/film/hidden_dim", "film.hidden_dim"),
        (
            TAC,
            "/film/blocks/featurizer/1",
            "film.blocks.featurizer[1]",
        ),
        (STATS, "/peg_insertion/num_transitions", "num_transitions"),
    ];
    for (file, ptr, name) in ints {
        for v in not_numbers().into_iter().chain([json!(4.5), json!(-4)]) {
            refused("film_pre_all", file, ptr, v, &[name]);
        }
    }
    let others: &[(&str, &str, Value, &str)] = &[
        (
            TAC,
            "/vision_towers/0/class_token",
            json!("yes"),
            "vision_towers[0].class_token",
        ),
        (
            TAC,
            "/vision_towers/1/layerscale",
            json!(0),
            "vision_towers[1].layerscale",
        ),
        (
            TAC,
            "/vision_towers/1/act",
            json!(5),
            "vision_towers[1].act",
        ),
        (
            TAC,
            "/tactile_encoder/layerscale",
            json!("true"),
            "tactile_encoder.layerscale",
        ),
        (
            TAC,
            "/tactile_encoder/kind",
            json!(1),
            "tactile_encoder.kind",
        ),
        (TAC, "/normalization", json!(1), "normalization"),
        (TAC, "/unnorm_key", json!(3), "unnorm_key"),
        (TAC, "/fusion", json!(null), "fusion"),
        (TAC, "/film/placement", json!(2), "film.placement"),
        (
            TAC,
            "/vision_towers/0/std",
            json!([0.2, 0.2]),
            "vision_towers[0].std",
        ),
        (TAC, "/vision_towers", json!({}), "vision_towers"),
        (CFG, "/text_config", json!(7), "text_config"),
    ];
    for (file, ptr, v, name) in others {
        refused("film_pre_all", file, ptr, v.clone(), &[name]);
    }
}

/// Every number in each fixture's JSON, replaced in turn by values no field should silently
/// take: loading must never panic; a refusal is one line naming the file; a non-number is
/// always refused, naming the field.
#[test]
fn every_numeric_field_survives_hostile_values() {
    fn numeric_leaves(v: &Value, ptr: String, out: &mut Vec<String>) {
        match v {
            Value::Number(_) => out.push(ptr),
            Value::Array(a) => a
                .iter()
                .enumerate()
                .for_each(|(i, x)| numeric_leaves(x, format!("{ptr}/{i}"), out)),
            Value::Object(o) => o
                .iter()
                .for_each(|(k, x)| numeric_leaves(x, format!("{ptr}/{k}"), out)),
            _ => {}
        }
    }
    let hostile = [
        json!(0),
        json!(-1),
        json!(-1e-9),
        json!(1e39),
        json!(u64::MAX),
        json!(1u64 << 40),
        json!(0.5),
    ];
    for fx in [
        "film_pre_all",
        "concat_patches",
        "cross_attn",
        "oftplus_langfilm",
    ] {
        let d = json_copy(fx);
        for file in JSON_FILES {
            let orig = read(&d.0, file);
            let mut leaves = Vec::new();
            numeric_leaves(&orig, String::new(), &mut leaves);
            for ptr in leaves {
                // The field's name as the error writes it: `q99[3]`, `rope_theta`.
                let parts: Vec<&str> = ptr.rsplitn(3, '/').collect();
                let name = if parts[0].parse::<usize>().is_ok() {
                    format!("{}[{}]", parts[1], parts[0])
                } else {
                    parts[0].to_string()
                };
                for v in hostile.iter().cloned().chain(not_numbers()) {
                    let mut changed = orig.clone();
                    *changed.pointer_mut(&ptr).unwrap() = v.clone();
                    std::fs::write(d.0.join(file), changed.to_string()).unwrap();
                    let r = std::panic::catch_unwind(|| load(&d.0));
                    let what = format!("{fx}/{file}{ptr} = {v}");
                    match r {
                        Err(_) => panic!("{what}: load panicked"),
                        Ok(Ok(_)) => assert!(v.is_number(), "{what}: a non-number loaded"),
                        Ok(Err(e)) => {
                            let e = format!("{e:#}");
                            assert_eq!(e.lines().count(), 1, "{what}: {e}");
                            assert!(
                                e.contains(file),
                                "{what}: the error does not name {file}: {e}"
                            );
                            if !v.is_number() {
                                assert!(
                                    e.contains(&name),
                                    "{what}: the error does not name {name}: {e}"
                                );
                            }
                        }
                    }
                }
            }
            std::fs::write(d.0.join(file), orig.to_string()).unwrap();
        }
    }
}
