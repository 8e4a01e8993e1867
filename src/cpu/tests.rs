//! The CPU ops give the same bits whatever the thread count and however the work is split,
//! and the same bits with weights kept widened or packed.

use super::*;
use crate::rng::SplitMix64;

fn t(rng: &mut SplitMix64, rows: usize, cols: usize, scale: f32) -> CpuTensor {
    CpuTensor::new(rng.vec(rows * cols, scale), rows, cols).unwrap()
}

fn w(ops: &CpuOps, rng: &mut SplitMix64, dtype: DType, rows: usize, cols: usize) -> CpuWeight {
    let hw = HostWeight::from_f32(dtype, rows, cols, &rng.vec(rows * cols, 0.1));
    ops.upload_weight(&hw).unwrap()
}

fn bits(t: &CpuTensor) -> Vec<u32> {
    t.data.iter().map(|v| v.to_bits()).collect()
}

/// Every op on shapes below and above the threshold for splitting, as bit patterns.
fn run_all(ops: &CpuOps) -> Vec<(String, Vec<u32>)> {
    let mut out = Vec::new();
    let mut rng = SplitMix64::new(11);
    for (m, k, n) in [(1, 64, 96), (3, 600, 1100), (70, 384, 1536), (257, 96, 40)] {
        let x = t(&mut rng, m, k, 1.0);
        let b = t(&mut rng, 1, n, 0.1);
        let res = t(&mut rng, m, n, 1.0);
        let s = t(&mut rng, 1, n, 0.5);
        for dtype in DType::ALL {
            let wt = w(ops, &mut rng, dtype, n, k);
            for act in [Act::None, Act::Gelu, Act::Silu] {
                let y = ops.linear(&x, &wt, Some(&b), act).unwrap();
                out.push((format!("linear {m}x{k}x{n} {dtype} {act:?}"), bits(&y)));
            }
            let y = ops
                .linear_residual(&x, &wt, Some(&b), &res, Some(&s))
                .unwrap();
            out.push((format!("linear_residual {m}x{k}x{n} {dtype}"), bits(&y)));
        }
    }
    for (rows, cols) in [(5, 48), (300, 384), (600, 1024)] {
        let x = t(&mut rng, rows, cols, 2.0);
        let y = t(&mut rng, rows, cols, 1.0);
        let g = t(&mut rng, 1, cols, 0.3);
        let be = t(&mut rng, 1, cols, 0.3);
        let tag = format!("{rows}x{cols}");
        let r = |name: &str, v: CpuTensor| (format!("{name} {tag}"), bits(&v));
        out.push(r("layernorm", ops.layernorm(&x, &g, &be, 1e-6).unwrap()));
        out.push(r(
            "layernorm_film",
            ops.layernorm_film(&x, &g, &be, &y.row(0).to_vec().into_row(), &g, 1e-6)
                .unwrap(),
        ));
        out.push(r("rmsnorm", ops.rmsnorm(&x, &g, 1e-6).unwrap()));
        out.push(r("activation", ops.activation(&x, Act::GeluTanh).unwrap()));
        out.push(r("silu_mul", ops.silu_mul(&x).unwrap()));
        out.push(r("residual", ops.residual(&x, &y, Some(&g)).unwrap()));
        out.push(r("residual none", ops.residual(&x, &y, None).unwrap()));
        out.push(r("film", ops.film(&x, &g, &be).unwrap()));
        out.push(r("mean_tokens", ops.mean_tokens(&x).unwrap()));
        out.push(r("concat_tokens", ops.concat_tokens(&[&x, &y]).unwrap()));
        out.push(r(
            "concat_channels",
            ops.concat_channels(&[&x, &y]).unwrap(),
        ));
        let rp = RopeParams {
            num_heads: (cols / 32).max(2) - 1,
            head_dim: 32,
            theta: 10000.0,
            pos_offset: 3,
        };
        out.push(r("rope", ops.rope(&x, &rp).unwrap()));
    }
    for (lq, lk, h, hk, hd, causal) in [
        (4, 4, 2, 2, 8, false),
        (257, 257, 6, 6, 64, false),
        (590, 590, 16, 16, 64, true),
        (37, 120, 8, 2, 32, true),
    ] {
        let q = t(&mut rng, lq, h * hd, 1.0);
        let k = t(&mut rng, lk, hk * hd, 1.0);
        let v = t(&mut rng, lk, hk * hd, 1.0);
        let p = AttnParams {
            num_kv_heads: hk,
            causal,
            ..AttnParams::new(h, hd)
        };
        let a = ops.attention(&q, &k, &v, &p).unwrap();
        out.push((format!("attention {lq}x{lk} {h}/{hk} {causal}"), bits(&a)));
    }
    out
}

trait IntoRow {
    fn into_row(self) -> CpuTensor;
}

impl IntoRow for Vec<f32> {
    fn into_row(self) -> CpuTensor {
        let n = self.len();
        CpuTensor::new(self, 1, n).unwrap()
    }
}

fn same(a: &[(String, Vec<u32>)], b: &[(String, Vec<u32>)], what: &str) {
    assert_eq!(a.len(), b.len());
    for ((name, x), (_, y)) in a.iter().zip(b) {
        assert!(x == y, "{name}: {what} changed the result");
    }
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let base = run_all(&CpuOps::with_profile(false));
    for n in [1, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap();
        let other = pool.install(|| run_all(&CpuOps::with_profile(false)));
        same(&base, &other, &format!("{n} threads"));
    }
}

#[test]
fn packed_weights_give_the_widened_results() {
    let wide = run_all(&CpuOps::with_profile(false));
    let packed = run_all(&CpuOps::with_profile(false).with_widen_budget(0));
    same(&wide, &packed, "keeping weights packed");
    let ops = CpuOps::with_profile(false).with_widen_budget(0);
    let mut rng = SplitMix64::new(3);
    let table = w(&ops, &mut rng, DType::BF16, 50, 40);
    assert!(table.wide().is_none());
    let g = ops.gather_rows(&table, &[7, 0, 49]).unwrap();
    assert_eq!(g.row(0), &table.rows_f32(7, 1)[..]);
    assert_eq!(g.row(2), &table.rows_f32(49, 1)[..]);
}

#[test]
fn attention_does_not_depend_on_the_query_blocks() {
    let mut rng = SplitMix64::new(5);
    for (lq, lk, causal) in [(257, 257, false), (96, 200, true), (64, 64, true)] {
        let (h, hd) = (4, 64);
        let q = t(&mut rng, lq, h * hd, 1.0);
        let k = t(&mut rng, lk, h * hd, 1.0);
        let v = t(&mut rng, lk, h * hd, 1.0);
        let p = AttnParams {
            causal,
            ..AttnParams::new(h, hd)
        };
        let one = attention::attention_split(&q, &k, &v, &p, Some(1)).unwrap();
        for blocks in [2, 5, lq / 2] {
            let split = attention::attention_split(&q, &k, &v, &p, Some(blocks)).unwrap();
            assert!(
                bits(&one) == bits(&split),
                "{lq}x{lk} causal {causal}: {blocks} blocks"
            );
        }
        // And against softmax(q·kᵀ)·v summed naively in f64.
        let offset = lk - lq.min(lk);
        for (i, hh) in [(0, 0), (lq / 2, 1), (lq - 1, h - 1)] {
            let visible = if causal { i + offset + 1 } else { lk };
            let dot = |j: usize| -> f64 {
                (0..hd)
                    .map(|d| q.row(i)[hh * hd + d] as f64 * k.row(j)[hh * hd + d] as f64)
                    .sum::<f64>()
                    * p.scale as f64
            };
            let sc: Vec<f64> = (0..visible).map(dot).collect();
            let mx = sc.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = sc.iter().map(|s| (s - mx).exp()).collect();
            let sum: f64 = e.iter().sum();
            for d in 0..hd {
                let want: f64 = (0..visible)
                    .map(|j| e[j] / sum * v.row(j)[hh * hd + d] as f64)
                    .sum();
                let got = one.row(i)[hh * hd + d] as f64;
                assert!(
                    (got - want).abs() < 1e-5,
                    "row {i} head {hh}: {got} vs {want}"
                );
            }
        }
    }
}

/// GFLOP/s of faer on the products of a small-tacfilm step, weight `[N, K]` as stored and
/// transposed to `[K, N]`: `cargo test --release --lib cpu::tests::product_speed -- --ignored --nocapture`.
#[test]
#[ignore]
fn product_speed() {
    use faer::{linalg::matmul::matmul, Accum, MatMut, MatRef, Par};
    let mut rng = SplitMix64::new(1);
    for (m, k, n) in [
        (257, 384, 1152),
        (257, 384, 1536),
        (257, 1536, 384),
        (590, 1024, 3072),
        (590, 1024, 5632),
        (590, 2816, 1024),
    ] {
        let x = rng.vec(m * k, 1.0);
        let w = rng.vec(n * k, 1.0);
        let mut wt = vec![0.0f32; k * n];
        for i in 0..n {
            for j in 0..k {
                wt[j * n + i] = w[i * k + j];
            }
        }
        let mut out = vec![0.0f32; m * n];
        let mut out2 = vec![0.0f32; m * n];
        let xm = MatRef::from_row_major_slice(&x, m, k);
        let time = |f: &mut dyn FnMut()| {
            f();
            let reps = 5;
            let t = std::time::Instant::now();
            for _ in 0..reps {
                f();
            }
            2.0 * (m * n * k) as f64 * reps as f64 / t.elapsed().as_secs_f64() / 1e9
        };
        let a = time(&mut || {
            let wm = MatRef::from_row_major_slice(&w, n, k);
            matmul(
                MatMut::from_row_major_slice_mut(&mut out, m, n),
                Accum::Replace,
                xm,
                wm.transpose(),
                1.0f32,
                Par::rayon(0),
            )
        });
        let b = time(&mut || {
            let wm = MatRef::from_row_major_slice(&wt, k, n);
            matmul(
                MatMut::from_row_major_slice_mut(&mut out2, m, n),
                Accum::Replace,
                xm,
                wm,
                1.0f32,
                Par::rayon(0),
            )
        });
        let same = out
            .iter()
            .zip(&out2)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        println!("{m}x{k}x{n}: W [N,K] {a:.0} GFLOP/s, W [K,N] {b:.0} GFLOP/s, same bits {same}");
    }
}
