//! The encoder's gates: linear probes from its pooled embedding on held-out episodes, and
//! the gates a written encoder file records.

use super::*;
use crate::checkpoint::config::VitConfig;
use crate::checkpoint::WeightStore;
use crate::model::layers::Loader;
use crate::model::names::TACTILE_ENCODER;
use crate::model::vit::Vit;
use crate::ops::Ops;
use anyhow::{Context, Result};
use std::path::Path;

/// The pooled embedding `z` (mean over the patch tokens, as the policy pools it) of every
/// sample's raw input, from the encoder file at `path` loaded as a policy loads it.
pub fn pooled_embeddings<O: Ops>(
    ops: &O,
    path: &Path,
    cfg: &VitConfig,
    samples: &[Sample],
) -> Result<Vec<Vec<f64>>> {
    let mut store = WeightStore::new();
    store.add_safetensors(path, TACTILE_ENCODER)?;
    let l = Loader::new(ops, &store);
    let enc = Vit::load(&l, TACTILE_ENCODER, cfg, cfg.depth, true)?;
    samples
        .iter()
        .map(|s| {
            let x = ops.upload(&s.input, cfg.in_chans, cfg.img_size * cfg.img_size)?;
            let tokens = enc.forward(ops, &x, &|_| None)?;
            let z = ops.download(&ops.mean_tokens(&tokens)?)?;
            Ok(z.iter().map(|v| *v as f64).collect())
        })
        .collect()
}

/// Ridge regression from features `x` (standardised on the rows `fit`, a bias added) to
/// targets `y`; the predictions on every row.
pub fn ridge_predict(x: &[Vec<f64>], y: &[Vec<f64>], fit: &[usize], lambda: f64) -> Vec<Vec<f64>> {
    let d = x[0].len();
    let t = y[0].len();
    let nf = fit.len().max(1) as f64;
    let mu: Vec<f64> = (0..d)
        .map(|j| fit.iter().map(|&i| x[i][j]).sum::<f64>() / nf)
        .collect();
    let sd: Vec<f64> = (0..d)
        .map(|j| {
            let v = fit.iter().map(|&i| (x[i][j] - mu[j]).powi(2)).sum::<f64>() / nf;
            v.sqrt().max(1e-12)
        })
        .collect();
    let feat = |i: usize| -> Vec<f64> {
        let mut f: Vec<f64> = (0..d).map(|j| (x[i][j] - mu[j]) / sd[j]).collect();
        f.push(1.0);
        f
    };
    let p = d + 1;
    let mut a = vec![0.0f64; p * p];
    let mut rhs = vec![0.0f64; p * t];
    for &i in fit {
        let f = feat(i);
        for r in 0..p {
            for c in 0..p {
                a[r * p + c] += f[r] * f[c];
            }
            for k in 0..t {
                rhs[r * t + k] += f[r] * y[i][k];
            }
        }
    }
    // The bias is not shrunk.
    for r in 0..d {
        a[r * p + r] += lambda * nf;
    }
    a[d * p + d] += 1e-9;
    // Cholesky: A = L Lᵀ, then two triangular solves per target.
    let mut l = vec![0.0f64; p * p];
    for r in 0..p {
        for c in 0..=r {
            let mut v = a[r * p + c];
            for k in 0..c {
                v -= l[r * p + k] * l[c * p + k];
            }
            l[r * p + c] = if r == c {
                v.max(1e-12).sqrt()
            } else {
                v / l[c * p + c]
            };
        }
    }
    let mut w = vec![0.0f64; p * t];
    for k in 0..t {
        let mut z = vec![0.0f64; p];
        for r in 0..p {
            let mut v = rhs[r * t + k];
            for c in 0..r {
                v -= l[r * p + c] * z[c];
            }
            z[r] = v / l[r * p + r];
        }
        for r in (0..p).rev() {
            let mut v = z[r];
            for c in r + 1..p {
                v -= l[c * p + r] * w[c * t + k];
            }
            w[r * t + k] = v / l[r * p + r];
        }
    }
    (0..x.len())
        .map(|i| {
            let f = feat(i);
            (0..t)
                .map(|k| (0..p).map(|r| f[r] * w[r * t + k]).sum())
                .collect()
        })
        .collect()
}

/// Per target column, over the rows `rows`: R² of `pred` against `y` and the RMSE over the
/// deviation (`None` for a column that does not vary there).
pub(super) fn probe_scores(
    y: &[Vec<f64>],
    pred: &[Vec<f64>],
    rows: &[usize],
) -> Vec<Option<(f64, f64)>> {
    let t = y[0].len();
    let n = rows.len().max(1) as f64;
    (0..t)
        .map(|k| {
            let m = rows.iter().map(|&i| y[i][k]).sum::<f64>() / n;
            let sst = rows.iter().map(|&i| (y[i][k] - m).powi(2)).sum::<f64>();
            let sse = rows
                .iter()
                .map(|&i| (y[i][k] - pred[i][k]).powi(2))
                .sum::<f64>();
            (sst / n > 1e-9).then(|| (1.0 - sse / sst, (sse / sst).sqrt()))
        })
        .collect()
}

/// The [`Gates`] of the encoder at `path` on `samples` (module docs): probes fitted on the
/// episodes but every fifth, scored on those held out.
pub fn check_gates<O: Ops>(
    ops: &O,
    path: &Path,
    cfg: &VitConfig,
    samples: &[Sample],
) -> Result<Gates> {
    let z = pooled_embeddings(ops, path, cfg, samples)?;
    let mut episodes: Vec<usize> = samples.iter().map(|s| s.episode).collect();
    episodes.sort_unstable();
    episodes.dedup();
    let mut held: Vec<usize> = episodes.iter().copied().filter(|e| e % 5 == 4).collect();
    if held.is_empty() && episodes.len() >= 2 {
        held.push(*episodes.last().unwrap());
    }
    let is_held = |e: usize| held.contains(&e);
    let fit: Vec<usize> = (0..samples.len())
        .filter(|&i| !is_held(samples[i].episode))
        .collect();
    let test: Vec<usize> = (0..samples.len())
        .filter(|&i| is_held(samples[i].episode))
        .collect();
    let mut g = Gates {
        train_episodes: episodes.len() - held.len(),
        heldout_episodes: held.len(),
        heldout_frames: test.len(),
        ..Gates::default()
    };
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let mean_norm = z.iter().map(|v| norm(v)).sum::<f64>() / z.len() as f64;
    let dist = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let centroid = |rows: &[usize]| -> Option<Vec<f64>> {
        (!rows.is_empty()).then(|| {
            let mut c = vec![0.0; z[0].len()];
            for &i in rows {
                for (a, b) in c.iter_mut().zip(&z[i]) {
                    *a += b;
                }
            }
            c.iter().map(|v| v / rows.len() as f64).collect()
        })
    };
    // Each episode's free-frame mean (all its frames where it never is free).
    let free_means: Vec<(usize, Vec<f64>)> = episodes
        .iter()
        .filter_map(|&e| {
            let all: Vec<usize> = (0..samples.len())
                .filter(|&i| samples[i].episode == e)
                .collect();
            let free: Vec<usize> = all
                .iter()
                .copied()
                .filter(|&i| !samples[i].in_contact())
                .collect();
            centroid(if free.is_empty() { &all } else { &free }).map(|c| (e, c))
        })
        .collect();
    let contact: Vec<f64> = (0..samples.len())
        .filter(|&i| samples[i].in_contact())
        .filter_map(|i| {
            let (_, c) = free_means.iter().find(|(e, _)| *e == samples[i].episode)?;
            Some(dist(&z[i], c) / mean_norm.max(1e-12))
        })
        .collect();
    g.z_contact_motion =
        (!contact.is_empty()).then(|| contact.iter().sum::<f64>() / contact.len() as f64);
    if !fit.is_empty() && !test.is_empty() {
        let lambda = 1e-3;
        // The wrench.
        let y: Vec<Vec<f64>> = samples.iter().map(|s| s.wrench.to_vec()).collect();
        let pred = ridge_predict(&z, &y, &fit, lambda);
        let each: Vec<Option<(f64, f64)>> = probe_scores(&y, &pred, &test);
        g.wrench_err_each = each.iter().map(|e| e.map_or(f64::NAN, |e| e.1)).collect();
        let errs: Vec<f64> = each.iter().flatten().map(|e| e.1).collect();
        g.wrench_err = (!errs.is_empty()).then(|| errs.iter().sum::<f64>() / errs.len() as f64);
        // The in-hand pose.
        if samples.iter().all(|s| s.inhand.is_some()) {
            let y: Vec<Vec<f64>> = samples.iter().map(|s| s.inhand.unwrap().to_vec()).collect();
            let pred = ridge_predict(&z, &y, &fit, lambda);
            let sc = probe_scores(&y, &pred, &test);
            let off: Vec<f64> = sc[..2].iter().flatten().map(|e| e.0).collect();
            g.offset_r2 = (!off.is_empty()).then(|| off.iter().sum::<f64>() / off.len() as f64);
            g.rot_r2 = sc[2].map(|e| e.0);
            if g.offset_r2.is_some() {
                let mut far = 0.0f64;
                for (a, (_, ca)) in free_means.iter().enumerate() {
                    for (_, cb) in &free_means[a + 1..] {
                        far = far.max(dist(ca, cb));
                    }
                }
                g.z_motion = Some(far / mean_norm.max(1e-12));
            }
        }
    }
    let mut failures = Vec::new();
    match g.offset_r2 {
        Some(r) if r < GATE_OFFSET_R2 => failures.push(format!(
            "in-hand offset probe R² {r:.3} < {GATE_OFFSET_R2} on held-out episodes"
        )),
        _ => {}
    }
    match g.wrench_err {
        Some(e) if e > GATE_WRENCH_ERR => failures.push(format!(
            "wrench probe standardised error {e:.3} > {GATE_WRENCH_ERR} on held-out episodes"
        )),
        None => failures.push(
            "the wrench could not be probed (fewer than two episodes, or it never varies)".into(),
        ),
        _ => {}
    }
    match g.z_motion {
        Some(m) if m < GATE_Z_MOTION => failures.push(format!(
            "z moves by {:.1} % of its norm across the in-hand poses (< {:.0} %)",
            100.0 * m,
            100.0 * GATE_Z_MOTION
        )),
        _ => {}
    }
    g.passed = failures.is_empty();
    g.failures = failures;
    Ok(g)
}

/// The gates' verdict a written encoder file carries (`None` for one written without).
pub fn stored_gates(path: &Path) -> Result<Option<Gates>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    match meta.metadata().as_ref().and_then(|m| m.get(GATES_KEY)) {
        Some(s) => Ok(Some(serde_json::from_str(s).with_context(|| {
            format!("{}: {GATES_KEY} is not a gates record", path.display())
        })?)),
        None => Ok(None),
    }
}
