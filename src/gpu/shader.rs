//! Shader sources and the small preprocessor that specialises them.
//!
//! Every kernel is one file in `shaders/`, embedded at build time. WGSL has no generics, so a
//! kernel that must exist per weight dtype or per head dimension is specialised by text:
//! - `//#include NAME` pastes `shaders/common/NAME.wgsl`;
//! - `//#if FLAG`, `//#else`, `//#endif` keep or drop lines (nestable);
//! - `{{KEY}}` is replaced by the define's value.
//! - `//#for V in A..B` … `//#endfor` repeats its lines for V = A..B-1 with `{{V}}` replaced
//!   (A and B literals or defines; nestable). Source-level unrolling: CPU adapters' compilers
//!   keep named variables in registers but turn arrays indexed in loops into slow, huge code.
//! A define whose value is `"1"` counts as a set flag. `NATIVE_F16` also emits `enable f16;`,
//! which WGSL requires before any declaration.

use anyhow::{anyhow, bail, Result};

macro_rules! shader_table {
    ($($name:literal),* $(,)?) => {
        /// The embedded source of a kernel or common snippet, by file stem.
        pub fn source(name: &str) -> Option<&'static str> {
            match name {
                $($name => Some(include_str!(concat!("../../shaders/", $name, ".wgsl"))),)*
                _ => None,
            }
        }
        /// Every kernel and snippet name (for `tacfilm info` and the shader-compile test).
        pub const ALL: &[&str] = &[$($name),*];
    };
}

shader_table!(
    "common/activations",
    "common/weights",
    "common/grid",
    "common/linear_io",
    "common/direct_io",
    "common/attention_params",
    "linear",
    "linear_matvec",
    "linear_direct",
    "linear_direct_sg",
    "linear_coop",
    "linear_reg",
    "patch_embed",
    "layernorm",
    "rmsnorm",
    "attention",
    "attention_direct",
    "attention_tiled",
    "rope",
    "activation",
    "silu_mul",
    "residual",
    "film",
    "mean_tokens",
    "copy_block",
    "gather_rows",
    // backward: norm, attention, pointwise, tokens
    "backward/norm",
    "backward/norm_params",
    "backward/col_sum",
    "backward/attention_dq",
    "backward/attention_dkv",
    "backward/activation",
    "backward/silu_mul",
    "backward/scale_channels",
    "backward/broadcast_row",
    "backward/pad_rows",
    "backward/scatter_rows",
    // backward: matrix, optimiser
    "backward/matmul",
    "backward/linear_db",
    "backward/update",
    "backward/sum_squares",
    "backward/adamw",
    "backward/l1_loss",
);

/// Expand `src` with `defines` (see the module docs).
pub fn preprocess(
    src: &str,
    defines: &[(&str, String)],
    overrides: &dyn Fn(&str) -> Option<String>,
) -> Result<String> {
    let mut out = String::new();
    if defines.iter().any(|(k, v)| *k == "NATIVE_F16" && v == "1") {
        out.push_str("enable f16;\n");
    }
    expand(src, defines, overrides, &mut out, 0)?;
    // Replace {{KEY}} after expansion so included snippets can use defines too.
    let mut text = out;
    for (k, v) in defines {
        text = text.replace(&format!("{{{{{k}}}}}"), v);
    }
    if let Some(pos) = text.find("{{") {
        let end = text[pos..].find("}}").map_or(pos + 20, |e| pos + e + 2);
        bail!(
            "shader uses an undefined placeholder {}",
            &text[pos..end.min(text.len())]
        );
    }
    Ok(text)
}

fn expand(
    src: &str,
    defines: &[(&str, String)],
    overrides: &dyn Fn(&str) -> Option<String>,
    out: &mut String,
    depth: usize,
) -> Result<()> {
    if depth > 4 {
        bail!("shader includes nest too deeply");
    }
    let src = &unroll(src, defines)?;
    let is_set = |flag: &str| defines.iter().any(|(k, v)| *k == flag && v == "1");
    // Stack of (this branch is active, an enclosing branch is active).
    let mut stack: Vec<(bool, bool)> = Vec::new();
    let active = |stack: &Vec<(bool, bool)>| stack.iter().all(|&(a, _)| a);
    for line in src.lines() {
        let t = line.trim();
        if let Some(flag) = t.strip_prefix("//#if ") {
            let flag = flag.trim();
            let (neg, flag) = match flag.strip_prefix('!') {
                Some(f) => (true, f),
                None => (false, flag),
            };
            stack.push((is_set(flag) != neg, active(&stack)));
        } else if t == "//#else" {
            let top = stack
                .last_mut()
                .ok_or_else(|| anyhow!("//#else without //#if"))?;
            top.0 = !top.0;
        } else if t == "//#endif" {
            stack
                .pop()
                .ok_or_else(|| anyhow!("//#endif without //#if"))?;
        } else if let Some(name) = t.strip_prefix("//#include ") {
            if active(&stack) {
                let name = format!("common/{}", name.trim());
                let inc = match overrides(&name) {
                    Some(s) => s,
                    None => source(&name)
                        .ok_or_else(|| anyhow!("unknown shader include {name}"))?
                        .to_string(),
                };
                expand(&inc, defines, overrides, out, depth + 1)?;
            }
        } else if active(&stack) {
            out.push_str(line);
            out.push('\n');
        }
    }
    if !stack.is_empty() {
        bail!("//#if without //#endif");
    }
    Ok(())
}

/// Expand the `//#for` blocks of `src` (outermost first, then their bodies).
fn unroll(src: &str, defines: &[(&str, String)]) -> Result<String> {
    if !src.contains("//#for ") {
        return Ok(src.to_string());
    }
    let bound = |b: &str| -> Result<usize> {
        let b = b.trim();
        b.parse().or_else(|_| {
            defines
                .iter()
                .find(|(k, _)| *k == b)
                .and_then(|(_, v)| v.parse().ok())
                .ok_or_else(|| anyhow!("//#for bound {b} is neither a number nor a numeric define"))
        })
    };
    let lines: Vec<&str> = src.lines().collect();
    let mut out = String::new();
    let mut i = 0;
    while i < lines.len() {
        let t = lines[i].trim();
        let Some(head) = t.strip_prefix("//#for ") else {
            out.push_str(lines[i]);
            out.push('\n');
            i += 1;
            continue;
        };
        let (var, range) = head
            .split_once(" in ")
            .ok_or_else(|| anyhow!("malformed {t:?}: expected //#for V in A..B"))?;
        let (a, b) = range
            .split_once("..")
            .ok_or_else(|| anyhow!("malformed {t:?}: expected //#for V in A..B"))?;
        let (a, b) = (bound(a)?, bound(b)?);
        // Find the matching //#endfor.
        let mut depth = 1;
        let mut j = i + 1;
        while j < lines.len() {
            let u = lines[j].trim();
            if u.starts_with("//#for ") {
                depth += 1;
            } else if u == "//#endfor" {
                depth -= 1;
                if depth == 0 {
                    break;
                }
            }
            j += 1;
        }
        if depth != 0 {
            bail!("{t:?} without //#endfor");
        }
        let mut body = lines[i + 1..j].join("\n");
        body.push('\n');
        let key = format!("{{{{{}}}}}", var.trim());
        for v in a..b {
            out.push_str(&unroll(&body.replace(&key, &v.to_string()), defines)?);
        }
        i = j + 1;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conditionals_and_placeholders() {
        let src = "a\n//#if X\nb {{N}}\n//#else\nc\n//#endif\n//#if !X\nd\n//#endif\n";
        let none = |_: &str| None;
        let on = preprocess(src, &[("X", "1".into()), ("N", "7".into())], &none).unwrap();
        assert_eq!(on, "a\nb 7\n");
        let off = preprocess(src, &[("X", "0".into()), ("N", "7".into())], &none).unwrap();
        assert_eq!(off, "a\nc\nd\n");
        assert!(preprocess("{{MISSING}}", &[], &none).is_err());
        assert!(preprocess("//#if X\n", &[], &none).is_err());
    }

    #[test]
    fn for_blocks_unroll_and_nest() {
        let none = |_: &str| None;
        let src = "//#for a in 0..N\n//#for b in 1..3\nv{{a}}_{{b}}\n//#endfor\n//#endfor\nend\n";
        let out = preprocess(src, &[("N", "2".into())], &none).unwrap();
        assert_eq!(out, "v0_1\nv0_2\nv1_1\nv1_2\nend\n");
        assert!(preprocess("//#for a in 0..2\nx\n", &[], &none).is_err());
        assert!(preprocess("//#for a in 0..M\nx\n//#endfor\n", &[], &none).is_err());
    }
}
