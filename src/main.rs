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
    /// More log output (-v info, -vv debug, -vvv trace); RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Errors only.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
}

#[derive(Args, Clone)]
struct DeviceArgs {
    /// auto | software | a substring of the adapter name (default: auto)
    #[arg(long, env = "TACFILM_ADAPTER")]
    adapter: Option<String>,
    /// The graphics API (default: $WGPU_BACKEND, else all).
    #[arg(long, env = "TACFILM_BACKEND", value_parser = ["vulkan", "metal", "dx12", "gl", "all"])]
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
    #[command(args_override_self = true)]
    Run(RunArgs),
    /// Record demonstrations by teleoperation (SpaceMouse), in the same log layout as `run`.
    #[command(args_override_self = true)]
    Record(RecordArgs),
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
        /// Write one row per episode as CSV to this file (`-`: stdout, the table to stderr).
        #[arg(long)]
        csv: Option<PathBuf>,
    },
    /// Label an episode log after the fact (the latest label wins).
    Label(LabelArgs),
    /// Run a policy on a recorded episode and report per-step L1 error against its actions.
    Replay(ReplayArgs),
    /// Time one policy step per fusion mode (random weights) on the GPU and the faer CPU path.
    Bench(BenchArgs),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell) on stdout.
    Completions { shell: clap_complete::Shell },
    /// Write the man pages (tacfilm.1 and one per command) into a folder.
    Man {
        #[arg(long, default_value = ".")]
        out: PathBuf,
    },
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

/// What `run` and `record` share: the devices, the loop, the safety limits and the log.
#[derive(Args, Clone)]
struct LoopArgs {
    /// A run configuration: any of this command's flags as TOML keys (`max_seconds = 30`,
    /// `robot = "franka://172.16.0.2"`); flags given on the command line override it.
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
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
    /// Episode length limit (s), at most a day.
    #[arg(long, default_value_t = 60.0)]
    max_seconds: f64,
    /// What an action means: deltas of the measured end-effector pose, or absolute poses.
    #[arg(long, value_enum, default_value = "ee_delta")]
    action_space: ActionSpaceArg,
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
    /// (franka) Run without realtime scheduling. By default, as libfranka does, the control
    /// thread must get SCHED_FIFO on a realtime kernel; without one (a workstation, a
    /// simulator) give this. The choice is written to the log.
    #[arg(long)]
    no_realtime: bool,
    /// Task and method names for `tacfilm eval`.
    #[arg(long, default_value = "task")]
    task: String,
    #[arg(long)]
    method: Option<String>,
    /// The outcome, when not asked at the terminal (y, d and n are accepted too).
    #[arg(long, value_enum)]
    label: Option<Outcome>,
    /// Print the episode summary as JSON on stdout.
    #[arg(long)]
    json: bool,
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

#[derive(Args, Clone)]
struct RunArgs {
    /// Checkpoint directory (omit with --random-weights).
    ckpt: Option<PathBuf>,
    /// Seeded random weights of a named config instead: tiny-tacfilm, small-tacfilm,
    /// openvla-7b-sparsh.
    #[arg(long)]
    random_weights: Option<String>,
    /// Actions of each chunk to execute (default: the whole chunk).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    execute_steps: Option<u32>,
    /// Where the policy runs.
    #[arg(long, value_enum, default_value = "gpu")]
    device: DeviceKind,
    #[command(flatten)]
    gpu: DeviceArgs,
    #[command(flatten)]
    lp: LoopArgs,
}

#[derive(Args, Clone)]
struct RecordArgs {
    /// The operator's device: spacemouse (found by vendor id), spacemouse:/dev/hidrawN,
    /// or scripted (a fixed motion, for dry runs).
    #[arg(long, default_value = "spacemouse")]
    teleop: String,
    /// Translation gain: metres per step at full deflection.
    #[arg(long, default_value_t = 0.01)]
    teleop_translation_gain: f64,
    /// Rotation gain: radians per step at full deflection.
    #[arg(long, default_value_t = 0.04)]
    teleop_rotation_gain: f64,
    #[command(flatten)]
    lp: LoopArgs,
}

/// Where a policy runs.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum DeviceKind {
    Gpu,
    Cpu,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ActionSpaceArg {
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
enum Outcome {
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
    /// Where the policy runs.
    #[arg(long, value_enum, default_value = "gpu")]
    device: DeviceKind,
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
    /// Where the policy runs (gpu falls back to cpu when no adapter is found).
    #[arg(long, value_enum, default_value = "gpu")]
    device: DeviceKind,
    #[command(flatten)]
    gpu: DeviceArgs,
    /// Print the episode summary as JSON on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct LabelArgs {
    /// The episode log to label.
    log: PathBuf,
    /// The outcome (y, d and n are accepted too).
    #[arg(value_enum, required_unless_present_any = ["success", "direct", "fail"])]
    outcome: Option<Outcome>,
    /// Same as the outcome `success`.
    #[arg(long, hide = true, conflicts_with_all = ["outcome", "direct", "fail"])]
    success: bool,
    /// Same as the outcome `direct`.
    #[arg(long, hide = true, conflicts_with_all = ["outcome", "fail"])]
    direct: bool,
    /// Same as the outcome `fail`.
    #[arg(long, hide = true, conflicts_with = "outcome")]
    fail: bool,
    /// A free-text note stored with the label.
    #[arg(long)]
    note: Option<String>,
    /// Print what was written as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ReplayArgs {
    /// The recorded episode (.mcap).
    episode: PathBuf,
    /// Checkpoint directory (omit with --random-weights).
    ckpt: Option<PathBuf>,
    /// The checkpoint as a flag, as before it was positional.
    #[arg(long = "ckpt", hide = true, conflicts_with = "ckpt")]
    ckpt_flag: Option<PathBuf>,
    /// Seeded random weights of a named config instead: tiny-tacfilm, small-tacfilm,
    /// openvla-7b-sparsh.
    #[arg(long)]
    random_weights: Option<String>,
    /// dim=0.8 (80 % dimmer camera) or freeze=0.5 (half of the frames update)
    #[arg(long)]
    perturb: Option<String>,
    /// Where the policy runs.
    #[arg(long, value_enum, default_value = "gpu")]
    device: DeviceKind,
    #[command(flatten)]
    gpu: DeviceArgs,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchArgs {
    /// tiny-tacfilm | small-tacfilm | openvla-7b-sparsh
    #[arg(long, default_value = "tiny-tacfilm")]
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
    let argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    let argv = match app::config::expand(argv, &<Cli as clap::CommandFactory>::command()) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            std::process::exit(2);
        }
    };
    let cli = Cli::parse_from(argv);
    // Warnings by default, so wgpu's and naga's are seen; RUST_LOG, when set, wins.
    let level = match (cli.quiet, cli.verbose) {
        (true, _) => log::LevelFilter::Error,
        (_, 0) => log::LevelFilter::Warn,
        (_, 1) => log::LevelFilter::Info,
        (_, 2) => log::LevelFilter::Debug,
        _ => log::LevelFilter::Trace,
    };
    env_logger::Builder::new()
        .filter_level(level)
        .parse_env("RUST_LOG")
        .init();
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
        Command::Completions { shell } => {
            let mut cmd = <Cli as clap::CommandFactory>::command();
            clap_complete::generate(shell, &mut cmd, "tacfilm", &mut std::io::stdout());
            Ok(0)
        }
        Command::Man { out } => {
            let cmd = <Cli as clap::CommandFactory>::command();
            clap_mangen::generate_to(cmd, &out)?;
            eprintln!("man pages written to {}", out.display());
            Ok(0)
        }
        Command::Run(args) => app::run::run(&args),
        Command::Record(args) => app::run::record(&args),
        Command::Replay(args) => app::replay::replay(args),
        Command::Eval {
            logs,
            json,
            plot,
            csv,
        } => tacfilm::log::eval_cli(&logs, json, plot.as_deref(), csv.as_deref()),
        Command::Label(args) => app::label::label(args),
        Command::Bench(args) => app::bench::bench(args),
        Command::Demo(args) => app::run::demo(args),
    }
}
