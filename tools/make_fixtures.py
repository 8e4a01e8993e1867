#!/usr/bin/env python3
"""Build the small reference checkpoints under tests/fixtures/ and their expected outputs.

Each fixture directory is a complete, tiny TacFiLM / OpenVLA-OFT checkpoint laid out exactly
like a published one (sharded model.safetensors, tokenizer.json, torch.save'd action head and
proprio projector, tacfilm.json, tactile encoder and fusion weights), plus the inputs of one
control step (PNG images and tactile frames, a proprio vector, an instruction) and
expected.json with the actions the policy must produce for them.

The models are built from the real upstream modules (timm's VisionTransformer for the two
vision towers and the Sparsh-style tactile encoder, transformers' Llama for the language
model) with small shapes and random weights, and the expected outputs are computed in float64
from exactly the values stored in the files. A second, independent float64 implementation
written from the file contents alone (plain numpy, no torch modules) must agree with the
module-based one before the fixture is accepted, so the fixtures test the checkpoint contract
and not just one way of reading it. Each fixture is also checked to be sensitive to what it is
about: swapping the two tactile frames, or switching the fusion off, must move the actions (and
for the OpenVLA-OFT+ fixture, dropping its LoRA, its language FiLM or the tower tensors its
vision_backbone file replaces).

All fixtures share one random base model (towers, projector, LLM, heads, tactile encoder);
the fusion weights, dataset statistics and inputs are seeded per fixture. Identical weight
files are then identical blobs in git.

Training fixtures (`--train`, tests/fixtures/train/<case>/, described in the README.md there):
for the fusion modes none, film pre_attn, film with a generator MLP (post_attn, GQA), concat
pooled, concat patches, cross_attn and film with a bf16 base, a complete tiny checkpoint with a
peft-layout adapter (adapter_model.safetensors + adapter_config.json; LoRA r = 4, alpha = 4,
random non-zero A and B on every Linear that ../shared/reference/training.md §1 names) and
train.safetensors: a B = 2 batch in `tacfilm train --dump-batch` layout, the L1 loss, every
trainable parameter's gradient under its `--dump-grads` name, and every trainable parameter
after three AdamW steps on that batch, all from float64 autograd through the same timm /
transformers modules (with LoRA wrappers). Each case is accepted only if
python/tacfilm_torch/functional.py (a second float64 implementation written from the file contents alone,
no timm / transformers) gives the same loss, gradients and parameters after three steps, and a
few central differences agree with autograd.

Usage:

    python3 tools/make_fixtures.py                   # all inference fixtures
    python3 tools/make_fixtures.py --only cross_attn
    python3 tools/make_fixtures.py --train           # all training fixtures (tests/fixtures/train)
    python3 tools/make_fixtures.py --train --only film_pre --only cross_attn

It needs `pip install torch timm transformers safetensors pillow` (tokenizers comes with
transformers; a virtual environment, e.g. /work/fixture-venv, keeps them apart). It is a
development tool for regenerating the committed fixtures, not a CI dependency: the Rust tests
only read the files it writes. Seeds are fixed, so re-running it on the same library versions
reproduces the files byte for byte (the last digits of expected.json's float64 values move
with the torch version). The training fixtures were made with torch 2.16.0, timm 1.0.31,
transformers 5.27.1, tokenizers 0.23.3, safetensors 0.8.0, numpy 2.4.6; they copy
tests/fixtures/none_1img/tokenizer.json, so build the inference fixtures first on a fresh tree.

This file is the command line; the code is in tools/fixtures/ (its __init__.py lists the modules).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fixtures.common import DEFAULT_OUT, SPIECE
from fixtures.inference import FIXTURES, build_fixture, build_tokenizer, check_tokenizer
from fixtures.training import build_train

# The names of the single-file tool, which tools/make_tactile_fixtures.py reads as `mf.<name>`.
from fixtures.common import *  # noqa: F401,F403
from fixtures.reference import *  # noqa: F401,F403
from fixtures.inference import *  # noqa: F401,F403
from fixtures.training import *  # noqa: F401,F403


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--only", action="append", help="fixture name (repeatable)")
    ap.add_argument("--train", action="store_true",
                    help="build the training fixtures under OUT/train/ instead (--only then "
                         "names training cases)")
    args = ap.parse_args()
    if args.train:
        build_train(args.out, args.only)
        return
    tok_text, tokenizer, vocab = build_tokenizer()
    check_tokenizer(tokenizer, vocab)
    print(f"tokenizer: {len(vocab)} pieces, id('\u2581') = {vocab[SPIECE]}")
    chosen = [f for f in FIXTURES if not args.only or f.name in args.only]
    if args.only and len(chosen) != len(set(args.only)):
        sys.exit(f"unknown fixture in {args.only}")
    args.out.mkdir(parents=True, exist_ok=True)
    for fx in chosen:
        build_fixture(fx, args.out, tok_text, tokenizer, vocab)


if __name__ == "__main__":
    main()
