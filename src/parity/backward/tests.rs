use super::*;
use crate::dtype::DType;
use crate::ops::backward::{AdamW as AdamWParams, LinearWants};
use crate::parity::AttnShape;
use crate::rng::SplitMix64;

const B: Mode = Mode::Backward;

/// Every op's thresholds, pinned: a change here is a change of what parity accepts.
#[test]
fn tolerances_are_as_documented() {
    let pinned = |op: BackwardOp| match op.name() {
        "linear_backward"
        | "lora_linear_backward"
        | "linear_residual_backward"
        | "patch_embed_backward"
        | "attention_backward" => (1e-9, 1e-4),
        "layernorm_backward" | "layernorm_film_backward" | "rmsnorm_backward" => (1e-10, 5e-5),
        "attention_with_stats" => (1e-10, 5e-4),
        "rope_backward" | "residual_backward" | "film_backward" | "mean_tokens_backward" => {
            (1e-12, 1e-6)
        }
        "activation_backward" => (1e-10, 1e-5),
        "silu_mul_backward" => (1e-11, 5e-6),
        "l1_loss" => (1e-10, 1e-5),
        "adamw" => (1e-12, 1e-6),
        "sum_squares" | "clip_grad_norm" => (1e-11, 5e-6),
        "concat_tokens_backward"
        | "concat_channels_backward"
        | "slice_tokens_backward"
        | "gather_rows_backward"
        | "accumulate"
        | "scale_in_place"
        | "zeros"
        | "weight_from_tensor" => (0.0, 0.0),
        other => panic!("no pinned tolerance for {other}"),
    };
    for op in BackwardOp::ALL {
        let t = tolerance(op);
        assert_eq!((t.nmse, t.max_abs), pinned(op), "{op}");
    }
}

#[test]
fn op_names_parse_and_a_misspelled_one_is_an_error() {
    for op in BackwardOp::ALL {
        assert_eq!(op.name().parse::<BackwardOp>().unwrap(), op);
    }
    for bad in ["", "linear", "linear_backwards", "AdamW", "adamw ", "sgd"] {
        let e = bad.parse::<BackwardOp>().unwrap_err();
        assert!(
            format!("{e}").contains("no backward op named"),
            "{bad:?}: {e}"
        );
    }
    let mut names: Vec<_> = BackwardOp::ALL.iter().map(|o| o.name()).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), BackwardOp::ALL.len());
}

/// Every op has cases, every op reading a weight has them in every dtype, every case of the
/// one list whose op has a backward is checked backward, and no case is listed twice.
#[test]
fn every_op_has_cases_in_every_dtype_it_reads() {
    for real in [false, true] {
        let list = cases(real);
        for op in BackwardOp::ALL {
            assert!(
                list.iter().any(|c| c.backward_op() == Some(op)),
                "no case for {op}"
            );
        }
        for op in [
            "linear_backward",
            "lora_linear_backward",
            "linear_residual_backward",
        ] {
            for dtype in DType::ALL {
                assert!(
                    list.iter()
                        .any(|c| c.op(B) == Some(op) && c.dtype(B) == dtype),
                    "no {dtype} case for {op}"
                );
            }
        }
        let key = |c: &Case| (c.op(B), c.dtype(B).name(), c.shape(B));
        let mut keys: Vec<_> = list.iter().map(key).collect();
        let n = keys.len();
        keys.sort();
        keys.dedup();
        assert_eq!(keys.len(), n, "a case is listed twice");
        for c in super::super::cases::all(real) {
            if c.backward_op().is_some() {
                assert!(
                    list.iter().any(|b| key(b) == key(&c)),
                    "the backward of {:?} {} is not in the list",
                    c.op(Mode::Forward),
                    c.shape(Mode::Forward)
                );
            }
        }
    }
    assert!(cases(false).len() > 150, "{} cases", cases(false).len());
}

/// The harness itself, with the CPU reference on both sides: every case runs, the
/// reference is finite, every case has a value that is not zero, and so has every output of
/// every op in some case (a comparison against zeros would prove little; a 1-column
/// LayerNorm's dx is zero by the math), and every output matches exactly (the reference is
/// deterministic).
#[test]
fn the_cpu_reference_against_itself_passes_every_case() {
    let cpu = CpuOps::new();
    let list = cases(false);
    let report = run(&cpu, &list, |_| {});
    for r in &report.cases {
        assert!(r.pass, "{} {} {}: {:?}", r.op, r.dtype, r.shape, r.error);
        assert_eq!((r.nmse, r.max_abs), (0.0, 0.0), "{} {}", r.op, r.shape);
    }
    assert!(report.passed);
    let mut nonzero = std::collections::BTreeMap::<(&str, String), bool>::new();
    for (i, case) in list.iter().enumerate() {
        let out = case.run_backward(&cpu, &cpu, 99 + i as u64).unwrap();
        let mut any = false;
        for (o, v) in out.iter().filter_map(|o| o.value.as_ref().map(|v| (o, v))) {
            assert!(
                v.data.iter().all(|x| x.is_finite()),
                "{} {}",
                case.op(B).unwrap(),
                o.name
            );
            let nz = v.data.iter().any(|&x| x != 0.0);
            any |= nz;
            *nonzero
                .entry((case.op(B).unwrap(), o.name.clone()))
                .or_default() |= nz;
        }
        let zero_by_design = matches!(case, Case::Zeros { .. } | Case::ScaleInPlace { s: 0.0, .. });
        assert!(
            any || zero_by_design,
            "{} {}: every value is zero",
            case.op(B).unwrap(),
            case.shape(B)
        );
    }
    for ((op, name), nz) in nonzero {
        assert!(nz || op == "zeros", "{op}: {name} is zero in every case");
    }
}

fn tampered(case: &Case, tamper: &dyn Fn(&mut Vec<Output>)) -> CaseResult {
    let cpu = CpuOps::new();
    check_case_with(&cpu, &cpu, case, 5, tamper)
}

/// Every case can fail: its largest value moved by just over the op's max-abs bound (one
/// ulp for exact ops) in any one output fails it as over tolerance.
#[test]
fn every_case_fails_on_an_error_just_over_its_bound() {
    for case in cases(false) {
        let tol = case.tolerance(B).unwrap();
        let cpu = CpuOps::new();
        let out = case.run_backward(&cpu, &cpu, 5).unwrap();
        for (idx, o) in out.iter().enumerate() {
            if o.value.is_none() {
                continue;
            }
            let r = tampered(&case, &|got| {
                let v = got[idx].value.as_mut().unwrap();
                let (i, &x) = v
                    .data
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
                    .unwrap();
                v.data[i] = if tol.max_abs == 0.0 {
                    f32::from_bits(x.to_bits() + 1)
                } else {
                    x + 1.5 * tol.max_abs as f32 + 2.0 * f32::EPSILON * x.abs()
                };
            });
            assert!(
                !r.pass,
                "{} {} {}: passed",
                case.op(B).unwrap(),
                case.shape(B),
                o.name
            );
            let e = r.error.unwrap();
            assert!(
                e.contains("over tolerance") && e.contains(&o.name),
                "{}: {e}",
                case.op(B).unwrap()
            );
        }
    }
}

fn case_linear() -> Case {
    Case::linear(65, 100, 130, DType::BF16, crate::ops::Act::None, true)
}

#[test]
fn an_unwritten_element_a_missing_or_extra_gradient_and_a_wrong_shape_fail() {
    let case = case_linear();
    let r = tampered(&case, &|g| g[1].value.as_mut().unwrap().data[7] = f32::NAN);
    assert!(!r.pass && r.error.unwrap().contains("dw: NaN"));
    let r = tampered(&case, &|g| g[0].value = None);
    assert!(!r.pass && r.error.unwrap().contains("dx: not returned"));
    let r = tampered(&case, &|g| {
        let v = g[2].value.as_mut().unwrap();
        v.cols -= 1;
        v.data.pop();
    });
    assert!(!r.pass && r.error.unwrap().contains("db: [1, 129]"));
    let r = tampered(&case, &|g| g.truncate(2));
    assert!(!r.pass && r.error.unwrap().contains("returned"));
    let frozen = Case::Linear {
        m: 65,
        k: 100,
        n: 130,
        dtype: DType::BF16,
        act: crate::ops::Act::None,
        bias: false,
        want: LinearWants::DX,
    };
    let r = tampered(&frozen, &|g| {
        g[1].value = Some(Value {
            rows: 1,
            cols: 1,
            data: vec![0.0],
        })
    });
    assert!(!r.pass && r.error.unwrap().contains("dw: returned, but not asked for"));
}

/// A gradient zero by the math is judged by the absolute bound alone: noise within it
/// passes (its NMSE is noise over noise), anything over it fails.
#[test]
fn a_gradient_zero_by_the_math_is_judged_by_max_abs() {
    let one_key = Case::Attention(AttnShape {
        lq: 1,
        lk: 1,
        heads: 1,
        kv_heads: 1,
        hd: 8,
        causal: false,
        fused: false,
    });
    let noise = |by: f32| {
        move |g: &mut Vec<Output>| {
            for v in g[0].value.as_mut().unwrap().data.iter_mut() {
                *v += by;
            }
        }
    };
    let r = tampered(&one_key, &noise(2e-8));
    assert!(r.pass, "{:?}", r.error);
    assert!(
        r.outputs.as_ref().unwrap()[0].nmse > 1e-9,
        "dq should be zero by the math"
    );
    let r = tampered(&one_key, &noise(2e-4));
    assert!(!r.pass && r.error.unwrap().contains("dq: over tolerance"));
}

/// What the mutation tests break in the kernels, done to the read-back values: a weight
/// gradient without the last row of its reduction, a dK without its last key block, AdamW
/// without bias correction. Each must fail.
#[test]
fn realistic_kernel_bugs_fail() {
    let cpu = CpuOps::new();
    // dW = Σ_m dyᵀ·x without row m − 1: recomputed from the case's own inputs.
    let (m, k, n) = (65, 100, 130);
    let case = case_linear();
    let mut rng = SplitMix64::new(5);
    let x = rng.vec(m * k, 1.0);
    let dy = rng.vec(m * n, 1.0 / (m as f32).sqrt());
    let r = tampered(&case, &|g| {
        let dw = g[1].value.as_mut().unwrap();
        for i in 0..n {
            for j in 0..k {
                dw.data[i * k + j] -= dy[(m - 1) * n + i] * x[(m - 1) * k + j];
            }
        }
    });
    assert!(!r.pass && r.error.unwrap().contains("dw: over tolerance"));
    // dK with its last key block (keys 64..) zero, as a kernel skipping it would leave it.
    let s = AttnShape {
        lq: 130,
        lk: 130,
        heads: 2,
        kv_heads: 1,
        hd: 64,
        causal: true,
        fused: false,
    };
    let r = tampered(&Case::Attention(s), &|g| {
        let dk = g[1].value.as_mut().unwrap();
        let cols = dk.cols;
        dk.data[128 * cols..].fill(0.0);
    });
    assert!(!r.pass && r.error.unwrap().contains("dk: over tolerance"));
    // AdamW without bias correction, computed for the case's inputs.
    let hp = AdamWParams::default();
    let case = Case::AdamW {
        rows: 37,
        cols: 129,
        steps: 3,
        first_step: 1,
        hp,
    };
    let no_bias_correction = {
        let mut rng = SplitMix64::new(5);
        let mut p = rng.vec(37 * 129, 1.0);
        let (mut mm, mut vv) = (vec![0.0f64; p.len()], vec![0.0f64; p.len()]);
        for step in 1..=3usize {
            let mut g = rng.vec(37 * 129, 1.0);
            for i in (step % 7..g.len()).step_by(7) {
                g[i] = 0.0;
            }
            for i in 0..p.len() {
                let gi = g[i] as f64;
                mm[i] = hp.beta1 * mm[i] + (1.0 - hp.beta1) * gi;
                vv[i] = hp.beta2 * vv[i] + (1.0 - hp.beta2) * gi * gi;
                let pi = p[i] as f64 * (1.0 - hp.lr * hp.weight_decay);
                p[i] = (pi - hp.lr * mm[i] / (vv[i].sqrt() + hp.eps)) as f32;
            }
        }
        p
    };
    let r = tampered(&case, &|g| {
        g[0].value.as_mut().unwrap().data = no_bias_correction.clone();
    });
    assert!(!r.pass && r.error.unwrap().contains("p: over tolerance"));
    // And the backend's own error is the case's error.
    let bad = Case::LinearResidual {
        m: 3,
        k: 4,
        n: 5,
        dtype: DType::F32,
        bias: true,
        scale: false,
        want: LinearWants::ALL,
        want_dscale: true,
    };
    let r = check_case(&cpu, &cpu, &bad, 1);
    assert!(!r.pass && r.error.unwrap().contains("without a LayerScale"));
}
