//! `tacfilm bench`: one policy step per fusion mode with random weights, per stage and in
//! total, with the work it does (FLOPs, sequence length, parameters the fusion adds), memory
//! and per-kernel GPU time; the same configs on the faer CPU path beside it.

use crate::checkpoint::config::{film_preset, ConcatTokens, FilmPlacement, Fusion, PolicyConfig};
use crate::checkpoint::WeightStore;
use crate::cpu::CpuOps;
use crate::dtype::DType;
use crate::gpu::{GpuOptions, KernelTime};
use crate::model::{Policy, StepInputs};
use crate::ops::count::CountOps;
use crate::ops::Ops;
use crate::timing::{measure, Timing};
use anyhow::Result;
use serde::Serialize;
use std::time::Instant;

pub mod sweep;

/// The fusion modes the paper compares, on a base config.
pub fn modes(base: &PolicyConfig) -> Result<Vec<(String, PolicyConfig)>> {
    let mut out = Vec::new();
    let with = |f: Fusion| PolicyConfig {
        fusion: f,
        ..base.clone()
    };
    out.push(("none".to_string(), with(Fusion::None)));
    for preset in ["all", "early", "middle", "late"] {
        let blocks = base
            .towers
            .iter()
            .map(|t| film_preset(preset, t.depth))
            .collect::<Result<Vec<_>>>()?;
        out.push((
            format!("film_{preset}"),
            with(Fusion::Film {
                placement: FilmPlacement::PreAttn,
                hidden_dim: 0,
                blocks,
            }),
        ));
    }
    let d = base.llm.hidden;
    out.push((
        "concat_pooled".into(),
        with(Fusion::Concat {
            tokens: ConcatTokens::Pooled,
            hidden_dim: d,
        }),
    ));
    out.push((
        "concat_patches".into(),
        with(Fusion::Concat {
            tokens: ConcatTokens::Patches,
            hidden_dim: d,
        }),
    ));
    let dv: usize = base.towers.iter().map(|t| t.embed_dim).sum();
    let heads = (1..=dv).find(|h| dv % h == 0 && dv / h <= 128).unwrap_or(1);
    out.push((
        "cross_attn".into(),
        with(Fusion::CrossAttn {
            num_blocks: 6,
            num_heads: heads,
            mlp_ratio: 4.0,
        }),
    ));
    Ok(out)
}

/// Stand-in inputs of the right shapes.
#[derive(Clone, Debug, Serialize)]
pub struct StageTime {
    pub stage: String,
    pub ms: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ModeResult {
    pub mode: String,
    pub llm_seq_len: usize,
    pub gflop: f64,
    pub params: u64,
    /// Parameters beyond the vision-only policy: fusion module plus tactile encoder.
    pub params_added: u64,
    pub fusion_params: u64,
    pub gpu: Option<Timing>,
    pub gpu_stages: Vec<StageTime>,
    /// Relative to the vision-only policy timed in alternation with this mode.
    pub gpu_overhead_vs_none_pct: Option<f64>,
    /// That vision-only policy's timing from the same alternation.
    pub gpu_baseline: Option<Timing>,
    pub actions_per_s: Option<f64>,
    pub peak_device_bytes: Option<u64>,
    pub kernels: Vec<KernelTime>,
    pub cpu: Option<Timing>,
    /// Page faults and peak RSS of the CPU steps ([`CpuStepMemory`]).
    pub cpu_memory: Option<CpuStepMemory>,
    /// The tactile encoder this mode ran with (`--tactile-encoder`), and its own forward's
    /// GFLOP (one frame pair or frame to tokens).
    pub tactile_encoder: Option<String>,
    pub tactile_gflop: Option<f64>,
}

/// What the CPU steps cost the memory system, from `getrusage` around the timed steps (the
/// warm-up step excluded): every fresh buffer a step allocates and zeroes shows up as minor
/// page faults, so this is the number an allocation plan brings down.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct CpuStepMemory {
    pub minor_faults_per_step: f64,
    pub major_faults_per_step: f64,
    /// The process's peak resident set so far (weights, both policies, everything before).
    pub peak_rss_bytes: u64,
}

fn time_cpu_steps<O: Ops>(
    ops: &O,
    p: &Policy<O>,
    inputs: &StepInputs,
    reps: usize,
) -> Result<(Timing, CpuStepMemory)> {
    use crate::cpu::profile::process_usage;
    p.step(ops, inputs)?;
    let u0 = process_usage();
    let t = time_steps(ops, p, inputs, reps, 0)?;
    let u1 = process_usage();
    let n = reps.max(1) as f64;
    Ok((
        t,
        CpuStepMemory {
            minor_faults_per_step: (u1.minor_faults - u0.minor_faults) as f64 / n,
            major_faults_per_step: (u1.major_faults - u0.major_faults) as f64 / n,
            peak_rss_bytes: u1.peak_rss_bytes,
        },
    ))
}

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub config: String,
    pub adapter: Option<crate::gpu::device::AdapterReport>,
    /// The `linear` blocking the GPU ran with, and where it came from (`gpu::tune`).
    pub linear_tuning: Option<(crate::gpu::LinearTuning, crate::gpu::TuningSource)>,
    pub modes: Vec<ModeResult>,
}

pub struct BenchOptions {
    pub config: String,
    pub gpu: Option<GpuOptions>,
    pub cpu: bool,
    pub reps: usize,
    pub only: Option<String>,
    /// Run every fusion mode once per tactile encoder (`sparsh-base`, `t3-medium`), the paper's
    /// Q1 comparison by cost; empty: the config's own encoder.
    pub tactile_encoders: Vec<String>,
}

/// A published tactile encoder at its real size, by `--tactile-encoder` name.
pub fn tactile_encoder_named(name: &str) -> Result<crate::checkpoint::config::VitConfig> {
    use crate::checkpoint::config::{sparsh_base, t3_medium};
    Ok(match name {
        "sparsh-base" => sparsh_base(),
        "t3-medium" => t3_medium(),
        other => anyhow::bail!("unknown tactile encoder {other:?} (sparsh-base, t3-medium)"),
    })
}

/// FLOPs of the tactile encoder's forward alone (input to patch tokens, final norm included).
fn encoder_flops(t: &crate::checkpoint::config::VitConfig) -> Result<f64> {
    let ops = CountOps::default();
    let store = WeightStore::shapes_only(DType::BF16);
    let l = crate::model::layers::Loader::new(&ops, &store);
    let enc =
        crate::model::vit::Vit::load(&l, crate::model::names::TACTILE_ENCODER, t, t.depth, true)?;
    ops.take_flops();
    let x = ops.upload(
        &vec![0.5; t.in_chans * t.img_size * t.img_size],
        t.in_chans,
        t.img_size * t.img_size,
    )?;
    let tok = enc.forward(&ops, &x, &|_| None)?;
    ops.mean_tokens(&tok)?;
    Ok(ops.take_flops())
}

fn count(cfg: &PolicyConfig, inputs: &StepInputs) -> Result<(f64, u64, usize)> {
    let ops = CountOps::default();
    let store = WeightStore::shapes_only(DType::BF16);
    let p = Policy::load(&ops, &store, cfg)?;
    let params = ops.params.get();
    ops.take_flops();
    ops.params.set(0);
    p.step(&ops, inputs)?;
    let seq = p.num_patches(inputs.images.len())
        + inputs.prompt_ids.len()
        + cfg.chunk * cfg.action_dim
        + 1;
    Ok((ops.take_flops(), params, seq))
}

/// Steps of `p` and of the vision-only `base` in alternation, so that both see the same
/// machine state: on a shared or thermally throttling machine, timing one mode after the other
/// drifts by more than the fusion overheads being measured. Returns (p, base).
fn time_paired<O: Ops>(
    ops: &O,
    p: &Policy<O>,
    base: &Policy<O>,
    inputs: &StepInputs,
    reps: usize,
) -> Result<(Timing, Timing)> {
    p.step(ops, inputs)?;
    base.step(ops, inputs)?;
    let (mut tp, mut tb) = (Vec::new(), Vec::new());
    for rep in 0..reps.max(1) {
        // Order alternates too (AB, BA, ...), so neither side always follows the other.
        let mut pair = [(p, &mut tp), (base, &mut tb)];
        if rep % 2 == 1 {
            pair.reverse();
        }
        for (policy, out) in pair {
            let s = Instant::now();
            policy.step(ops, inputs)?;
            out.push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok((Timing::from_ms(tp), Timing::from_ms(tb)))
}

/// `reps` timed steps after `warmup` untimed ones.
fn time_steps<O: Ops>(
    ops: &O,
    p: &Policy<O>,
    inputs: &StepInputs,
    reps: usize,
    warmup: usize,
) -> Result<Timing> {
    let mut err = None;
    let t = measure(warmup, reps, || {
        if let Err(e) = p.step(ops, inputs) {
            err = Some(e);
        }
    });
    match err {
        Some(e) => Err(e),
        None => Ok(t),
    }
}

pub fn run(opts: &BenchOptions, mut progress: impl FnMut(&str)) -> Result<BenchReport> {
    // `PRESET:q8` / `PRESET:q4`: the same random weights quantized at load.
    let (preset, quant) = crate::checkpoint::quantize::split_preset(&opts.config)?;
    let base = PolicyConfig::named(preset)?;
    let inputs = StepInputs::stand_in(&base);
    // Per encoder, the fusion modes with that encoder (the vision-only mode once).
    let mut all_modes: Vec<(String, Option<String>, PolicyConfig)> = Vec::new();
    if opts.tactile_encoders.is_empty() {
        all_modes.extend(modes(&base)?.into_iter().map(|(n, c)| (n, None, c)));
    } else {
        for enc in &opts.tactile_encoders {
            let with = PolicyConfig {
                tactile: Some(tactile_encoder_named(enc)?),
                ..base.clone()
            };
            with.validate()?;
            for (n, c) in modes(&with)? {
                if n == "none" {
                    if all_modes.is_empty() {
                        all_modes.push((n, None, c));
                    }
                } else {
                    all_modes.push((format!("{enc}/{n}"), Some(enc.clone()), c));
                }
            }
        }
    }
    let gpu = match &opts.gpu {
        Some(g) => Some(crate::kernel_check::tuned(&GpuOptions {
            profile: true,
            ..g.clone()
        })?),
        None => None,
    };
    let mut out = Vec::new();
    let (_, vision_only_params, _) = count(
        &PolicyConfig {
            fusion: Fusion::None,
            tactile: None,
            ..base.clone()
        },
        &inputs,
    )?;
    // The vision-only policy stays loaded: every mode is timed in alternation with it.
    let mut store = WeightStore::random(7, DType::BF16);
    if let Some(q) = quant {
        store.quantize_on_load(q)?;
    }
    let baseline = match &gpu {
        Some(g) => {
            let p = Policy::load(g, &store, &all_modes[0].2)?;
            let bytes = g.stats().weight_bytes;
            Some((p, bytes))
        }
        None => None,
    };
    for (name, encoder, cfg) in all_modes.clone() {
        let inputs = StepInputs::stand_in(&cfg);
        if opts
            .only
            .as_ref()
            .is_some_and(|o| !name.contains(o.as_str()))
        {
            continue;
        }
        progress(&name);
        let (flops, params, seq) = count(&cfg, &inputs)?;
        let (_, no_fusion_params, _) = count(
            &PolicyConfig {
                fusion: Fusion::None,
                ..cfg.clone()
            },
            &inputs,
        )?;
        let mut r = ModeResult {
            mode: name.clone(),
            llm_seq_len: seq,
            gflop: flops / 1e9,
            params,
            params_added: params - vision_only_params,
            fusion_params: params - no_fusion_params,
            gpu: None,
            gpu_stages: Vec::new(),
            gpu_overhead_vs_none_pct: None,
            gpu_baseline: None,
            actions_per_s: None,
            peak_device_bytes: None,
            kernels: Vec::new(),
            cpu: None,
            cpu_memory: None,
            tactile_gflop: match (&cfg.tactile, &cfg.fusion) {
                (Some(t), f) if *f != Fusion::None => Some(encoder_flops(t)? / 1e9),
                _ => None,
            },
            tactile_encoder: encoder,
        };
        if let (Some(g), Some((base_p, base_bytes))) = (&gpu, &baseline) {
            g.trim_pool();
            let p = Policy::load(g, &store, &cfg)?;
            // Steady state first (pipelines compiled, pool filled), kernel times from it.
            p.step(g, &inputs)?;
            g.take_kernel_times();
            p.step(g, &inputs)?;
            r.kernels = g.take_kernel_times();
            let (t, t_base) = time_paired(g, &p, base_p, &inputs, opts.reps)?;
            // Stage split: a sync at each stage boundary (the total above has none).
            let mut stages = Vec::new();
            let mut last = Instant::now();
            p.step_staged(g, &inputs, false, &mut |s| {
                g.sync()?;
                let now = Instant::now();
                stages.push(StageTime {
                    stage: s.to_string(),
                    ms: (now - last).as_secs_f64() * 1e3,
                });
                last = now;
                Ok(())
            })?;
            let st = g.stats();
            // This mode's weights (the resident baseline's are not counted) plus the pool's
            // peak, which is the larger of the two policies' activations.
            r.peak_device_bytes = Some(st.weight_bytes - base_bytes + st.pool_peak_bytes);
            r.actions_per_s = Some(cfg.chunk as f64 / (t.median_ms / 1e3));
            r.gpu_overhead_vs_none_pct =
                Some(100.0 * (t.median_ms - t_base.median_ms) / t_base.median_ms);
            r.gpu_baseline = Some(t_base);
            r.gpu = Some(t);
            r.gpu_stages = stages;
            drop(p);
            g.trim_pool();
        }
        if opts.cpu {
            let cpu = CpuOps::new();
            let p = Policy::load(&cpu, &store, &cfg)?;
            let (t, mem) = time_cpu_steps(&cpu, &p, &inputs, opts.reps.min(3))?;
            r.cpu = Some(t);
            r.cpu_memory = Some(mem);
        }
        out.push(r);
    }
    Ok(BenchReport {
        config: opts.config.clone(),
        adapter: gpu.as_ref().map(|g| g.report()),
        linear_tuning: gpu.as_ref().map(|g| (g.tuning(), g.tuning_source())),
        modes: out,
    })
}

/// The markdown table `tacfilm bench` prints and RESULTS.md keeps.
pub fn markdown(r: &BenchReport) -> String {
    let mut s = String::new();
    if let Some(a) = &r.adapter {
        s.push_str(&format!(
            "config `{}` on {} ({}, {})\n\n",
            r.config, a.name, a.backend, a.driver_info
        ));
        if let Some((t, _)) = &r.linear_tuning {
            s.push_str(&format!(
                "linear blocking: {} rows per invocation (barrier-free), tiled {}×{} K step {}\n\n",
                t.direct_rows, t.tiled.wg_x, t.tiled.wg_y, t.tiled.bk
            ));
        }
    }
    s.push_str("| mode | LLM tokens | GFLOP | GFLOP vs none | params added | GPU median ms | GPU p99 ms | none, same run | vs none | actions/s | peak GPU MiB | faer ms | faer ms / GPU ms | faer page faults/step | peak RSS MiB |\n");
    s.push_str("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    let none_gflop = r.modes.iter().find(|m| m.mode == "none").map(|m| m.gflop);
    for m in &r.modes {
        let fl = none_gflop.map_or("–".into(), |n| {
            format!("{:+.2}%", 100.0 * (m.gflop - n) / n)
        });
        let g = m.gpu.map_or("–".into(), |t| format!("{:.1}", t.median_ms));
        let p99 = m.gpu.map_or("–".into(), |t| format!("{:.1}", t.p99_ms));
        let ov = m
            .gpu_overhead_vs_none_pct
            .map_or("–".into(), |v| format!("{v:+.1}%"));
        let base = m
            .gpu_baseline
            .map_or("–".into(), |t| format!("{:.1}", t.median_ms));
        let aps = m.actions_per_s.map_or("–".into(), |v| format!("{v:.1}"));
        let mem = m
            .peak_device_bytes
            .map_or("–".into(), |b| format!("{:.0}", b as f64 / 1048576.0));
        let c = m.cpu.map_or("–".into(), |t| format!("{:.1}", t.median_ms));
        let ratio = match (m.cpu, m.gpu) {
            (Some(c), Some(g)) => format!("{:.2}×", c.median_ms / g.median_ms),
            _ => "–".into(),
        };
        let faults = m.cpu_memory.map_or("–".into(), |c| {
            format!("{:.0}", c.minor_faults_per_step + c.major_faults_per_step)
        });
        let rss = m.cpu_memory.map_or("–".into(), |c| {
            format!("{:.0}", c.peak_rss_bytes as f64 / 1048576.0)
        });
        s.push_str(&format!(
            "| {} | {} | {:.2} | {fl} | {:.2} M | {g} | {p99} | {base} | {ov} | {aps} | {mem} | {c} | {ratio} | {faults} | {rss} |\n",
            m.mode,
            m.llm_seq_len,
            m.gflop,
            m.params_added as f64 / 1e6
        ));
    }
    // The encoder as a dimension (`--tactile-encoder`): its own cost beside each mode's.
    if r.modes.iter().any(|m| m.tactile_encoder.is_some()) {
        s.push_str("\n| tactile encoder | mode | encoder GFLOP | GPU tactile stage ms | GPU median ms | faer ms |\n");
        s.push_str("|---|---|---:|---:|---:|---:|\n");
        for m in r.modes.iter().filter(|m| m.tactile_encoder.is_some()) {
            let stage = m
                .gpu_stages
                .iter()
                .find(|st| st.stage == "tactile")
                .map_or("–".into(), |st| format!("{:.2}", st.ms));
            s.push_str(&format!(
                "| {} | {} | {} | {stage} | {} | {} |\n",
                m.tactile_encoder.as_deref().unwrap_or(""),
                m.mode.rsplit('/').next().unwrap_or(&m.mode),
                m.tactile_gflop.map_or("–".into(), |g| format!("{g:.2}")),
                m.gpu.map_or("–".into(), |t| format!("{:.1}", t.median_ms)),
                m.cpu.map_or("–".into(), |t| format!("{:.1}", t.median_ms)),
            ));
        }
    }
    s
}
