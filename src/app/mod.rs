//! One module per command; `main.rs` parses the flags and calls in here.

pub mod bench;
#[cfg(test)]
mod cli_tests;
pub mod config;
pub mod convert_tactile;
pub mod dataset;
pub mod digit_background;
pub mod eval;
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
use tacfilm::gpu::device::{self, AdapterChoice};
use tacfilm::gpu::GpuOptions;
use tacfilm::load::Checkpoint;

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

#[derive(clap::Args, Clone)]
pub struct DeviceArgs {
    /// The GPU adapter: auto, software, or part of its name (default: auto).
    ///
    /// auto takes a discrete GPU, else an integrated one, else the software adapter; software
    /// takes the CPU adapter (lavapipe/llvmpipe, SwiftShader, WARP); any other text takes the
    /// first adapter whose name contains it, ignoring case. `tacfilm info` lists the adapters.
    #[arg(long, env = "TACFILM_ADAPTER")]
    pub adapter: Option<String>,
    /// The graphics API (default: $WGPU_BACKEND, else all).
    #[arg(long, env = "TACFILM_BACKEND", value_parser = ["vulkan", "metal", "dx12", "gl", "all"])]
    pub backend: Option<String>,
}

impl DeviceArgs {
    pub fn options(&self) -> Result<GpuOptions> {
        Ok(GpuOptions {
            adapter: AdapterChoice::from_flag_or_env(self.adapter.as_deref()),
            backends: device::backends_from_flag_or_env(self.backend.as_deref())?,
            ..GpuOptions::default()
        })
    }
}

/// Where a policy runs.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceKind {
    Gpu,
    Cpu,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionSpaceArg {
    /// `[dx, dy, dz, droll, dpitch, dyaw, gripper]` relative to the measured pose (OFT/LIBERO).
    #[value(name = "ee_delta")]
    EeDelta,
    /// `[x, y, z, roll, pitch, yaw, gripper]` in the base frame.
    #[value(name = "ee_abs")]
    EeAbs,
}

/// An episode's outcome: the one vocabulary of `run --label`, `record --label`, `label` and the
/// outcome prompt.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// The peg went in.
    #[value(alias = "y")]
    Success,
    /// The peg went in at the first attempt, without search.
    #[value(alias = "d")]
    Direct,
    /// It did not.
    #[value(alias = "n")]
    Fail,
}

impl Outcome {
    /// The log's label kind for this outcome.
    pub fn kind(self) -> tacfilm::log::LabelKind {
        match self {
            Outcome::Success => tacfilm::log::LabelKind::Success,
            Outcome::Direct => tacfilm::log::LabelKind::Direct,
            Outcome::Fail => tacfilm::log::LabelKind::Fail,
        }
    }

    /// The outcome's name on the command line (and in JSON summaries).
    pub fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self)
            .map_or_else(String::new, |v| v.get_name().to_string())
    }
}

/// An error and its causes on one line. Some libraries' messages already include their source
/// (the image crate's do) or span lines: a cause the line already holds is not repeated, and
/// line breaks become spaces, so every error is one line a log or a script can take.
pub fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let msg = cause
            .to_string()
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ");
        if msg.is_empty() || line.contains(&msg) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&msg);
    }
    line
}
