"""Fine-tune a TacFiLM / OpenVLA-OFT checkpoint under torchrun: training.md's recipe with DDP.

    torchrun --nproc_per_node N -m tacfilm_torch.train BASE --data DS --out DIR [--steps N]
        [--batch B] [--lr LR] [--lora-rank R] [--full] [--train-tactile full|lora|frozen]
        [--grad-accum G] [--warmup N] [--decay-after N] [--no-image-aug] [--no-shuffle]
        [--seed S] [--save-every N] [--resume] [--merge] [--clip-grad NORM]
        [--include-failures] [--dump-batch F] [--dump-grads F] [--checkpointing]
        [--device cpu|gpu] [--json] [--log-every N] [--no-bf16]

The flags are `tacfilm train`'s. `--batch` is per process: a step averages `batch × G ×
processes` samples. DDP over NCCL on GPUs, gloo on CPUs; on GPUs the frozen base is held in
bf16 and the step runs under bf16 autocast (`--no-bf16`: f32), LoRA factors, trained modules,
gradients and AdamW moments stay f32. `DS` is a LeRobot dataset (a directory with
`meta/info.json`, read through lerobot's `LeRobotDataset`) or MCAP episodes (files or
directories). `DIR` is a checkpoint directory in the layout `tacfilm train` writes, which
`tacfilm infer` / `run` load and either trainer continues from.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from . import data as D
from .policy import REPLACED, Config, Policy, _unused


def parse_args(argv=None):
    ap = argparse.ArgumentParser(
        prog="tacfilm-torch-train",
        description="Fine-tune a policy on recorded episodes or a LeRobot dataset under "
                    "torchrun: LoRA on the backbone, FiLM and the head trained fully, L1 on "
                    "action chunks, AdamW (the recipe of `tacfilm train`)")
    ap.add_argument("base", help="the base checkpoint directory; its tacfilm.json picks the "
                                 "fusion mode (adapters or fusion weights it holds are trained "
                                 "further)")
    ap.add_argument("--data", nargs="+", required=True,
                    help="episode logs (.mcap) or directories searched recursively, or a "
                         "LeRobot dataset directory")
    ap.add_argument("--out", required=True, help="the output checkpoint directory")
    ap.add_argument("--steps", type=int, default=1000, help="optimiser steps")
    ap.add_argument("--batch", type=int, default=8, help="samples per micro-batch per process")
    ap.add_argument("--lr", type=float, default=5e-4, help="peak learning rate")
    ap.add_argument("--lora-rank", type=int, default=32,
                    help="LoRA rank r (alpha = min(r, 16), scale alpha/r)")
    ap.add_argument("--full", action="store_true",
                    help="train every weight (no LoRA): for small policies trained from scratch")
    ap.add_argument("--train-tactile", choices=("full", "lora", "frozen"),
                    help="how the tactile encoder is trained (default: lora, or full with "
                         "--full)")
    ap.add_argument("--grad-accum", type=int, default=1,
                    help="average the gradients of G micro-batches per optimiser step")
    ap.add_argument("--warmup", type=int, default=0,
                    help="linear warm-up from 10%% to 100%% of --lr over N steps")
    ap.add_argument("--decay-after", type=int, default=100_000,
                    help="multiply the learning rate by 0.1 after N steps")
    ap.add_argument("--no-image-aug", action="store_true",
                    help="no image augmentation (random crop and colour jitter)")
    ap.add_argument("--no-shuffle", action="store_true",
                    help="samples in episode order, t ascending")
    ap.add_argument("--seed", type=int, default=7,
                    help="seed of the shuffling, the augmentation and the LoRA init")
    ap.add_argument("--save-every", type=int,
                    help="also save the output every N steps (always saved at the end)")
    ap.add_argument("--resume", action="store_true",
                    help="continue the run saved in --out (its training_state.safetensors)")
    ap.add_argument("--merge", action="store_true",
                    help="fold the adapters into the base and write full shards")
    ap.add_argument("--clip-grad", type=float, metavar="NORM",
                    help="clip the gradients' global L2 norm to NORM")
    ap.add_argument("--include-failures", action="store_true",
                    help="train on episodes labelled failures too")
    ap.add_argument("--dump-batch", metavar="F",
                    help="write the first step's batch as safetensors (rank 0's micro-batch)")
    ap.add_argument("--dump-grads", metavar="F",
                    help="write the first step's gradients as safetensors, named "
                         "<file stem>/<key>")
    ap.add_argument("--checkpointing", action="store_true",
                    help="activation checkpointing per transformer block")
    ap.add_argument("--device", choices=("gpu", "cuda", "cpu"), default=None,
                    help="where training runs (default: the GPU when torch sees one)")
    ap.add_argument("--json", action="store_true", help="print a summary as JSON on stdout")
    ap.add_argument("--log-every", type=int, default=10,
                    help="a progress line every N steps (rank 0)")
    ap.add_argument("--no-bf16", action="store_true",
                    help="on GPUs: f32 base and no autocast")
    ap.add_argument("--dump-weights", metavar="DIR",
                    help="each process writes its trained parameters at the end to "
                         "DIR/rank<R>.safetensors (for checking that the ranks agree)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads per process (default: torch's)")
    a = ap.parse_args(argv)
    for flag, v in (("--steps", a.steps), ("--batch", a.batch), ("--grad-accum", a.grad_accum),
                    ("--lora-rank", a.lora_rank)):
        if v < 1:
            ap.error(f"{flag} must be at least 1")
    if not (a.lr > 0 and math.isfinite(a.lr)):
        ap.error("--lr must be a positive number")
    if a.clip_grad is not None and not a.clip_grad > 0:
        ap.error("--clip-grad must be a positive norm")
    if a.full and a.merge:
        ap.error("--merge folds LoRA adapters; --full training has none")
    return a


def lr_at(a, s):
    """training.md §3 for optimiser step s (from 0)."""
    warm = 0.1 + 0.9 * min((s + 1) / a.warmup, 1.0) if a.warmup > 0 else 1.0
    return a.lr * warm * (0.1 if s >= a.decay_after else 1.0)


# ---- saving (training.md §5, as src/train/output.rs writes it) -----------------------------

def _f32(t):
    return t.detach().to("cpu", torch.float32).contiguous()


def _base_tensors(d: Path, files):
    """{key: tensor as stored} of the given base safetensors files."""
    out = {}
    for f in files:
        out.update(load_file(d / f))
    return out


def save_output(pol: Policy, a, out: Path, step, log, stats, world):
    base = pol.base_dir
    out.mkdir(parents=True, exist_ok=True)
    trained = {}                                     # stem -> {key: f32}
    lora = {}                                        # module -> (A, B)
    for name, p in pol.named_parameters():
        m = re.match(r"(.+)\.lora_([AB])\.default\.weight$", name)
        if m:
            lora.setdefault(m.group(1), {})[m.group(2)] = _f32(p)
            continue
        n = name.replace(".base_layer.", ".")
        if p.requires_grad and n in pol.key_of:
            stem, key = pol.key_of[n]
            trained.setdefault(stem, {})[key] = _f32(p)
    index = base / "model.safetensors.index.json"
    shards = (sorted(set(json.loads(index.read_text())["weight_map"].values()))
              if index.exists() else ["model.safetensors"])
    merged = {}
    if a.merge and lora:
        # OFT's merge: W + (alpha/r)·B·A in f64 from the stored base weight, written f32.
        scale = min(pol.lora_rank, 16) / pol.lora_rank
        stored = {"model": _base_tensors(base, shards)}
        if any(m.startswith("tactile_encoder") for m in lora):
            stored["tactile_encoder"] = load_file(base / "tactile_encoder.safetensors")
        for m, ab in lora.items():
            stem, key = pol.key_of[m + ".weight"]
            w = stored[stem][key].to(torch.float64)
            merged.setdefault(stem, {})[key] = (
                w + scale * ab["B"].double() @ ab["A"].double()).float()
    full_model = "model" in trained or "model" in merged
    full_tactile = "tactile_encoder" in trained or "tactile_encoder" in merged

    for e in sorted(base.iterdir()):
        nm = e.name
        if (not e.is_file() or nm in REPLACED or nm.startswith("action_head--")
                or nm.startswith("proprio_projector--")
                or (full_model and nm.startswith("model") and nm.endswith(
                    (".safetensors", ".index.json")))
                or (full_tactile and nm == "tactile_encoder.safetensors")):
            continue
        dst = out / nm
        if dst.exists():
            continue
        try:
            os.link(e, dst)
        except OSError:
            shutil.copyfile(e, dst)

    if lora and not a.merge:
        t = {}
        for m, ab in sorted(lora.items()):
            t[f"base_model.model.{m}.lora_A.weight"] = ab["A"]
            t[f"base_model.model.{m}.lora_B.weight"] = ab["B"]
        _save(dict(sorted(t.items())), out / "adapter_model.safetensors")
        r = pol.lora_rank
        cfg = {"peft_type": "LORA", "r": r, "lora_alpha": min(r, 16), "lora_dropout": 0.0,
               "target_modules": sorted(lora), "init_lora_weights": "gaussian",
               "bias": "none", "task_type": None, "inference_mode": True}
        (out / "adapter_config.json").write_text(json.dumps(cfg, indent=2, sort_keys=True))

    def write_full(stem, file, srcs, key_filter):
        all_t = {}
        for k, v in _base_tensors(base, srcs).items():
            if not key_filter(k):
                continue
            all_t[k] = (trained.get(stem, {}).get(k) if k in trained.get(stem, {})
                        else merged.get(stem, {}).get(k, v))
        _save(dict(sorted(all_t.items())), out / file)

    if full_model:
        write_full("model", "model.safetensors", shards, lambda k: True)
    if full_tactile:
        write_full("tactile_encoder", "tactile_encoder.safetensors",
                   ["tactile_encoder.safetensors"], lambda k: True)

    fusion = trained.get("fusion", {})
    if (base / "fusion.safetensors").exists():
        for k, v in load_file(base / "fusion.safetensors").items():
            fusion.setdefault(k, v)
    if fusion:
        _save(dict(sorted(fusion.items())), out / "fusion.safetensors")
    for stem in ("action_head", "proprio_projector"):
        t = trained.get(stem)
        if not t:
            continue
        for e in out.iterdir():
            if e.name.startswith(f"{stem}--"):
                e.unlink()
        _save(dict(sorted(t.items())), out / f"{stem}--{step}_checkpoint.safetensors")

    key, action_stats, proprio_stats, samples, episodes = stats
    (out / "dataset_statistics.json").write_text(json.dumps(
        {key: D.statistics_json(action_stats, proprio_stats, samples, episodes)}, indent=2,
        sort_keys=True))
    tj = json.loads((base / "tacfilm.json").read_text())
    tj["image_aug"] = not a.no_image_aug
    tj["unnorm_key"] = key
    (out / "tacfilm.json").write_text(json.dumps(tj, indent=2, sort_keys=True))
    with open(out / "train_log.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "loss", "lr", "samples_per_s"])
        for row in log:
            w.writerow(row)


def _save(tensors, path):
    tmp = path.with_suffix(".safetensors.partial")
    save_file({k: v.contiguous() for k, v in tensors.items()}, tmp)
    os.replace(tmp, path)


STATE_FORMAT = "tacfilm-torch/1"


def save_state(pol, opt, out: Path, step, seed, world):
    t, names = {}, []
    for name, p in pol.named_parameters():
        if not p.requires_grad:
            continue
        dn = pol.dump_name(name)
        names.append(dn)
        t[f"value/{dn}"] = _f32(p)
        st = opt.state.get(p, {})
        if "exp_avg" in st:
            t[f"exp_avg/{dn}"] = _f32(st["exp_avg"])
            t[f"exp_avg_sq/{dn}"] = _f32(st["exp_avg_sq"])
    tmp = out / "training_state.safetensors.partial"
    save_file(t, tmp, metadata={"format": STATE_FORMAT, "step": str(step), "seed": str(seed),
                                "world": str(world), "params": json.dumps(names)})
    os.replace(tmp, out / "training_state.safetensors")


def load_state(pol, opt, out: Path):
    path = out / "training_state.safetensors"
    if not path.exists():
        raise SystemExit(f"--resume: cannot read {path}")
    with safe_open(path, "pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != STATE_FORMAT:
        raise SystemExit(f"{path}: not a tacfilm-torch training state (written by `tacfilm "
                         "train`? resume it there, or start from that directory as a base)")
    t = load_file(path)
    params = {pol.dump_name(n): p for n, p in pol.named_parameters() if p.requires_grad}
    names = json.loads(meta["params"])
    if sorted(names) != sorted(params):
        raise SystemExit(f"{path}: its parameters are not this run's (another base or other "
                         "options?)")
    step = int(meta["step"])
    with torch.no_grad():
        for n, p in params.items():
            p.copy_(t[f"value/{n}"].to(p.device, p.dtype))
            if f"exp_avg/{n}" in t:
                opt.state[p] = {"step": torch.tensor(float(step)),
                                "exp_avg": t[f"exp_avg/{n}"].to(p.device),
                                "exp_avg_sq": t[f"exp_avg_sq/{n}"].to(p.device)}
    return step


def read_log(out: Path):
    try:
        with open(out / "train_log.csv") as f:
            r = csv.reader(f)
            next(r)
            return [[int(x[0]), float(x[1]), float(x[2]), float(x[3])] for x in r]
    except (OSError, StopIteration, ValueError, IndexError):
        return []


# ---- the run ----------------------------------------------------------------------------------

def main(argv=None):
    a = parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = (a.device in ("gpu", "cuda")) or (a.device is None and torch.cuda.is_available())
    if use_cuda and not torch.cuda.is_available():
        raise SystemExit("--device gpu: torch sees no CUDA device")
    dev = torch.device(f"cuda:{local}") if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1:
        dist.init_process_group("nccl" if use_cuda else "gloo")
    bf16 = use_cuda and not a.no_bf16
    out = Path(a.out)
    base = Path(a.base)
    t_start = time.time()

    cfg = Config(base)
    episodes, skipped = D.load_episodes(a.data, cfg, a.include_failures)
    if rank == 0:
        for p, why in skipped:
            print(f"skipping {p}: {why}", file=sys.stderr)
    action_stats, proprio_stats = D.statistics(episodes, cfg.proprio_dim)
    unnorm_key = cfg.unnorm_key or episodes[0].task
    num_samples = sum(len(e.actions) for e in episodes)

    if rank == 0 and out.exists():
        if not out.is_dir():
            raise SystemExit(f"{out} exists and is not a directory")
        if out.resolve() == base.resolve():
            raise SystemExit(f"--out {out} is the base checkpoint itself; choose a new directory")
        if any(out.iterdir()) and not a.resume:
            raise SystemExit(f"{out} already holds files: --resume continues that run, or "
                             "choose a new --out")

    tactile_mode = a.train_tactile or ("full" if a.full else "lora")
    base_dtype = torch.bfloat16 if (bf16 and not a.full) else torch.float32
    pol = Policy.load(base, base_dtype=base_dtype)
    pol.checkpointing = a.checkpointing
    if a.full:
        model = pol
        pol.lora_rank = 0
        _mark_full(pol, tactile_mode)
    else:
        model = pol.add_lora(a.lora_rank, a.seed, tactile=tactile_mode == "lora")
        pol.mark_trainable(lora=True, tactile_mode=tactile_mode)
    model.to(dev)
    params = [p for p in pol.parameters() if p.requires_grad]
    if not params:
        raise SystemExit("nothing to train: every part is frozen")
    opt = torch.optim.AdamW(params, lr=a.lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01)
    start = 0
    if a.resume:
        start = load_state(pol, opt, out)
        if start >= a.steps:
            raise SystemExit(f"{out}: already trained for {start} steps (--steps {a.steps})")
    ddp = model
    if world > 1:
        ddp = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[local] if use_cuda else None)

    sampler = D.Sampler(episodes, cfg, base, action_stats, proprio_stats, a.batch, a.seed,
                        shuffle=not a.no_shuffle, image_aug=not a.no_image_aug,
                        rank=rank, world=world)
    stats = (unnorm_key, action_stats, proprio_stats, num_samples, len(episodes))
    G = a.grad_accum
    per_step = a.batch * G * world
    log = read_log(out) if a.resume else []
    first = last = float("nan")
    done = start
    interrupted = False
    n_train = sum(p.numel() for p in params)
    if rank == 0:
        print(f"{len(episodes)} episode(s), {num_samples} samples; {n_train} trainable values"
              f" ({len(getattr(pol, 'lora_modules', []))} LoRA modules); {world} process(es) on "
              f"{dev.type}{' bf16' if bf16 else ''}; {per_step} samples per step",
              file=sys.stderr, flush=True)
    try:
        for s in range(start, a.steps):
            ts = time.time()
            lr = lr_at(a, s)
            for g in opt.param_groups:
                g["lr"] = lr
            opt.zero_grad(set_to_none=True)
            loss_sum = torch.zeros((), dtype=torch.float64)
            for mb in range(G):
                bt = sampler.batch_at(s * G + mb)
                if s == 0 and mb == 0 and a.dump_batch and rank == 0:
                    save_file({k: v.contiguous() for k, v in bt.items()
                               if k != "proprio_norm"}, a.dump_batch)
                sync = ddp.no_sync() if (world > 1 and mb < G - 1) else contextlib.nullcontext()
                with sync, torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
                    pred = ddp(bt["images"].to(dev),
                               bt["tactile"].to(dev) if "tactile" in bt else None,
                               bt["proprio_norm"].to(dev) if "proprio_norm" in bt else None,
                               bt["prompt_ids"].to(dev))
                    loss = (pred.float() - bt["targets"].to(dev)).abs().mean() / G
                loss.backward()
                loss_sum += loss.detach().double().cpu()
                if s == start and mb == 0:
                    _every_trained_parameter_has_a_gradient(pol)
            if world > 1:
                dist.all_reduce(loss_sum)
                loss_sum /= world
            if s == 0 and a.dump_grads and rank == 0:
                save_file({pol.dump_name(n): (_f32(p.grad) if p.grad is not None
                                              else torch.zeros(p.shape))
                           for n, p in pol.named_parameters() if p.requires_grad},
                          a.dump_grads)
            if a.clip_grad is not None:
                torch.nn.utils.clip_grad_norm_(params, a.clip_grad)
            opt.step()
            done = s + 1
            lv = float(loss_sum)
            if not math.isfinite(lv):
                raise SystemExit(f"the loss is not finite at step {done} (diverged, or a "
                                 "non-finite input)")
            first = lv if math.isnan(first) else first
            last = lv
            if use_cuda:
                torch.cuda.synchronize()
            sps = per_step / max(time.time() - ts, 1e-9)
            log.append([done, lv, lr, sps])
            if rank == 0 and not a.json and (done % a.log_every == 0 or done == a.steps
                                             or done == start + 1):
                print(f"step {done}/{a.steps}  loss {lv:.5f}  lr {lr:.2e}  {sps:.1f} samples/s",
                      file=sys.stderr, flush=True)
            if a.save_every and done % a.save_every == 0 and done < a.steps:
                _save_all(pol, opt, a, out, done, log, stats, world, rank)
    except KeyboardInterrupt:
        interrupted = True
    _save_all(pol, opt, a, out, done, log, stats, world, rank)
    if a.dump_weights:
        Path(a.dump_weights).mkdir(parents=True, exist_ok=True)
        save_file({pol.dump_name(n): _f32(p) for n, p in pol.named_parameters()
                   if p.requires_grad}, Path(a.dump_weights) / f"rank{rank}.safetensors")
    secs = time.time() - t_start
    summary = {"out": str(out), "backend": f"torch {torch.__version__} {dev.type}"
               f"{' bf16 autocast' if bf16 else ''} x{world}", "episodes": len(episodes),
               "skipped_episodes": len(skipped), "samples": num_samples, "steps": done,
               "first_loss": first, "final_loss": last, "trainable_params": n_train,
               "lora_modules": len(getattr(pol, "lora_modules", [])),
               "samples_per_s": (done - start) * per_step / secs if done > start else 0.0,
               "seconds": secs, "world_size": world, "interrupted": interrupted}
    if rank == 0:
        if a.json:
            print(json.dumps(summary, indent=2))
        else:
            print(f"{done} steps on {num_samples} samples from {len(episodes)} episode(s) "
                  f"({summary['backend']}): loss {first:.5f} → {last:.5f}; written to {out}"
                  + (" (interrupted: --resume continues)" if interrupted else ""))
    if world > 1:
        dist.destroy_process_group()
    return 130 if interrupted else 0


def _every_trained_parameter_has_a_gradient(pol):
    """A trained parameter the forward never reaches gets no gradient. DDP would then never
    finish its bucket and leave every rank with its own, un-averaged gradients (silently, on a
    one-step run), and AdamW would skip it where `tacfilm train` decays it: refused here, once,
    after the first backward."""
    missing = [pol.dump_name(n) for n, p in pol.named_parameters()
               if p.requires_grad and p.grad is None]
    if missing:
        raise SystemExit(f"{len(missing)} trained parameter(s) get no gradient from the loss "
                         f"(the forward never reaches them): {', '.join(missing[:6])}")


def _save_all(pol, opt, a, out, step, log, stats, world, rank):
    if rank == 0:
        save_output(pol, a, out, step, log, stats, world)
        save_state(pol, opt, out, step, a.seed, world)
    if world > 1:
        dist.barrier()


def _mark_full(pol, tactile_mode):
    """`--full`: every weight that runs is trained, as `tacfilm train --full` does (towers'
    patch embeddings, positions, tokens and LayerScale, the projector, Llama's embeddings,
    layers and norm), but the towers' unused last block and final norm, SigLIP's pooling head,
    lm_head and Sparsh's fixed sinusoidal positions; the tactile encoder as `tactile_mode`."""
    pol.mark_trainable(lora=False, full=False, tactile_mode=tactile_mode)
    for name, p in pol.named_parameters():
        if name.startswith("tactile_encoder") or name not in pol.key_of or _unused(name, pol.cfg):
            continue
        p.requires_grad_(True)


if __name__ == "__main__":
    sys.exit(main())
