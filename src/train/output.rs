//! What `tacfilm train` writes (`training.md` §5): a checkpoint directory the runtime loads as
//! it is, the resumable state, the log, and the `--dump-batch` / `--dump-grads` files.

use super::{Batch, LogRow, Trainer};
use crate::checkpoint::store_module_to_adapter;
use crate::load::Checkpoint;
use crate::ops::backward::Backward;
use anyhow::{anyhow, bail, ensure, Context, Result};
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// `(file stem, key in that file)` of a stored tensor name: LoRA factors go to
/// `adapter_model` in peft's layout, the action head and proprio projector to their own files
/// (without their prefix), fusion weights to `fusion`, the tactile encoder's to
/// `tactile_encoder`, everything else to the model shards.
pub fn file_of(name: &str) -> (&'static str, String) {
    for factor in ["lora_A", "lora_B"] {
        if let Some(m) = name.strip_suffix(&format!(".{factor}.default.weight")) {
            return ("adapter_model", store_module_to_adapter(m, factor));
        }
    }
    if let Some(r) = name.strip_prefix("action_head.") {
        return ("action_head", r.to_string());
    }
    if let Some(r) = name.strip_prefix("proprio_projector.") {
        return ("proprio_projector", r.to_string());
    }
    if ["film.", "tactile_projector.", "cross_attn."]
        .iter()
        .any(|p| name.starts_with(p))
    {
        return ("fusion", name.to_string());
    }
    if let Some(r) = name.strip_prefix("tactile.") {
        return ("tactile_encoder", r.to_string());
    }
    ("model", name.to_string())
}

/// Files of a base checkpoint the output replaces (never linked in).
fn replaced(name: &str) -> bool {
    name.starts_with("action_head--")
        || name.starts_with("proprio_projector--")
        || matches!(
            name,
            "fusion.safetensors"
                | "adapter_model.safetensors"
                | "adapter_config.json"
                | "dataset_statistics.json"
                | "tacfilm.json"
                | "training_state.safetensors"
                | "train_log.csv"
                | "loss.png"
        )
}

fn is_model_shard(name: &str) -> bool {
    name.starts_with("model") && (name.ends_with(".safetensors") || name.ends_with(".index.json"))
}

/// The output directory: new (or, with `--resume`, the one being continued), the base's
/// unchanged files hard-linked in (copied where linking fails).
pub fn prepare_dir(ck: &Checkpoint, out: &Path, resume: bool) -> Result<()> {
    let base = ck
        .files
        .as_ref()
        .ok_or_else(|| anyhow!("training needs a checkpoint directory as its base"))?
        .dir
        .clone();
    if out.exists() {
        ensure!(
            out.is_dir(),
            "{} exists and is not a directory",
            out.display()
        );
        ensure!(
            base.canonicalize().ok() != out.canonicalize().ok(),
            "--out {} is the base checkpoint itself; choose a new directory",
            out.display()
        );
        // The lock file of this run (see `lock_out`) does not count.
        ensure!(
            resume || crate::files::is_empty_output(out)?,
            "{} already holds files: --resume continues that run, or choose a new --out",
            out.display()
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    Ok(())
}

/// Locks the output folder (made if absent) for this run, so a second `train` into it stops
/// at once and says who is writing there. Held until the returned lock is dropped.
pub fn lock_out(out: &Path) -> Result<crate::files::OutputLock> {
    ensure!(
        !out.exists() || out.is_dir(),
        "{} exists and is not a directory",
        out.display()
    );
    crate::files::OutputLock::acquire(out, "train")
}

/// Link (or copy) the base files the output keeps as they are.
fn link_base(ck: &Checkpoint, out: &Path, full_model: bool, full_tactile: bool) -> Result<()> {
    let base = &ck.files.as_ref().unwrap().dir;
    for e in std::fs::read_dir(base).with_context(|| format!("listing {}", base.display()))? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        let p = e.path();
        if !p.is_file()
            || replaced(&name)
            || (full_model && is_model_shard(&name))
            || (full_tactile && name == "tactile_encoder.safetensors")
        {
            continue;
        }
        let dst = out.join(&name);
        if dst.exists() {
            continue;
        }
        if std::fs::hard_link(&p, &dst).is_err() {
            std::fs::copy(&p, &dst)
                .with_context(|| format!("copying {} to {}", p.display(), dst.display()))?;
        }
    }
    Ok(())
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    bytemuck::cast_slice(v).to_vec()
}

/// Write `tensors` (name → (dtype, shape, bytes)) as a safetensors file, atomically.
fn write_safetensors(
    path: &Path,
    tensors: &BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>,
    meta: Option<HashMap<String, String>>,
) -> Result<()> {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, (d, s, b))| {
            TensorView::new(*d, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| anyhow!("{n}: {e}"))
        })
        .collect::<Result<_>>()?;
    crate::checkpoint::write::write_safetensors(path, views, meta)
}

fn st_dtype(d: crate::DType) -> Dtype {
    match d {
        crate::DType::F32 => Dtype::F32,
        crate::DType::F16 => Dtype::F16,
        crate::DType::BF16 => Dtype::BF16,
        // A quantized weight as it is held in memory (crate::quant's row layout).
        crate::DType::Q8_0 | crate::DType::Q4_0 => Dtype::U8,
    }
}

/// A stored tensor as it is: `(dtype, shape, bytes)`.
fn stored(ck: &Checkpoint, name: &str) -> Result<(Dtype, Vec<usize>, Vec<u8>)> {
    let info = ck.store.info(name)?;
    let shape = info.shape.clone();
    let numel: usize = shape.iter().product();
    let w = ck.store.matrix(name, &shape, 1, numel)?;
    Ok((st_dtype(w.dtype), shape, w.bytes.into_owned()))
}

/// Save everything (`step` optimiser steps done).
pub fn save<B: Backward>(
    tr: &Trainer<'_, B>,
    ck: &Checkpoint,
    out: &Path,
    step: u64,
    log: &[LogRow],
) -> Result<()>
where
    B::Tensor: Clone,
{
    let o = &tr.opts;
    let values = tr.named_values(false)?;
    let mut files: BTreeMap<&str, BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>> = BTreeMap::new();
    for (full, shape, v) in &values {
        let (stem, key) = full.split_once('/').unwrap();
        let stem: &'static str = match stem {
            "adapter_model" => "adapter_model",
            "fusion" => "fusion",
            "action_head" => "action_head",
            "proprio_projector" => "proprio_projector",
            "tactile_encoder" => "tactile_encoder",
            _ => "model",
        };
        files
            .entry(stem)
            .or_default()
            .insert(key.to_string(), (Dtype::F32, shape.clone(), f32_bytes(v)));
    }
    let full_model = files.contains_key("model") || (o.merge && tr.lora_modules > 0);
    let full_tactile = files.contains_key("tactile_encoder")
        || (o.merge
            && tr
                .keys
                .iter()
                .any(|k| k.part == crate::model::layers::Part::Tactile));
    link_base(ck, out, full_model, full_tactile)?;

    // LoRA factors: peft's layout beside the base, or folded into it (`--merge`).
    let adapters = files.remove("adapter_model").unwrap_or_default();
    let mut merged: HashMap<String, Vec<f32>> = HashMap::new();
    if o.merge {
        for (key, (_, shape, a)) in &adapters {
            let Some(m) = key
                .strip_prefix("base_model.model.")
                .and_then(|k| k.strip_suffix(".lora_A.weight"))
            else {
                continue;
            };
            let (_, _, bm) = adapters
                .get(&format!("base_model.model.{m}.lora_B.weight"))
                .ok_or_else(|| anyhow!("{m}: lora_A without lora_B"))?;
            let a: &[f32] = bytemuck::cast_slice(a);
            let bm: &[f32] = bytemuck::cast_slice(bm);
            let (r, inp) = (shape[0], shape[1]);
            let outd = bm.len() / r;
            let module = match m.strip_prefix("tactile_encoder.") {
                Some(t) => format!("tactile.{t}"),
                None => m.to_string(),
            };
            let wname = format!("{module}.weight");
            let w = ck.store.f32s(
                &wname,
                &[outd, inp],
                crate::checkpoint::random::Init::Matrix,
            )?;
            let s = crate::model::layers::lora_scale(r) as f64;
            let mut out_w = vec![0f32; outd * inp];
            for i in 0..outd {
                for j in 0..inp {
                    let d: f64 = (0..r)
                        .map(|k| bm[i * r + k] as f64 * a[k * inp + j] as f64)
                        .sum();
                    out_w[i * inp + j] = (w[i * inp + j] as f64 + s * d) as f32;
                }
            }
            merged.insert(wname, out_w);
        }
    } else if !adapters.is_empty() {
        write_safetensors(&out.join("adapter_model.safetensors"), &adapters, None)?;
        // Full module paths, not leaf names: peft matches a target against the end of every
        // module's path, so a leaf name like `fc1` would also put adapters on the action head
        // and the fusion layers, which hold none here.
        let mut targets: Vec<String> = adapters
            .keys()
            .filter_map(|k| k.strip_suffix(".lora_A.weight"))
            .map(|m| m.strip_prefix("base_model.model.").unwrap_or(m).to_string())
            .collect();
        targets.sort();
        targets.dedup();
        // The rank the factors have (a base's own adapters keep theirs), which can differ from
        // --lora-rank; peft scales by lora_alpha / r, so a wrong r would rescale every update.
        let mut ranks: Vec<usize> = adapters
            .iter()
            .filter(|(k, _)| k.ends_with(".lora_A.weight"))
            .map(|(_, (_, shape, _))| shape[0])
            .collect();
        ranks.sort();
        ranks.dedup();
        if ranks.len() > 1 {
            bail!(
                "adapters of several ranks {ranks:?}: one adapter_config.json cannot describe them"
            );
        }
        let r = ranks.first().copied().unwrap_or(o.lora_rank);
        let cfg = serde_json::json!({
            "peft_type": "LORA",
            "r": r,
            "lora_alpha": r.min(16),
            "lora_dropout": 0.0,
            "target_modules": targets,
            "init_lora_weights": "gaussian",
            "bias": "none",
            "task_type": null,
            "inference_mode": true,
        });
        crate::files::write_atomic(
            &out.join("adapter_config.json"),
            serde_json::to_string_pretty(&cfg)?.as_bytes(),
        )?;
    }

    // Full shards: every stored backbone (or tactile) tensor, trained or merged ones in f32.
    let mut write_full =
        |stem: &str, file: &str, inside: &dyn Fn(&str) -> Option<String>| -> Result<()> {
            let trained = files.remove(stem).unwrap_or_default();
            let mut all: BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)> = BTreeMap::new();
            for name in ck.store.names() {
                let Some(key) = inside(name) else { continue };
                if name.ends_with(".lora_A.default.weight")
                    || name.ends_with(".lora_B.default.weight")
                {
                    continue;
                }
                let t = if let Some(t) = trained.get(&key) {
                    t.clone()
                } else if let Some(m) = merged.get(name) {
                    let info = ck.store.info(name)?;
                    (Dtype::F32, info.shape.clone(), f32_bytes(m))
                } else {
                    stored(ck, name)?
                };
                all.insert(key, t);
            }
            write_safetensors(&out.join(file), &all, None)
        };
    if full_model {
        write_full("model", "model.safetensors", &|n| {
            (file_of(n).0 == "model").then(|| n.to_string())
        })?;
    }
    if full_tactile {
        write_full("tactile_encoder", "tactile_encoder.safetensors", &|n| {
            n.strip_prefix("tactile.").map(str::to_string)
        })?;
    }

    // The fusion module, the head and the proprio projector: complete files (what was not
    // trained is copied from the base).
    let mut complete = |stem: &str,
                        inside: &dyn Fn(&str) -> Option<String>|
     -> Result<BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>> {
        let mut t = files.remove(stem).unwrap_or_default();
        for name in ck.store.names() {
            if let Some(key) = inside(name) {
                if !t.contains_key(&key) {
                    t.insert(key, stored(ck, name)?);
                }
            }
        }
        Ok(t)
    };
    let fusion = complete("fusion", &|n| {
        (file_of(n).0 == "fusion").then(|| n.to_string())
    })?;
    if !fusion.is_empty() {
        write_safetensors(&out.join("fusion.safetensors"), &fusion, None)?;
    }
    for stem in ["action_head", "proprio_projector"] {
        let prefix = format!("{stem}.");
        let t = complete(stem, &|n| n.strip_prefix(&prefix).map(str::to_string))?;
        if t.is_empty() {
            continue;
        }
        // Earlier saves of this run go: the newest step is the one loaded anyway.
        for e in std::fs::read_dir(out)? {
            let p = e?.path();
            if p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(&format!("{stem}--")))
            {
                std::fs::remove_file(&p)?;
            }
        }
        write_safetensors(
            &out.join(format!("{stem}--{step}_checkpoint.safetensors")),
            &t,
            None,
        )?;
    }

    // Statistics, tacfilm.json, the resumable state, the log.
    let key = tr.unnorm_key.clone();
    let stats = serde_json::json!({
        key.clone(): super::statistics_json(
            &tr.action_stats,
            tr.proprio_stats.as_ref(),
            tr.num_samples,
            tr.num_episodes,
        )
    });
    crate::files::write_atomic(
        &out.join("dataset_statistics.json"),
        serde_json::to_string_pretty(&stats)?.as_bytes(),
    )?;
    let base = &ck.files.as_ref().unwrap().dir;
    let mut tj: serde_json::Value = match std::fs::read_to_string(base.join("tacfilm.json")) {
        Ok(t) => serde_json::from_str(&t).context("the base's tacfilm.json")?,
        Err(_) => bail!(
            "{}: no tacfilm.json; training needs the policy's shape declared there",
            base.display()
        ),
    };
    tj["image_aug"] = serde_json::Value::Bool(o.image_aug);
    tj["unnorm_key"] = serde_json::Value::String(key);
    crate::files::write_atomic(
        &out.join("tacfilm.json"),
        serde_json::to_string_pretty(&tj)?.as_bytes(),
    )?;
    save_state(tr, out, step)?;
    write_log(out, log)?;
    Ok(())
}

fn save_state<B: Backward>(tr: &Trainer<'_, B>, out: &Path, step: u64) -> Result<()>
where
    B::Tensor: Clone,
{
    let b = tr.tape.b;
    let ps = tr.tape.params();
    let mut t: BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)> = BTreeMap::new();
    for (i, p) in ps.iter().enumerate() {
        let shape = vec![p.rows, p.cols];
        t.insert(
            format!("value.{i}"),
            (Dtype::F32, shape.clone(), f32_bytes(&b.download(&p.value)?)),
        );
        if let (Some(m), Some(v)) = (&p.m, &p.v) {
            t.insert(
                format!("m.{i}"),
                (Dtype::F32, shape.clone(), f32_bytes(&b.download(m)?)),
            );
            t.insert(
                format!("v.{i}"),
                (Dtype::F32, shape, f32_bytes(&b.download(v)?)),
            );
        }
    }
    let names: Vec<&str> = ps.iter().map(|p| p.name.as_str()).collect();
    let meta = HashMap::from([
        ("step".to_string(), step.to_string()),
        ("seed".to_string(), tr.opts.seed.to_string()),
        ("params".to_string(), serde_json::to_string(&names)?),
    ]);
    write_safetensors(&out.join("training_state.safetensors"), &t, Some(meta))
}

/// Restore parameters and AdamW moments from `out/training_state.safetensors`; returns the
/// optimiser steps already done.
pub fn load_state<B: Backward>(tr: &Trainer<'_, B>, out: &Path) -> Result<u64>
where
    B::Tensor: Clone,
{
    let path = out.join("training_state.safetensors");
    let bytes = std::fs::read(&path)
        .with_context(|| format!("--resume: cannot read {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    let step: u64 = meta
        .get("step")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow!("{}: no step", path.display()))?;
    let names: Vec<String> = serde_json::from_str(meta.get("params").map_or("[]", |s| s))?;
    let b = tr.tape.b;
    let mut ps = tr.tape.params_mut();
    ensure!(
        names.len() == ps.len() && names.iter().zip(ps.iter()).all(|(n, p)| *n == p.name),
        "{}: its parameters are not this run's (another base or other options?)",
        path.display()
    );
    let read = |k: &str, rows: usize, cols: usize| -> Result<Option<B::Tensor>> {
        match st.tensor(k) {
            Ok(v) => {
                ensure!(
                    v.dtype() == Dtype::F32 && v.shape() == [rows, cols],
                    "{}: {k} has the wrong shape",
                    path.display()
                );
                let f: Vec<f32> = bytemuck::pod_collect_to_vec(v.data());
                Ok(Some(b.upload(&f, rows, cols)?))
            }
            Err(_) => Ok(None),
        }
    };
    for (i, p) in ps.iter_mut().enumerate() {
        p.value = std::rc::Rc::new(
            read(&format!("value.{i}"), p.rows, p.cols)?
                .ok_or_else(|| anyhow!("{}: no value.{i}", path.display()))?,
        );
        p.m = read(&format!("m.{i}"), p.rows, p.cols)?;
        p.v = read(&format!("v.{i}"), p.rows, p.cols)?;
    }
    drop(ps);
    tr.tape.refresh_weights()?;
    Ok(step)
}

fn write_log(out: &Path, log: &[LogRow]) -> Result<()> {
    let mut w = csv::Writer::from_writer(crate::files::AtomicFile::create(
        &out.join("train_log.csv"),
    )?);
    for r in log {
        w.serialize(r)?;
    }
    w.into_inner()
        .map_err(|e| anyhow!("writing train_log.csv: {}", e.error()))?
        .commit()?;
    if log.len() >= 2 {
        // The plot is a convenience: a failure to draw it does not fail the run.
        if let Err(e) = plot_loss(&out.join("loss.png"), log) {
            log::warn!("loss plot not written: {e}");
        }
    }
    Ok(())
}

pub fn read_log(out: &Path) -> Result<Vec<LogRow>> {
    #[derive(serde::Deserialize)]
    struct Row {
        step: u64,
        loss: f64,
        lr: f64,
        samples_per_s: f64,
    }
    let mut r = csv::Reader::from_path(out.join("train_log.csv"))?;
    r.deserialize::<Row>()
        .map(|row| {
            row.map(|x| LogRow {
                step: x.step,
                loss: x.loss,
                lr: x.lr,
                samples_per_s: x.samples_per_s,
            })
            .map_err(Into::into)
        })
        .collect()
}

fn plot_loss(path: &Path, log: &[LogRow]) -> Result<()> {
    use plotters::prelude::*;
    crate::log::register_fonts()?;
    let (w, h) = (800u32, 480u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
        let lo = log
            .iter()
            .map(|r| r.loss)
            .fold(f64::INFINITY, f64::min)
            .max(1e-6);
        let hi = log
            .iter()
            .map(|r| r.loss)
            .fold(0.0, f64::max)
            .max(lo * 1.01);
        let (s0, s1) = (log[0].step, log[log.len() - 1].step.max(log[0].step + 1));
        let mut chart = ChartBuilder::on(&root)
            .caption("training loss (L1, normalised)", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(s0..s1, (lo..hi).log_scale())
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("loss")
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .draw_series(LineSeries::new(
                log.iter().map(|r| (r.step, r.loss.max(lo))),
                &BLUE,
            ))
            .map_err(|e| anyhow!("{e}"))?;
        root.present().map_err(|e| anyhow!("{e}"))?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).context("plot buffer size")?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    crate::files::write_atomic(path, &png)?;
    Ok(())
}

/// `--dump-batch`: the first step's batch (`training.md` §4's names, dtypes and shapes).
pub fn dump_batch<B: Backward>(tr: &Trainer<'_, B>, bt: &Batch, path: &Path) -> Result<()>
where
    B::Tensor: Clone,
{
    let cfg = &tr.policy.cfg;
    let n = bt.images.len();
    let s = cfg.towers[0].img_size;
    let mut t: BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)> = BTreeMap::new();
    let imgs: Vec<u8> = bt.images.iter().flatten().flatten().copied().collect();
    t.insert(
        "images".into(),
        (Dtype::U8, vec![n, cfg.num_images, s, s, 3], imgs),
    );
    if let (Some(tc), Some(_)) = (&cfg.tactile, bt.tactile.first().and_then(|x| x.as_ref())) {
        let v: Vec<f32> = bt
            .tactile
            .iter()
            .flat_map(|x| x.clone().unwrap_or_default())
            .collect();
        t.insert(
            "tactile".into(),
            (
                Dtype::F32,
                vec![n, tc.in_chans, tc.img_size, tc.img_size],
                f32_bytes(&v),
            ),
        );
    }
    if cfg.proprio_dim > 0 {
        let v: Vec<f32> = bt.proprio_raw.iter().flatten().copied().collect();
        t.insert(
            "proprio".into(),
            (Dtype::F32, vec![n, cfg.proprio_dim], f32_bytes(&v)),
        );
    }
    let v: Vec<f32> = bt.targets.iter().flatten().copied().collect();
    t.insert(
        "targets".into(),
        (
            Dtype::F32,
            vec![n, cfg.chunk, cfg.action_dim],
            f32_bytes(&v),
        ),
    );
    let l = bt.prompt_ids.iter().map(Vec::len).max().unwrap_or(0);
    let mut ids: Vec<i64> = Vec::with_capacity(n * l);
    for p in &bt.prompt_ids {
        ids.extend(p.iter().map(|&x| x as i64));
        ids.extend(std::iter::repeat_n(-1i64, l - p.len()));
    }
    t.insert(
        "prompt_ids".into(),
        (Dtype::I64, vec![n, l], bytemuck::cast_slice(&ids).to_vec()),
    );
    write_safetensors(path, &t, None)
}

/// `--dump-grads`: the first step's gradient of every trainable parameter, f32, named
/// `<file stem>/<key>`.
pub fn dump_grads<B: Backward>(tr: &Trainer<'_, B>, path: &Path) -> Result<()>
where
    B::Tensor: Clone,
{
    let mut t: BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)> = BTreeMap::new();
    for (name, shape, v) in tr.named_values(true)? {
        t.insert(name, (Dtype::F32, shape, f32_bytes(&v)));
    }
    write_safetensors(path, &t, None)
}
