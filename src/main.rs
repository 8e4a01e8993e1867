//! The `tacfilm` command line: the clap definitions and the dispatch; each command's work is
//! in `app/`.

mod app;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use tacfilm::gpu::device::{self, AdapterChoice};
use tacfilm::gpu::GpuOptions;

#[derive(Parser)]
#[command(
    name = "tacfilm",
    version,
    about = "Tactile-conditioned VLA policies on any GPU"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct DeviceArgs {
    /// auto | software | a substring of the adapter name (default: $TACFILM_ADAPTER or auto)
    #[arg(long)]
    adapter: Option<String>,
    /// vulkan | metal | dx12 | gl | all (default: $TACFILM_BACKEND, $WGPU_BACKEND or all)
    #[arg(long)]
    backend: Option<String>,
}

impl DeviceArgs {
    fn options(&self) -> Result<GpuOptions> {
        Ok(GpuOptions {
            adapter: AdapterChoice::from_flag_or_env(self.adapter.as_deref()),
            backends: device::backends_from_flag_or_env(self.backend.as_deref())?,
            ..GpuOptions::default()
        })
    }
}

#[derive(Subcommand)]
enum Command {
    /// List every adapter with its backend, type, driver, features and limits.
    Info {
        #[arg(long)]
        json: bool,
        /// vulkan | metal | dx12 | gl | all
        #[arg(long)]
        backend: Option<String>,
    },
    /// Describe a checkpoint: towers, dims, fusion, chunk, parameters and bytes per component.
    Inspect {
        /// Checkpoint directory (as published: config.json, safetensors shards, .pt heads, ...).
        ckpt: PathBuf,
        #[arg(long)]
        json: bool,
        #[arg(long)]
        platform: Option<String>,
    },
    /// Run the policy once on the given observation and print the action chunk.
    Infer(InferArgs),
    /// Closed loop on a robot: observe, infer chunks, execute them under the safety guard, log.
    Run(RunArgs),
    /// Record demonstrations by teleoperation (SpaceMouse), in the same log layout as `run`.
    Record(RunArgs),
    /// Ten seconds of closed loop on the built-in simulated arm with synthetic sensors and a
    /// small built-in TacFiLM (random weights: it shows the loop, not a skill).
    Demo(DemoArgs),
    /// The paper's metrics per task and method from episode logs: success %, direct %,
    /// max force, completion time.
    Eval {
        /// Episode logs (.mcap) or directories of them.
        #[arg(required = true)]
        logs: Vec<PathBuf>,
        #[arg(long)]
        json: bool,
        /// Write force-over-time and completion-time plots to this PNG.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Label an episode log after the fact (the latest label wins).
    Label(LabelArgs),
    /// Run a policy on a recorded episode and report per-step L1 error against its actions.
    Replay(ReplayArgs),
    /// Time one policy step per fusion mode (random weights) on the GPU and the faer CPU path.
    Bench(BenchArgs),
    /// Check every GPU kernel against the CPU reference on this adapter and driver.
    Parity {
        #[command(flatten)]
        device: DeviceArgs,
        #[arg(long)]
        json: bool,
        /// Add the full model shapes (default: on a hardware GPU only).
        #[arg(long)]
        real_shapes: bool,
        /// Only the cases whose op name contains this.
        #[arg(long)]
        op: Option<String>,
    },
}

#[derive(Args, Clone)]
struct RunArgs {
    /// Checkpoint directory (omit with --random-weights).
    ckpt: Option<PathBuf>,
    /// Seeded random weights of a named config instead: tiny-tacfilm, openvla-7b-sparsh.
    #[arg(long)]
    random_weights: Option<String>,
    /// franka://HOST[?fci=5|10] or sim
    #[arg(long, default_value = "sim")]
    robot: String,
    /// v4l2:/dev/videoN, replay:FILE.mcap or synthetic
    #[arg(long, default_value = "synthetic")]
    camera: String,
    #[arg(long)]
    wrist_camera: Option<String>,
    /// digit:SERIAL, v4l2:/dev/videoN, replay:FILE.mcap or synthetic
    #[arg(long, default_value = "synthetic")]
    tactile: String,
    #[arg(long, default_value = "insert the peg into the hole")]
    prompt: String,
    #[arg(long, default_value = "episode.mcap")]
    log: PathBuf,
    /// Control rate (Hz), 1 to 100.
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    /// Actions of each chunk to execute (default: the whole chunk).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    execute_steps: Option<u32>,
    /// Episode length limit (s), at most a day.
    #[arg(long, default_value_t = 60.0)]
    max_seconds: f64,
    /// ee_delta | ee_abs
    #[arg(long, default_value = "ee_delta")]
    action_space: String,
    /// gpu | cpu
    #[arg(long, default_value = "gpu")]
    device: String,
    #[command(flatten)]
    gpu: DeviceArgs,
    /// Safety limits from a TOML file (fields of SafetyLimits; flags below override).
    #[arg(long)]
    safety: Option<PathBuf>,
    /// Stop when the external force exceeds this (N).
    #[arg(long)]
    max_force: Option<f64>,
    /// Hold when a sensor's newest frame is older than this (ms).
    #[arg(long)]
    stale_ms: Option<f64>,
    /// Accept safety limits beyond the arm's published envelope (force over 100 N, speed over
    /// 1.7 m/s or 2.5 rad/s, sensors staler than 1 s); the overrides are written to the log.
    #[arg(long)]
    override_envelope: bool,
    /// (franka) Run the robot's automatic error recovery on connect.
    #[arg(long)]
    recover_errors: bool,
    /// (franka) No gripper is attached (or it is not to be used).
    #[arg(long)]
    no_gripper: bool,
    /// Task and method names for `tacfilm eval`.
    #[arg(long, default_value = "task")]
    task: String,
    #[arg(long)]
    method: Option<String>,
    /// The operator's verdict, when not asked interactively: y (success), d (direct), n (fail).
    #[arg(long, value_parser = ["y", "d", "n"])]
    label: Option<String>,
    /// (record) The operator's device: spacemouse (found by vendor id), spacemouse:/dev/hidrawN,
    /// or scripted (a fixed motion, for dry runs).
    #[arg(long, default_value = "spacemouse")]
    teleop: String,
    /// (record) Translation gain: metres per step at full deflection.
    #[arg(long, default_value_t = 0.01)]
    teleop_translation_gain: f64,
    /// (record) Rotation gain: radians per step at full deflection.
    #[arg(long, default_value_t = 0.04)]
    teleop_rotation_gain: f64,
    /// Simulator fault injection: STEP:NEWTONS adds a pressing force from that step on.
    #[arg(long, hide = true)]
    sim_inject_force: Option<String>,
    /// Simulator fault injection: the synthetic tactile sensor stops after N frames.
    #[arg(long, hide = true)]
    sim_tactile_stop_after: Option<u64>,
    /// Simulator fault injection: the robot reports a reflex from this step on.
    #[arg(long, hide = true)]
    sim_fail_at_step: Option<u64>,
}

#[derive(Args)]
struct InferArgs {
    /// Checkpoint directory (omit with --random-weights).
    ckpt: Option<PathBuf>,
    /// Real model shapes with seeded random weights instead of a checkpoint: openvla-7b-sparsh.
    #[arg(long)]
    random_weights: Option<String>,
    #[arg(long, default_value = "pick up the peg and insert it")]
    prompt: String,
    /// Camera image(s), third-person first (PNG/JPEG, any size).
    #[arg(long = "image")]
    images: Vec<PathBuf>,
    /// Current tactile frame.
    #[arg(long)]
    tactile: Option<PathBuf>,
    /// Tactile frame `frame_stride` frames earlier.
    #[arg(long)]
    tactile_prev: Option<PathBuf>,
    /// No-contact background frame; without it the frames are taken as background-subtracted.
    #[arg(long)]
    tactile_bg: Option<PathBuf>,
    /// Proprio, comma-separated.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    proprio: Option<Vec<f32>>,
    /// gpu | cpu
    #[arg(long, default_value = "gpu")]
    device: String,
    #[command(flatten)]
    gpu: DeviceArgs,
    /// libero | aloha | bridge (checkpoints without tacfilm.json)
    #[arg(long)]
    platform: Option<String>,
    #[arg(long)]
    unnorm_key: Option<String>,
    /// Centre-crop 0.9 of the area (checkpoints trained with crop augmentation).
    #[arg(long)]
    center_crop: bool,
    /// Fold unmerged LoRA weights (OFT+ vision backbones) into the base weights at load.
    #[arg(long)]
    merge_lora: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct DemoArgs {
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    #[arg(long, default_value = "tacfilm-demo.mcap")]
    log: PathBuf,
    /// gpu | cpu (gpu falls back to cpu when no adapter is found)
    #[arg(long, default_value = "gpu")]
    device: String,
    #[command(flatten)]
    gpu: DeviceArgs,
}

#[derive(Args)]
struct LabelArgs {
    log: PathBuf,
    #[arg(long, group = "verdict")]
    success: bool,
    #[arg(long, group = "verdict")]
    direct: bool,
    #[arg(long, group = "verdict")]
    fail: bool,
    #[arg(long)]
    note: Option<String>,
}

#[derive(Args)]
struct ReplayArgs {
    /// Checkpoint directory (omit with --random-weights).
    #[arg(long)]
    ckpt: Option<PathBuf>,
    #[arg(long)]
    random_weights: Option<String>,
    episode: PathBuf,
    /// dim=0.8 (80 % dimmer camera) or freeze=0.5 (half of the frames update)
    #[arg(long)]
    perturb: Option<String>,
    /// gpu | cpu
    #[arg(long, default_value = "gpu")]
    device: String,
    #[command(flatten)]
    gpu: DeviceArgs,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchArgs {
    /// tiny | small | openvla-7b-sparsh
    #[arg(long, default_value = "tiny")]
    config: String,
    #[command(flatten)]
    device: DeviceArgs,
    #[arg(long)]
    json: bool,
    /// Fewer repetitions; finishes in under a minute on the software adapter.
    #[arg(long)]
    quick: bool,
    /// Skip the faer CPU path.
    #[arg(long)]
    no_cpu: bool,
    /// Only count FLOPs, parameters and tokens per mode (no GPU, no timing): seconds, at
    /// any config, on any machine.
    #[arg(long)]
    count_only: bool,
    /// Only modes whose name contains this.
    #[arg(long)]
    mode: Option<String>,
    #[arg(long, default_value_t = 10)]
    reps: usize,
    /// Also write the markdown table to this file.
    #[arg(long)]
    markdown: Option<PathBuf>,
}

fn main() {
    // Mesa's Vulkan loader complains on every adapter query without a runtime dir; give it one
    // (before any thread exists).
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
    }
    let cli = Cli::parse();
    let code = match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            1
        }
    };
    std::process::exit(code);
}

/// An error and its causes on one line. Some libraries' messages already include their source
/// (the image crate's do) or span lines: a cause the line already holds is not repeated, and
/// line breaks become spaces, so every error is one line a log or a script can take.
fn one_line(e: &anyhow::Error) -> String {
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

fn run(cli: Cli) -> Result<i32> {
    match cli.command {
        Command::Info { json, backend } => app::info::info(json, backend.as_deref()),
        Command::Parity {
            device,
            json,
            real_shapes,
            op,
        } => app::parity::parity(&device, json, real_shapes, op),
        Command::Inspect {
            ckpt,
            json,
            platform,
        } => app::inspect::inspect(&ckpt, json, platform),
        Command::Infer(args) => app::infer::infer(&args),
        Command::Run(args) => app::run::run_loop(&args, false),
        Command::Record(args) => app::run::run_loop(&args, true),
        Command::Replay(args) => app::replay::replay(args),
        Command::Eval { logs, json, plot } => tacfilm::log::eval_cli(&logs, json, plot.as_deref()),
        Command::Label(args) => app::label::label(args),
        Command::Bench(args) => app::bench::bench(args),
        Command::Demo(args) => app::run::demo(args),
    }
}
