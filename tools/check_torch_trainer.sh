#!/usr/bin/env bash
# The PyTorch trainer (python/tacfilm_torch, run under torchrun) against `tacfilm train`:
# gradients of one step on every training fixture, the augmented batch, outputs loaded by the
# other trainer and by `tacfilm infer`, a 2-process gloo torchrun whose ranks must end with
# identical weights, the trainer's own options, and sim episodes exported as a LeRobot dataset
# trained under torchrun and run on the sim arm. Opt-in (needs torch); not part of
# `cargo test`. One JSON line per check; exit status 1 if one fails.
#
#   tools/check_torch_trainer.sh [grads] [preprocess] [aug] [cross] [ddp] [features] [lerobot]
#
# PYTHON: a Python with torch, timm, transformers, peft, safetensors, tokenizers and mcap
# (`pip install ./python` installs them); TACFILM: the binary (built here when missing);
# LEROBOT_SITE: the site-packages of an environment with lerobot, when PYTHON has none (the
# lerobot check then imports it from there, after PYTHON's own packages).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
export PYTHON
export TACFILM="${TACFILM:-target/release/tacfilm}"
[ -x "$TACFILM" ] || cargo build --release
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec "$PYTHON" tools/check_torch_trainer.py "$@"
