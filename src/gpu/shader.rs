//! Shader sources and the small preprocessor that specialises them.
//!
//! Every kernel is one file in `shaders/`, embedded at build time. WGSL has no generics, so a
//! kernel that must exist per weight dtype or per head dimension is specialised by text:
//! - `//#include NAME` pastes `shaders/common/NAME.wgsl`;
//! - `//#if FLAG`, `//#else`, `//#endif` keep or drop lines (nestable);
//! - `{{KEY}}` is replaced by the define's value.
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
    "linear",
    "linear_matvec",
    "linear_direct",
    "patch_embed",
    "layernorm",
    "rmsnorm",
    "attention",
    "rope",
    "activation",
    "silu_mul",
    "residual",
    "film",
    "mean_tokens",
    "copy_block",
    "gather_rows",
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
}
