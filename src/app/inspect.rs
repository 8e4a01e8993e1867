//! `tacfilm inspect`: a checkpoint's towers, dims, fusion, chunk and bytes per component.

use anyhow::Result;
use std::path::PathBuf;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::runtime::Checkpoint;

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
                serde_json::json!({"component": name, "params": params, "bytes": bytes, "dtypes": dtypes})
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
    let doc = serde_json::json!({
        "towers": towers,
        "llm": {"hidden": c.llm.hidden, "layers": c.llm.layers, "heads": c.llm.heads, "kv_heads": c.llm.kv_heads,
                "intermediate": c.llm.intermediate, "vocab": c.llm.vocab},
        "tactile_encoder": c.tactile.as_ref().map(|t| serde_json::json!({"kind": "sparsh", "embed_dim": t.embed_dim, "depth": t.depth, "heads": t.num_heads, "patch": t.patch_size, "in_chans": t.in_chans})),
        "fusion": fusion_name,
        "film_blocks": film_blocks,
        "chunk": c.chunk, "action_dim": c.action_dim, "proprio_dim": c.proprio_dim, "num_images": c.num_images,
        "unnorm_key": c.unnorm_key,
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
        if let Some(t) = &c.tactile {
            println!(
                "  tactile: sparsh d={} depth={} heads={} patch={}",
                t.embed_dim, t.depth, t.num_heads, t.patch_size
            );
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
        for comp in &comps {
            println!(
                "  {:<26} {:>14} params {:>10.1} MiB {}",
                comp["component"].as_str().unwrap(),
                comp["params"],
                comp["bytes"].as_u64().unwrap() as f64 / 1048576.0,
                comp["dtypes"]
            );
        }
    }
    Ok(0)
}
