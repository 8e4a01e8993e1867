//! `tacfilm inspect`: a checkpoint's towers, dims, fusion, chunk and bytes per component.

use anyhow::Result;
use std::path::PathBuf;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::load::Checkpoint;

pub fn inspect(ckpt: &PathBuf, json: bool, platform: Option<String>) -> Result<i32> {
    let ck = Checkpoint::open(
        ckpt,
        &ConfigOverrides {
            platform,
            unnorm_key: None,
        },
    )?;
    let c = &ck.cfg;
    let comps: Vec<_> = tacfilm::model::names::COMPONENTS
        .iter()
        .filter_map(|(name, prefix)| {
            let (bytes, params) = ck.store.totals(prefix);
            (params > 0).then(|| {
                let dtypes: Vec<&str> = ck.store.dtypes(prefix).iter().map(|d| d.name()).collect();
                let per = bytes as f64 / params as f64;
                serde_json::json!({"component": name, "params": params, "bytes": bytes,
                    "bytes_per_param": per, "dtypes": dtypes})
            })
        })
        .collect();
    let towers: Vec<_> = c
        .towers
        .iter()
        .map(|t| serde_json::json!({"embed_dim": t.embed_dim, "depth": t.depth, "heads": t.num_heads, "mlp_hidden": t.mlp_hidden,
            "patch": t.patch_size, "img_size": t.img_size, "prefix_tokens": t.num_prefix(), "layerscale": t.layerscale}))
        .collect();
    // OFT+ checkpoints carry their FiLM (language-conditioned) in the vision backbone file.
    let fusion_name = if tacfilm::model::names::has_language_film(&ck.store) {
        "language_film (OFT+, post_attn, every block)".to_string()
    } else {
        c.fusion.name()
    };
    let film_blocks = match &c.fusion {
        tacfilm::checkpoint::config::Fusion::Film { blocks, .. } => serde_json::json!(blocks),
        _ => serde_json::Value::Null,
    };
    let tactile = c.tactile.as_ref().map(|t| TactileDesc::of(t, &ck));
    // Unmerged LoRA adapters (peft's adapter_model.safetensors, or OFT+'s wrapped layers):
    // how many modules carry them, at which ranks, and whether the images get the centre crop.
    let mut ranks: Vec<usize> = Vec::new();
    let mut lora_modules = 0usize;
    for n in ck.store.names() {
        if n.ends_with(".lora_A.default.weight") {
            lora_modules += 1;
            if let Ok(i) = ck.store.info(n) {
                ranks.push(i.shape.first().copied().unwrap_or(0));
            }
        }
    }
    ranks.sort_unstable();
    ranks.dedup();
    let doc = serde_json::json!({
        "towers": towers,
        "llm": {"hidden": c.llm.hidden, "layers": c.llm.layers, "heads": c.llm.heads, "kv_heads": c.llm.kv_heads,
                "intermediate": c.llm.intermediate, "vocab": c.llm.vocab},
        "tactile_encoder": tactile.as_ref().map(|d| d.json(c.tactile.as_ref().unwrap())),
        "fusion": fusion_name,
        "film_blocks": film_blocks,
        "chunk": c.chunk, "action_dim": c.action_dim, "proprio_dim": c.proprio_dim, "num_images": c.num_images,
        "unnorm_key": c.unnorm_key,
        "lora": {"modules": lora_modules, "ranks": ranks, "merged_at_load": ck.merge_lora},
        "image_aug": c.image_aug,
        "components": comps,
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!("{}", ckpt.display());
        for (i, t) in c.towers.iter().enumerate() {
            println!(
                "  tower {i}: ViT d={} depth={} heads={} mlp={} patch={} img={} prefix={}",
                t.embed_dim,
                t.depth,
                t.num_heads,
                t.mlp_hidden,
                t.patch_size,
                t.img_size,
                t.num_prefix()
            );
        }
        println!(
            "  llm: d={} layers={} heads={}/{} ffn={} vocab={}",
            c.llm.hidden,
            c.llm.layers,
            c.llm.heads,
            c.llm.kv_heads,
            c.llm.intermediate,
            c.llm.vocab
        );
        if let (Some(t), Some(desc)) = (&c.tactile, &tactile) {
            println!(
                "  tactile: {}{} d={} depth={} heads={} patch={} img={} registers={}",
                desc.kind,
                desc.variant
                    .as_ref()
                    .map_or(String::new(), |v| format!("-{v}")),
                t.embed_dim,
                desc.depth,
                t.num_heads,
                t.patch_size,
                t.img_size,
                t.reg_tokens
            );
            println!("    input: {}", desc.transform);
        }
        println!(
            "  fusion: {}  {}",
            c.fusion.name(),
            if film_blocks.is_null() {
                String::new()
            } else {
                format!("blocks {film_blocks}")
            }
        );
        println!(
            "  actions: chunk {} × {} dims, proprio {}, images {}",
            c.chunk, c.action_dim, c.proprio_dim, c.num_images
        );
        if lora_modules > 0 {
            println!(
                "  lora: {lora_modules} modules, rank {ranks:?}, applied unmerged (--merge-lora folds them)"
            );
        }
        if c.image_aug {
            println!(
                "  images: trained with augmentation, centre crop 0.9 of the area at run time"
            );
        }
        for comp in &comps {
            println!(
                "  {:<26} {:>14} params {:>10.1} MiB {:>6.3} B/param {}",
                comp["component"].as_str().unwrap(),
                comp["params"],
                comp["bytes"].as_u64().unwrap() as f64 / 1048576.0,
                comp["bytes_per_param"].as_f64().unwrap_or(0.0),
                comp["dtypes"]
            );
        }
        let (b, p) = comps.iter().fold((0u64, 0u64), |(b, p), c| {
            (
                b + c["bytes"].as_u64().unwrap_or(0),
                p + c["params"].as_u64().unwrap_or(0),
            )
        });
        println!(
            "  {:<26} {:>14} params {:>10.1} MiB {:>6.3} B/param",
            "total",
            p,
            b as f64 / 1048576.0,
            b as f64 / p.max(1) as f64
        );
    }
    Ok(0)
}

/// The tactile encoder as `inspect` names it: kind, variant (tacfilm.json's, else the one
/// `convert-tactile` recorded in the file), blocks and the input transform.
struct TactileDesc {
    kind: &'static str,
    variant: Option<String>,
    depth: String,
    transform: String,
}

impl TactileDesc {
    fn of(t: &tacfilm::checkpoint::config::VitConfig, ck: &Checkpoint) -> Self {
        use tacfilm::checkpoint::config::TactileKind;
        let stored = ck
            .files
            .as_ref()
            .and_then(|f| f.tactile_encoder.as_ref())
            .and_then(|p| tacfilm::checkpoint::store::safetensors_header_full(p).ok())
            .map(|(_, meta)| meta)
            .unwrap_or_default();
        let s = t.img_size;
        match t.tactile {
            Some(TactileKind::T3) => {
                let from = t.trunk.map_or(t.depth, |tr| tr.from);
                TactileDesc {
                    kind: "t3",
                    variant: None,
                    depth: format!("{from} encoder + {} trunk", t.depth - from),
                    transform: format!(
                        "one RGB frame: shorter side to {}, centre crop {s}, /255, (x - mean)/std \
                         with mean {:?} std {:?}",
                        s * 256 / 224,
                        t.mean,
                        t.std
                    ),
                }
            }
            _ => {
                let variant = match t.tactile {
                    Some(TactileKind::Sparsh(Some(v))) => Some(v.name().to_string()),
                    _ => stored.get("tacfilm.variant").cloned(),
                };
                TactileDesc {
                    kind: "sparsh",
                    variant,
                    depth: t.depth.to_string(),
                    transform: format!(
                        "frame pair (current, stride back): background-subtracted (I - bg)/255 + 0.5 \
                         to 8 bit, landscape rotated 90° clockwise, bilinear to {s}×{s}, /255"
                    ),
                }
            }
        }
    }

    fn json(&self, t: &tacfilm::checkpoint::config::VitConfig) -> serde_json::Value {
        serde_json::json!({
            "kind": self.kind, "variant": self.variant, "embed_dim": t.embed_dim,
            "depth": t.depth, "blocks": self.depth, "heads": t.num_heads, "patch": t.patch_size,
            "img_size": t.img_size, "in_chans": t.in_chans, "register_tokens": t.reg_tokens,
            "layerscale": t.layerscale, "transform": self.transform,
        })
    }
}

#[derive(clap::Args)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm inspect ./my-ckpt\n",
    "  tacfilm inspect moojink/openvla-7b-oft-finetuned-libero-spatial --platform libero --json\n",
))]
pub struct InspectArgs {
    /// Checkpoint: a directory, or a Hugging Face repo id org/name[@revision] (cached).
    ///
    /// A directory as published: config.json, safetensors shards, .pt heads,
    /// dataset_statistics.json, tacfilm.json. A repo id `org/name` or `org/name@revision`
    /// (a branch, tag or commit; default: main) is resolved offline from the local Hugging
    /// Face cache ($HF_HUB_CACHE, else $HF_HOME/hub, else $XDG_CACHE_HOME/huggingface/hub,
    /// else ~/.cache/huggingface/hub) and never downloaded; a path that exists wins over a
    /// repo id of the same spelling.
    pub ckpt: PathBuf,
    /// Print the description as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// For a checkpoint without tacfilm.json: libero, aloha or bridge.
    ///
    /// Sets the chunk, the action and proprio dims and the normalisation that OpenVLA-OFT
    /// uses on that platform (libero: 8 actions of 7, aloha: 25 of 14, bridge: 5 of 7). A
    /// checkpoint with tacfilm.json declares these itself, and the flag is ignored.
    #[arg(long)]
    pub platform: Option<String>,
}
