//! A backend that computes nothing and counts: FLOPs of every op and parameters uploaded. Run
//! the real model code on it to get exact per-step work and per-component parameter counts.

use crate::ops::{Act, AttnParams, HostWeight, Ops, RopeParams};
use anyhow::{ensure, Result};
use std::cell::Cell;

#[derive(Default)]
pub struct CountOps {
    pub flops: Cell<f64>,
    pub params: Cell<u64>,
}

impl CountOps {
    fn add(&self, f: f64) {
        self.flops.set(self.flops.get() + f);
    }
    pub fn take_flops(&self) -> f64 {
        self.flops.replace(0.0)
    }
}

type T = (usize, usize);

impl Ops for CountOps {
    type Tensor = T;
    type Weight = T;

    fn describe(&self) -> String {
        "flop counter".into()
    }
    fn upload(&self, data: &[f32], rows: usize, cols: usize) -> Result<T> {
        ensure!(data.len() == rows * cols, "upload: shape mismatch");
        self.params.set(self.params.get() + data.len() as u64);
        Ok((rows, cols))
    }
    fn download(&self, t: &T) -> Result<Vec<f32>> {
        Ok(vec![0.0; t.0 * t.1])
    }
    fn shape(&self, t: &T) -> (usize, usize) {
        *t
    }
    fn upload_weight(&self, w: &HostWeight<'_>) -> Result<T> {
        self.params
            .set(self.params.get() + (w.rows * w.cols) as u64);
        Ok((w.rows, w.cols))
    }
    fn weight_shape(&self, w: &T) -> (usize, usize) {
        *w
    }
    fn linear(&self, x: &T, w: &T, _b: Option<&T>, _a: Act) -> Result<T> {
        ensure!(
            x.1 == w.1,
            "linear: x [{}, {}] vs W [{}, {}]",
            x.0,
            x.1,
            w.0,
            w.1
        );
        self.add(2.0 * (x.0 * x.1 * w.0) as f64);
        Ok((x.0, w.0))
    }
    fn lora_linear(&self, x: &T, w: &T, b: Option<&T>, a: &T, _bm: &T, _s: f32) -> Result<T> {
        self.add(2.0 * (x.0 * a.0 * (x.1 + w.0)) as f64);
        self.linear(x, w, b, Act::None)
    }
    fn patch_embed(&self, img: &T, h: usize, wd: usize, p: usize, w: &T, _b: &T) -> Result<T> {
        let n = (h / p) * (wd / p);
        self.add(2.0 * (n * img.0 * p * p * w.0) as f64);
        Ok((n, w.0))
    }
    fn layernorm(&self, x: &T, _w: &T, _b: &T, _e: f32) -> Result<T> {
        self.add(8.0 * (x.0 * x.1) as f64);
        Ok(*x)
    }
    fn layernorm_film(&self, x: &T, _w: &T, _b: &T, _g: &T, _be: &T, _e: f32) -> Result<T> {
        self.add(10.0 * (x.0 * x.1) as f64);
        Ok(*x)
    }
    fn rmsnorm(&self, x: &T, _w: &T, _e: f32) -> Result<T> {
        self.add(4.0 * (x.0 * x.1) as f64);
        Ok(*x)
    }
    fn attention(&self, q: &T, k: &T, _v: &T, p: &AttnParams) -> Result<T> {
        // QKᵀ and PV, plus the softmax (≈5 flops per score).
        self.add((q.0 * k.0 * p.num_heads) as f64 * (4.0 * p.head_dim as f64 + 5.0));
        Ok((q.0, p.num_heads * p.head_dim))
    }
    fn rope(&self, x: &T, p: &RopeParams) -> Result<T> {
        // Only the rotated heads (a fused QKV's V columns are copied).
        self.add(3.0 * (x.0 * p.num_heads * p.head_dim) as f64);
        Ok(*x)
    }
    fn activation(&self, x: &T, _a: Act) -> Result<T> {
        self.add(8.0 * (x.0 * x.1) as f64);
        Ok(*x)
    }
    fn silu_mul(&self, gu: &T) -> Result<T> {
        self.add(6.0 * (gu.0 * gu.1 / 2) as f64);
        Ok((gu.0, gu.1 / 2))
    }
    fn residual(&self, x: &T, _y: &T, _s: Option<&T>) -> Result<T> {
        self.add(2.0 * (x.0 * x.1) as f64);
        Ok(*x)
    }
    fn film(&self, x: &T, _g: &T, _b: &T) -> Result<T> {
        self.add(2.0 * (x.0 * x.1) as f64);
        Ok(*x)
    }
    fn mean_tokens(&self, x: &T) -> Result<T> {
        self.add((x.0 * x.1) as f64);
        Ok((1, x.1))
    }
    fn concat_tokens(&self, parts: &[&T]) -> Result<T> {
        Ok((parts.iter().map(|p| p.0).sum(), parts[0].1))
    }
    fn concat_channels(&self, parts: &[&T]) -> Result<T> {
        Ok((parts[0].0, parts.iter().map(|p| p.1).sum()))
    }
    fn reshape(&self, x: &T, rows: usize, cols: usize) -> Result<T> {
        ensure!(x.0 * x.1 == rows * cols, "reshape");
        Ok((rows, cols))
    }
    fn slice_tokens(&self, x: &T, start: usize, len: usize) -> Result<T> {
        ensure!(start + len <= x.0, "slice_tokens");
        Ok((len, x.1))
    }
    fn gather_rows(&self, table: &T, ids: &[u32]) -> Result<T> {
        Ok((ids.len(), table.1))
    }
}
