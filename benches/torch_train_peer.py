#!/usr/bin/env python3
"""PyTorch peer of `tacfilm bench --train`: one fine-tuning step (forward, backward, AdamW) of
a TacFiLM / OpenVLA-OFT checkpoint, timed, in float32 (or bf16 autocast), printed as JSON.

Run by hand (it is not part of CI):

    pip install torch safetensors
    python3 benches/torch_train_peer.py tests/fixtures/train/film_pre [DIR ...] \\
        [--device cpu|cuda] [--iters 10] [--warmup 2] [--batch FILE] [--batch-size B] \\
        [--lora-rank 32] [--no-adapter] [--autocast-bf16] [--threads 1]

Each DIR is a checkpoint directory (model.md §1; its tacfilm.json picks the fusion mode, so
passing the seven tests/fixtures/train/* directories times every mode). The batch is the
directory's `train.safetensors` (`batch.*` tensors, the `tacfilm train --dump-batch` layout of
training.md §4), or `--batch FILE` (a dump-batch file, keys without the `batch.` prefix also
accepted); `--batch-size B` repeats or cuts its samples to B. The model is
`tacfilm_torch.functional` (python/), written from the model contract alone: LoRA on every
Linear that training.md §1 names (from `adapter_model.safetensors` when the directory has one, else fresh:
A ~ N(0, 1/r²), B = 0, alpha = min(r, 16)), the fusion module, the action head and the proprio
projector trained fully, everything else frozen; L1 loss; torch.optim.AdamW(lr 5e-4, betas
(0.9, 0.999), eps 1e-8, weight decay 0.01). The frozen base is held in float32 (bf16 weights
widened); `--autocast-bf16` runs the forward under bf16 autocast on CUDA instead.

Each timed iteration is zero_grad + forward + loss + backward + optimizer.step, synchronised
on CUDA; the report per directory is the median over `--iters` iterations after `--warmup`:

    {"peer": "torch", "torch": "2.x", "device": "...", "dtype": "float32", "results": [
      {"dir": ..., "fusion": ..., "batch": B, "trainable_params": N, "median_ms": ...,
       "min_ms": ..., "samples_per_s": B / median, "loss_first": ..., "loss_last": ...,
       "minor_faults_per_step": ..., "peak_rss_bytes": ...}]}
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))
import tacfilm_torch  # noqa: E402  (python/tacfilm_torch; or pip install ./python)
from safetensors.torch import load_file  # noqa: E402


def load_batch(d: Path, path: Path | None, size: int | None):
    t = load_file(path or d / "train.safetensors")
    batch = {k.removeprefix("batch."): v for k, v in t.items()
             if k.startswith("batch.") or path is not None}
    batch = {k: v for k, v in batch.items()
             if k in ("images", "tactile", "proprio", "targets", "prompt_ids")}
    if size is not None:
        n = batch["images"].shape[0]
        idx = torch.arange(size) % n
        batch = {k: v[idx] for k, v in batch.items()}
    return batch


def sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def bench_dir(d: Path, args):
    ck = tacfilm_torch.Checkpoint.load(d, dtype=torch.float32, device=args.device,
                                       lora_rank=args.lora_rank, adapter=not args.no_adapter)
    params = ck.trainable()
    batch = load_batch(d, args.batch, args.batch_size)
    batch = {k: v.to(args.device) for k, v in batch.items()}
    targets = batch["targets"].float()
    opt = torch.optim.AdamW(list(params.values()), lr=5e-4, betas=(0.9, 0.999), eps=1e-8,
                            weight_decay=0.01)

    def step():
        opt.zero_grad(set_to_none=True)
        if args.autocast_bf16:
            with torch.autocast("cuda", dtype=torch.bfloat16):
                pred = ck.forward(batch)
        else:
            pred = ck.forward(batch)
        loss = (pred.float() - targets).abs().mean()
        loss.backward()
        opt.step()
        return float(loss.detach())

    losses, times = [], []
    faults0 = None
    for i in range(args.warmup + args.iters):
        sync(args.device)
        if i == args.warmup:
            faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t0 = time.perf_counter()
        losses.append(step())
        sync(args.device)
        if i >= args.warmup:
            times.append(time.perf_counter() - t0)
    B = batch["images"].shape[0]
    med = statistics.median(times)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "dir": str(d), "fusion": ck.fusion, "batch": B,
        "trainable_params": sum(p.numel() for p in params.values()),
        "iters": args.iters, "median_ms": med * 1e3, "min_ms": min(times) * 1e3,
        "samples_per_s": B / med, "loss_first": losses[0], "loss_last": losses[-1],
        # As `tacfilm bench --train` reports them: minor page faults per timed step (the
        # warm-up excluded) and the process's peak resident set so far (Linux: KiB).
        "minor_faults_per_step": (usage.ru_minflt - faults0) / max(args.iters, 1),
        "peak_rss_bytes": usage.ru_maxrss * 1024,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=Path, help="a --dump-batch file instead of train.safetensors")
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--lora-rank", type=int, default=32, help="when there is no adapter")
    ap.add_argument("--no-adapter", action="store_true",
                    help="ignore adapter_model.safetensors and start fresh LoRA")
    ap.add_argument("--autocast-bf16", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    results = [bench_dir(d, args) for d in args.dirs]
    dev = (torch.cuda.get_device_name(args.device) if args.device.startswith("cuda")
           else "cpu")
    print(json.dumps({"peer": "torch", "torch": torch.__version__, "device": dev,
                      "dtype": "bf16-autocast" if args.autocast_bf16 else "float32",
                      "threads": args.threads, "results": results}, indent=2))


if __name__ == "__main__":
    main()
