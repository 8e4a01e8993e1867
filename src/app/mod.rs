//! One module per command; `main.rs` parses the flags and calls in here.

pub mod bench;
pub mod config;
pub mod convert_tactile;
pub mod dataset;
pub mod digit_background;
pub mod infer;
pub mod info;
pub mod init;
pub mod inspect;
pub mod label;
pub mod lerobot;
pub mod parity;
pub mod pretrain;
pub mod quantize;
pub mod replay;
pub mod run;
pub mod session;
pub mod train;

use anyhow::Result;
use std::path::PathBuf;
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::runtime::Checkpoint;

pub fn open_checkpoint(
    ckpt: Option<&PathBuf>,
    random: Option<&str>,
    ov: &ConfigOverrides,
) -> Result<Checkpoint> {
    match (ckpt, random) {
        (_, Some(name)) => Checkpoint::random(name, 0x7AC),
        (Some(dir), None) => Checkpoint::open(dir, ov),
        (None, None) => anyhow::bail!("give a checkpoint directory or --random-weights NAME"),
    }
}
