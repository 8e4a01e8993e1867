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

#[derive(Args, Clone)]
struct DeviceArgs {
    /// The GPU adapter: auto, software, or part of its name (default: auto).
    ///
    /// auto takes a discrete GPU, else an integrated one, else the software adapter; software
    /// takes the CPU adapter (lavapipe/llvmpipe, SwiftShader, WARP); any other text takes the
    /// first adapter whose name contains it, ignoring case. `tacfilm info` lists the adapters.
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
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm info\n",
        "  tacfilm info --backend vulkan --json\n",
    ))]
    Info {
        /// Print the adapters and their cached matmul tuning as JSON on stdout.
        #[arg(long)]
        json: bool,
        /// Only the adapters of this graphics API: vulkan, metal, dx12, gl or all.
        ///
        /// Default: $TACFILM_BACKEND, else $WGPU_BACKEND, else all.
        #[arg(long)]
        backend: Option<String>,
    },
    /// Describe a checkpoint: towers, dims, fusion, chunk, parameters and bytes per component.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm inspect ./my-ckpt\n",
        "  tacfilm inspect moojink/openvla-7b-oft-finetuned-libero-spatial --platform libero --json\n",
    ))]
    Inspect {
        /// Checkpoint: a directory, or a Hugging Face repo id org/name[@revision] (cached).
        ///
        /// A directory as published: config.json, safetensors shards, .pt heads,
        /// dataset_statistics.json, tacfilm.json. A repo id `org/name` or `org/name@revision`
        /// (a branch, tag or commit; default: main) is resolved offline from the local Hugging
        /// Face cache ($HF_HUB_CACHE, else $HF_HOME/hub, else $XDG_CACHE_HOME/huggingface/hub,
        /// else ~/.cache/huggingface/hub) and never downloaded; a path that exists wins over a
        /// repo id of the same spelling.
        ckpt: PathBuf,
        /// Print the description as JSON on stdout.
        #[arg(long)]
        json: bool,
        /// For a checkpoint without tacfilm.json: libero, aloha or bridge.
        ///
        /// Sets the chunk, the action and proprio dims and the normalisation that OpenVLA-OFT
        /// uses on that platform (libero: 8 actions of 7, aloha: 25 of 14, bridge: 5 of 7). A
        /// checkpoint with tacfilm.json declares these itself, and the flag is ignored.
        #[arg(long)]
        platform: Option<String>,
    },
    /// Run the policy once on the given observation and print the action chunk.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm infer ./my-ckpt --prompt \"insert the peg\" --image cam.png \\\n",
        "      --tactile touch.png --tactile-prev touch-prev.png --json\n",
        "  tacfilm infer --random-weights openvla-7b-sparsh --device cpu\n",
    ))]
    Infer(InferArgs),
    /// Closed loop on a robot: observe, infer chunks, execute them under the safety guard, log.
    #[command(
        args_override_self = true,
        after_help = concat!(
            "Examples:\n",
            "  # A Franka with a USB camera and a DIGIT; the outcome given up front\n",
            "  tacfilm run ./my-ckpt --robot franka://172.16.0.2 --camera v4l2:/dev/video0 \\\n",
            "      --tactile digit:D20001 --task peg-1mm --label y\n",
            "  # The devices and limits of a lab's file, at most 30 s\n",
            "  tacfilm run ./my-ckpt --config lab.toml --max-seconds 30\n",
            "  # A dry run on the simulated arm, without a checkpoint\n",
            "  tacfilm run --random-weights tiny-tacfilm --device cpu --log dry-run.mcap\n",
        )
    )]
    Run(RunArgs),
    /// Record demonstrations by teleoperation (SpaceMouse), in the same log layout as `run`.
    #[command(
        args_override_self = true,
        after_help = concat!(
            "Examples:\n",
            "  tacfilm record --teleop spacemouse --log demo-01.mcap\n",
            "  tacfilm record --config lab.toml --log demo-02.mcap --label success\n",
            "  # A dry run: a fixed motion on the simulated arm\n",
            "  tacfilm record --teleop scripted --max-seconds 5 --log dry-run.mcap --label n\n",
            "  # A session of 80 demonstrations in one folder (run again to add to it)\n",
            "  tacfilm record --episodes 80 --out demos/peg --task peg --prompt \"insert the peg\"\n",
        )
    )]
    Record(RecordArgs),
    /// Ten seconds of closed loop on the built-in simulated arm with synthetic sensors and a
    /// small built-in TacFiLM (random weights: it shows the loop, not a skill).
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm demo --device cpu\n",
        "  tacfilm demo --seconds 30 --log demo.mcap --json\n",
    ))]
    Demo(DemoArgs),
    /// The paper's metrics per task and method from episode logs: success %, direct %,
    /// max force, completion time.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm eval runs/ --plot cmp.png --csv -\n",
        "  tacfilm eval runs/peg-1mm/ episode.mcap --json\n",
    ))]
    Eval {
        /// Episode logs (.mcap) or directories, searched recursively for *.mcap.
        #[arg(required = true)]
        logs: Vec<PathBuf>,
        /// Print the table per task and method as JSON on stdout.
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
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm label episode.mcap y\n",
        "  tacfilm label runs/ep-07.mcap fail --note \"slipped at the chamfer\" --json\n",
    ))]
    Label(LabelArgs),
    /// What a folder of episode logs holds (info) and what in it would mislead training (check).
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm dataset info demos/peg\n",
        "  tacfilm dataset check demos/\n",
    ))]
    Dataset {
        #[command(subcommand)]
        what: DatasetCommand,
    },
    /// Write episode logs as a LeRobot dataset (v3.0: parquet frames, images as logged,
    /// meta/ with info, stats, tasks and episodes, the outcome as an episode field).
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm export demos/peg --format lerobot --out datasets/peg\n",
        "  tacfilm export demos/ --format lerobot --out /tmp/ds --json\n",
    ))]
    Export {
        /// Episode logs or folders of them (searched recursively; discarded/ is left out).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The dataset format (only lerobot).
        #[arg(long, value_enum)]
        format: ExportFormat,
        /// The dataset folder to create (new or empty).
        #[arg(long)]
        out: PathBuf,
        /// Camera and tactile frames as video (needs an encoder, which this build lacks).
        #[arg(long)]
        video: bool,
        /// Sensor frames between the tactile pair, for steps whose log names no pair (older logs).
        #[arg(long, value_parser = tacfilm::cli::int(1usize, 1000), default_value_t = 5)]
        frame_stride: usize,
        /// Print a summary as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Write a LeRobot dataset's episodes as episode logs (the reverse of export).
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm import datasets/peg --out demos/peg-again\n",
        "  tacfilm import /tmp/ds --out /tmp/logs --json\n",
    ))]
    Import {
        /// The dataset folder (its meta/info.json says codebase_version v3.0).
        ds: PathBuf,
        /// The folder to write episode_NNN.mcap logs into (new or empty).
        #[arg(long)]
        out: PathBuf,
        /// Print the files written as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Run a policy on a recorded episode and report per-step L1 error against its actions.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm replay demo-01.mcap ./my-ckpt --perturb dim=0.8\n",
        "  tacfilm replay demo-01.mcap ./my-ckpt --touch none --every-step   # touch replaced by no contact\n",
        "  tacfilm replay demo-01.mcap ./my-ckpt --touch shuffled --touch-source demo-02.mcap\n",
        "  tacfilm replay demo-01.mcap --random-weights tiny-tacfilm --device cpu --json\n",
    ))]
    Replay(ReplayArgs),
    /// Fine-tune a policy on recorded episodes: LoRA on the backbone, FiLM and the head trained
    /// fully, L1 on action chunks, AdamW (the paper's recipe); writes a checkpoint `run` loads.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm train ./base-ckpt --data demos/ --out ./my-policy --steps 2000\n",
        "  tacfilm train ./base-ckpt --data demos/ --out ./my-policy --device cpu --batch 4 --json\n",
        "  tacfilm train ./base-ckpt --data demos/ --out ./my-policy --resume --steps 4000\n",
        "  tacfilm train ./base-ckpt --data ep.mcap --out /tmp/o --no-shuffle --no-image-aug \\\n",
        "      --steps 1 --dump-batch batch.safetensors --dump-grads grads.safetensors\n",
    ))]
    Train(TrainArgs),
    /// Time one policy step per fusion mode (random weights) on the GPU and the faer CPU path.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm bench --quick\n",
        "  tacfilm bench --count-only --config openvla-7b-sparsh\n",
        "  tacfilm bench --config small-tacfilm --mode film --reps 20 --markdown bench.md\n",
    ))]
    Bench(BenchArgs),
    /// Convert a released tactile encoder (T3, Sparsh-MAE/I-JEPA/DINO) to
    /// tactile_encoder.safetensors and print its tacfilm.json block.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm convert-tactile --kind sparsh --ckpt dino_vitbase.ckpt --out my-ckpt/\n",
        "  tacfilm convert-tactile --kind t3 --encoder encoders/digit.pth --trunk trunk.pth --out my-ckpt/\n",
    ))]
    ConvertTactile(app::convert_tactile::ConvertTactileArgs),
    /// Take a DIGIT's no-contact background (frames averaged, refused when they look like
    /// contact) and store it per serial, where run and record find it.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm digit-background --tactile digit:D20001\n",
        "  tacfilm digit-background --tactile v4l2:/dev/video2 --out bg.png --frames 60\n",
    ))]
    DigitBackground(app::digit_background::DigitBackgroundArgs),
    /// Write a policy of fresh weights (a base for train --full), or add a fresh fusion module
    /// and a tactile encoder to a trained vision-only base.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm init --config tiny-tacfilm --fusion none --num-images 2 --out base/\n",
        "  tacfilm init --from trained-base/ --fusion film-late --tactile-encoder enc.safetensors --out film-late/\n",
    ))]
    Init(app::init::InitArgs),
    /// Pretrain the small tactile encoder on the logs' /tactile frames (masked autoencoding or
    /// contact regression) and write tactile_encoder.safetensors.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm pretrain-tactile --data demos/ --out tactile_encoder.safetensors --steps 500\n",
        "  tacfilm pretrain-tactile --data demos/ --out enc.safetensors --objective contact --json\n",
    ))]
    PretrainTactile(app::pretrain::PretrainArgs),
    /// Write a copy of a checkpoint with 8-bit or 4-bit weights (blocks of 32 along K, one f16
    /// scale each); every command loads it as it loads the original.
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm quantize ./my-policy --to q8 --out ./my-policy-q8\n",
        "  tacfilm quantize ./my-policy --to q4 --out ./my-policy-q4 --json\n",
    ))]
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
    #[command(after_help = concat!(
        "Examples:\n",
        "  tacfilm parity\n",
        "  tacfilm parity --adapter software --op linear --json\n",
        "  # Only the training kernels, only attention's\n",
        "  tacfilm parity --only backward --op attention\n",
    ))]
    Parity {
        #[command(flatten)]
        device: DeviceArgs,
        /// Print every case and the verdict as JSON on stdout (exit status 1 if one fails).
        #[arg(long)]
        json: bool,
        /// Also the full model shapes on the software adapter (a hardware GPU always runs them).
        #[arg(long)]
        real_shapes: bool,
        /// Only the cases whose op name contains this (linear, attention, rope, film, adamw,
        /// l1_loss, ...; `_backward` selects every gradient op).
        #[arg(long)]
        op: Option<String>,
        /// Only the forward kernels or only the backward ones (default: both).
        #[arg(long, value_enum)]
        only: Option<app::parity::Only>,
    },
}

/// What `run` and `record` share: the devices, the loop, the safety limits and the log.
#[derive(Args, Clone)]
struct LoopArgs {
    /// Take flags from a TOML file; flags given on the command line override it.
    ///
    /// Its keys are this command's flags in snake case (`max_seconds = 30`,
    /// `robot = "franka://172.16.0.2"`, `no_realtime = true`); a key that is not one of them is
    /// an error. The checkpoint is not a flag: give it on the command line.
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
    /// The arm: franka://HOST[?fci=5|10], or sim (the built-in simulated arm).
    ///
    /// franka:// connects over FCI at once, so an unreachable host fails before anything loads;
    /// fci=5 is Panda/FER, fci=10 is FR3, and without it the version is negotiated.
    #[arg(long, default_value = "sim")]
    robot: String,
    /// Third-person camera: v4l2:/dev/videoN, replay:FILE.mcap or synthetic.
    ///
    /// synthetic draws the simulated arm's scene; replay: plays a recorded episode's frames.
    #[arg(long, default_value = "synthetic")]
    camera: String,
    /// Wrist camera, as --camera (default: none, or --camera's wrist view for two-view policies).
    ///
    /// Without it a policy that takes two views reads the --camera source a second time as
    /// its wrist view (synthetic and replay: sources have one), and a one-view policy gets none.
    #[arg(long)]
    wrist_camera: Option<String>,
    /// Tactile sensor: digit:SERIAL, v4l2:/dev/videoN, replay:FILE.mcap or synthetic.
    ///
    /// Opened only when the policy uses touch (always when recording).
    #[arg(long, default_value = "synthetic")]
    tactile: String,
    /// A DIGIT's no-contact background: FILE, or at-open (averaged when the sensor opens,
    /// whatever touches it then). Default: the one `tacfilm digit-background` stored for the
    /// serial, else at open with a warning.
    #[arg(long, value_name = "FILE|at-open")]
    tactile_bg: Option<String>,
    /// The language instruction given to the policy, and logged with the episode.
    #[arg(long, default_value = "insert the peg into the hole")]
    prompt: String,
    /// The episode log to write (.mcap); an existing file is an error, before anything connects.
    #[arg(long, default_value = "episode.mcap")]
    log: PathBuf,
    /// Control rate (Hz), 1 to 100.
    #[arg(long, value_parser = tacfilm::cli::float(0.1, 1000.0), default_value_t = 10.0)]
    hz: f64,
    /// Episode length limit (s), at most a day (86400 s).
    #[arg(long, value_parser = tacfilm::cli::float(0.1, 86400.0), default_value_t = 60.0)]
    max_seconds: f64,
    /// What an action means: deltas of the measured end-effector pose, or absolute poses.
    #[arg(long, value_enum, default_value = "ee_delta")]
    action_space: ActionSpaceArg,
    /// Safety limits from a TOML file (the --max-force and --stale-ms flags override it).
    ///
    /// Its keys are the fields of SafetyLimits, each optional: workspace_min and workspace_max
    /// (m, base frame), max_step_translation (m), max_step_rotation (rad), max_speed (m/s),
    /// max_force (N), stale_ms (ms). Default: the built-in limits (30 N, 250 ms, 0.1 m/s,
    /// 0.01 m and 0.05 rad per step).
    #[arg(long)]
    safety: Option<PathBuf>,
    /// Stop when the external force exceeds this (N; default: 30, or the --safety file's).
    #[arg(long, value_parser = tacfilm::cli::float(0.1, 1e4))]
    max_force: Option<f64>,
    /// Hold when a sensor's newest frame is older than this (ms; default: 250, or --safety's).
    #[arg(long, value_parser = tacfilm::cli::float(1.0, 60000.0))]
    stale_ms: Option<f64>,
    /// Accept safety limits beyond the arm's published envelope (written to the log).
    ///
    /// The envelope: force up to 100 N, speed up to 1.7 m/s and 2.5 rad/s, sensors at most 1 s
    /// stale. Each limit beyond it is written to the episode log.
    #[arg(long)]
    override_envelope: bool,
    /// (franka) Run the robot's automatic error recovery on connect.
    #[arg(long)]
    recover_errors: bool,
    /// (franka) No gripper is attached (or it is not to be used).
    #[arg(long)]
    no_gripper: bool,
    /// (franka) Run without realtime scheduling (the choice is written to the log).
    ///
    /// By default, as libfranka does, the control thread must get SCHED_FIFO on a realtime
    /// kernel; without one (a workstation, a simulator) give this.
    #[arg(long)]
    no_realtime: bool,
    /// The task's name, logged with the episode; `tacfilm eval` groups by it.
    #[arg(long, default_value = "task")]
    task: String,
    /// The method's name, logged with the episode; `tacfilm eval` groups by it.
    ///
    /// Default: the policy's fusion mode (film (pre_attn), concat (pooled), ...), or teleop when
    /// recording.
    #[arg(long)]
    method: Option<String>,
    /// The outcome, instead of asking at the terminal after the episode (y, d and n too).
    ///
    /// Default: asked when stdin is a terminal; otherwise the episode stays unlabelled (label it
    /// later with `tacfilm label`).
    #[arg(long, value_enum)]
    label: Option<Outcome>,
    /// Print the episode summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Simulator fault injection: STEP:NEWTONS adds a pressing force from that step on.
    #[arg(long, hide = true)]
    sim_inject_force: Option<String>,
    /// Simulator fault injection: the synthetic tactile sensor stops after N frames.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, 1_000_000_000), hide = true)]
    sim_tactile_stop_after: Option<u64>,
    /// Simulator fault injection: `N:MS`, the N-th command (from 0) takes MS ms (the step
    /// after it misses its deadline).
    #[arg(long, hide = true)]
    sim_stall: Option<String>,
    /// Simulator fault injection: the robot reports a reflex from this step on.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, 1_000_000_000), hide = true)]
    sim_fail_at_step: Option<u64>,
    /// (mujoco) The first episode's seed (the base's pose); each next episode adds one.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, u64::MAX))]
    seed: Option<u64>,
    /// (mujoco) Lockstep: each step advances the simulation one control period, the run's clock
    /// is simulated time, and the run is reproducible from its seed.
    #[arg(long)]
    lockstep: bool,
    /// (mujoco, lockstep) The policy's latency in simulated time (ms; default: as measured).
    #[arg(long, value_parser = tacfilm::cli::float(0.0, 60000.0), requires = "lockstep")]
    latency_ms: Option<f64>,
    /// A camera perturbation on the live frames: dim=F (F dimmer) or drop=F (a fraction F of
    /// the frames never arrive; the previous one stays the newest), F in [0, 1).
    #[arg(long, value_name = "dim=F|drop=F")]
    perturb: Option<String>,
}

#[derive(Args, Clone)]
struct RunArgs {
    /// Checkpoint directory or Hugging Face repo id org/name[@revision] (omit with --random-weights).
    ///
    /// A directory as published: config.json, safetensors shards, .pt heads,
    /// dataset_statistics.json, tacfilm.json. A repo id `org/name` or `org/name@revision`
    /// (a branch, tag or commit; default: main) is resolved offline from the local Hugging
    /// Face cache ($HF_HUB_CACHE, else $HF_HOME/hub, else $XDG_CACHE_HOME/huggingface/hub,
    /// else ~/.cache/huggingface/hub) and never downloaded; a path that exists wins over a
    /// repo id of the same spelling.
    ckpt: Option<PathBuf>,
    /// Seeded random weights instead: tiny-tacfilm, small-tacfilm or openvla-7b-sparsh.
    ///
    /// The loop runs as with a checkpoint, but the policy has no skill.
    #[arg(long)]
    random_weights: Option<String>,
    /// Actions of each chunk to execute before the next inference, 1 to 4096 (default: all).
    #[arg(long, value_parser = tacfilm::cli::int(1u32, 4096))]
    execute_steps: Option<u32>,
    /// What touch the policy is given: own (its sensor's), none or shuffled (an ablation).
    ///
    /// none: the sensor's background as both frames of every pair (no contact); shuffled: for
    /// the run's episode k, episode file (k mod count) of --touch-source's sorted list, its
    /// pair logged at step min(i, m−1) at control step i. The log still records the sensor's
    /// real frames, the guard judges them, and the episode's metadata names the touch given
    /// (`touch`, `touch_source`). Only for a policy that uses touch.
    #[arg(long, value_name = "own|none|shuffled", default_value = "own",
          value_parser = clap::builder::PossibleValuesParser::new(["own", "none", "shuffled"]))]
    touch: String,
    /// The episode log or folder of them whose touch --touch shuffled gives the policy.
    #[arg(long, value_name = "LOG_OR_DIR")]
    touch_source: Option<PathBuf>,
    /// Where the policy runs: gpu (wgpu, on the --adapter) or cpu (faer).
    #[arg(long, value_enum, default_value = "gpu")]
    device: DeviceKind,
    #[command(flatten)]
    gpu: DeviceArgs,
    #[command(flatten)]
    lp: LoopArgs,
}

#[derive(Args, Clone)]
struct RecordArgs {
    /// The operator's device: spacemouse, spacemouse:/dev/hidrawN or scripted.
    ///
    /// spacemouse finds a 3Dconnexion SpaceMouse by its USB vendor id; spacemouse:/dev/hidrawN
    /// opens that node; scripted plays a fixed motion on the built-in sim (for dry runs) and
    /// is the peg-insertion expert on a mujoco: robot.
    #[arg(long, visible_alias = "operator", default_value = "spacemouse")]
    teleop: String,
    /// Translation gain: metres per step at full deflection (m).
    #[arg(long, value_parser = tacfilm::cli::float(1e-6, 1.0), default_value_t = 0.01)]
    teleop_translation_gain: f64,
    /// Rotation gain: radians per step at full deflection (rad).
    #[arg(long, value_parser = tacfilm::cli::float(1e-6, 1.0), default_value_t = 0.04)]
    teleop_rotation_gain: f64,
    /// Record a session of N episodes into --out (instead of one episode into --log).
    ///
    /// Between episodes: the outcome (y/d/n), keep (Enter), discard (x) or re-record (r) the
    /// take, q to keep it and stop; then the reset phase (the simulated arm is driven back to
    /// its start pose; at a terminal, Enter starts the next episode). Without a terminal every
    /// take is kept, labelled with --label.
    #[arg(long, requires = "out", value_parser = tacfilm::cli::int(1u32, 100_000))]
    episodes: Option<u32>,
    /// The session folder: episode_000.mcap, episode_001.mcap, ... (created if missing; a
    /// folder that holds a session already is added to, numbering on).
    #[arg(long, requires = "episodes", value_name = "DIR")]
    out: Option<PathBuf>,
    /// The session's answers as keys, in order (tests and dry runs): y/d/n/- outcome, then
    /// k/x/r/q for the take, then Enter (k) or q at an operator reset.
    #[arg(long, hide = true)]
    session_keys: Option<String>,
    #[command(flatten)]
    lp: LoopArgs,
}

/// `tacfilm export --format`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum ExportFormat {
    Lerobot,
}

/// `tacfilm dataset ...`.
#[derive(Subcommand)]
enum DatasetCommand {
    /// Episodes, steps, labels, durations, cameras and the tactile rate.
    Info {
        /// Episode logs or folders of them (searched recursively; discarded/ is left out).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Every episode's facts as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Gaps, clock jumps, missing frames, steps without actions, truncated files: each named
    /// with its file and time; exit status 1 if any.
    Check {
        /// Episode logs or folders of them (searched recursively; discarded/ is left out).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The problems as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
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

impl Outcome {
    /// The log's label kind for this outcome.
    fn kind(self) -> tacfilm::log::LabelKind {
        match self {
            Outcome::Success => tacfilm::log::LabelKind::Success,
            Outcome::Direct => tacfilm::log::LabelKind::Direct,
            Outcome::Fail => tacfilm::log::LabelKind::Fail,
        }
    }

    /// The outcome's name on the command line (and in JSON summaries).
    fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self)
            .map_or_else(String::new, |v| v.get_name().to_string())
    }
}

#[derive(Args)]
struct InferArgs {
    /// Checkpoint directory or Hugging Face repo id org/name[@revision] (omit with --random-weights).
    ///
    /// A directory as published: config.json, safetensors shards, .pt heads,
    /// dataset_statistics.json, tacfilm.json. A repo id `org/name` or `org/name@revision`
    /// (a branch, tag or commit; default: main) is resolved offline from the local Hugging
    /// Face cache ($HF_HUB_CACHE, else $HF_HOME/hub, else $XDG_CACHE_HOME/huggingface/hub,
    /// else ~/.cache/huggingface/hub) and never downloaded; a path that exists wins over a
    /// repo id of the same spelling.
    ckpt: Option<PathBuf>,
    /// Seeded random weights instead: tiny-tacfilm, small-tacfilm or openvla-7b-sparsh.
    ///
    /// openvla-7b-sparsh has the real OpenVLA-OFT + Sparsh shapes. Images, tactile frames and
    /// proprio may then be left out: stand-ins of the right shapes are used.
    #[arg(long)]
    random_weights: Option<String>,
    /// The language instruction given to the policy.
    #[arg(long, default_value = "pick up the peg and insert it")]
    prompt: String,
    /// A camera image (PNG/JPEG, any size); repeat for each view, third-person first.
    ///
    /// Each is resized to the vision tower's input as OpenVLA-OFT does at evaluation time.
    #[arg(long = "image")]
    images: Vec<PathBuf>,
    /// The current tactile frame (PNG/JPEG); a Sparsh encoder also needs --tactile-prev, a T3
    /// encoder reads this frame alone.
    #[arg(long)]
    tactile: Option<PathBuf>,
    /// The tactile frame `frame_stride` frames before --tactile (PNG/JPEG).
    ///
    /// The stride is the checkpoint's (tacfilm.json's tactile_encoder.frame_stride, default 5).
    #[arg(long)]
    tactile_prev: Option<PathBuf>,
    /// A no-contact background frame to subtract (default: the frames are already subtracted).
    #[arg(long)]
    tactile_bg: Option<PathBuf>,
    /// Proprio in robot units, comma-separated (normalised with the checkpoint's statistics).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true,
          value_parser = tacfilm::cli::float(-1e4f32, 1e4))]
    proprio: Option<Vec<f32>>,
    /// Where the policy runs: gpu (wgpu, on the --adapter) or cpu (faer).
    #[arg(long, value_enum, default_value = "gpu")]
    device: DeviceKind,
    #[command(flatten)]
    gpu: DeviceArgs,
    /// For a checkpoint without tacfilm.json: libero, aloha or bridge.
    ///
    /// Sets the chunk, the action and proprio dims and the normalisation that OpenVLA-OFT
    /// uses on that platform (libero: 8 actions of 7, aloha: 25 of 14, bridge: 5 of 7). A
    /// checkpoint with tacfilm.json declares these itself, and the flag is ignored.
    #[arg(long)]
    platform: Option<String>,
    /// Which entry of the checkpoint's dataset statistics un-normalises the actions.
    ///
    /// A key of dataset_statistics.json (or of config.json's norm_stats), e.g. the training
    /// dataset's name. Default: the key tacfilm.json names, else the only entry; statistics
    /// with several entries and no default need this.
    #[arg(long)]
    unnorm_key: Option<String>,
    /// Centre-crop 0.9 of the image area (checkpoints trained with crop augmentation).
    ///
    /// The crop (side √0.9, centred) is resized back to the tower's input, as OpenVLA-OFT
    /// evaluates policies trained with random-crop augmentation.
    #[arg(long)]
    center_crop: bool,
    /// Fold unmerged LoRA weights (OFT+ vision backbones) into the base weights at load.
    ///
    /// Without it the LoRA factors are kept apart and applied at every step.
    #[arg(long)]
    merge_lora: bool,
    /// Print the action chunk (robot units and normalised), timings and device as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct DemoArgs {
    /// How long the demo runs (s).
    #[arg(long, value_parser = tacfilm::cli::float(0.1, 86400.0), default_value_t = 10.0)]
    seconds: f64,
    /// The episode log to write (.mcap); a rerun replaces it.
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
    /// The recorded episode (.mcap): the policy sees its observations and is scored on its actions.
    episode: PathBuf,
    /// Checkpoint directory or Hugging Face repo id org/name[@revision] (omit with --random-weights).
    ///
    /// A directory as published: config.json, safetensors shards, .pt heads,
    /// dataset_statistics.json, tacfilm.json. A repo id `org/name` or `org/name@revision`
    /// (a branch, tag or commit; default: main) is resolved offline from the local Hugging
    /// Face cache ($HF_HUB_CACHE, else $HF_HOME/hub, else $XDG_CACHE_HOME/huggingface/hub,
    /// else ~/.cache/huggingface/hub) and never downloaded; a path that exists wins over a
    /// repo id of the same spelling.
    ckpt: Option<PathBuf>,
    /// The checkpoint as a flag, as before it was positional.
    #[arg(long = "ckpt", hide = true, conflicts_with = "ckpt")]
    ckpt_flag: Option<PathBuf>,
    /// Seeded random weights instead: tiny-tacfilm, small-tacfilm or openvla-7b-sparsh.
    #[arg(long)]
    random_weights: Option<String>,
    /// A camera perturbation: dim=F or freeze=F, F in [0, 1) (default: none).
    ///
    /// dim=0.8: the images 80 % dimmer; freeze=0.5: only half of the camera frames update
    /// (every other one repeats the previous). The tactile frames are left as recorded.
    #[arg(long)]
    perturb: Option<String>,
    /// What touch the policy sees: own (as logged), none or shuffled.
    ///
    /// none: every tactile pair replaced by the log's background (no contact); shuffled: at
    /// step i of the episode's n, the pair --touch-source logged at step round(i·(m−1)/(n−1))
    /// of its m (the same phase of another episode), with its background. With none or
    /// shuffled the policy also runs on its own touch from the same inputs, and each step
    /// reports delta_mm and delta_rad: how far apart the tool poses of the two chunks are.
    #[arg(long, value_name = "own|none|shuffled", default_value = "own",
          value_parser = clap::builder::PossibleValuesParser::new(["own", "none", "shuffled"]))]
    touch: String,
    /// The episode (.mcap) whose touch --touch shuffled shows.
    #[arg(long, value_name = "EP.mcap")]
    touch_source: Option<PathBuf>,
    /// The same as --touch none (the flag's former name).
    #[arg(long, hide = true, conflicts_with = "touch")]
    no_touch: bool,
    /// Predict a chunk at every step instead of every K: one entry per step, the mean L1 of
    /// its chunk over the K recorded actions from there (the training loss of that sample).
    #[arg(long)]
    every_step: bool,
    /// Where the policy runs: gpu (wgpu, on the --adapter) or cpu (faer).
    #[arg(long, value_enum, default_value = "gpu")]
    device: DeviceKind,
    #[command(flatten)]
    gpu: DeviceArgs,
    /// Print the per-step L1 errors and their mean as JSON on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct TrainArgs {
    /// The base checkpoint directory (or Hugging Face repo id); its tacfilm.json picks the
    /// fusion mode.
    ///
    /// Adapters or fusion weights it already holds are trained further; missing LoRA factors
    /// start as peft's gaussian init (A ~ N(0, 1/r²), B = 0).
    base: PathBuf,
    /// Episode logs (.mcap from `record` or `run`) or directories searched recursively.
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// The output checkpoint directory (new, or the one --resume continues).
    #[arg(long)]
    out: PathBuf,
    /// Optimiser steps.
    #[arg(long, value_parser = tacfilm::cli::int(1u64, 1_000_000_000), default_value_t = 1000)]
    steps: u64,
    /// Samples per micro-batch.
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 65536), default_value_t = 8)]
    batch: usize,
    /// Peak learning rate.
    #[arg(long, value_parser = tacfilm::cli::float(1e-12, 1.0), default_value_t = 5e-4)]
    lr: f64,
    /// LoRA rank r (alpha = min(r, 16), scale alpha/r).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 4096), default_value_t = 32)]
    lora_rank: usize,
    /// Train every weight (no LoRA): for small policies trained from scratch.
    #[arg(long)]
    full: bool,
    /// How the tactile encoder is trained (default: lora, or full with --full).
    #[arg(long, value_enum)]
    train_tactile: Option<TactileTrainingArg>,
    /// Average the gradients of G micro-batches per optimiser step.
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 65536), default_value_t = 1)]
    grad_accum: usize,
    /// Linear warm-up from 10 % to 100 % of --lr over N steps.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, 1_000_000_000), default_value_t = 0)]
    warmup: u64,
    /// Multiply the learning rate by 0.1 after N steps.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, 1_000_000_000), default_value_t = 100_000)]
    decay_after: u64,
    /// No image augmentation (random crop and colour jitter); the output then runs without
    /// the centre crop.
    #[arg(long)]
    no_image_aug: bool,
    /// Samples in episode order, t ascending (with --batch = all samples, every step sees the
    /// same batch).
    #[arg(long)]
    no_shuffle: bool,
    /// Seed of the shuffling, the augmentation and the LoRA init.
    #[arg(long, value_parser = tacfilm::cli::int(0u64, u64::MAX), default_value_t = 7)]
    seed: u64,
    /// Also save the output every N steps (it is always saved at the end and on Ctrl-C).
    #[arg(long, value_parser = tacfilm::cli::int(1u64, 1_000_000_000))]
    save_every: Option<u64>,
    /// Continue the run saved in --out (its training_state.safetensors) up to --steps.
    #[arg(long)]
    resume: bool,
    /// Fold the adapters into the base and write full shards instead of adapter files.
    #[arg(long)]
    merge: bool,
    /// Clip the gradients' global L2 norm to NORM.
    #[arg(long, value_parser = tacfilm::cli::float(1e-6f32, 1e6), value_name = "NORM")]
    clip_grad: Option<f32>,
    /// Train on episodes labelled failures too.
    #[arg(long)]
    include_failures: bool,
    /// Write the first step's batch as safetensors (images, tactile, proprio, targets, prompt_ids).
    #[arg(long, value_name = "F")]
    dump_batch: Option<PathBuf>,
    /// Write the first step's gradients as safetensors, named <file stem>/<key>.
    #[arg(long, value_name = "F")]
    dump_grads: Option<PathBuf>,
    /// Activation checkpointing per transformer block: keep each block's input only and
    /// recompute the block in the backward (less memory, one more forward of the blocks).
    ///
    /// `tacfilm bench --train --count-only` shows what it saves for a config.
    #[arg(long)]
    checkpointing: bool,
    /// Where training runs: gpu (wgpu, on the --adapter) or cpu (faer).
    #[arg(long, value_enum, default_value = "gpu")]
    device: DeviceKind,
    #[command(flatten)]
    gpu: DeviceArgs,
    /// Print a summary as JSON on stdout (and no progress bar).
    #[arg(long)]
    json: bool,
}

/// `--train-tactile`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum TactileTrainingArg {
    Full,
    Lora,
    Frozen,
}

#[derive(Args)]
struct BenchArgs {
    /// The model config to time: tiny-tacfilm, small-tacfilm or openvla-7b-sparsh.
    #[arg(long, default_value = "tiny-tacfilm")]
    config: String,
    #[command(flatten)]
    device: DeviceArgs,
    /// Print the report as JSON on stdout (and no progress lines).
    #[arg(long)]
    json: bool,
    /// 3 repetitions, whatever --reps says; under a minute on the software adapter.
    #[arg(long)]
    quick: bool,
    /// Skip the faer CPU path.
    #[arg(long)]
    no_cpu: bool,
    /// Only count FLOPs, parameters and tokens per mode: no GPU, no timing.
    ///
    /// Needs no GPU and no weights, so it runs at any config (openvla-7b-sparsh too) on any
    /// machine.
    #[arg(long)]
    count_only: bool,
    /// Time (or with --count-only, count) one training step instead of one inference step.
    ///
    /// Per fusion mode: forward, backward and AdamW of the default recipe (LoRA r = 32 on the
    /// backbone, fusion and head fully) on random weights. With --count-only: FLOPs, trainable
    /// parameters and the memory of one step at batch 1 and 8, with and without activation
    /// checkpointing, by running the step on a counting backend (no GPU, no weights).
    #[arg(long)]
    train: bool,
    /// Samples per timed training step (--train).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 1024), default_value_t = 1)]
    train_batch: usize,
    /// Only the fusion modes whose name contains this (none, film_all, concat_pooled, ...).
    ///
    /// The modes: none, film_all, film_early, film_middle, film_late, concat_pooled,
    /// concat_patches, cross_attn.
    #[arg(long)]
    mode: Option<String>,
    /// Timed steps per mode on the GPU, each paired with the vision-only policy (CPU: at most 3).
    #[arg(long, value_parser = tacfilm::cli::int(1usize, 100_000), default_value_t = 10)]
    reps: usize,
    /// Also write the markdown table to this file.
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Run the fusion modes with this tactile encoder at its published size (sparsh-base,
    /// t3-medium; repeat or comma-separate for several): FLOPs and latency per encoder.
    #[arg(long, value_delimiter = ',')]
    tactile_encoder: Vec<String>,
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
            only,
        } => app::parity::parity(&device, json, real_shapes, op, only),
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
        Command::Train(args) => app::train::train(args),
        Command::Eval {
            logs,
            json,
            plot,
            csv,
        } => tacfilm::log::eval_cli(&logs, json, plot.as_deref(), csv.as_deref()),
        Command::Label(args) => app::label::label(args),
        Command::Dataset { what } => match what {
            DatasetCommand::Info { dirs, json } => app::dataset::info(&dirs, json),
            DatasetCommand::Check { dirs, json } => app::dataset::check(&dirs, json),
        },
        Command::Export {
            dirs,
            format: ExportFormat::Lerobot,
            out,
            video,
            frame_stride,
            json,
        } => app::lerobot::export(&dirs, &out, video, frame_stride, json),
        Command::Import { ds, out, json } => app::lerobot::import(&ds, &out, json),
        Command::Bench(args) => app::bench::bench(args),
        Command::ConvertTactile(args) => app::convert_tactile::convert_tactile(&args),
        Command::DigitBackground(args) => app::digit_background::digit_background(&args),
        Command::Init(args) => app::init::init(&args),
        Command::PretrainTactile(args) => app::pretrain::pretrain_tactile(&args),
        Command::Quantize(args) => app::quantize::quantize(&args),
        Command::Demo(args) => app::run::demo(args),
    }
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::builder::ValueRange;
    use clap::error::ErrorKind;
    use clap::CommandFactory;

    /// Flags whose whole type is their range: any seed is a seed.
    const FREE: &[&str] = &["seed"];

    fn is_numeric(arg: &clap::Arg) -> Option<bool> {
        use std::any::TypeId;
        let id = arg.get_value_parser().type_id();
        let is = |t: TypeId| id == t;
        let ints = [
            TypeId::of::<u16>(),
            TypeId::of::<u32>(),
            TypeId::of::<u64>(),
            TypeId::of::<usize>(),
            TypeId::of::<i32>(),
            TypeId::of::<i64>(),
        ];
        let floats = [TypeId::of::<f32>(), TypeId::of::<f64>()];
        if ints.into_iter().any(is) {
            Some(false)
        } else if floats.into_iter().any(is) {
            Some(true)
        } else {
            None
        }
    }

    /// Every subcommand, with the path of names that reaches it.
    fn commands(
        cmd: &clap::Command,
        path: Vec<String>,
        out: &mut Vec<(Vec<String>, clap::Command)>,
    ) {
        for sub in cmd.get_subcommands() {
            let mut p = path.clone();
            p.push(sub.get_name().to_string());
            out.push((p.clone(), sub.clone()));
            commands(sub, p, out);
        }
    }

    /// Parses `path --flag value` and returns the error, if the value itself was refused.
    fn refusal(root: &clap::Command, path: &[String], flag: &str, value: &str) -> Option<String> {
        let mut argv = vec!["tacfilm".to_string()];
        argv.extend(path.iter().cloned());
        argv.push(format!("--{flag}={value}"));
        match root.clone().try_get_matches_from(&argv) {
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::ValueValidation | ErrorKind::InvalidValue
                ) =>
            {
                Some(e.to_string())
            }
            _ => None,
        }
    }

    /// Every numeric flag of every command refuses NaN, infinities and values just outside its
    /// range (and so zero and negatives where they make no sense), with an error naming the
    /// flag, the value and the range; accepts both ends; and states a range no wider than a
    /// sensible bound unless it is a seed.
    #[test]
    fn every_numeric_flag_states_and_checks_its_range() {
        let root = Cli::command();
        let mut cmds = Vec::new();
        commands(&root, Vec::new(), &mut cmds);
        let mut checked = 0;
        let mut problems = Vec::new();
        for (path, cmd) in &cmds {
            for arg in cmd.get_arguments() {
                let Some(float) = is_numeric(arg) else {
                    continue;
                };
                let Some(long) = arg.get_long() else { continue };
                if arg.get_num_args() == Some(ValueRange::EMPTY) {
                    continue;
                }
                let name = format!("{} --{long}", path.join(" "));
                checked += 1;
                let Some(e) = refusal(&root, path, long, "NaN") else {
                    problems.push(format!("{name}: NaN accepted"));
                    continue;
                };
                let Some((lo, hi)) = tacfilm::cli::stated_range(&e) else {
                    problems.push(format!("{name}: no range stated: {e}"));
                    continue;
                };
                if !e.contains(&format!("--{long}")) || !e.contains("NaN") {
                    problems.push(format!(
                        "{name}: the error does not name the flag and value: {e}"
                    ));
                }
                for v in ["inf", "-inf", "1e999", "-1e999", ""] {
                    if refusal(&root, path, long, v).is_none() {
                        problems.push(format!("{name}: {v:?} accepted"));
                    }
                }
                for v in [&lo, &hi] {
                    if let Some(e) = refusal(&root, path, long, v) {
                        problems.push(format!("{name}: the range's end {v} refused: {e}"));
                    }
                }
                let (below, above) = if float {
                    let (l, h): (f64, f64) = (lo.parse().unwrap(), hi.parse().unwrap());
                    // Far enough out to show in f32 as well.
                    let step = |x: f64| x.abs().max(1e-30) * 1e-5;
                    ((l - step(l)).to_string(), (h + step(h)).to_string())
                } else {
                    let (l, h): (i128, i128) = (lo.parse().unwrap(), hi.parse().unwrap());
                    ((l - 1).to_string(), (h + 1).to_string())
                };
                for v in [&below, &above] {
                    if refusal(&root, path, long, v).is_none() {
                        problems.push(format!("{name}: {v} (outside {lo} to {hi}) accepted"));
                    }
                }
                let free = FREE.contains(&long);
                let hi_f: f64 = hi.parse().unwrap();
                if !free && hi_f > 1e12 {
                    problems.push(format!(
                        "{name}: the range {lo} to {hi} admits absurd values"
                    ));
                }
            }
        }
        eprintln!("{checked} numeric flags checked");
        assert!(checked > 40, "only {checked} numeric flags found");
        assert!(
            problems.is_empty(),
            "{} problem(s):\n{}",
            problems.len(),
            problems.join("\n")
        );
    }
}
