//! Per-feature statistics (`meta/stats.json`): mean, std, min, max and quantiles.

use super::*;
use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder};
use arrow_array::ArrayRef;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::sync::Arc;

pub const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// One feature's statistics as lerobot stores them: per dimension (images: per channel, over
/// pixels scaled to [0, 1]).
#[derive(Clone, Debug, Default)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: usize,
    pub q: Vec<Vec<f64>>,
    pub image: bool,
}

pub(super) fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

impl FeatureStats {
    /// Over `rows` rows of `width` values.
    pub fn numeric(v: &[f64], width: usize) -> FeatureStats {
        let rows = if width == 0 { 0 } else { v.len() / width };
        let mut s = FeatureStats {
            count: rows,
            q: vec![Vec::new(); QUANTILES.len()],
            ..Default::default()
        };
        for d in 0..width {
            let mut col: Vec<f64> = (0..rows).map(|r| v[r * width + d]).collect();
            let n = col.len().max(1) as f64;
            let mean = col.iter().sum::<f64>() / n;
            let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
            col.sort_by(|a, b| a.total_cmp(b));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            s.min.push(col.first().copied().unwrap_or(0.0));
            s.max.push(col.last().copied().unwrap_or(0.0));
            for (i, (q, _)) in QUANTILES.iter().enumerate() {
                s.q[i].push(if col.is_empty() {
                    0.0
                } else {
                    quantile(&col, *q)
                });
            }
        }
        s
    }

    /// From per-channel histograms of 8-bit values, over `count` images.
    pub fn image(hist: &[[u64; 256]; 3], count: usize) -> FeatureStats {
        let mut s = FeatureStats {
            count,
            q: vec![Vec::new(); QUANTILES.len()],
            image: true,
            ..Default::default()
        };
        for h in hist {
            let n: u64 = h.iter().sum();
            let nf = n.max(1) as f64;
            let mean = h
                .iter()
                .enumerate()
                .map(|(v, &c)| v as f64 * c as f64)
                .sum::<f64>()
                / nf;
            let var = h
                .iter()
                .enumerate()
                .map(|(v, &c)| (v as f64 - mean).powi(2) * c as f64)
                .sum::<f64>()
                / nf;
            let min = h.iter().position(|&c| c > 0).unwrap_or(0) as f64;
            let max = h.iter().rposition(|&c| c > 0).unwrap_or(0) as f64;
            // The value at sorted position p (0-based), as numpy's linear quantile reads it.
            let at = |p: u64| -> f64 {
                let mut acc = 0;
                for (v, &c) in h.iter().enumerate() {
                    acc += c;
                    if acc > p {
                        return v as f64;
                    }
                }
                255.0
            };
            s.mean.push(mean / 255.0);
            s.std.push(var.sqrt() / 255.0);
            s.min.push(min / 255.0);
            s.max.push(max / 255.0);
            for (i, (q, _)) in QUANTILES.iter().enumerate() {
                let pos = q * (n.max(1) - 1) as f64;
                let lo = pos.floor() as u64;
                let (a, b) = (at(lo), at((lo + 1).min(n.max(1) - 1)));
                s.q[i].push((a + (b - a) * (pos - lo as f64)) / 255.0);
            }
        }
        s
    }

    fn shaped(&self, v: &[f64]) -> Value {
        if self.image {
            json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
        } else {
            json!(v)
        }
    }

    /// The `stats.json` entry.
    pub fn to_json(&self) -> Value {
        let mut m = serde_json::Map::new();
        m.insert("min".into(), self.shaped(&self.min));
        m.insert("max".into(), self.shaped(&self.max));
        m.insert("mean".into(), self.shaped(&self.mean));
        m.insert("std".into(), self.shaped(&self.std));
        m.insert("count".into(), json!([self.count]));
        for (i, (_, name)) in QUANTILES.iter().enumerate() {
            m.insert((*name).into(), self.shaped(&self.q[i]));
        }
        Value::Object(m)
    }

    /// The `(name, values)` of each statistic, `count` last.
    pub fn entries(&self) -> Vec<(&'static str, &[f64])> {
        let mut v: Vec<(&'static str, &[f64])> = vec![
            ("min", &self.min),
            ("max", &self.max),
            ("mean", &self.mean),
            ("std", &self.std),
        ];
        for (i, (_, name)) in QUANTILES.iter().enumerate() {
            v.push((name, &self.q[i]));
        }
        v
    }
}

/// Per-episode statistics columns (`stats/<feature>/<stat>`), one row per episode: images as
/// `[[[c0]], [[c1]], [[c2]]]`, others as lists, `count` as a one-element list.
pub fn stats_columns(
    features: &BTreeMap<String, Feature>,
    per_episode: &[BTreeMap<String, FeatureStats>],
) -> Vec<(String, ArrayRef)> {
    let mut out = Vec::new();
    for (k, f) in features {
        if !per_episode.iter().all(|e| e.contains_key(k)) {
            continue;
        }
        let first = &per_episode[0][k];
        for (i, (name, _)) in first.entries().into_iter().enumerate() {
            let col: ArrayRef = if f.is_image() {
                let mut b =
                    ListBuilder::new(ListBuilder::new(ListBuilder::new(Float64Builder::new())));
                for e in per_episode {
                    let vals = e[k].entries()[i].1;
                    for &x in vals {
                        b.values().values().values().append_value(x);
                        b.values().values().append(true);
                        b.values().append(true);
                    }
                    b.append(true);
                }
                Arc::new(b.finish())
            } else {
                let mut b = ListBuilder::new(Float64Builder::new());
                for e in per_episode {
                    b.values().append_slice(e[k].entries()[i].1);
                    b.append(true);
                }
                Arc::new(b.finish())
            };
            out.push((format!("stats/{k}/{name}"), col));
        }
        let mut b = ListBuilder::new(Int64Builder::new());
        for e in per_episode {
            b.values().append_value(e[k].count as i64);
            b.append(true);
        }
        out.push((format!("stats/{k}/count"), Arc::new(b.finish())));
    }
    out
}
