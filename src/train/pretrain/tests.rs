use super::*;

#[test]
fn folding_the_normalisation_is_the_same_patch_embedding_on_raw_input() {
    // 3 outputs, 2 channels, 2×2 patch: W·((x − μ)/σ) + b == W'·x + b'.
    let (d, c, pp) = (3usize, 2usize, 4usize);
    let mut rng = SplitMix64::new(5);
    let mut r = || (rng.below(2001) as f64 / 1000.0 - 1.0) as f32;
    let w: Vec<f32> = (0..d * c * pp).map(|_| r()).collect();
    let b: Vec<f32> = (0..d).map(|_| r()).collect();
    let x: Vec<f32> = (0..c * pp).map(|_| 0.5 + 0.01 * r()).collect();
    let (mean, std) = (vec![0.498, 0.503], vec![0.004, 0.02]);
    let apply = |w: &[f32], b: &[f32], x: &[f64]| -> Vec<f64> {
        (0..d)
            .map(|o| {
                b[o] as f64
                    + (0..c * pp)
                        .map(|k| w[o * c * pp + k] as f64 * x[k])
                        .sum::<f64>()
            })
            .collect()
    };
    let xn: Vec<f64> = x
        .iter()
        .enumerate()
        .map(|(k, v)| (*v as f64 - mean[k / pp]) / std[k / pp])
        .collect();
    let want = apply(&w, &b, &xn);
    let (mut w2, mut b2) = (w.clone(), b.clone());
    fold_normalisation(&mut w2, &mut b2, &mean, &std).unwrap();
    let raw: Vec<f64> = x.iter().map(|v| *v as f64).collect();
    let got = apply(&w2, &b2, &raw);
    for (a, e) in got.iter().zip(&want) {
        // f32 weights of up to 1/0.004 = 250 times the input: a few 1e-5 relative.
        assert!(
            (a - e).abs() < 1e-4 * (1.0 + e.abs()),
            "{got:?} vs {want:?}"
        );
    }
    // 24 weights are no whole number of rows for 5 outputs of 2 channels.
    assert!(fold_normalisation(&mut w2, &mut [0.0; 5], &mean, &std).is_err());
}

#[test]
fn channel_stats_are_per_channel_with_a_floor() {
    let f = [0.5f32, 0.5, 0.5, 0.5, 0.0, 1.0, 0.0, 1.0];
    let (m, s) = channel_stats(&[&f], 2);
    assert_eq!(m, vec![0.5, 0.5]);
    assert_eq!(s[0], 1e-3, "a constant channel keeps the floor");
    assert!((s[1] - 0.5).abs() < 1e-12);
}

#[test]
fn the_ridge_probe_recovers_a_linear_target_and_not_noise() {
    let mut rng = SplitMix64::new(11);
    let mut r = || rng.below(10_001) as f64 / 10_000.0 - 0.5;
    let n = 200;
    let x: Vec<Vec<f64>> = (0..n).map(|_| (0..5).map(|_| r()).collect()).collect();
    // y0 linear in x, y1 independent noise.
    let y: Vec<Vec<f64>> = x
        .iter()
        .map(|f| vec![3.0 * f[0] - 2.0 * f[3] + 0.7, r()])
        .collect();
    let fit: Vec<usize> = (0..150).collect();
    let test: Vec<usize> = (150..n).collect();
    let pred = ridge_predict(&x, &y, &fit, 1e-6);
    let sc = probe_scores(&y, &pred, &test);
    let (r2, err) = sc[0].unwrap();
    assert!(r2 > 0.999 && err < 0.03, "{r2} {err}");
    let (r2, err) = sc[1].unwrap();
    assert!(
        r2 < 0.2 && err > 0.9,
        "noise is not predictable: {r2} {err}"
    );
    // A column that never varies has no score.
    let flat: Vec<Vec<f64>> = x.iter().map(|_| vec![1.0]).collect();
    assert!(probe_scores(&flat, &flat, &test)[0].is_none());
}

#[test]
fn supervised_targets_are_standardised_and_carry_the_inhand_pose() {
    let s = |f: f64, x: f64| Sample {
        input: vec![],
        wrench: [0.0, 0.0, f, 0.0, 0.0, 0.0],
        inhand: Some([x, 0.0, 0.0]),
        episode: 0,
    };
    let t = supervised_targets(&[s(0.0, -1.0), s(2.0, 1.0)]);
    assert_eq!(t[0].len(), 9);
    assert_eq!(t[0][2], -1.0);
    assert_eq!(t[1][2], 1.0);
    assert_eq!(t[1][6], 1.0);
    // The constant components stay at zero.
    assert_eq!(t[0][0], 0.0);
    assert!(s(2.0, 0.0).in_contact() && !s(0.5, 0.0).in_contact());
}
