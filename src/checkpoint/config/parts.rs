//! Each part of the policy from its JSON: the towers, the tactile encoder, the fusion and the
//! statistics entry, each validated against the limits.

use super::*;
use crate::ops::Act;
use anyhow::{anyhow, bail, ensure, Context, Result};
use serde_json::Value;
use std::path::Path;

impl VitConfig {
    /// Tokens one image gives: the patch grid plus class and register tokens.
    pub(super) fn tokens(&self) -> Count {
        let grid = self.img_size / self.patch_size.max(1);
        Count::zero().add(&[grid, grid]).add(&[self.num_prefix()])
    }

    pub(super) fn params(&self) -> Count {
        let (d, m) = (self.embed_dim, self.mlp_hidden);
        Count::zero()
            .add(&[self.in_chans, self.patch_size, self.patch_size, d])
            .add(&[d])
            .plus(self.tokens().times(d))
            .add(&[self.depth, 4, d, d])
            .add(&[self.depth, 2, d, m])
            .add(&[self.depth, 10, d])
            .add(&[self.depth, m])
    }

    /// `at` is `file: path` of the ViT's section; the messages use its field names.
    pub(super) fn validate(&self, at: &str, keys: &VitKeys) -> Result<()> {
        let f = |k: &str| format!("{at}.{k}");
        check_size(&f("embed_dim"), self.embed_dim, 1, MAX_HIDDEN)?;
        check_size(&f("depth"), self.depth, keys.min_depth, MAX_LAYERS)?;
        check_size(&f("num_heads"), self.num_heads, 1, self.embed_dim)?;
        ensure!(
            self.embed_dim % self.num_heads == 0,
            "{} = {} does not divide embed_dim = {}",
            f("num_heads"),
            self.num_heads,
            self.embed_dim
        );
        check_size(&f("mlp_hidden"), self.mlp_hidden, 1, MAX_MLP_HIDDEN)?;
        check_size(&f("img_size"), self.img_size, 1, MAX_IMG)?;
        check_size(&f("patch_size"), self.patch_size, 1, self.img_size)?;
        ensure!(
            self.img_size % self.patch_size == 0,
            "{} = {} is not a multiple of patch_size = {}",
            f("img_size"),
            self.img_size,
            self.patch_size
        );
        let chans = self.tactile.map_or(keys.in_chans, TactileKind::in_chans);
        ensure!(
            self.in_chans == chans,
            "{} = {} but the runtime feeds {} channels",
            f("in_chans"),
            self.in_chans,
            chans
        );
        check_size(&f(keys.reg), self.reg_tokens, 0, MAX_REG_TOKENS)?;
        let tokens = self.tokens().at_most(MAX_TOKENS as u64, |n| {
            format!(
                "{at}: img_size {} in patches of {} gives {n} tokens",
                self.img_size, self.patch_size
            )
        })? as usize;
        let widest = self.embed_dim.max(self.mlp_hidden).max(3 * self.embed_dim);
        Count::zero()
            .add(&[tokens, widest])
            .at_most(MAX_ACTIVATION as u64, |n| {
                format!("{at}: {tokens} tokens × {widest} channels is an activation of {n} values")
            })?;
        check_eps(&f("ln_eps"), self.ln_eps)?;
        for c in 0..3 {
            check_float(
                &format!("{}[{c}]", f("mean")),
                self.mean[c],
                -MAX_PIXEL_MEAN,
                MAX_PIXEL_MEAN,
                true,
            )?;
            check_float(
                &format!("{}[{c}]", f("std")),
                self.std[c],
                MIN_PIXEL_STD,
                MAX_PIXEL_STD,
                true,
            )?;
        }
        Ok(())
    }
}

pub(super) fn act_of(s: &str, at: &str) -> Result<Act> {
    Ok(match s {
        "gelu" => Act::Gelu,
        "gelu_tanh" | "gelu_pytorch_tanh" => Act::GeluTanh,
        other => bail!("{at} = {other:?} is not an activation (gelu, gelu_tanh)"),
    })
}

pub(super) fn tower_from(t: &TowerJson, i: usize) -> Result<VitConfig> {
    let at = format!("tacfilm.json: vision_towers[{i}]");
    let defaults = if i == 0 {
        dinov2_large()
    } else {
        siglip_so400m()
    };
    let triple = |k: &str, a: &Option<Vec<f64>>, def: [f32; 3]| -> Result<[f32; 3]> {
        match a {
            None => Ok(def),
            Some(a) if a.len() == 3 => Ok([a[0] as f32, a[1] as f32, a[2] as f32]),
            Some(a) => bail!("{at}.{k} needs 3 values, has {}", a.len()),
        }
    };
    let c = VitConfig {
        embed_dim: t.embed_dim,
        depth: t.depth,
        num_heads: t.num_heads,
        mlp_hidden: t.mlp_hidden,
        patch_size: t.patch_size,
        img_size: t.img_size,
        in_chans: 3,
        class_token: t.class_token.unwrap_or(defaults.class_token),
        reg_tokens: t.reg_tokens.unwrap_or(defaults.reg_tokens),
        layerscale: t.layerscale.unwrap_or(defaults.layerscale),
        act: act_of(t.act.as_deref().unwrap_or("gelu"), &format!("{at}.act"))?,
        pos: PosEmbed::Learned,
        ln_eps: 1e-6,
        mean: triple("mean", &t.mean, defaults.mean)?,
        std: triple("std", &t.std, defaults.std)?,
        tactile: None,
        trunk: None,
    };
    c.validate(&at, &TOWER_KEYS)?;
    Ok(c)
}

pub(super) fn towers_from_timm_ids(ids: &[Value]) -> Result<Vec<VitConfig>> {
    ids.iter()
        .enumerate()
        .map(|(i, v)| {
            let at = format!("config.json: timm_model_ids[{i}]");
            let id = v
                .as_str()
                .ok_or_else(|| anyhow!("{at} = {} is not a string", show(v)))?;
            if id.starts_with("vit_large_patch14_reg4_dinov2") {
                Ok(dinov2_large())
            } else if id.starts_with("vit_so400m_patch14_siglip_224") {
                Ok(siglip_so400m())
            } else {
                bail!("{at}: vision tower {id:?} is not known; describe it in tacfilm.json `vision_towers`")
            }
        })
        .collect()
}

pub(super) fn tactile_from(t: &TactileJson, dir: Option<&Path>) -> Result<(VitConfig, usize)> {
    let at = |k: &str| format!("tacfilm.json: tactile_encoder.{k}");
    let variant = match t.variant.as_deref() {
        None => None,
        Some(v) => Some(SparshVariant::parse(v).ok_or_else(|| {
            anyhow!(
                "{} = {v:?} is not a Sparsh variant (mae, ijepa, dino)",
                at("variant")
            )
        })?),
    };
    let kind = match t.kind.as_deref().unwrap_or("sparsh") {
        "sparsh" => TactileKind::Sparsh(variant),
        "t3" => {
            ensure!(
                variant.is_none(),
                "{} names a Sparsh variant; kind \"t3\" has none",
                at("variant")
            );
            TactileKind::T3
        }
        other => bail!(
            "tacfilm.json: tactile_encoder: kind {other:?} is not supported (\"sparsh\" or \"t3\")"
        ),
    };
    let d = t.embed_dim;
    check_size(&at("embed_dim"), d, 1, MAX_HIDDEN)?;
    let ratio = t.mlp_ratio.unwrap_or(4.0);
    check_float(&at("mlp_ratio"), ratio, 0.0, MAX_MLP_RATIO, false)?;
    // timm: int(dim * mlp_ratio).
    let mlp_hidden = (d as f64 * ratio) as usize;
    ensure!(
        mlp_hidden >= 1,
        "{} = {ratio} leaves no MLP channel for embed_dim = {d}",
        at("mlp_ratio")
    );
    let triple = |k: &str, a: &Option<Vec<f64>>, def: [f32; 3]| -> Result<[f32; 3]> {
        match a {
            None => Ok(def),
            Some(a) if a.len() == 3 => Ok([a[0] as f32, a[1] as f32, a[2] as f32]),
            Some(a) => bail!("{} needs 3 values, has {}", at(k), a.len()),
        }
    };
    let cfg = match kind {
        TactileKind::Sparsh(_) => {
            for (k, v) in [("img_mean", &t.img_mean), ("img_std", &t.img_std)] {
                ensure!(
                    v.is_none(),
                    "{} is T3's input normalisation; kind \"sparsh\" feeds the frames as they are",
                    at(k)
                );
            }
            ensure!(
                t.trunk_depth.is_none(),
                "{} is T3's; kind \"sparsh\" has no trunk",
                at("trunk_depth")
            );
            // The register-token count is what the encoder file holds (Sparsh-DINO 1, MAE and
            // I-JEPA none) unless tacfilm.json says it.
            let reg = match t.num_register_tokens {
                Some(r) => r,
                None => dir
                    .map(|d| stored_register_tokens(&d.join("tactile_encoder.safetensors")))
                    .transpose()?
                    .flatten()
                    .unwrap_or(0),
            };
            VitConfig {
                embed_dim: d,
                depth: t.depth,
                num_heads: t.num_heads,
                mlp_hidden,
                patch_size: t.patch_size,
                img_size: t.img_size,
                in_chans: t.in_chans.unwrap_or(TACTILE_CHANS),
                reg_tokens: reg,
                layerscale: t.layerscale.unwrap_or(true),
                tactile: Some(kind),
                ..sparsh_base()
            }
        }
        TactileKind::T3 => {
            for (k, bad) in [
                (
                    "num_register_tokens",
                    t.num_register_tokens.is_some_and(|r| r != 0),
                ),
                ("layerscale", t.layerscale == Some(true)),
            ] {
                ensure!(!bad, "{}: T3 has no {k}", at(k));
            }
            let trunk = t.trunk_depth.ok_or_else(|| {
                anyhow!(
                    "{}: kind \"t3\" needs trunk_depth (t3_medium: depth 3, trunk_depth 9)",
                    at("trunk_depth")
                )
            })?;
            check_size(&at("trunk_depth"), trunk, 0, MAX_LAYERS)?;
            check_size(&at("depth"), t.depth, 0, MAX_LAYERS)?;
            VitConfig {
                embed_dim: d,
                depth: t.depth + trunk,
                num_heads: t.num_heads,
                mlp_hidden,
                patch_size: t.patch_size,
                img_size: t.img_size,
                in_chans: t.in_chans.unwrap_or(3),
                mean: triple("img_mean", &t.img_mean, IMAGENET_MEAN)?,
                std: triple("img_std", &t.img_std, IMAGENET_STD)?,
                trunk: Some(Trunk {
                    from: t.depth,
                    ln_eps: 1e-5,
                }),
                ..t3_medium()
            }
        }
    };
    cfg.validate("tacfilm.json: tactile_encoder", &TACTILE_KEYS)?;
    let stride = t.frame_stride.unwrap_or(5);
    check_size(&at("frame_stride"), stride, 1, MAX_FRAME_STRIDE)?;
    Ok((cfg, stride))
}

/// `register_tokens`' count in a `tactile_encoder.safetensors` (its shape `[1, R, D]`), read
/// from the header alone; `None` when the file has no such tensor or does not exist.
pub(super) fn stored_register_tokens(path: &Path) -> Result<Option<usize>> {
    if !path.exists() {
        return Ok(None);
    }
    let header = crate::checkpoint::store::safetensors_header(path)?;
    Ok(header
        .get("register_tokens")
        .and_then(|shape| (shape.len() == 3).then(|| shape[1])))
}

/// Section `k` of `t`, or an empty one (every field at its default) where it is absent.
pub(super) fn section<'a>(t: &Obj<'a>, k: &str, empty: &'a Value) -> Result<Obj<'a>> {
    Ok(match t.child(k)? {
        Some(o) => o,
        None => Obj::root(&t.file, k, empty)?,
    })
}

pub(super) fn fusion_from(t: &TacfilmJson, towers: &[VitConfig]) -> Result<Fusion> {
    let tac = |k: &str| format!("tacfilm.json: {k}");
    Ok(match t.fusion.as_deref().unwrap_or("none") {
        "none" => Fusion::None,
        "film" => {
            let f = t
                .film
                .as_ref()
                .ok_or_else(|| anyhow!("tacfilm.json: fusion \"film\" needs a `film` section"))?;
            let placement = match f.placement.as_deref().unwrap_or("pre_attn") {
                "pre_attn" => FilmPlacement::PreAttn,
                "post_attn" => FilmPlacement::PostAttn,
                other => bail!(
                    "{} = {other:?} (pre_attn, post_attn)",
                    tac("film.placement")
                ),
            };
            let default_blocks = Value::String("all".into());
            let blocks_v = f.blocks.as_ref().unwrap_or(&default_blocks);
            if let Value::Object(m) = blocks_v {
                for k in m.keys() {
                    ensure!(
                        TOWER_NAMES.contains(&k.as_str()),
                        "{}: {k:?} is not a tower (featurizer, fused_featurizer)",
                        tac("film.blocks")
                    );
                }
            }
            let no_blocks = Value::Array(vec![]);
            let mut blocks = Vec::new();
            for (tower, name) in towers.iter().zip(TOWER_NAMES) {
                let (spec, at) = match blocks_v {
                    Value::Object(m) => (
                        m.get(name).unwrap_or(&no_blocks),
                        tac(&format!("film.blocks.{name}")),
                    ),
                    other => (other, tac("film.blocks")),
                };
                let list = match spec {
                    Value::String(p) => film_preset(p, tower.depth).with_context(|| at.clone())?,
                    Value::Array(a) => a
                        .iter()
                        .enumerate()
                        .map(|(j, x)| as_usize(x, &format!("{at}[{j}]")))
                        .collect::<Result<_>>()?,
                    other => bail!("{at} = {} must be a preset name or a list", show(other)),
                };
                blocks.push(list);
            }
            Fusion::Film {
                placement,
                hidden_dim: f.hidden_dim.unwrap_or(0),
                blocks,
            }
        }
        "concat" => {
            let c = t.concat.clone().unwrap_or_default();
            let tokens = match c.tokens.as_deref().unwrap_or("pooled") {
                "pooled" => ConcatTokens::Pooled,
                "patches" => ConcatTokens::Patches,
                other => bail!("{} = {other:?} (pooled, patches)", tac("concat.tokens")),
            };
            Fusion::Concat {
                tokens,
                hidden_dim: c.hidden_dim.unwrap_or(4096),
            }
        }
        "cross_attn" => {
            let c = t.cross_attn.clone().unwrap_or_default();
            let ratio = c.mlp_ratio.unwrap_or(4.0);
            check_float(
                &tac("cross_attn.mlp_ratio"),
                ratio,
                0.0,
                MAX_MLP_RATIO,
                false,
            )?;
            Fusion::CrossAttn {
                num_blocks: c.num_blocks.unwrap_or(6),
                num_heads: c.num_heads.unwrap_or(17),
                mlp_ratio: ratio as f32,
            }
        }
        other => bail!(
            "{} = {other:?} is not a fusion (none, film, concat, cross_attn)",
            tac("fusion")
        ),
    })
}

/// One entry of the statistics: `action`, optional `proprio`, and the counts.
pub(super) fn stats_entry(
    entry: &Value,
    norm: Normalization,
    at: &str,
) -> Result<(Bounds, Option<Bounds>)> {
    let o = entry
        .as_object()
        .ok_or_else(|| anyhow!("{at} = {} is not an object", show(entry)))?;
    for k in ["num_transitions", "num_trajectories"] {
        if let Some(v) = o.get(k) {
            as_usize(v, &format!("{at}.{k}"))?;
        }
    }
    let action = o
        .get("action")
        .ok_or_else(|| anyhow!("{at} has no `action`"))?;
    let action = Bounds::from_json(action, norm, &format!("{at}.action"))?;
    let proprio = o
        .get("proprio")
        .map(|p| Bounds::from_json(p, norm, &format!("{at}.proprio")))
        .transpose()?;
    Ok((action, proprio))
}

/// Where a config's parts were read from, for the error lines of the checks.
pub(super) struct Names {
    pub(super) config: String,
    pub(super) tacfilm: String,
    pub(super) towers: String,
    /// `file: path` of the statistics entry in use.
    pub(super) stats: String,
}

impl Names {
    pub(super) fn files(unnorm_key: &str) -> Self {
        Names {
            config: "config.json".into(),
            tacfilm: "tacfilm.json".into(),
            towers: "tacfilm.json: vision_towers".into(),
            stats: format!("dataset_statistics.json: {unnorm_key}"),
        }
    }

    pub(super) fn preset(name: &str) -> Self {
        let n = format!("built-in config {name:?}");
        Names {
            config: n.clone(),
            tacfilm: n.clone(),
            towers: format!("{n}: vision_towers"),
            stats: format!("{n}: statistics"),
        }
    }
}
