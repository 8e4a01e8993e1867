//! `tacfilm quantize`: a float checkpoint rewritten with 8-bit or 4-bit block-quantized
//! weights (layout and what is quantized: `tacfilm::quant`).

use anyhow::Result;
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use tacfilm::DType;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum QuantArg {
    /// 8-bit, one f16 scale per 32 values (8.5 bits per weight).
    Q8,
    /// 4-bit, one f16 scale per 32 values (4.5 bits per weight).
    Q4,
}

#[derive(Args, Debug)]
#[command(after_help = concat!(
    "Examples:\n",
    "  tacfilm quantize ./my-policy --to q8 --out ./my-policy-q8\n",
    "  tacfilm quantize ./my-policy --to q4 --out ./my-policy-q4 --json\n",
))]
pub struct QuantizeArgs {
    /// The float checkpoint directory.
    pub ckpt: PathBuf,
    /// The format to quantize to.
    #[arg(long = "to", value_enum)]
    pub to: QuantArg,
    /// The directory to write (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Print the per-file report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn quantize(a: &QuantizeArgs) -> Result<i32> {
    let dtype = match a.to {
        QuantArg::Q8 => DType::Q8_0,
        QuantArg::Q4 => DType::Q4_0,
    };
    let reports = tacfilm::checkpoint::quantize::quantize_checkpoint(&a.ckpt, &a.out, dtype)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
        return Ok(0);
    }
    let mib = |b: u64| b as f64 / 1048576.0;
    for r in &reports {
        println!(
            "  {:<40} {:>5} quantized {:>5} kept  {:>10.1} MiB -> {:>10.1} MiB",
            r.file,
            r.quantized,
            r.kept,
            mib(r.bytes_in),
            mib(r.bytes_out)
        );
    }
    let (i, o): (u64, u64) = reports
        .iter()
        .fold((0, 0), |(i, o), r| (i + r.bytes_in, o + r.bytes_out));
    println!(
        "{} -> {} ({dtype}): {:.1} MiB -> {:.1} MiB in the quantized files; other files copied",
        a.ckpt.display(),
        a.out.display(),
        mib(i),
        mib(o)
    );
    Ok(0)
}
