//! The kernels' uniform parameter structs, one home for every Rust mirror of a WGSL `Params`.
//!
//! Each struct is written into a kernel's parameter slot with `bytemuck::bytes_of` and read by
//! the shader as `@group(0) @binding(0) var<uniform> p: Params`, so the two must agree on every
//! member's name, offset and type and on the size. The test below checks that with naga's
//! reflection of each preprocessed shader; a drift on either side fails it.

/// `shaders/common/linear_io.wgsl`: `linear`, `linear_matvec`, `linear_direct`,
/// `linear_direct_sg`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct LinearParams {
    pub(crate) m: u32,
    pub(crate) n: u32,
    pub(crate) k: u32,
    pub(crate) n_total: u32,
    pub(crate) n_offset: u32,
    pub(crate) act: u32,
    pub(crate) has_bias: u32,
    pub(crate) lora_rank: u32,
    pub(crate) lora_scale: f32,
    pub(crate) res_has_scale: u32,
}

/// `shaders/patch_embed.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct PatchParams {
    pub(crate) channels: u32,
    pub(crate) height: u32,
    pub(crate) width: u32,
    pub(crate) patch_size: u32,
    pub(crate) grid_w: u32,
    pub(crate) row_len: u32,
    pub(crate) total: u32,
}

/// `shaders/common/attention_params.wgsl`: `attention`, `attention_direct`, `attention_tiled`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct AttnKernelParams {
    pub(crate) lq: u32,
    pub(crate) lk: u32,
    pub(crate) num_heads: u32,
    pub(crate) group: u32,
    pub(crate) q_stride: u32,
    pub(crate) k_stride: u32,
    pub(crate) v_stride: u32,
    pub(crate) q_col: u32,
    pub(crate) k_col: u32,
    pub(crate) v_col: u32,
    pub(crate) causal: u32,
    pub(crate) causal_offset: u32,
    pub(crate) scale: f32,
}

impl AttnKernelParams {
    /// The parameters of attention over q `[Lq, ·]`, k and v `[Lk, ·]` (rows, cols each) as
    /// `p` reads them: the forward's kernels and the backward's share them.
    pub(crate) fn of(
        q: (usize, usize),
        k: (usize, usize),
        v: (usize, usize),
        p: &crate::ops::AttnParams,
    ) -> Self {
        AttnKernelParams {
            lq: q.0 as u32,
            lk: k.0 as u32,
            num_heads: p.num_heads as u32,
            group: (p.num_heads / p.num_kv_heads) as u32,
            q_stride: q.1 as u32,
            k_stride: k.1 as u32,
            v_stride: v.1 as u32,
            q_col: p.q_col as u32,
            k_col: p.k_col as u32,
            v_col: p.v_col as u32,
            causal: p.causal as u32,
            causal_offset: (k.0 - q.0.min(k.0)) as u32,
            scale: p.scale,
        }
    }
}

/// `shaders/rope.wgsl` (forward, and with BACKWARD its gradient).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct RopeKernelParams {
    pub(crate) rows: u32,
    pub(crate) cols: u32,
    pub(crate) num_heads: u32,
    pub(crate) head_dim: u32,
    pub(crate) pos_offset: u32,
}

/// `shaders/copy_block.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct CopyParams {
    pub(crate) rows: u32,
    pub(crate) cols: u32,
    pub(crate) src_stride: u32,
    pub(crate) src_row0: u32,
    pub(crate) src_col0: u32,
    pub(crate) dst_stride: u32,
    pub(crate) dst_row0: u32,
    pub(crate) dst_col0: u32,
}

/// `shaders/activation.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct ActParams {
    pub(crate) count: u32,
    pub(crate) act: u32,
}

/// `shaders/residual.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct ChannelParams {
    pub(crate) count: u32,
    pub(crate) cols: u32,
    pub(crate) has_scale: u32,
}

/// `shaders/layernorm.wgsl`, `shaders/rmsnorm.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct NormParams {
    pub(crate) rows: u32,
    pub(crate) cols: u32,
    pub(crate) eps: f32,
}

/// `shaders/backward/update.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct UpdateParams {
    pub(crate) count: u32,
    pub(crate) op: u32,
    pub(crate) s: f32,
}

/// `shaders/backward/sum_squares.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct SumSquaresParams {
    pub(crate) count: u32,
    pub(crate) groups: u32,
    pub(crate) out_off: u32,
}

/// `shaders/backward/adamw.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct AdamWParams {
    pub(crate) count: u32,
    pub(crate) beta1: f32,
    pub(crate) beta2: f32,
    pub(crate) one_minus_beta1: f32,
    pub(crate) one_minus_beta2: f32,
    pub(crate) eps: f32,
    pub(crate) decay: f32,
    pub(crate) step_size: f32,
    pub(crate) bc2_sqrt: f32,
}

/// `shaders/backward/l1_loss.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct L1Params {
    pub(crate) count: u32,
    pub(crate) g: f32,
}

/// `shaders/backward/matmul.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct MatmulParams {
    pub(crate) m: u32,
    pub(crate) n: u32,
    pub(crate) r: u32,
    pub(crate) a_off: u32,
    pub(crate) a_si: u32,
    pub(crate) a_sr: u32,
    pub(crate) accumulate: u32,
    pub(crate) alpha: f32,
    pub(crate) scale_mode: u32,
    pub(crate) s_off: u32,
}

/// `shaders/backward/linear_db.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct ColSumParams {
    pub(crate) rows: u32,
    pub(crate) cols: u32,
    pub(crate) mode: u32,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::shader;

    struct Field {
        name: &'static str,
        offset: usize,
        ty: &'static str,
    }

    /// What the Rust side writes into a kernel's parameter slot.
    struct Layout {
        rust: String,
        size: usize,
        fields: Vec<Field>,
    }

    /// The layout of a params struct. The destructuring pattern lists every field, so the
    /// table cannot silently miss one: a field added to the struct fails to compile here.
    macro_rules! layout {
        ($t:ident { $($f:ident),* $(,)? }) => {{
            let $t { $($f),* } = <$t as bytemuck::Zeroable>::zeroed();
            Layout {
                rust: stringify!($t).to_string(),
                size: std::mem::size_of::<$t>(),
                fields: vec![$(Field {
                    name: stringify!($f),
                    offset: std::mem::offset_of!($t, $f),
                    ty: std::any::type_name_of_val(&$f),
                }),*],
            }
        }};
    }

    /// A kernel whose params are a plain `[u32; N]` (in the order its wrapper fills it).
    fn words(names: &[&'static str]) -> Layout {
        Layout {
            rust: format!("[u32; {}]", names.len()),
            size: 4 * names.len(),
            fields: names
                .iter()
                .enumerate()
                .map(|(i, &name)| Field {
                    name,
                    offset: 4 * i,
                    ty: "u32",
                })
                .collect(),
        }
    }

    /// Every kernel and the params its wrapper in `gpu::kernels` writes.
    fn kernel_layouts() -> Vec<(&'static str, Layout)> {
        let linear = || {
            layout!(LinearParams {
                m,
                n,
                k,
                n_total,
                n_offset,
                act,
                has_bias,
                lora_rank,
                lora_scale,
                res_has_scale,
            })
        };
        let attention = || {
            layout!(AttnKernelParams {
                lq,
                lk,
                num_heads,
                group,
                q_stride,
                k_stride,
                v_stride,
                q_col,
                k_col,
                v_col,
                causal,
                causal_offset,
                scale,
            })
        };
        let norm = || layout!(NormParams { rows, cols, eps });
        vec![
            ("linear", linear()),
            ("linear_matvec", linear()),
            ("linear_direct", linear()),
            ("linear_direct_sg", linear()),
            ("linear_coop", linear()),
            ("linear_reg", linear()),
            (
                "patch_embed",
                layout!(PatchParams {
                    channels,
                    height,
                    width,
                    patch_size,
                    grid_w,
                    row_len,
                    total,
                }),
            ),
            ("attention", attention()),
            ("attention_direct", attention()),
            ("attention_tiled", attention()),
            (
                "rope",
                layout!(RopeKernelParams {
                    rows,
                    cols,
                    num_heads,
                    head_dim,
                    pos_offset,
                }),
            ),
            (
                "copy_block",
                layout!(CopyParams {
                    rows,
                    cols,
                    src_stride,
                    src_row0,
                    src_col0,
                    dst_stride,
                    dst_row0,
                    dst_col0,
                }),
            ),
            ("activation", layout!(ActParams { count, act })),
            (
                "residual",
                layout!(ChannelParams {
                    count,
                    cols,
                    has_scale
                }),
            ),
            ("layernorm", norm()),
            ("rmsnorm", norm()),
            ("mean_tokens", words(&["rows", "cols"])),
            ("silu_mul", words(&["count", "half"])),
            ("film", words(&["count", "cols"])),
            (
                "gather_rows",
                words(&["n_ids", "cols", "row0", "chunk_rows"]),
            ),
            // backward: norm, attention, pointwise, tokens
            ("backward/norm", norm()),
            (
                "backward/norm_params",
                words(&["rows", "cols", "block", "nblocks"]),
            ),
            (
                "backward/col_sum",
                words(&["rows", "cols", "block", "row0"]),
            ),
            ("backward/attention_dq", attention()),
            ("backward/attention_dkv", attention()),
            ("backward/activation", layout!(ActParams { count, act })),
            ("backward/silu_mul", words(&["count", "half"])),
            ("backward/scale_channels", words(&["count", "cols"])),
            ("backward/broadcast_row", words(&["rows", "cols"])),
            (
                "backward/pad_rows",
                words(&["rows", "cols", "start", "len"]),
            ),
            ("backward/scatter_rows", words(&["table_rows", "cols"])),
            // backward: matrix, optimiser (their structs live beside their wrappers)
            (
                "backward/matmul",
                layout!(MatmulParams {
                    m,
                    n,
                    r,
                    a_off,
                    a_si,
                    a_sr,
                    accumulate,
                    alpha,
                    scale_mode,
                    s_off,
                }),
            ),
            (
                "backward/linear_db",
                layout!(ColSumParams { rows, cols, mode }),
            ),
            ("backward/update", layout!(UpdateParams { count, op, s })),
            (
                "backward/sum_squares",
                layout!(SumSquaresParams {
                    count,
                    groups,
                    out_off,
                }),
            ),
            (
                "backward/adamw",
                layout!(AdamWParams {
                    count,
                    beta1,
                    beta2,
                    one_minus_beta1,
                    one_minus_beta2,
                    eps,
                    decay,
                    step_size,
                    bc2_sqrt,
                }),
            ),
            ("backward/l1_loss", layout!(L1Params { count, g })),
        ]
    }

    /// Define sets to preprocess a kernel with, as its wrapper can pass them: every
    /// placeholder filled, then each flag the wrapper sets turned on by itself and each weight
    /// dtype, so that a member under `//#if` is seen too.
    fn define_sets(kernel: &str) -> Vec<Vec<(&'static str, String)>> {
        let (flags, fixed, dtypes): (&[&str], &[(&str, &str)], bool) = match kernel {
            "linear" => (&["LORA", "RESIDUAL"], &[], true),
            "linear_direct" => (&["LORA", "RESIDUAL", "QUAD_IO"], &[], true),
            "linear_direct_sg" => (&["LORA", "RESIDUAL"], &[("QUAD_IO", "1")], true),
            "linear_matvec" => (&["LORA", "RESIDUAL", "SUBGROUPS"], &[], true),
            "linear_coop" => (&["LORA", "RESIDUAL"], &[], true),
            "linear_reg" => (&["LORA", "RESIDUAL", "QUAD_IO", "F16_MATH"], &[], true),
            "layernorm" => (&["FILM", "SG_REDUCE"], &[], false),
            "rmsnorm" => (&["SG_REDUCE"], &[], false),
            "gather_rows" => (&[], &[], true),
            // backward: norm, attention, pointwise, tokens
            "attention" | "attention_tiled" => (&["STATS"], &[], false),
            "backward/norm" => (&["RMS", "FILM", "SG_REDUCE"], &[], false),
            "backward/norm_params" => (&["PARAMS", "RMS", "FILM"], &[], false),
            "backward/col_sum" => (&["PROD"], &[], false),
            "backward/scale_channels" => (&["ONE_PLUS"], &[], false),
            // backward: matrix, optimiser
            "backward/matmul" => (&[], &[], true),
            _ => (&[], &[], false),
        };
        let mut base: Vec<(&str, String)> = [
            ("W_F32", "1"),
            ("W_F16", "0"),
            ("W_BF16", "0"),
            ("W_QUANT", "0"),
            ("W_Q8", "0"),
            ("W_Q4", "0"),
            ("NATIVE_F16", "0"),
            ("LORA", "0"),
            ("RESIDUAL", "0"),
            ("QUAD_IO", "0"),
            ("SUBGROUPS", "0"),
            ("SG_REDUCE", "0"),
            ("FILM", "0"),
            ("RES_BINDING", "5"),
            ("RES_SCALE_BINDING", "6"),
            ("WG", "8"),
            ("TM", "8"),
            ("SG", "8"),
            ("XS", "1"),
            ("WG_X", "16"),
            ("WG_Y", "16"),
            ("BK", "16"),
            ("HD", "64"),
            ("HQ", "16"),
            ("QB", "4"),
            // linear_coop: 16×16 f32 tiles, which need no `enable f16;`
            ("COOP_MAT", "coop_mat16x16"),
            ("COOP_AB", "f32"),
            ("COOP_T", "16"),
            ("COOP_SG", "32"),
            ("COOP_WARPS_M", "2"),
            ("COOP_WARPS_N", "2"),
            ("COOP_TILES_M", "2"),
            ("COOP_TILES_N", "2"),
            ("COOP_BK", "32"),
            ("COOP_PAD", "4"),
            ("TN", "8"),
            ("TMQ", "2"),
            ("TNQ", "2"),
            ("XL", "1"),
            ("WL", "1"),
            ("F16_MATH", "0"),
            ("BR", "32"),
            ("RI", "4"),
            ("NJ", "4"),
            // backward: norm, attention, pointwise, tokens
            ("STATS", "0"),
            ("RMS", "0"),
            ("PARAMS", "0"),
            ("PROD", "0"),
            ("ONE_PLUS", "0"),
        ]
        .into_iter()
        .map(|(k, v)| (k, v.to_string()))
        .collect();
        let set = |d: &mut Vec<(&str, String)>, changes: &[(&str, &str)]| {
            for (k, v) in changes {
                d.iter_mut().find(|(n, _)| n == k).unwrap().1 = v.to_string();
            }
        };
        set(&mut base, fixed);
        let with = |changes: &[(&str, &str)]| {
            let mut d = base.clone();
            set(&mut d, changes);
            d
        };
        let mut sets = vec![base.clone()];
        for flag in flags {
            sets.push(with(&[(flag, "1")]));
        }
        if dtypes {
            sets.push(with(&[("W_F32", "0"), ("W_F16", "1")]));
            sets.push(with(&[("W_F32", "0"), ("W_F16", "1"), ("NATIVE_F16", "1")]));
            sets.push(with(&[("W_F32", "0"), ("W_BF16", "1")]));
            if kernel != "gather_rows" {
                // The products read block-quantized weights too (embeddings stay float).
                sets.push(with(&[("W_F32", "0"), ("W_QUANT", "1"), ("W_Q8", "1")]));
                sets.push(with(&[("W_F32", "0"), ("W_QUANT", "1"), ("W_Q4", "1")]));
            }
        }
        sets
    }

    fn type_name(module: &naga::Module, ty: naga::Handle<naga::Type>) -> String {
        use naga::{ScalarKind, TypeInner};
        match &module.types[ty].inner {
            TypeInner::Scalar(s) => match (s.kind, s.width) {
                (ScalarKind::Uint, 4) => "u32".into(),
                (ScalarKind::Sint, 4) => "i32".into(),
                (ScalarKind::Float, 4) => "f32".into(),
                (kind, width) => format!("{kind:?}{}", 8 * width),
            },
            other => format!("{other:?}"),
        }
    }

    /// Every difference between the shader's binding-0 uniform struct and `rust`.
    fn compare(kernel: &str, module: &naga::Module, rust: &Layout) -> Vec<String> {
        let var = module.global_variables.iter().find(|(_, v)| {
            v.binding
                .as_ref()
                .is_some_and(|b| b.group == 0 && b.binding == 0)
        });
        let Some((_, var)) = var else {
            return vec![format!("{kernel}: no @group(0) @binding(0) variable")];
        };
        if var.space != naga::AddressSpace::Uniform {
            return vec![format!(
                "{kernel}: binding 0 is {:?}, not uniform",
                var.space
            )];
        }
        let ty = &module.types[var.ty];
        let naga::TypeInner::Struct { members, span } = &ty.inner else {
            return vec![format!("{kernel}: binding 0 is not a struct")];
        };
        let wgsl = ty.name.as_deref().unwrap_or("?");
        let mut errs = Vec::new();
        if *span as usize != rust.size {
            errs.push(format!(
                "{kernel}: WGSL {wgsl} is {span} bytes, Rust {} is {}",
                rust.rust, rust.size
            ));
        }
        if members.len() != rust.fields.len() {
            errs.push(format!(
                "{kernel}: WGSL {wgsl} has {} members, Rust {} has {}",
                members.len(),
                rust.rust,
                rust.fields.len()
            ));
        }
        for (m, f) in members.iter().zip(&rust.fields) {
            let name = m.name.as_deref().unwrap_or("");
            let ty = type_name(module, m.ty);
            if name != f.name || m.offset as usize != f.offset || ty != f.ty {
                errs.push(format!(
                    "{kernel}: WGSL {wgsl}.{name}: {ty} at offset {}, Rust {}.{}: {} at offset {}",
                    m.offset, rust.rust, f.name, f.ty, f.offset
                ));
            }
        }
        errs
    }

    #[test]
    fn params_structs_match_the_shaders() {
        let kernels = kernel_layouts();
        let none = |_: &str| None;
        let mut errs = Vec::new();
        for name in shader::ALL.iter().filter(|n| !n.starts_with("common/")) {
            if !kernels.iter().any(|(k, _)| k == name) {
                errs.push(format!("{name}: no params layout listed for this kernel"));
            }
        }
        for (kernel, rust) in &kernels {
            let src = shader::source(kernel).unwrap_or_else(|| panic!("no shader {kernel}"));
            for defines in define_sets(kernel) {
                let text = shader::preprocess(src, &defines, &none)
                    .unwrap_or_else(|e| panic!("preprocessing {kernel} {defines:?}: {e:#}"));
                let module = naga::front::wgsl::parse_str(&text).unwrap_or_else(|e| {
                    panic!("parsing {kernel} {defines:?}: {}", e.emit_to_string(&text))
                });
                for e in compare(kernel, &module, rust) {
                    if !errs.contains(&e) {
                        errs.push(e);
                    }
                }
            }
        }
        assert!(
            errs.is_empty(),
            "kernel params drifted between Rust and WGSL:\n{}",
            errs.join("\n")
        );
    }
}
