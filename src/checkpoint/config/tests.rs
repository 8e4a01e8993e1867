use super::*;

#[test]
fn a_dim_that_never_varied_unnormalises_to_its_constant() {
    // Demos that hold the peg throughout: the gripper is 1 at every step, unmasked.
    let v = serde_json::json!({
        "q01": [-0.5, 1.0], "q99": [0.5, 1.0], "min": [-0.6, 1.0], "max": [0.7, 1.0],
        "mask": [true, false]
    });
    let b = Bounds::from_json(&v, Normalization::BoundsQ99, "t: k.action").unwrap();
    assert_eq!(b.constant, vec![None, Some(1.0)]);
    // Training made the gripper's target 0 (training.md): whatever the network says there,
    // the loop gets the demos' constant, not the raw output a gripper reads as half open.
    for x in [0.0, 0.03, -0.2] {
        let a = b.unnormalize(&[x, x]);
        assert!((a[0] - (0.5 * (x + 1.0) * (1.0 + 1e-8) - 0.5)).abs() < 1e-6);
        assert_eq!(a[1], 1.0);
    }
    // A varying unmasked dim, or statistics without min/max, pass the raw value through.
    let v = serde_json::json!({"q01": [-1.0], "q99": [1.0], "mask": [false]});
    let b = Bounds::from_json(&v, Normalization::BoundsQ99, "t: k.action").unwrap();
    assert!(b.constant.is_empty());
    assert_eq!(b.unnormalize(&[0.25]), vec![0.25]);
}

#[test]
fn the_built_in_configs_pass_validation() {
    for name in ["tiny-tacfilm", "openvla-7b-sparsh"] {
        PolicyConfig::named(name).unwrap().validate().unwrap();
    }
    let small = PolicyConfig::small();
    small.validate().unwrap();
    for (mode, c) in crate::bench::modes(&small).unwrap() {
        c.validate().unwrap_or_else(|e| panic!("{mode}: {e:#}"));
    }
}

#[test]
fn validate_refuses_what_would_divide_by_zero_or_overflow() {
    let base = PolicyConfig::tiny_tacfilm();
    let cases: Vec<(PolicyConfig, &str)> = vec![
        (
            PolicyConfig {
                llm: LlamaConfig {
                    heads: 0,
                    ..base.llm.clone()
                },
                ..base.clone()
            },
            "text_config.num_attention_heads = 0",
        ),
        (
            PolicyConfig {
                chunk: 0,
                ..base.clone()
            },
            "num_actions_chunk = 0",
        ),
        (
            PolicyConfig {
                chunk: usize::MAX,
                ..base.clone()
            },
            "num_actions_chunk",
        ),
        (
            PolicyConfig {
                frame_stride: 0,
                ..base.clone()
            },
            "frame_stride = 0",
        ),
        (
            PolicyConfig {
                tactile: base
                    .tactile
                    .clone()
                    .map(|t| VitConfig { patch_size: 0, ..t }),
                ..base.clone()
            },
            "tactile_encoder.patch_size = 0",
        ),
        (
            PolicyConfig {
                llm: LlamaConfig {
                    rope_theta: 0.0,
                    ..base.llm.clone()
                },
                ..base.clone()
            },
            "rope_theta = 0",
        ),
        (
            PolicyConfig {
                llm: LlamaConfig {
                    rms_eps: f32::NAN,
                    ..base.llm.clone()
                },
                ..base.clone()
            },
            "rms_norm_eps = NaN",
        ),
        (
            PolicyConfig {
                action_bounds: Bounds {
                    lo: base.action_bounds.hi.clone(),
                    hi: base.action_bounds.lo.clone(),
                    mask: base.action_bounds.mask.clone(),
                    constant: vec![],
                },
                ..base.clone()
            },
            "action.q01[0]",
        ),
    ];
    for (c, want) in cases {
        let e = format!("{:#}", c.validate().unwrap_err());
        assert!(e.contains(want), "{want}: {e}");
    }
}

#[test]
fn counts_overflow_into_an_error() {
    let c = Count::zero().add(&[usize::MAX, usize::MAX]);
    let e = c.at_most(10, |n| format!("x: {n} things")).unwrap_err();
    assert_eq!(
        e.to_string(),
        "x: more than 2^64 things, above the limit of 10"
    );
    assert_eq!(Count::zero().add(&[3, 4]).add(&[5]).0, Some(17));
}

#[test]
fn floats_print_as_written() {
    assert_eq!(show(&serde_json::json!(1e39)), "1e39");
    assert_eq!(show(&serde_json::json!(0.25)), "0.25");
    assert_eq!(show(&serde_json::json!("NaN")), "\"NaN\"");
    assert_eq!(show(&Value::Null), "null");
}
