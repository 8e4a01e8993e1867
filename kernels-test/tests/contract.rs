//! The op contract (`tacfilm::ops::check`) is one for both backends: the same bad shapes are an
//! error on the GPU and on the CPU, with the same text, and never a panic.

use kernels_test::{env_options, gpu_or_skip};
use std::panic::{catch_unwind, AssertUnwindSafe};
use tacfilm::cpu::CpuOps;
use tacfilm::dtype::DType;
use tacfilm::ops::{Act, AttnParams, HostWeight, Ops, RopeParams};

/// Bad calls, by number. Every input is a valid (non-empty) tensor, made without error; only
/// their shapes or the op's arguments disagree.
const BAD: usize = 27;

fn bad<O: Ops>(o: &O, case: usize) -> Result<O::Tensor, impl std::fmt::Display> {
    let t = |r: usize, c: usize| o.upload(&vec![0.25; r * c], r, c).unwrap();
    let w = |r: usize, c: usize| {
        o.upload_weight(&HostWeight::from_f32(DType::BF16, r, c, &vec![0.25; r * c]))
            .unwrap()
    };
    let rope = |heads, head_dim| RopeParams {
        num_heads: heads,
        head_dim,
        theta: 1e4,
        pos_offset: 0,
    };
    match case {
        0 => o.upload(&[0.0; 5], 2, 3),
        1 => o.linear(&t(3, 5), &w(4, 6), None, Act::Gelu),
        2 => o.linear(&t(3, 5), &w(4, 5), Some(&t(1, 3)), Act::None),
        3 => o.lora_linear(&t(2, 8), &w(6, 8), None, &w(2, 7), &w(6, 2), 1.0),
        4 => o.lora_linear(&t(2, 8), &w(6, 8), None, &w(2, 8), &w(6, 3), 1.0),
        5 => o.lora_linear(&t(2, 7), &w(6, 8), None, &w(2, 8), &w(6, 2), 1.0),
        6 => o.linear_residual(&t(2, 5), &w(6, 5), None, &t(2, 5), None),
        7 => o.linear_residual(&t(2, 5), &w(6, 5), None, &t(2, 6), Some(&t(1, 5))),
        8 => o.patch_embed(&t(3, 100), 10, 11, 5, &w(4, 75), &t(1, 4)),
        9 => o.patch_embed(&t(3, 100), 10, 10, 3, &w(4, 27), &t(1, 4)),
        10 => o.patch_embed(&t(3, 100), 10, 10, 5, &w(4, 74), &t(1, 4)),
        11 => o.layernorm(&t(2, 8), &t(1, 8), &t(2, 8), 1e-6),
        12 => o.layernorm_film(&t(2, 8), &t(1, 7), &t(1, 8), &t(1, 6), &t(1, 8), 1e-6),
        13 => o.rmsnorm(&t(2, 8), &t(1, 9), 1e-6),
        14 => {
            let mut p = AttnParams::new(4, 8);
            p.num_kv_heads = 3;
            o.attention(&t(2, 32), &t(2, 24), &t(2, 24), &p)
        }
        15 => o.attention(&t(2, 31), &t(2, 32), &t(2, 32), &AttnParams::new(4, 8)),
        16 => o.attention(&t(2, 32), &t(3, 32), &t(2, 32), &AttnParams::new(4, 8)),
        17 => {
            let p = AttnParams {
                causal: true,
                ..AttnParams::new(4, 8)
            };
            o.attention(&t(3, 32), &t(2, 32), &t(2, 32), &p)
        }
        18 => o.rope(&t(2, 12), &rope(2, 5)),
        19 => o.rope(&t(2, 12), &rope(2, 8)),
        20 => o.silu_mul(&t(2, 7)),
        21 => o.residual(&t(2, 4), &t(4, 2), None),
        22 => o.film(&t(2, 4), &t(1, 4), &t(4, 1)),
        23 => o.concat_tokens(&[&t(2, 3), &t(2, 4)]),
        24 => o.concat_channels(&[]),
        25 => o.slice_tokens(&t(4, 2), 3, usize::MAX),
        26 => o.gather_rows(&w(5, 3), &[1, 5]),
        _ => unreachable!("{case} is past BAD"),
    }
}

/// The error text of a bad call, or what went wrong instead (accepted, or a panic).
fn outcome<O: Ops>(o: &O, case: usize) -> String {
    match catch_unwind(AssertUnwindSafe(|| bad(o, case))) {
        Ok(Err(e)) => format!("{e:#}"),
        Ok(Ok(_)) => "accepted".into(),
        Err(_) => "panicked".into(),
    }
}

#[test]
fn bad_shapes_are_the_same_error_on_both_backends() {
    let cpu = CpuOps::new();
    let cpu_errors: Vec<String> = (0..BAD).map(|i| outcome(&cpu, i)).collect();
    for (i, e) in cpu_errors.iter().enumerate() {
        assert!(
            e != "accepted" && e != "panicked",
            "case {i} on the CPU: {e}"
        );
    }
    assert_eq!(cpu_errors[1], "linear: x is [3, 5] but W is [4, 6]");
    assert_eq!(cpu_errors[23], "concat_tokens: 4 columns vs 3");
    let Some(gpu) = gpu_or_skip(env_options()) else {
        return;
    };
    for (i, want) in cpu_errors.iter().enumerate() {
        assert_eq!(&outcome(&gpu, i), want, "case {i}");
    }
    // The device is still usable afterwards.
    let x = gpu.upload(&[1.0, 2.0], 1, 2).unwrap();
    let y = gpu.residual(&x, &x, None).unwrap();
    assert_eq!(gpu.download(&y).unwrap(), vec![2.0, 4.0]);
}
