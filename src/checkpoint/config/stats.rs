//! Dataset statistics (`dataset_statistics.json`): the action and proprio bounds and how
//! actions are normalised with them.

use super::*;
use anyhow::{anyhow, ensure, Result};
use serde_json::Value;

impl Bounds {
    /// One side of a statistics entry; `at` is `file: key.action`. Every array that is present
    /// (`mean`, `std`, `min`, `max`, `q01`, `q99`) is checked, not only the two bounds used, so
    /// that a corrupt file is refused whichever normalisation reads it.
    pub(super) fn from_json(v: &Value, norm: Normalization, at: &str) -> Result<Self> {
        let o = v
            .as_object()
            .ok_or_else(|| anyhow!("{at} = {} is not an object", show(v)))?;
        let (lo_k, hi_k) = norm.keys();
        let path = path_of(at);
        let mut arrays: Vec<(&str, Vec<f64>)> = Vec::new();
        for k in STAT_KEYS {
            let Some(a) = o.get(k) else { continue };
            let a = a
                .as_array()
                .ok_or_else(|| anyhow!("{at}.{k} = {} is not an array", show(a)))?;
            let vals = a
                .iter()
                .enumerate()
                .map(|(i, x)| {
                    x.as_f64()
                        .filter(|x| x.is_finite() && x.abs() <= MAX_STAT)
                        .ok_or_else(|| {
                            anyhow!(
                                "{at}.{k}[{i}] = {} is not a finite value within ±{MAX_STAT:e}",
                                show(x)
                            )
                        })
                })
                .collect::<Result<Vec<f64>>>()?;
            arrays.push((k, vals));
        }
        let get = |k: &str| arrays.iter().find(|(n, _)| *n == k).map(|(_, v)| v);
        let lo = get(lo_k).ok_or_else(|| anyhow!("{at} has no `{lo_k}`"))?;
        let hi = get(hi_k).ok_or_else(|| anyhow!("{at} has no `{hi_k}`"))?;
        let n = lo.len();
        ensure!(n > 0, "{at}.{lo_k} is empty");
        for (k, a) in &arrays {
            ensure!(
                a.len() == n,
                "{at}.{k} has {} values but {lo_k} has {n}",
                a.len()
            );
        }
        // Orderings the data implies. The bounds used must satisfy lo ≤ hi exactly (an
        // inverted pair flips the sign of the unnormalised action and can make hi − lo + 1e-8
        // zero); the others get a little slack for values rounded when the file was written.
        let slack = |a: f64, b: f64| 1e-6 * (1.0 + a.abs().max(b.abs()));
        for i in 0..n {
            ensure!(
                lo[i] <= hi[i],
                "{at}.{lo_k}[{i}] = {} is above {path}.{hi_k}[{i}] = {}",
                lo[i],
                hi[i]
            );
            let chain = ["min", "q01", "q99", "max"];
            for (j, a) in chain.iter().enumerate() {
                for b in &chain[j + 1..] {
                    if let (Some(x), Some(y)) = (get(a), get(b)) {
                        ensure!(
                            x[i] <= y[i] + slack(x[i], y[i]),
                            "{at}.{a}[{i}] = {} is above {path}.{b}[{i}] = {}",
                            x[i],
                            y[i]
                        );
                    }
                }
            }
            if let (Some(m), Some(mn), Some(mx)) = (get("mean"), get("min"), get("max")) {
                ensure!(
                    m[i] >= mn[i] - slack(m[i], mn[i]) && m[i] <= mx[i] + slack(m[i], mx[i]),
                    "{at}.mean[{i}] = {} is outside {path}.min[{i}] = {} .. max[{i}] = {}",
                    m[i],
                    mn[i],
                    mx[i]
                );
            }
            if let Some(s) = get("std") {
                // No supported normalisation divides by std (both use bounds), so std = 0 is
                // valid for a dim that never moves; it must not be negative, and it cannot be
                // 0 while the samples span a range.
                ensure!(s[i] >= 0.0, "{at}.std[{i}] = {} is negative", s[i]);
                if let (Some(mn), Some(mx)) = (get("min"), get("max")) {
                    ensure!(
                        s[i] > 0.0 || mx[i] - mn[i] <= slack(mn[i], mx[i]),
                        "{at}.std[{i}] = 0 but {path}.min[{i}] = {} < max[{i}] = {}: the \
                         statistics contradict each other",
                        mn[i],
                        mx[i]
                    );
                }
            }
        }
        let mask = match o.get("mask") {
            None => vec![true; n],
            Some(m) => {
                let m = m
                    .as_array()
                    .ok_or_else(|| anyhow!("{at}.mask = {} is not an array", show(m)))?;
                ensure!(
                    m.len() == n,
                    "{at}.mask has {} entries for {n} dims",
                    m.len()
                );
                m.iter()
                    .enumerate()
                    .map(|(i, b)| {
                        b.as_bool().ok_or_else(|| {
                            anyhow!("{at}.mask[{i}] = {} is not true or false", show(b))
                        })
                    })
                    .collect::<Result<_>>()?
            }
        };
        let constant = match (get("min"), get("max")) {
            (Some(mn), Some(mx)) => mn
                .iter()
                .zip(mx)
                .map(|(&a, &b)| (a == b).then_some(a as f32))
                .collect(),
            _ => Vec::new(),
        };
        let b = Bounds {
            lo: lo.iter().map(|&x| x as f32).collect(),
            hi: hi.iter().map(|&x| x as f32).collect(),
            mask,
            constant,
        };
        b.validate(at, norm)?;
        Ok(b)
    }

    /// The stored bounds: one value per dim in each, finite, within ±1e6, lo ≤ hi. A dim with
    /// lo == hi is accepted: OFT's `+ 1e-8` keeps the division finite, `unnormalize` gives the
    /// constant back and `normalize` saturates at ±1, as in training.
    pub fn validate(&self, at: &str, norm: Normalization) -> Result<()> {
        let (lo_k, hi_k) = norm.keys();
        let path = path_of(at);
        let n = self.lo.len();
        ensure!(n > 0, "{at}.{lo_k} is empty");
        ensure!(
            self.hi.len() == n && self.mask.len() == n,
            "{at}: {lo_k} has {n} values, {hi_k} {} and mask {}",
            self.hi.len(),
            self.mask.len()
        );
        for i in 0..n {
            for (k, x) in [(lo_k, self.lo[i]), (hi_k, self.hi[i])] {
                ensure!(
                    x.is_finite() && x.abs() as f64 <= MAX_STAT,
                    "{at}.{k}[{i}] = {x} is not a finite value within ±{MAX_STAT:e}"
                );
            }
            ensure!(
                self.lo[i] <= self.hi[i],
                "{at}.{lo_k}[{i}] = {} is above {path}.{hi_k}[{i}] = {}",
                self.lo[i],
                self.hi[i]
            );
        }
        Ok(())
    }

    /// OFT's `normalize_proprio`: `clip(where(mask, 2·(p − lo)/(hi − lo + 1e-8) − 1, p), −1, 1)`.
    pub fn normalize(&self, p: &[f32]) -> Vec<f32> {
        p.iter()
            .enumerate()
            .map(|(i, &x)| {
                let y = if self.mask[i] {
                    2.0 * (x - self.lo[i]) / (self.hi[i] - self.lo[i] + 1e-8) - 1.0
                } else {
                    x
                };
                y.clamp(-1.0, 1.0)
            })
            .collect()
    }

    /// `0.5·(x + 1)·(hi − lo + 1e-8) + lo` where masked, else `x`; an unmasked dim that never
    /// varied in the statistics gives its constant (see [`Bounds::constant`]).
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                if self.mask[i] {
                    0.5 * (v + 1.0) * (self.hi[i] - self.lo[i] + 1e-8) + self.lo[i]
                } else if let Some(Some(c)) = self.constant.get(i) {
                    *c
                } else {
                    v
                }
            })
            .collect()
    }
}
