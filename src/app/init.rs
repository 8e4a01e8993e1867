//! `tacfilm init`: a policy checkpoint directory of fresh weights (a base to train whole with
//! `train --full`), or a trained base with a fusion module and a tactile encoder added (the
//! policy each method fine-tunes from).

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use tacfilm::checkpoint::config::{
    film_preset, ConcatTokens, ConfigOverrides, FilmPlacement, Fusion, PolicyConfig,
};
use tacfilm::load::Checkpoint;
use tacfilm::train::init as fresh;

#[derive(Args, Debug)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm init --config tiny-tacfilm --fusion none --num-images 2 --out base/\n",
    "  tacfilm init --from trained-base/ --fusion film-late --tactile-encoder enc.safetensors --out film-late/\n",
))]
pub struct InitArgs {
    /// The directory to create (new or empty).
    #[arg(long)]
    pub out: PathBuf,
    /// The built-in shape to draw (tiny-tacfilm, small-tacfilm); not with --from.
    #[arg(long, default_value = "tiny-tacfilm")]
    pub config: String,
    /// none | film (every block) | film-early | film-middle | film-late | concat (pooled) |
    /// concat-patches | cross-attn.
    #[arg(long, default_value = "none")]
    pub fusion: String,
    /// A trained base to add the fusion module (fresh) and --tactile-encoder to; its other
    /// files are linked in unchanged.
    #[arg(long)]
    pub from: Option<PathBuf>,
    /// The tactile encoder (a `tactile_encoder.safetensors` from `pretrain-tactile`, its
    /// shape in the file's metadata) for a policy with touch.
    #[arg(long)]
    pub tactile_encoder: Option<PathBuf>,
    /// Images per step (third-person first, then wrist).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 8))]
    pub num_images: Option<usize>,
    /// Actions per chunk.
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 1024))]
    pub chunk: Option<usize>,
    /// Action dimensions (the last is the gripper, not normalised).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 1024))]
    pub action_dim: Option<usize>,
    /// Proprio dimensions (0: no proprio projector).
    #[arg(long, value_parser = tacfilm::cli::int(0usize, 1024))]
    pub proprio_dim: Option<usize>,
    /// Camera image side of both towers (a multiple of their patch size).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 4096))]
    pub img_size: Option<usize>,
    /// Seed of the drawn weights.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, u64::MAX), default_value_t = 0)]
    pub seed: u64,
    /// Use a --tactile-encoder whose pretraining gates missed (its file records them).
    #[arg(long)]
    pub force: bool,
    /// Print what was written as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `--fusion`'s modes for `cfg`'s towers.
fn fusion_of(name: &str, cfg: &PolicyConfig) -> Result<Fusion> {
    let film = |preset: &str| -> Result<Fusion> {
        Ok(Fusion::Film {
            placement: FilmPlacement::PreAttn,
            hidden_dim: 0,
            blocks: cfg
                .towers
                .iter()
                .map(|t| film_preset(preset, t.depth))
                .collect::<Result<_>>()?,
        })
    };
    let d = cfg.llm.hidden;
    Ok(match name {
        "none" => Fusion::None,
        "film" | "film-all" => film("all")?,
        "film-early" => film("early")?,
        "film-middle" => film("middle")?,
        "film-late" => film("late")?,
        "concat" | "concat-pooled" => Fusion::Concat {
            tokens: ConcatTokens::Pooled,
            hidden_dim: d,
        },
        "concat-patches" => Fusion::Concat {
            tokens: ConcatTokens::Patches,
            hidden_dim: d,
        },
        "cross-attn" | "cross_attn" => {
            let fused: usize = cfg.towers.iter().map(|t| t.embed_dim).sum();
            // The most heads up to the towers' own that divide the fused width.
            let heads = (1..=cfg.towers[0].num_heads)
                .rev()
                .find(|h| fused % h == 0)
                .unwrap_or(1);
            Fusion::CrossAttn {
                num_blocks: 2,
                num_heads: heads,
                mlp_ratio: 4.0,
            }
        }
        other => bail!(
            "--fusion {other:?}: none, film, film-early, film-middle, film-late, concat, \
             concat-patches, cross-attn"
        ),
    })
}

fn resized(mut cfg: PolicyConfig, a: &InitArgs) -> Result<PolicyConfig> {
    if let Some(n) = a.num_images {
        cfg.num_images = n;
    }
    if let Some(k) = a.chunk {
        cfg.chunk = k;
    }
    if let Some(s) = a.img_size {
        for t in &mut cfg.towers {
            t.img_size = s;
        }
    }
    if let Some(ad) = a.action_dim {
        ensure!(ad >= 1, "--action-dim must be at least 1");
        let b = &mut cfg.action_bounds;
        b.lo.resize(ad, -1.0);
        b.hi.resize(ad, 1.0);
        b.mask.resize(ad, true);
        b.mask[ad - 1] = false;
        b.constant.clear();
        cfg.action_dim = ad;
    }
    if let Some(p) = a.proprio_dim {
        cfg.proprio_dim = p;
        cfg.proprio_bounds = (p > 0).then(|| tacfilm::checkpoint::config::Bounds {
            lo: vec![-1.0; p],
            hi: vec![1.0; p],
            mask: vec![true; p],
            constant: vec![],
        });
    }
    Ok(cfg)
}

pub fn init(a: &InitArgs) -> Result<i32> {
    let summary = match &a.from {
        None => {
            let mut cfg = resized(PolicyConfig::named(&a.config)?, a)?;
            cfg.unnorm_key = "init".into();
            cfg.fusion = fusion_of(&a.fusion, &cfg)?;
            ensure!(
                a.tactile_encoder.is_none(),
                "--tactile-encoder goes with --from BASE (a new base draws its own encoder)"
            );
            fresh::write_base(&cfg, a.seed, &a.out)?
        }
        Some(base) => {
            ensure!(
                a.num_images.is_none()
                    && a.chunk.is_none()
                    && a.action_dim.is_none()
                    && a.proprio_dim.is_none()
                    && a.img_size.is_none(),
                "--from keeps the base's shape; the size flags are for a new base"
            );
            let enc = a
                .tactile_encoder
                .as_ref()
                .context("--from adds touch to a base: give --tactile-encoder FILE")?;
            // An encoder whose embedding does not see contact makes a touch policy that
            // cannot use touch: refuse it unless asked.
            if let Some(g) = tacfilm::train::pretrain::stored_gates(enc)? {
                if !g.passed {
                    let why = g.failures.join("; ");
                    if a.force {
                        eprintln!(
                            "--force: {} missed its pretraining gates ({why})",
                            enc.display()
                        );
                    } else {
                        anyhow::bail!(
                            "{} missed its pretraining gates ({why}); a policy fine-tuned on it is \
                             unlikely to use touch. Pretrain it further, or --force",
                            enc.display()
                        );
                    }
                }
            }
            with_fusion(base, enc, &a.fusion, a.seed, &a.out)?
        }
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} ({} tensors, {} parameters, fusion {}): {}",
            summary.out,
            summary.tensors,
            summary.parameters,
            summary.fusion,
            summary.files.join(", ")
        );
    }
    Ok(0)
}

/// `base` with a fresh fusion module of `fusion` over the tactile encoder `enc`, in `out`.
fn with_fusion(
    base: &Path,
    enc: &Path,
    fusion: &str,
    seed: u64,
    out: &Path,
) -> Result<fresh::BaseSummary> {
    let ck = Checkpoint::open(base, &ConfigOverrides::default())?;
    ensure!(
        ck.cfg.fusion == Fusion::None,
        "{}: already fuses touch ({}); --from takes a vision-only base",
        base.display(),
        ck.cfg.fusion.name()
    );
    let (tcfg, stride) = fresh::encoder_config(enc)?;
    let mut cfg = ck.cfg.clone();
    cfg.tactile = Some(tcfg);
    cfg.frame_stride = stride;
    cfg.fusion = fusion_of(fusion, &cfg)?;
    ensure!(
        cfg.fusion != Fusion::None,
        "--from needs a --fusion other than none"
    );
    cfg.validate()?;
    if out.exists() {
        ensure!(
            out.is_dir() && std::fs::read_dir(out)?.next().is_none(),
            "{} exists and is not an empty directory",
            out.display()
        );
    }
    std::fs::create_dir_all(out)?;
    let mut files = Vec::new();
    for e in std::fs::read_dir(base)? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        if !e.path().is_file()
            || matches!(
                name.as_str(),
                "tacfilm.json"
                    | "fusion.safetensors"
                    | "tactile_encoder.safetensors"
                    | "training_state.safetensors"
                    | "train_log.csv"
                    | "loss.png"
            )
        {
            continue;
        }
        let dst = out.join(&name);
        if std::fs::hard_link(e.path(), &dst).is_err() {
            std::fs::copy(e.path(), &dst)?;
        }
        files.push(name);
    }
    std::fs::copy(enc, out.join("tactile_encoder.safetensors"))
        .with_context(|| format!("copying {}", enc.display()))?;
    // The base's own tacfilm.json (its statistics key, augmentation) with touch added.
    let mut tj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(base.join("tacfilm.json"))?)?;
    let fresh = fresh::tacfilm_json(&cfg)?;
    for k in ["fusion", "tactile_encoder", "film", "concat", "cross_attn"] {
        if let Some(v) = fresh.get(k) {
            tj[k] = v.clone();
        }
    }
    tacfilm::files::write_atomic(
        &out.join("tacfilm.json"),
        serde_json::to_string_pretty(&tj)?.as_bytes(),
    )?;
    let tensors = fresh::fresh_tensors(&cfg, seed)?;
    let fusion_t = fresh::fresh_fusion(tensors.get("fusion").cloned().unwrap_or_default());
    fresh::write_f32_safetensors(&out.join("fusion.safetensors"), &fusion_t)?;
    files.extend(
        [
            "tacfilm.json",
            "tactile_encoder.safetensors",
            "fusion.safetensors",
        ]
        .map(String::from),
    );
    files.sort();
    // It must load as it is.
    Checkpoint::open(out, &ConfigOverrides::default())
        .with_context(|| format!("{} does not load", out.display()))?;
    Ok(fresh::BaseSummary {
        out: out.display().to_string(),
        fusion: cfg.fusion.name(),
        tensors: fusion_t.len(),
        parameters: fusion_t
            .values()
            .map(|(s, _)| s.iter().product::<usize>())
            .sum(),
        files,
    })
}
