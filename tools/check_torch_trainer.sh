#!/usr/bin/env bash
# The PyTorch trainer (python/tacfilm_torch, run under torchrun) against `tacfilm train`:
# gradients of one step on every training fixture, the augmented batch, outputs loaded by the
# other trainer and by `tacfilm infer`, 2-rank torchruns on every mode against one process and
# against `tacfilm train`, the trainer's own options, and sim episodes exported as a LeRobot
# dataset trained under torchrun and run on the sim arm. Opt-in (needs torch); not part of
# `cargo test`. One JSON line per check; exit status 1 if one fails.
#
#   tools/check_torch_trainer.sh [grads] [preprocess] [aug] [cross] [ddp] [features] [lerobot]
#
# On a fresh machine this one command is enough: without PYTHON it makes its own environment
# in $TORCH_ENV (default target/torch-env: CPU torch and `pip install ./python`) and puts
# lerobot, whose pins would move torch, in its own folder $LEROBOT_SITE (default
# target/lerobot-site), imported after the environment's packages. Both are kept for the next
# run. PYTHON: use that Python instead (torch, timm, transformers, peft, safetensors,
# tokenizers, mcap); TACFILM: the binary (built here when missing).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${PYTHON:-}" ]; then
    TORCH_ENV="${TORCH_ENV:-target/torch-env}"
    if [ ! -x "$TORCH_ENV/bin/torchrun" ]; then
        echo "making $TORCH_ENV (torch for CPU, then ./python's dependencies)" >&2
        python3 -m venv "$TORCH_ENV"
        # The CPU wheel is ~200 MB; PyPI's default one carries CUDA (several GB) and works too.
        "$TORCH_ENV/bin/pip" install -q torch --index-url https://download.pytorch.org/whl/cpu \
            || "$TORCH_ENV/bin/pip" install -q torch
        "$TORCH_ENV/bin/pip" install -q ./python
    fi
    PYTHON="$TORCH_ENV/bin/python"
    export LEROBOT_SITE="${LEROBOT_SITE:-target/lerobot-site}"
    if [ ! -d "$LEROBOT_SITE/lerobot" ]; then
        echo "installing lerobot into $LEROBOT_SITE" >&2
        "$PYTHON" -m pip install -q --target "$LEROBOT_SITE" lerobot \
            || echo "lerobot did not install: its checks read the MCAP logs instead" >&2
    fi
    if [ -d "$LEROBOT_SITE/lerobot" ]; then
        LEROBOT_SITE="$(cd "$LEROBOT_SITE" && pwd)"
    else
        unset LEROBOT_SITE
    fi
fi
export PYTHON
export TACFILM="${TACFILM:-target/release/tacfilm}"
[ -x "$TACFILM" ] || cargo build --release
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec "$PYTHON" tools/check_torch_trainer.py "$@"
