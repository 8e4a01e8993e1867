//! `PolicyConfig::load` and the checks across parts (`validate`).

use super::*;
use anyhow::{anyhow, bail, ensure, Result};
use serde_json::Value;
use std::path::Path;

impl PolicyConfig {
    /// Reads the checkpoint's config and statistics and checks every value: one error line
    /// naming the file and field for the first that is missing, mistyped or out of range.
    pub fn load(dir: &Path, ov: &ConfigOverrides) -> Result<Self> {
        let config_v = read_json(&dir.join("config.json"))?;
        let config = Obj::root("config.json", "", &config_v)?;
        let tacfilm_path = dir.join("tacfilm.json");
        let t = if tacfilm_path.exists() {
            Some(read_tacfilm(&tacfilm_path)?)
        } else {
            None
        };
        let mut names = Names::files("");

        // Each part is checked as soon as it is read: later parts are sized by earlier ones.
        let empty = Value::Object(Default::default());
        let text_config = section(&config, "text_config", &empty)?;
        let llm = LlamaConfig::parse(&text_config)?;
        llm.validate(&text_config.here())?;
        // Not used by the runtime, but still numbers a sound checkpoint gets right.
        for (k, lo, hi) in [
            ("llm_max_length", 1, MAX_POSITIONS),
            ("n_action_bins", 1, 1 << 16),
            ("pad_to_multiple_of", 0, 1 << 16),
        ] {
            if let Some(n) = config.usize_opt(k)? {
                check_size(&config.at(k), n, lo, hi)?;
            }
        }

        let towers = match t.as_ref().and_then(|t| t.vision_towers.as_ref()) {
            Some(list) => list
                .iter()
                .enumerate()
                .map(|(i, v)| tower_from(v, i))
                .collect::<Result<Vec<_>>>()?,
            None => {
                names.towers = "config.json: timm_model_ids".into();
                let ids = config.array("timm_model_ids")?.ok_or_else(|| {
                    anyhow!(
                        "config.json: no `timm_model_ids` and tacfilm.json has no `vision_towers`"
                    )
                })?;
                towers_from_timm_ids(ids)?
            }
        };
        ensure!(
            towers.len() == 2,
            "{}: expected a fused backbone of two towers, found {}",
            names.towers,
            towers.len()
        );
        if let Some(sizes) = config.array("image_sizes")? {
            ensure!(
                sizes.len() == towers.len(),
                "config.json: image_sizes has {} entries for {} towers",
                sizes.len(),
                towers.len()
            );
            for (i, (v, tower)) in sizes.iter().zip(&towers).enumerate() {
                let at = format!("config.json: image_sizes[{i}]");
                let s = as_usize(v, &at)?;
                ensure!(
                    s == tower.img_size,
                    "{at} = {s} but {}[{i}].img_size = {}",
                    names.towers,
                    tower.img_size
                );
            }
        }

        let (chunk, action_dim, proprio_dim, normalization, num_images, unnorm_key);
        match &t {
            Some(t) => {
                chunk = t.num_actions_chunk;
                action_dim = t.action_dim;
                proprio_dim = t.proprio_dim.unwrap_or(0);
                normalization = match t.normalization.as_deref().unwrap_or("bounds_q99") {
                    "bounds_q99" => Normalization::BoundsQ99,
                    "bounds" => Normalization::Bounds,
                    other => bail!("tacfilm.json: normalization = {other:?} (bounds_q99, bounds)"),
                };
                num_images = t.num_images.unwrap_or(1);
                unnorm_key = ov.unnorm_key.clone().or_else(|| t.unnorm_key.clone());
            }
            None => {
                let p = ov.platform.as_deref().ok_or_else(|| {
                    anyhow!(
                        "{} has no tacfilm.json: give --platform libero|aloha|bridge",
                        dir.display()
                    )
                })?;
                names.tacfilm = format!("--platform {p}");
                (chunk, action_dim, proprio_dim, normalization) = platform(p)?;
                num_images = 1;
                unnorm_key = ov.unnorm_key.clone();
            }
        }
        let (tactile, frame_stride) = match t.as_ref().and_then(|t| t.tactile_encoder.as_ref()) {
            Some(o) => {
                let (c, s) = tactile_from(o, Some(dir))?;
                (Some(c), s)
            }
            None => (None, 5),
        };
        let fusion = match &t {
            Some(t) => fusion_from(t, &towers)?,
            None => Fusion::None,
        };
        let empty_bounds = Bounds {
            lo: vec![],
            hi: vec![],
            mask: vec![],
            constant: vec![],
        };
        let mut cfg = PolicyConfig {
            towers,
            llm,
            chunk,
            action_dim,
            proprio_dim,
            num_images,
            normalization,
            unnorm_key: String::new(),
            tactile,
            frame_stride,
            fusion,
            action_bounds: empty_bounds,
            proprio_bounds: None,
            image_aug: t.as_ref().and_then(|t| t.image_aug).unwrap_or(false),
        };
        cfg.validate_shape(&names)?;

        // dataset_statistics.json wins over config.json's norm_stats.
        let stats_path = dir.join("dataset_statistics.json");
        let own;
        let (stats, stats_file, stats_prefix) = if stats_path.exists() {
            own = read_json(&stats_path)?;
            (&own, "dataset_statistics.json", "")
        } else {
            let s = config.get("norm_stats").ok_or_else(|| {
                anyhow!(
                    "{}: no dataset_statistics.json and no norm_stats",
                    dir.display()
                )
            })?;
            (s, "config.json", "norm_stats.")
        };
        let obj = stats.as_object().ok_or_else(|| {
            if stats_prefix.is_empty() {
                anyhow!("{stats_file} is not a JSON object")
            } else {
                anyhow!("{stats_file}: norm_stats is not an object")
            }
        })?;
        let key = match unnorm_key {
            Some(k) => k,
            None if obj.len() == 1 => obj.keys().next().unwrap().clone(),
            None => bail!(
                "{stats_file}: {} entries ({}); choose one with --unnorm-key",
                obj.len(),
                obj.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        };
        let entry = obj
            .get(&key)
            .ok_or_else(|| anyhow!("{stats_file}: no entry {key:?}"))?;
        names.stats = format!("{stats_file}: {stats_prefix}{key}");
        let (action_bounds, proprio_bounds) = stats_entry(entry, normalization, &names.stats)?;
        // The copy in config.json is shadowed, but a corrupt one is still a corrupt checkpoint.
        if stats_prefix.is_empty() {
            if let Some(e) = config
                .get("norm_stats")
                .and_then(Value::as_object)
                .and_then(|m| m.get(&key))
            {
                stats_entry(e, normalization, &format!("config.json: norm_stats.{key}"))?;
            }
        }
        ensure!(
            action_bounds.lo.len() == action_dim,
            "{}.action has {} dims but {}: action_dim = {action_dim}",
            names.stats,
            action_bounds.lo.len(),
            names.tacfilm
        );
        let proprio_bounds = match proprio_bounds {
            Some(b) if proprio_dim > 0 => {
                ensure!(
                    b.lo.len() == proprio_dim,
                    "{}.proprio has {} dims but {}: proprio_dim = {proprio_dim}",
                    names.stats,
                    b.lo.len(),
                    names.tacfilm
                );
                Some(b)
            }
            _ => None,
        };
        cfg.unnorm_key = key;
        cfg.action_bounds = action_bounds;
        cfg.proprio_bounds = proprio_bounds;
        cfg.validate_as(&names)?;
        Ok(cfg)
    }

    /// Every size, ratio, eps and statistic in range, the shapes divisible as the model needs,
    /// and the products (tokens, activations, parameters) within what a device can hold. The
    /// one check for loaded checkpoints and the built-in configs alike.
    pub fn validate(&self) -> Result<()> {
        self.validate_as(&Names::files(&self.unnorm_key))
    }

    pub(super) fn validate_as(&self, n: &Names) -> Result<()> {
        self.validate_shape(n)?;
        let at = format!("{}.action", n.stats);
        self.action_bounds.validate(&at, self.normalization)?;
        ensure!(
            self.action_bounds.lo.len() == self.action_dim,
            "{at} has {} dims but {}: action_dim = {}",
            self.action_bounds.lo.len(),
            n.tacfilm,
            self.action_dim
        );
        if let Some(b) = &self.proprio_bounds {
            let at = format!("{}.proprio", n.stats);
            b.validate(&at, self.normalization)?;
            ensure!(
                b.lo.len() == self.proprio_dim,
                "{at} has {} dims but {}: proprio_dim = {}",
                b.lo.len(),
                n.tacfilm,
                self.proprio_dim
            );
        }
        Ok(())
    }

    /// Everything but the statistics.
    pub(super) fn validate_shape(&self, n: &Names) -> Result<()> {
        let tac = |k: &str| format!("{}: {k}", n.tacfilm);
        ensure!(
            self.towers.len() == 2,
            "{}: expected a fused backbone of two towers, found {}",
            n.towers,
            self.towers.len()
        );
        for (i, t) in self.towers.iter().enumerate() {
            t.validate(&format!("{}[{i}]", n.towers), &TOWER_KEYS)?;
        }
        let (a, b) = (&self.towers[0], &self.towers[1]);
        ensure!(
            a.img_size == b.img_size && a.patch_size == b.patch_size,
            "{}: the two towers must share img_size and patch_size so their patch grids line \
             up ({} / {} against {} / {})",
            n.towers,
            a.img_size,
            a.patch_size,
            b.img_size,
            b.patch_size
        );
        let llm_at = format!("{}: text_config", n.config);
        self.llm.validate(&llm_at)?;
        check_size(&tac("num_actions_chunk"), self.chunk, 1, MAX_CHUNK)?;
        check_size(&tac("action_dim"), self.action_dim, 1, MAX_ACTION_DIM)?;
        check_size(&tac("proprio_dim"), self.proprio_dim, 0, MAX_PROPRIO_DIM)?;
        check_size(&tac("num_images"), self.num_images, 1, MAX_IMAGES)?;
        if let Some(t) = &self.tactile {
            t.validate(&tac("tactile_encoder"), &TACTILE_KEYS)?;
        }
        check_size(
            &tac("tactile_encoder.frame_stride"),
            self.frame_stride,
            1,
            MAX_FRAME_STRIDE,
        )?;
        let z = self.tactile.as_ref().map_or(0, |t| t.embed_dim);
        let dv: usize = self.towers.iter().map(|t| t.embed_dim).sum();
        let d = self.llm.hidden;
        let mut fusion_params = Count::zero();
        match &self.fusion {
            Fusion::None => {}
            Fusion::Film {
                hidden_dim, blocks, ..
            } => {
                check_size(&tac("film.hidden_dim"), *hidden_dim, 0, MAX_HIDDEN)?;
                ensure!(
                    blocks.len() == self.towers.len(),
                    "{}: FiLM block lists for {} towers, the backbone has {}",
                    tac("film.blocks"),
                    blocks.len(),
                    self.towers.len()
                );
                for ((tower, list), name) in self.towers.iter().zip(blocks).zip(TOWER_NAMES) {
                    let at = tac(&format!("film.blocks.{name}"));
                    let mut seen = vec![false; tower.depth];
                    for &b in list {
                        ensure!(
                            b < tower.depth,
                            "{at}: FiLM block {b} is past the tower's depth {}",
                            tower.depth
                        );
                        ensure!(!seen[b], "{at}: block {b} is listed twice");
                        seen[b] = true;
                    }
                    fusion_params = if *hidden_dim == 0 {
                        fusion_params.add(&[list.len(), z + 1, 2, tower.embed_dim])
                    } else {
                        fusion_params.add(&[list.len(), z + 1, *hidden_dim]).add(&[
                            list.len(),
                            *hidden_dim + 1,
                            2,
                            tower.embed_dim,
                        ])
                    };
                }
            }
            Fusion::Concat { hidden_dim, .. } => {
                check_size(&tac("concat.hidden_dim"), *hidden_dim, 1, MAX_HIDDEN)?;
                fusion_params = fusion_params
                    .add(&[z + 1, *hidden_dim])
                    .add(&[*hidden_dim + 1, d]);
            }
            Fusion::CrossAttn {
                num_blocks,
                num_heads,
                mlp_ratio,
            } => {
                check_size(&tac("cross_attn.num_blocks"), *num_blocks, 1, MAX_LAYERS)?;
                check_size(&tac("cross_attn.num_heads"), *num_heads, 1, dv)?;
                ensure!(
                    dv % num_heads == 0,
                    "{} = {num_heads} does not divide the {dv} fused vision channels",
                    tac("cross_attn.num_heads")
                );
                check_float(
                    &tac("cross_attn.mlp_ratio"),
                    *mlp_ratio,
                    0.0,
                    MAX_MLP_RATIO as f32,
                    false,
                )?;
                // As the model sizes it.
                let hidden = (dv as f32 * mlp_ratio) as usize;
                ensure!(
                    (1..=MAX_MLP_HIDDEN).contains(&hidden),
                    "{} = {mlp_ratio} gives an MLP of {hidden} channels over {dv}, outside \
                     1..={MAX_MLP_HIDDEN}",
                    tac("cross_attn.mlp_ratio")
                );
                fusion_params = fusion_params.add(&[*num_blocks, 4, dv + 1, dv]).add(&[
                    *num_blocks,
                    2,
                    dv + 1,
                    hidden,
                ]);
            }
        }
        ensure!(
            self.fusion == Fusion::None || self.tactile.is_some(),
            "{}: fusion {} needs a `tactile_encoder`",
            n.tacfilm,
            self.fusion.name()
        );

        // The LLM sequence before the prompt: [BOS][patches][proprio][concat][K·A][</s>].
        let grid = |t: &VitConfig| t.img_size / t.patch_size;
        let concat = match (&self.fusion, &self.tactile) {
            (
                Fusion::Concat {
                    tokens: ConcatTokens::Patches,
                    ..
                },
                Some(t),
            ) => grid(t) * grid(t),
            (Fusion::Concat { .. }, _) => 1,
            _ => 0,
        };
        let seq = Count::zero()
            .add(&[self.num_images, grid(a), grid(a)])
            .add(&[self.chunk, self.action_dim])
            .add(&[2 + (self.proprio_dim > 0) as usize + concat])
            .at_most(MAX_TOKENS as u64, |c| {
                format!(
                    "{}: {} image(s) of {} patches and num_actions_chunk × action_dim = {} × {} \
                     action tokens give an LLM sequence of {c} tokens",
                    n.tacfilm,
                    self.num_images,
                    grid(a) * grid(a),
                    self.chunk,
                    self.action_dim
                )
            })? as usize;
        let llm = &self.llm;
        let qkv = (llm.heads + 2 * llm.kv_heads) * llm.head_dim();
        // Q, K and V side by side; the MLP's gate and up halves are as wide each.
        let (wide_k, wide) = [
            ("hidden_size", qkv.max(d)),
            ("intermediate_size", llm.intermediate),
        ]
        .into_iter()
        .max_by_key(|&(_, w)| w)
        .unwrap();
        Count::zero()
            .add(&[seq, wide])
            .at_most(MAX_ACTIVATION as u64, |c| {
                format!(
                    "{llm_at}: {wide_k} gives {wide} channels over a sequence of {seq} tokens \
                     (num_actions_chunk × action_dim = {} × {} of them), an activation of {c} values",
                    self.chunk, self.action_dim
                )
            })?;

        // Parameters, each part and the whole.
        let llm_params = Count::zero()
            .add(&[llm.vocab, d])
            .add(&[llm.layers, d, qkv])
            .add(&[llm.layers, d, d])
            .add(&[llm.layers, 3, d, llm.intermediate])
            .add(&[llm.layers, 2, d])
            .add(&[d]);
        llm_params.at_most(MAX_PARAMS, |c| format!("{llm_at} describes {c} parameters"))?;
        let mut total = llm_params.plus(fusion_params);
        for (i, t) in self.towers.iter().chain(&self.tactile).enumerate() {
            let p = t.params();
            let at = if i < self.towers.len() {
                format!("{}[{i}]", n.towers)
            } else {
                tac("tactile_encoder")
            };
            p.at_most(MAX_PARAMS, |c| format!("{at} describes {c} parameters"))?;
            total = total.plus(p);
        }
        // Projector (fused GELU MLP v → 4v → d → d), action head, proprio projector.
        total = total
            .add(&[dv + 1, 4, dv])
            .add(&[4, dv + 1, d])
            .add(&[d + 1, d])
            .add(&[self.action_dim, d, d])
            .add(&[3, d + 1, d])
            .add(&[d + 1, self.action_dim])
            .add(&[self.proprio_dim + d + 2, d]);
        total.at_most(MAX_PARAMS, |c| {
            format!("{} and {} describe {c} parameters", n.config, n.tacfilm)
        })?;
        Ok(())
    }
}
