//! The `tacfilm` command line: the clap definitions and the dispatch; each command's work is
//! in `app/`.

mod app;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "tacfilm",
    version,
    about = "Tactile-conditioned VLA policies on any GPU",
    after_help = concat!(
        "Examples:\n",
        "  tacfilm demo --device cpu\n",
        "  tacfilm run ./my-ckpt --robot franka://172.16.0.2 --camera v4l2:/dev/video0 \\\n",
        "      --tactile digit:D20001 --task peg-1mm --label y\n",
        "  tacfilm eval runs/ --plot cmp.png --csv -\n",
        "\n",
        "`tacfilm <COMMAND> --help` shows each command's flags and examples.",
    )
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// More log output (-v info, -vv debug, -vvv trace); RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Errors only (no warnings); RUST_LOG overrides.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
}

#[derive(Subcommand)]
enum Command {
    /// List every adapter with its backend, type, driver, features and limits.
    Info(app::info::InfoArgs),
    /// Describe a checkpoint: towers, dims, fusion, chunk, parameters and bytes per component.
    Inspect(app::inspect::InspectArgs),
    /// Run the policy once on the given observation and print the action chunk.
    Infer(app::infer::InferArgs),
    /// Closed loop on a robot: observe, infer chunks, execute them under the safety guard, log.
    Run(app::run::RunArgs),
    /// Record demonstrations by teleoperation (SpaceMouse), in the same log layout as `run`.
    Record(app::run::RecordArgs),
    /// Ten seconds of closed loop on the built-in simulated arm with synthetic sensors and a
    /// small built-in TacFiLM (random weights: it shows the loop, not a skill).
    Demo(app::run::DemoArgs),
    /// The paper's metrics per task and method from episode logs: success %, direct %,
    /// max force, completion time.
    Eval(app::eval::EvalArgs),
    /// Label an episode log after the fact (the latest label wins).
    Label(app::label::LabelArgs),
    /// What a folder of episode logs holds (info) and what in it would mislead training (check).
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm dataset info demos/peg\n",
        "  tacfilm dataset check demos/\n",
    ))]
    Dataset {
        #[command(subcommand)]
        what: app::dataset::DatasetCommand,
    },
    /// Write episode logs as a LeRobot dataset (v3.0: parquet frames, images as logged,
    /// meta/ with info, stats, tasks and episodes, the outcome as an episode field).
    Export(app::lerobot::ExportArgs),
    /// Write a LeRobot dataset's episodes as episode logs (the reverse of export).
    Import(app::lerobot::ImportArgs),
    /// Run a policy on a recorded episode and report per-step L1 error against its actions.
    Replay(app::replay::ReplayArgs),
    /// Fine-tune a policy on recorded episodes: LoRA on the backbone, FiLM and the head trained
    /// fully, L1 on action chunks, AdamW (the paper's recipe); writes a checkpoint `run` loads.
    Train(app::train::TrainArgs),
    /// Time one policy step per fusion mode (random weights) on the GPU and the faer CPU path.
    Bench(app::bench::BenchArgs),
    /// Convert a released tactile encoder (T3, Sparsh-MAE/I-JEPA/DINO) to
    /// tactile_encoder.safetensors and print its tacfilm.json block.
    ConvertTactile(app::convert_tactile::ConvertTactileArgs),
    /// Take a DIGIT's no-contact background (frames averaged, refused when they look like
    /// contact) and store it per serial, where run and record find it.
    DigitBackground(app::digit_background::DigitBackgroundArgs),
    /// Write a policy of fresh weights (a base for train --full), or add a fresh fusion module
    /// and a tactile encoder to a trained vision-only base.
    Init(app::init::InitArgs),
    /// Pretrain the small tactile encoder on the logs' /tactile frames (masked autoencoding or
    /// contact regression) and write tactile_encoder.safetensors.
    PretrainTactile(app::pretrain::PretrainArgs),
    /// Write a copy of a checkpoint with 8-bit or 4-bit weights (blocks of 32 along K, one f16
    /// scale each); every command loads it as it loads the original.
    Quantize(app::quantize::QuantizeArgs),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell) on stdout.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm completions bash > ~/.local/share/bash-completion/completions/tacfilm\n",
        "  tacfilm completions zsh > ~/.zfunc/_tacfilm\n",
    ))]
    Completions {
        /// The shell the script is for.
        shell: clap_complete::Shell,
    },
    /// Write the man pages (tacfilm.1 and one per command) into a folder.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm man\n",
        "  # Where man finds them (the folder must exist)\n",
        "  tacfilm man --out ~/.local/share/man/man1\n",
    ))]
    Man {
        /// The folder to write the pages into (it must exist).
        #[arg(long, default_value = ".")]
        out: PathBuf,
    },
    /// Check every GPU kernel, forward and backward, against the CPU reference on this adapter
    /// and driver.
    ///
    /// The forward kernels (inference) run first, then the backward ones (training: every
    /// gradient, the L1 loss, AdamW, accumulation and gradient clipping). Exit status 1 if a
    /// case fails.
    Parity(app::parity::ParityArgs),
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
            eprintln!("error: {}", app::one_line(&e));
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
            eprintln!("error: {}", app::one_line(&e));
            1
        }
    };
    std::process::exit(code);
}

fn run(cli: Cli) -> Result<i32> {
    match cli.command {
        Command::Info(a) => app::info::info(a.json, a.backend.as_deref()),
        Command::Parity(a) => app::parity::parity(&a.device, a.json, a.real_shapes, a.op, a.only),
        Command::Inspect(a) => app::inspect::inspect(&a.ckpt, a.json, a.platform),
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
        Command::Train(args) => app::train::train(args),
        Command::Eval(a) => app::eval::eval(&a),
        Command::Label(args) => app::label::label(args),
        Command::Dataset { what } => app::dataset::dataset(&what),
        Command::Export(a) => {
            app::lerobot::export(&a.dirs, &a.out, a.video, a.frame_stride, a.json)
        }
        Command::Import(a) => app::lerobot::import(&a.ds, &a.out, a.json),
        Command::Bench(args) => app::bench::bench(args),
        Command::ConvertTactile(args) => app::convert_tactile::convert_tactile(&args),
        Command::DigitBackground(args) => app::digit_background::digit_background(&args),
        Command::Init(args) => app::init::init(&args),
        Command::PretrainTactile(args) => app::pretrain::pretrain_tactile(&args),
        Command::Quantize(args) => app::quantize::quantize(&args),
        Command::Demo(args) => app::run::demo(args),
    }
}
