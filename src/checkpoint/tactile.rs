//! `tacfilm convert-tactile`: the published tactile encoders, from their released files, to
//! the `tactile_encoder.safetensors` of a TacFiLM checkpoint (`model.md` §3) and the
//! `tacfilm.json` `tactile_encoder` block that describes them.
//!
//! Sparsh's three released checkpoints are training checkpoints (`torch.load(f)["model"]` is the
//! whole self-supervised model): the encoder to keep sits under `encoder.` (MAE),
//! `target_encoder.` (I-JEPA, whose context encoder is also under `encoder.`) or
//! `teacher_encoder.backbone.` (DINO, whose student is under `student_encoder.`). Optimiser,
//! scheduler and hyper-parameter objects beside it are skipped unread
//! ([`crate::checkpoint::pt::read_pt_released`]). T3 ships a sensor encoder and the shared
//! trunk as two plain state dicts; they are stored under `encoder.` and `trunk.`.

use crate::checkpoint::config::SparshVariant;
use crate::checkpoint::pt::{read_pt_released, PtTensor};
use crate::dtype::DType;
use anyhow::{anyhow, bail, ensure, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What to convert.
#[derive(Clone, Debug)]
pub enum Source {
    /// A released Sparsh `.ckpt`/`.pth` (or a `.safetensors` with the same keys); the variant
    /// is detected from the prefixes unless given.
    Sparsh {
        ckpt: PathBuf,
        variant: Option<SparshVariant>,
    },
    /// T3's `encoders/<sensor>.pth` and `trunk.pth`.
    T3 { encoder: PathBuf, trunk: PathBuf },
}

/// Settings the weights do not determine.
#[derive(Clone, Debug, Default)]
pub struct Options {
    /// Attention heads; default `embed_dim / 64` (ViT-S/B/L, Sparsh and T3-medium all use 64).
    pub num_heads: Option<usize>,
    /// Sparsh's input size (its sinusoidal positions leave it open); default 224.
    pub img_size: Option<usize>,
    /// Sparsh's frame stride; default 5 (the released models: 80 ms at 60 fps).
    pub frame_stride: Option<usize>,
    /// T3's per-channel input statistics; default ImageNet's, as T3's loader.
    pub img_mean: Option<[f64; 3]>,
    pub img_std: Option<[f64; 3]>,
}

pub struct Converted {
    /// The tensors to write, under their `tactile_encoder.safetensors` names.
    pub tensors: BTreeMap<String, PtTensor>,
    /// The `tacfilm.json` `tactile_encoder` block.
    pub block: serde_json::Value,
    /// The detected Sparsh variant.
    pub variant: Option<SparshVariant>,
    /// The opaque (skipped) globals the released file named.
    pub skipped_globals: Vec<String>,
    /// Released tensors not carried over (the prefix's other parts), counted.
    pub dropped: usize,
    pub source: String,
}

const TRAINING_STATE: [&str; 7] = [
    "optim",
    "optimizer",
    "optimizer_states",
    "scheduler",
    "lr_scheduler",
    "lr_schedulers",
    "wd_scheduler",
];

fn read_any(path: &Path) -> Result<(BTreeMap<String, PtTensor>, Vec<String>)> {
    if path.extension().is_some_and(|e| e == "safetensors") {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| anyhow!("{}: not a valid safetensors file ({e})", path.display()))?;
        let mut out = BTreeMap::new();
        for (name, view) in st.tensors() {
            let dtype = match view.dtype() {
                safetensors::Dtype::F32 => DType::F32,
                safetensors::Dtype::F16 => DType::F16,
                safetensors::Dtype::BF16 => DType::BF16,
                // Sparsh's frequency table is f64 in some exports; it is recomputed anyway.
                _ => continue,
            };
            out.insert(
                name,
                PtTensor {
                    dtype,
                    shape: view.shape().to_vec(),
                    data: view.data().to_vec(),
                },
            );
        }
        return Ok((out, Vec::new()));
    }
    // Optimiser and scheduler state is never read, only walked past; so is Sparsh's f64
    // frequency table, which the runtime recomputes.
    read_pt_released(path, &|name| {
        let top = name.split('.').next().unwrap_or("");
        !TRAINING_STATE.contains(&top) && !name.ends_with("pos_embed.frequency_bands")
    })
}

/// Drop the wrappers a saved state dict may carry: `torch.load(f)["model"]`, Lightning's
/// `state_dict`, DDP's `module.`.
fn unwrap_keys(t: BTreeMap<String, PtTensor>) -> BTreeMap<String, PtTensor> {
    let mut t = t;
    for p in ["model.", "state_dict.", "module."] {
        if !t.is_empty() && t.keys().all(|k| k.starts_with(p)) {
            t = t
                .into_iter()
                .map(|(k, v)| (k[p.len()..].to_string(), v))
                .collect();
        }
    }
    t
}

fn name_of(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}

/// The shape-determined facts of one ViT state dict (bare keys).
struct VitShape {
    d: usize,
    in_chans: usize,
    patch: usize,
    depth: usize,
    mlp_hidden: usize,
    layerscale: bool,
}

fn shape_of<'a>(t: &'a BTreeMap<String, PtTensor>, what: &str, key: &str) -> Result<&'a [usize]> {
    t.get(key)
        .map(|x| x.shape.as_slice())
        .ok_or_else(|| anyhow!("{what}: has no `{key}`"))
}

/// Blocks `0..n` (contiguous) of a bare state dict, checked tensor by tensor.
fn blocks_of(
    t: &BTreeMap<String, PtTensor>,
    what: &str,
    d: usize,
    need_stem: bool,
) -> Result<VitShape> {
    let (d, in_chans, patch) = if need_stem {
        let w = shape_of(t, what, "patch_embed.proj.weight")?;
        ensure!(
            w.len() == 4 && w[2] == w[3] && w[2] > 0,
            "{what}: patch_embed.proj.weight is {w:?}, not [D, C, p, p]"
        );
        (w[0], w[1], w[2])
    } else {
        (d, 0, 0)
    };
    let mut depth = 0;
    while t.contains_key(&format!("blocks.{depth}.attn.qkv.weight")) {
        depth += 1;
    }
    let stray = t
        .keys()
        .filter_map(|k| k.strip_prefix("blocks."))
        .filter_map(|k| k.split('.').next()?.parse::<usize>().ok())
        .find(|&i| i >= depth);
    if let Some(i) = stray {
        bail!("{what}: block {i} is present but block {depth} is missing");
    }
    let mlp_hidden = match depth {
        0 => 4 * d,
        _ => shape_of(t, what, "blocks.0.mlp.fc1.weight")?[0],
    };
    let layerscale = t.contains_key("blocks.0.ls1.gamma");
    for i in 0..depth {
        let p = format!("blocks.{i}.");
        let want: Vec<(String, Vec<usize>)> = [
            ("norm1.weight", vec![d]),
            ("norm1.bias", vec![d]),
            ("attn.qkv.weight", vec![3 * d, d]),
            ("attn.qkv.bias", vec![3 * d]),
            ("attn.proj.weight", vec![d, d]),
            ("attn.proj.bias", vec![d]),
            ("norm2.weight", vec![d]),
            ("norm2.bias", vec![d]),
            ("mlp.fc1.weight", vec![mlp_hidden, d]),
            ("mlp.fc1.bias", vec![mlp_hidden]),
            ("mlp.fc2.weight", vec![d, mlp_hidden]),
            ("mlp.fc2.bias", vec![d]),
        ]
        .into_iter()
        .map(|(k, s)| (format!("{p}{k}"), s))
        .chain(
            layerscale
                .then(|| {
                    [
                        (format!("{p}ls1.gamma"), vec![d]),
                        (format!("{p}ls2.gamma"), vec![d]),
                    ]
                })
                .into_iter()
                .flatten(),
        )
        .collect();
        for (k, s) in want {
            let got = shape_of(t, what, &k)?;
            ensure!(
                got == s.as_slice(),
                "{what}: `{k}` is {got:?}, expected {s:?}"
            );
        }
    }
    Ok(VitShape {
        d,
        in_chans,
        patch,
        depth,
        mlp_hidden,
        layerscale,
    })
}

fn heads_for(d: usize, opts: &Options, what: &str) -> Result<usize> {
    let h = opts.num_heads.unwrap_or((d / 64).max(1));
    ensure!(
        h >= 1 && d % h == 0,
        "{what}: {h} heads do not divide embed_dim {d}; give --num-heads"
    );
    Ok(h)
}

fn ratio(hidden: usize, d: usize) -> f64 {
    hidden as f64 / d as f64
}

/// Convert one released encoder.
pub fn convert(src: &Source, opts: &Options) -> Result<Converted> {
    match src {
        Source::Sparsh { ckpt, variant } => convert_sparsh(ckpt, *variant, opts),
        Source::T3 { encoder, trunk } => convert_t3(encoder, trunk, opts),
    }
}

fn convert_sparsh(
    path: &Path,
    variant: Option<SparshVariant>,
    opts: &Options,
) -> Result<Converted> {
    let what = name_of(path);
    let (all, skipped) = read_any(path)?;
    let all = unwrap_keys(all);
    let has_prefix = |p: &str| all.contains_key(&format!("{p}patch_embed.proj.weight"));
    // I-JEPA's target and DINO's teacher before MAE's `encoder.` (I-JEPA also has one).
    let variant = match variant {
        Some(v) => {
            ensure!(
                has_prefix(v.prefix()),
                "{what}: no Sparsh-{} encoder under `{}` (no `{}patch_embed.proj.weight`)",
                v.name(),
                v.prefix(),
                v.prefix()
            );
            Some(v)
        }
        None => [
            SparshVariant::Dino,
            SparshVariant::Ijepa,
            SparshVariant::Mae,
        ]
        .into_iter()
        .find(|v| has_prefix(v.prefix())),
    };
    let prefix = match variant {
        Some(v) => v.prefix(),
        None if has_prefix("") => "",
        None => bail!(
            "{what}: no Sparsh encoder found (no `patch_embed.proj.weight` under `encoder.`, \
             `target_encoder.`, `teacher_encoder.backbone.` or bare; {} tensors)",
            all.len()
        ),
    };
    let mut enc: BTreeMap<String, PtTensor> = BTreeMap::new();
    let mut dropped = 0;
    for (k, v) in all {
        match k.strip_prefix(prefix) {
            Some(r) => {
                enc.insert(r.to_string(), v);
            }
            None => dropped += 1,
        }
    }
    let s = blocks_of(&enc, &what, 0, true)?;
    ensure!(
        s.in_chans == 6,
        "{what}: patch_embed takes {} channels; Sparsh takes a frame pair (6)",
        s.in_chans
    );
    ensure!(s.depth >= 1, "{what}: the encoder has no blocks");
    let reg = match enc.get("register_tokens") {
        Some(r) => {
            ensure!(
                r.shape.len() == 3 && r.shape[0] == 1 && r.shape[2] == s.d,
                "{what}: register_tokens is {:?}, expected [1, R, {}]",
                r.shape,
                s.d
            );
            r.shape[1]
        }
        None => 0,
    };
    for k in ["norm.weight", "norm.bias"] {
        ensure!(
            shape_of(&enc, &what, k)? == [s.d],
            "{what}: `{k}` is not [{}]",
            s.d
        );
    }
    // Keep exactly what the runtime reads; the frequency table is recomputed.
    let keep = |k: &str| {
        k.starts_with("patch_embed.proj.")
            || k.starts_with("blocks.")
            || k.starts_with("norm.")
            || k == "register_tokens"
    };
    let before = enc.len();
    enc.retain(|k, _| keep(k));
    dropped += before - enc.len();
    let heads = heads_for(s.d, opts, &what)?;
    let img = opts.img_size.unwrap_or(224);
    let mut block = serde_json::json!({
        "kind": "sparsh",
        "embed_dim": s.d, "depth": s.depth, "num_heads": heads,
        "patch_size": s.patch, "img_size": img, "in_chans": 6,
        "mlp_ratio": ratio(s.mlp_hidden, s.d),
        "num_register_tokens": reg, "layerscale": s.layerscale,
        "frame_stride": opts.frame_stride.unwrap_or(5),
    });
    if let Some(v) = variant {
        block["variant"] = v.name().into();
    }
    Ok(Converted {
        tensors: enc,
        block,
        variant,
        skipped_globals: skipped,
        dropped,
        source: what,
    })
}

fn convert_t3(encoder: &Path, trunk: &Path, opts: &Options) -> Result<Converted> {
    let (ew, tw) = (name_of(encoder), name_of(trunk));
    let (e, mut skipped) = read_any(encoder)?;
    let (t, s2) = read_any(trunk)?;
    skipped.extend(s2);
    let (e, t) = (unwrap_keys(e), unwrap_keys(t));
    let es = blocks_of(&e, &ew, 0, true)?;
    ensure!(
        es.in_chans == 3,
        "{ew}: patch_embed takes {} channels; a T3 sensor encoder takes one RGB frame",
        es.in_chans
    );
    ensure!(
        !es.layerscale,
        "{ew}: holds LayerScale (`ls1.gamma`): not a T3 encoder"
    );
    let d = es.d;
    ensure!(
        shape_of(&e, &ew, "cls_token")? == [1, 1, d],
        "{ew}: cls_token is not [1, 1, {d}]"
    );
    let pos = shape_of(&e, &ew, "pos_embed")?;
    ensure!(
        pos.len() == 3 && pos[0] == 1 && pos[2] == d && pos[1] >= 2,
        "{ew}: pos_embed is {pos:?}, expected [1, 1 + N, {d}]"
    );
    let n = pos[1] - 1;
    let grid = (n as f64).sqrt().round() as usize;
    ensure!(
        grid * grid == n,
        "{ew}: pos_embed has {n} patch rows, not a square grid"
    );
    let ts = blocks_of(&t, &tw, d, false)?;
    ensure!(
        ts.mlp_hidden == es.mlp_hidden || ts.depth == 0 || es.depth == 0,
        "{tw}: trunk MLP width {} differs from the encoder's {}",
        ts.mlp_hidden,
        es.mlp_hidden
    );
    ensure!(
        !t.contains_key("blocks.0.ls1.gamma"),
        "{tw}: holds LayerScale (`ls1.gamma`): not T3's trunk"
    );
    for k in ["norm.weight", "norm.bias"] {
        ensure!(shape_of(&t, &tw, k)? == [d], "{tw}: `{k}` is not [{d}]");
    }
    let mut tensors = BTreeMap::new();
    let mut dropped = 0;
    let enc_keep = |k: &str| {
        k.starts_with("patch_embed.proj.")
            || k.starts_with("blocks.")
            || k == "cls_token"
            || k == "pos_embed"
    };
    for (k, v) in e {
        if enc_keep(&k) {
            tensors.insert(format!("encoder.{k}"), v);
        } else {
            dropped += 1;
        }
    }
    for (k, v) in t {
        if k.starts_with("blocks.") || k.starts_with("norm.") {
            tensors.insert(format!("trunk.{k}"), v);
        } else {
            dropped += 1;
        }
    }
    let heads = heads_for(d, opts, &ew)?;
    let mlp = if es.depth > 0 {
        es.mlp_hidden
    } else {
        ts.mlp_hidden
    };
    let mean = opts.img_mean.unwrap_or([0.485, 0.456, 0.406]);
    let std = opts.img_std.unwrap_or([0.229, 0.224, 0.225]);
    let block = serde_json::json!({
        "kind": "t3",
        "embed_dim": d, "depth": es.depth, "trunk_depth": ts.depth, "num_heads": heads,
        "patch_size": es.patch, "img_size": grid * es.patch, "in_chans": 3,
        "mlp_ratio": ratio(mlp, d),
        "img_mean": mean, "img_std": std,
    });
    Ok(Converted {
        tensors,
        block,
        variant: None,
        skipped_globals: skipped,
        dropped,
        source: format!("{ew} + {tw}"),
    })
}

/// Write `c` as a safetensors file (the released dtypes kept), with `__metadata__` naming the
/// encoder for `tacfilm inspect`.
pub fn write(c: &Converted, out: &Path) -> Result<()> {
    let kind = c.block["kind"].as_str().unwrap_or("sparsh");
    let mut meta = std::collections::HashMap::from([
        ("format".to_string(), "pt".to_string()),
        ("tacfilm.kind".to_string(), kind.to_string()),
        ("tacfilm.source".to_string(), c.source.clone()),
    ]);
    if let Some(v) = c.variant {
        meta.insert("tacfilm.variant".into(), v.name().into());
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = c
        .tensors
        .iter()
        .map(|(k, t)| {
            let dt = match t.dtype {
                DType::F32 => safetensors::Dtype::F32,
                DType::F16 => safetensors::Dtype::F16,
                DType::BF16 => safetensors::Dtype::BF16,
                // Released encoders are float; quantized files are written by crate::quant.
                DType::Q8_0 | DType::Q4_0 => {
                    anyhow::bail!("{k}: a released tensor cannot be {}", t.dtype)
                }
            };
            safetensors::tensor::TensorView::new(dt, t.shape.clone(), &t.data)
                .map(|v| (k.clone(), v))
                .map_err(|e| anyhow!("{k}: {e}"))
        })
        .collect::<Result<_>>()?;
    super::write::write_safetensors(out, views, Some(meta))
}
