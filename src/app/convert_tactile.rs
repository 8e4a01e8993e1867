//! `tacfilm convert-tactile`: a released T3 or Sparsh encoder to `tactile_encoder.safetensors`
//! plus the `tacfilm.json` `tactile_encoder` block that describes it.

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use tacfilm::checkpoint::config::SparshVariant;
use tacfilm::checkpoint::tactile::{self, Options, Source};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum KindArg {
    Sparsh,
    T3,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum VariantArg {
    Mae,
    Ijepa,
    Dino,
}

#[derive(Args, Debug)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm convert-tactile --kind sparsh --ckpt dino_vitbase.ckpt --out my-ckpt/\n",
    "  tacfilm convert-tactile --kind t3 --encoder encoders/digit.pth --trunk trunk.pth --out my-ckpt/\n",
))]
pub struct ConvertTactileArgs {
    /// Which encoder the files are.
    #[arg(long, value_enum)]
    pub kind: KindArg,
    /// Sparsh: the released checkpoint (`.ckpt`/`.pth`, or a `.safetensors` with its keys).
    #[arg(long, required_if_eq("kind", "sparsh"))]
    pub ckpt: Option<PathBuf>,
    /// Sparsh: the variant, when the prefix should not be detected (MAE `encoder.`, I-JEPA
    /// `target_encoder.`, DINO `teacher_encoder.backbone.`).
    #[arg(long, value_enum)]
    pub variant: Option<VariantArg>,
    /// T3: the sensor encoder, `encoders/<sensor>.pth` (DIGIT: `encoders/digit.pth`).
    #[arg(long, required_if_eq("kind", "t3"))]
    pub encoder: Option<PathBuf>,
    /// T3: the shared trunk, `trunk.pth`.
    #[arg(long, required_if_eq("kind", "t3"))]
    pub trunk: Option<PathBuf>,
    /// Where to write; a directory gets `tactile_encoder.safetensors` inside it.
    #[arg(long, short, default_value = "tactile_encoder.safetensors")]
    pub out: PathBuf,
    /// Attention heads (default: embed_dim / 64, as every published model).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 1024))]
    pub num_heads: Option<usize>,
    /// Sparsh: input size (default 224).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 4096))]
    pub img_size: Option<usize>,
    /// Sparsh: frames between the pair (default 5).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 1000))]
    pub frame_stride: Option<usize>,
    /// T3: per-channel input mean, `r,g,b` (default ImageNet's, as T3's loader).
    #[arg(long, value_delimiter = ',', value_parser = tacfilm::cli::float(-10.0, 10.0))]
    pub img_mean: Option<Vec<f64>>,
    /// T3: per-channel input std, `r,g,b`.
    #[arg(long, value_delimiter = ',', value_parser = tacfilm::cli::float(1e-6, 10.0))]
    pub img_std: Option<Vec<f64>>,
}

fn triple(v: &Option<Vec<f64>>, what: &str) -> Result<Option<[f64; 3]>> {
    match v {
        None => Ok(None),
        Some(v) if v.len() == 3 && v.iter().all(|x| x.is_finite()) => Ok(Some([v[0], v[1], v[2]])),
        Some(v) => bail!("--{what} needs 3 finite values, got {v:?}"),
    }
}

pub fn convert_tactile(a: &ConvertTactileArgs) -> Result<i32> {
    let src = match a.kind {
        KindArg::Sparsh => {
            if a.encoder.is_some() || a.trunk.is_some() {
                bail!("--encoder and --trunk are T3's; Sparsh takes --ckpt");
            }
            Source::Sparsh {
                ckpt: a.ckpt.clone().context("--kind sparsh needs --ckpt")?,
                variant: a.variant.map(|v| match v {
                    VariantArg::Mae => SparshVariant::Mae,
                    VariantArg::Ijepa => SparshVariant::Ijepa,
                    VariantArg::Dino => SparshVariant::Dino,
                }),
            }
        }
        KindArg::T3 => {
            if a.ckpt.is_some() || a.variant.is_some() {
                bail!("--ckpt and --variant are Sparsh's; T3 takes --encoder and --trunk");
            }
            Source::T3 {
                encoder: a.encoder.clone().context("--kind t3 needs --encoder")?,
                trunk: a.trunk.clone().context("--kind t3 needs --trunk")?,
            }
        }
    };
    let opts = Options {
        num_heads: a.num_heads,
        img_size: a.img_size,
        frame_stride: a.frame_stride,
        img_mean: triple(&a.img_mean, "img-mean")?,
        img_std: triple(&a.img_std, "img-std")?,
    };
    let c = tactile::convert(&src, &opts)?;
    let out = if a.out.is_dir() {
        a.out.join("tactile_encoder.safetensors")
    } else {
        a.out.clone()
    };
    tactile::write(&c, &out)?;
    let params: usize = c
        .tensors
        .values()
        .map(|t| t.shape.iter().product::<usize>())
        .sum();
    eprintln!(
        "{}: {} tensors ({params} parameters){} written to {}",
        c.source,
        c.tensors.len(),
        match c.variant {
            Some(v) => format!(", Sparsh-{}", v.name()),
            None => String::new(),
        },
        out.display()
    );
    if c.dropped > 0 {
        eprintln!(
            "  {} other tensors of the file not carried over (other networks, training state, \
             Sparsh's frequency table)",
            c.dropped
        );
    }
    if !c.skipped_globals.is_empty() {
        eprintln!(
            "  skipped as opaque (never constructed): {}",
            c.skipped_globals.join(", ")
        );
    }
    // What no released file holds: said as assumed, with the flag that sets it.
    let b = &c.block;
    let mut assumed = Vec::new();
    if a.num_heads.is_none() {
        assumed.push(format!(
            "num_heads = {} (embed_dim / 64, as the published models; --num-heads)",
            b["num_heads"]
        ));
    }
    if matches!(a.kind, KindArg::Sparsh) {
        if a.img_size.is_none() {
            assumed.push(format!(
                "img_size = {} (Sparsh's positions are sinusoidal, any size fits; --img-size)",
                b["img_size"]
            ));
        }
        if a.frame_stride.is_none() {
            assumed.push(format!(
                "frame_stride = {} (the released models' 80 ms at 60 fps; --frame-stride)",
                b["frame_stride"]
            ));
        }
    } else if a.img_mean.is_none() || a.img_std.is_none() {
        assumed.push(format!(
            "img_mean = {}, img_std = {} (ImageNet's, as T3's loader; --img-mean, --img-std)",
            b["img_mean"], b["img_std"]
        ));
    }
    for line in &assumed {
        eprintln!("  assumed, not in the file: {line}");
    }
    eprintln!("tacfilm.json \"tactile_encoder\":");
    println!("{}", serde_json::to_string(&c.block)?);
    Ok(0)
}
