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
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import re
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file, save_file
from tokenizers import AddedToken, Tokenizer, decoders, normalizers, processors
from tokenizers.models import BPE
import transformers
from transformers.models.llama.modeling_llama import LlamaRMSNorm

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))
import tacfilm_torch  # noqa: E402  (the package: python/tacfilm_torch)
from tacfilm_torch import modules as _modules  # noqa: E402
from tacfilm_torch.modules import (  # noqa: E402,F401
    CrossAttention, CrossAttnBlock, DDPWrapper, FiLMedVisionTransformerBlock, FilmGenerator,
    FusedProjector, L1RegressionActionHead, LoraLinear, MLPResNet, MLPResNetBlock,
    ProprioProjector, TwoLayer, add_lora, make_tower, sparsh_sinpos)

transformers.logging.set_verbosity_error()
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "tests" / "fixtures"

F64 = torch.float64

# ---------------------------------------------------------------------------------------------
# Shapes shared by every fixture
# ---------------------------------------------------------------------------------------------

CHUNK = 4          # K: actions per chunk
ACTION_DIM = 3     # A
PROPRIO_DIM = 5
LLM_DIM = 64
UNNORM_KEY = "peg_insertion"
STOP_ID = 2        # </s>; OFT appends it after the action slots
PLACEHOLDER_ID = 1 # OFT fills the action slots with torch.ones(); their embeddings are zeroed

DINO_MEAN, DINO_STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
SIGLIP_MEAN, SIGLIP_STD = [0.5, 0.5, 0.5], [0.5, 0.5, 0.5]

# Featurizer first, then fused_featurizer (the order OFT concatenates their channels in).
VISION_TOWERS = [
    dict(embed_dim=32, depth=3, num_heads=2, mlp_hidden=64, patch_size=14, img_size=28,
         class_token=True, reg_tokens=4, layerscale=True, act="gelu",
         mean=DINO_MEAN, std=DINO_STD),
    dict(embed_dim=24, depth=3, num_heads=2, mlp_hidden=40, patch_size=14, img_size=28,
         class_token=False, reg_tokens=0, layerscale=False, act="gelu_tanh",
         mean=SIGLIP_MEAN, std=SIGLIP_STD),
]
TOWER_NAMES = ["featurizer", "fused_featurizer"]
VISION_DIM = sum(t["embed_dim"] for t in VISION_TOWERS)  # 56
PATCHES_PER_IMAGE = (VISION_TOWERS[0]["img_size"] // VISION_TOWERS[0]["patch_size"]) ** 2

TACTILE = dict(kind="sparsh", embed_dim=32, depth=2, num_heads=2, patch_size=16, img_size=32,
               in_chans=6, mlp_ratio=4.0, num_register_tokens=1, layerscale=True, frame_stride=5)

TEXT_CONFIG_BASE = dict(hidden_size=LLM_DIM, num_hidden_layers=2, num_attention_heads=4,
                        intermediate_size=128, rms_norm_eps=1e-6, rope_theta=10000.0)

# The published checkpoints name these; the small towers here are described by
# tacfilm.json's "vision_towers" instead.
TIMM_MODEL_IDS = ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"]


@dataclass
class Fixture:
    name: str
    seed: int
    fusion: str                      # none | film | concat | cross_attn
    instruction: str
    num_images: int = 1
    use_proprio: bool = True
    kv_heads: int = 4
    dtype: str = "f32"               # storage dtype of every weight file
    ddp_prefix: bool = False         # `module.` on the .pt keys, as DDP training saves them
    normalization: str = "bounds_q99"
    proprio_mask: list | None = None
    film: dict = field(default_factory=dict)
    concat: dict = field(default_factory=dict)
    cross_attn: dict = field(default_factory=dict)
    tactile: bool = True             # tactile_encoder.safetensors and the tactile inputs
    # OpenVLA-OFT+ language FiLM: a vision_backbone--100_checkpoint.pt holding the whole
    # FiLM-wrapped backbone with unmerged LoRA of this rank. Empty: no such file.
    oftplus: dict = field(default_factory=dict)
    # The shared tokenizer is trained on these fixtures' prompts. A fixture that uses an
    # instruction the training text already holds leaves it out, so adding that fixture
    # leaves tokenizer.json (and with it every other fixture) unchanged.
    in_tokenizer_corpus: bool = True
    notes: str = ""


FIXTURES = [
    Fixture("none_1img", 101, "none", "Insert the peg into the hole",
            notes="no fusion; tactile encoder present but unused; proprio on"),
    Fixture("none_noproprio", 102, "none", "Pick up the red block",
            use_proprio=False,
            notes="no fusion, no proprio_projector file: NUM_PATCHES has no proprio token"),
    Fixture("film_pre_all", 103, "film", "Push the BLUE cube to the left", num_images=2,
            ddp_prefix=True, proprio_mask=[True, True, True, False, True],
            film=dict(placement="pre_attn", hidden_dim=0,
                      blocks={"featurizer": [0, 1, 2], "fused_featurizer": [0, 1, 2]}),
            notes="TacFiLM pre-attention on every block (block 2 of each tower is never run, "
                  "its FiLM weights are present but have no effect); 2 images; module.-prefixed "
                  ".pt keys; proprio mask leaves dim 3 unnormalised"),
    Fixture("film_post_mlp", 104, "film", "Turn the knob to 90\u00b0", kv_heads=2,
            film=dict(placement="post_attn", hidden_dim=16,
                      blocks={"featurizer": [1], "fused_featurizer": [0, 2]}),
            notes="FiLM after attention with a 2-layer generator; explicit block lists; "
                  "GQA (2 KV heads); the degree sign goes through byte fallback"),
    Fixture("concat_pooled", 105, "concat", "Wipe the table with the sponge",
            concat=dict(tokens="pooled", hidden_dim=40),
            notes="TactileConcat with the pooled embedding: 1 extra token after proprio"),
    Fixture("concat_patches", 106, "concat", "Place the cup on the plate", num_images=2,
            normalization="bounds",
            concat=dict(tokens="patches", hidden_dim=48),
            notes="TactileConcat with every tactile patch token (4 extra tokens); 2 images; "
                  "'bounds' (min/max) normalisation instead of q01/q99"),
    Fixture("cross_attn", 107, "cross_attn", "Open the drawer slowly", num_images=2,
            ddp_prefix=True,
            cross_attn=dict(num_blocks=2, num_heads=2, mlp_ratio=2.0),
            notes="cross-attention from each image's fused patches to the tactile tokens, "
                  "before the projector; 2 images; module.-prefixed .pt keys"),
    Fixture("film_pre_all_bf16", 103, "film", "Push the BLUE cube to the left", num_images=2,
            dtype="bf16", ddp_prefix=True, proprio_mask=[True, True, True, False, True],
            film=dict(placement="pre_attn", hidden_dim=0,
                      blocks={"featurizer": [0, 1, 2], "fused_featurizer": [0, 1, 2]}),
            notes="film_pre_all's weights rounded to bf16 (every tensor in every weight file "
                  "is bf16, 1-D ones included); expected values computed from the bf16 values "
                  "widened to float64"),
    Fixture("oftplus_langfilm", 108, "none", "Stack the blue cube on the red cube",
            tactile=False, in_tokenizer_corpus=False, oftplus=dict(lora_rank=20),
            notes="plain OpenVLA-OFT+ checkpoint (no tactile encoder): "
                  "vision_backbone--100_checkpoint.pt replaces every tower tensor of "
                  "model.safetensors; language FiLM after attention in every block of both "
                  "towers from the mean input embedding of the non-action ids; unmerged LoRA "
                  "with r=20, alpha=min(r,16)=16, scale 0.8 on every Linear of the towers; "
                  "the last block of each tower runs but its output is not used"),
]

BASE_SEED = 1000
BASE_MODULES = ("featurizer", "fused_featurizer", "projector", "llm", "proprio", "tactile", "head")

PROMPT_TEMPLATE = "In: What action should the robot take to {}?\nOut:"

# Extra instructions so the tokenizer learns a vocabulary beyond the fixture prompts.
EXTRA_INSTRUCTIONS = [
    "insert the peg into the hole", "pick up the block and place it in the bin",
    "push the cube to the right", "close the drawer", "open the gripper",
    "slide the block towards the robot", "press the red button", "put the sponge on the table",
    "stack the blue cube on the red cube", "rotate the knob clockwise", "lift the cup",
    "wipe the plate with the sponge", "align the peg with the hole", "move the arm up",
]

# ---------------------------------------------------------------------------------------------
# Tokenizer: a tiny Llama-2-style tokenizer.json
# ---------------------------------------------------------------------------------------------

SPIECE = "\u2581"


def _training_units(texts):
    """Split normalised text into the units sentencepiece would merge within: a piece starts
    at each "▁" and newlines are left out, so "\\n" reaches the byte-fallback tokens as it does
    in Llama-2 (<0x0A>). Non-ASCII characters are left out of the training alphabet for the
    same reason."""
    units = collections.Counter()
    for text in texts:
        norm = SPIECE + text.replace(" ", SPIECE)
        for line in norm.split("\n"):
            for piece in re.findall(SPIECE + "?[^" + SPIECE + "]*", line):
                piece = "".join(ch for ch in piece if ord(ch) < 128 or ch == SPIECE)
                if piece:
                    units[piece] += 1
    return units


def _train_bpe(units, num_merges):
    words = {tuple(u): c for u, c in sorted(units.items())}
    char_counts = collections.Counter()
    for w, c in words.items():
        for ch in w:
            char_counts[ch] += c
    merges, merged_tokens = [], []
    for _ in range(num_merges):
        pairs = collections.Counter()
        for w, c in words.items():
            for a, b in zip(w, w[1:]):
                pairs[(a, b)] += c
        if not pairs:
            break
        # Highest count wins; ties go to the lexicographically smallest pair so the result
        # does not depend on dictionary order.
        best = min(pairs, key=lambda p: (-pairs[p], p))
        merges.append(best)
        tok = best[0] + best[1]
        if tok not in merged_tokens:
            merged_tokens.append(tok)
        new_words = {}
        for w, c in words.items():
            out, i = [], 0
            while i < len(w):
                if i + 1 < len(w) and (w[i], w[i + 1]) == best:
                    out.append(tok)
                    i += 2
                else:
                    out.append(w[i])
                    i += 1
            new_words[tuple(out)] = new_words.get(tuple(out), 0) + c
        words = new_words
    chars = sorted(char_counts, key=lambda ch: (-char_counts[ch], ch))
    return merges, merged_tokens, chars


def build_tokenizer(vocab_size=400):
    """Llama-2 layout: <unk>=0, <s>=1, </s>=2, <0x00>..<0xFF> = 3..258, then the merged pieces,
    then the single characters (so "▁" sits near the end of the vocabulary, as 29871 does in
    Llama-2)."""
    instructions = ([f.instruction.lower() for f in FIXTURES if f.in_tokenizer_corpus]
                    + EXTRA_INSTRUCTIONS)
    texts = [PROMPT_TEMPLATE.format(i) for i in instructions]
    units = _training_units(texts)
    n_chars = len({ch for u in units for ch in u})
    merges, merged, chars = _train_bpe(units, vocab_size - 259 - n_chars)
    pieces = ["<unk>", "<s>", "</s>"] + [f"<0x{b:02X}>" for b in range(256)] + merged + chars
    assert len(pieces) == len(set(pieces)) <= 600, len(pieces)
    vocab = {p: i for i, p in enumerate(pieces)}

    tok = Tokenizer(BPE(vocab=vocab, merges=merges, unk_token="<unk>", fuse_unk=True,
                        byte_fallback=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend(SPIECE),
                                           normalizers.Replace(" ", SPIECE)])
    tok.pre_tokenizer = None
    tok.post_processor = processors.TemplateProcessing(
        single="<s> $A", pair="<s> $A <s>:1 $B:1", special_tokens=[("<s>", 1)])
    tok.decoder = decoders.Sequence([decoders.Replace(SPIECE, " "), decoders.ByteFallback(),
                                     decoders.Fuse(), decoders.Strip(" ", 1, 0)])
    tok.add_special_tokens([AddedToken(t, normalized=False, special=True)
                            for t in ("<unk>", "<s>", "</s>")])
    data = json.loads(tok.to_str())
    # Llama-2's published tokenizer.json writes merges as "a b" strings (newer tokenizers
    # versions write [a, b] pairs; both load). No piece contains a space: spaces are "▁".
    data["model"]["merges"] = [f"{a} {b}" for a, b in merges]
    text = json.dumps(data, ensure_ascii=False, indent=2) + "\n"
    reloaded = Tokenizer.from_str(text)
    assert reloaded.get_vocab_size() == len(pieces)
    return text, reloaded, vocab


TOKENIZER_CONFIG = {
    "add_bos_token": True,
    "add_eos_token": False,
    "added_tokens_decoder": {
        str(i): {"content": t, "lstrip": False, "normalized": False, "rstrip": False,
                 "single_word": False, "special": True}
        for i, t in enumerate(["<unk>", "<s>", "</s>"])
    },
    "bos_token": "<s>",
    "clean_up_tokenization_spaces": False,
    "eos_token": "</s>",
    "legacy": False,
    "model_max_length": 2048,
    "padding_side": "right",
    "sp_model_kwargs": {},
    "tokenizer_class": "LlamaTokenizer",
    "unk_token": "<unk>",
}


def prompt_ids(tokenizer, vocab, instruction):
    prompt = PROMPT_TEMPLATE.format(instruction.lower())
    ids = tokenizer.encode(prompt).ids
    assert ids[0] == 1
    if ids[-1] != vocab[SPIECE]:
        ids.append(vocab[SPIECE])
    return prompt, ids


# ---------------------------------------------------------------------------------------------
# Modules (python/tacfilm_torch/modules.py: timm towers, transformers' Llama, the OFT / TacFiLM
# heads under their upstream key names)
# ---------------------------------------------------------------------------------------------

def make_oftplus_backbone(fx: Fixture):
    """The module whose state_dict() OFT saves as vision_backbone--<step>_checkpoint.pt: a
    FiLMedPrismaticVisionBackbone around the LoRA-wrapped towers (LoRA is applied to the
    whole model first, the FiLM wrapper after, so scale/shift are plain Linears).

    Its towers are drawn afresh, independently of model.safetensors, so every tower tensor the
    file replaces differs from the one it replaces. LoRA B is random, not zero."""
    r = fx.oftplus["lora_rank"]
    alpha = min(r, 16)
    root = nn.Module()
    root.vision_backbone = nn.Module()
    for i, (tname, tcfg) in enumerate(zip(TOWER_NAMES, VISION_TOWERS)):
        vit = make_tower(tcfg)
        randomize(vit, torch.Generator().manual_seed(fx.seed * 1000 + i))
        add_lora(vit, r, alpha)
        vit.blocks = nn.Sequential(*[FiLMedVisionTransformerBlock(b, tcfg["embed_dim"], LLM_DIM)
                                     for b in vit.blocks])
        gen = torch.Generator().manual_seed(fx.seed * 1000 + 10 + i)
        with torch.no_grad():
            for mod in vit.modules():
                if isinstance(mod, LoraLinear):
                    a, b = mod.lora_A["default"].weight, mod.lora_B["default"].weight
                    a.copy_(torch.randn(a.shape, generator=gen) / math.sqrt(a.shape[1]))
                    b.copy_(0.5 * torch.randn(b.shape, generator=gen) / math.sqrt(b.shape[1]))
                elif isinstance(mod, FiLMedVisionTransformerBlock):
                    for lin in (mod.scale, mod.shift):
                        lin.weight.copy_(0.1 * torch.randn(lin.weight.shape, generator=gen))
                        lin.bias.copy_(0.1 * torch.randn(lin.bias.shape, generator=gen))
        setattr(root.vision_backbone, tname, vit)
    return root


def oftplus_tower_forward(vit, pixels, language):
    """OFT's FiLMedVisionTransformer.get_intermediate_layers(n={depth - 2}): every block runs
    with the language embedding, the output of the second-to-last one is taken, no final norm,
    prefix tokens dropped."""
    x = vit.norm_pre(vit.patch_drop(vit._pos_embed(vit.patch_embed(pixels))))
    out = None
    for i, blk in enumerate(vit.blocks):
        x = blk(x, language)
        if i == len(vit.blocks) - 2:
            out = x
    return out[0, vit.num_prefix_tokens:]


def make_tactile_encoder(c=None):
    return _modules.make_tactile_encoder(c or TACTILE)


def make_llm(kv_heads, vocab_size, text_config=None):
    return _modules.make_llm(dict(text_config or TEXT_CONFIG_BASE, num_key_value_heads=kv_heads,
                                  vocab_size=vocab_size, max_position_embeddings=2048,
                                  tie_word_embeddings=False), same_dtype_rmsnorm=True)


def make_fusion(fx, tactile=None, towers=None, llm_dim=LLM_DIM):
    tactile, towers = tactile or TACTILE, towers or VISION_TOWERS
    vision_dim = sum(t["embed_dim"] for t in towers)
    z_dim = tactile["embed_dim"]
    root = nn.Module()
    if fx.fusion == "film":
        root.film = nn.Module()
        for tname, tcfg in zip(TOWER_NAMES, towers):
            tower = nn.Module()
            tower.blocks = nn.ModuleDict({
                str(n): FilmGenerator(z_dim, tcfg["embed_dim"], fx.film["hidden_dim"])
                for n in fx.film["blocks"][tname]})
            setattr(root.film, tname, tower)
    elif fx.fusion == "concat":
        root.tactile_projector = TwoLayer(z_dim, fx.concat["hidden_dim"], llm_dim)
    elif fx.fusion == "cross_attn":
        ca = nn.Module()
        ca.tactile_proj = nn.Linear(z_dim, vision_dim)
        ca.blocks = nn.ModuleList([
            CrossAttnBlock(vision_dim, fx.cross_attn["num_heads"], fx.cross_attn["mlp_ratio"])
            for _ in range(fx.cross_attn["num_blocks"])])
        root.cross_attn = ca
    return root


def rope_cos_sin(head_dim, theta, positions):
    inv = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=F64) / head_dim))
    ang = positions.to(F64)[:, None] * inv[None]
    emb = torch.cat([ang, ang], dim=-1)
    return emb.cos()[None], emb.sin()[None]


# ---------------------------------------------------------------------------------------------
# Random weights
# ---------------------------------------------------------------------------------------------

NORM_TYPES = (nn.LayerNorm, LlamaRMSNorm)


def randomize(module, gen, linear_gain=1.0, skip=()):
    """Overwrite every parameter so no norm, scale or bias is the identity or zero."""
    def randn(shape):
        return torch.randn(shape, generator=gen, dtype=torch.float32)

    for mname, mod in module.named_modules():
        for pname, p in mod.named_parameters(recurse=False):
            full = f"{mname}.{pname}" if mname else pname
            if full in skip:
                continue
            with torch.no_grad():
                if isinstance(mod, NORM_TYPES) and pname == "weight":
                    v = 1.0 + 0.2 * randn(p.shape)
                elif pname == "gamma":                      # timm LayerScale
                    v = 0.5 + torch.rand(p.shape, generator=gen)
                elif pname in ("pos_embed", "cls_token", "reg_token", "latent"):
                    v = 0.5 * randn(p.shape)
                elif pname == "bias" or p.ndim == 1:
                    v = 0.1 * randn(p.shape)
                elif isinstance(mod, nn.Embedding):
                    v = 0.5 * randn(p.shape)
                else:
                    fan_in = p[0].numel()
                    v = randn(p.shape) * (linear_gain / math.sqrt(fan_in))
                p.copy_(v)


def quantize_(module, dtype):
    """Round every parameter to the storage dtype, then widen the module to float64."""
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(p.to(dtype).to(torch.float32))
    module.double()


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------

def make_image(rng, size):
    yy, xx = np.mgrid[0:size, 0:size] / (size - 1)
    base = np.stack([255 * xx, 255 * yy, 255 * (1 - xx * yy)], axis=-1)
    img = 0.6 * base + 0.4 * rng.uniform(0, 255, (size, size, 3))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def make_tactile_frame(rng, size, cy, cx):
    # A background-subtracted DIGIT frame: 127 where nothing touches, a soft contact blob.
    yy, xx = np.mgrid[0:size, 0:size]
    blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * (size / 5) ** 2))
    tint = rng.uniform(-90, 90, 3)
    img = 127 + blob[..., None] * tint + rng.normal(0, 6, (size, size, 3))
    return np.clip(np.floor(img), 0, 255).astype(np.uint8)


def make_stats_block(rng):
    def block(dim, mask):
        lo = rng.uniform(-1.0, -0.1, dim)
        hi = rng.uniform(0.1, 1.0, dim)
        d = {
            "mean": ((lo + hi) / 2).tolist(),
            "std": ((hi - lo) / 4).tolist(),
            "max": (hi * 1.2).tolist(),
            "min": (lo * 1.2).tolist(),
            "q99": hi.tolist(),
            "q01": lo.tolist(),
        }
        if mask is not None:
            d["mask"] = mask
        return d

    return block


def save_png(path, arr):
    Image.fromarray(arr).save(path, format="PNG")


def load_png(path):
    return np.array(Image.open(path).convert("RGB"), dtype=np.uint8)


# ---------------------------------------------------------------------------------------------
# The policy step, through the modules
# ---------------------------------------------------------------------------------------------

def _film_forward(blk, gamma, beta, placement):
    def forward(x, attn_mask=None, is_causal=False):
        if placement == "pre_attn":
            x = x + blk.ls1(blk.attn(blk.norm1(x) * (1 + gamma) + beta))
        else:
            x = x + blk.ls1(blk.attn(blk.norm1(x)))
            x = x * (1 + gamma) + beta
        return x + blk.ls2(blk.mlp(blk.norm2(x)))
    return forward


def tower_forward(tower, pixels, film=None, placement=None):
    """OFT: get_intermediate_layers(n={depth - 2}): the output of the second-to-last block,
    without the final norm and without prefix tokens."""
    return tower_forward_batch(tower, pixels, film, placement)[0]


def tower_forward_batch(tower, pixels, film=None, placement=None):
    """tower_forward for a batch of images: [B, patches, D]. A FiLM (gamma, beta) may be
    [D] (one for every image) or [B, 1, D] (one per image)."""
    patched = []
    for n, (g, b) in (film or {}).items():
        tower.blocks[n].forward = _film_forward(tower.blocks[n], g, b, placement)
        patched.append(n)
    try:
        out = tower.get_intermediate_layers(pixels, n=[len(tower.blocks) - 2])[0]
    finally:
        for n in patched:
            del tower.blocks[n].forward
    return out


def normalize(values, lo, hi, mask):
    values, lo, hi = np.asarray(values), np.asarray(lo), np.asarray(hi)
    return np.where(mask, 2 * (values - lo) / (hi - lo + 1e-8) - 1, values)


def bounds(stats, mode):
    return (stats["q01"], stats["q99"]) if mode == "bounds_q99" else (stats["min"], stats["max"])


def run_modules(m, fx, inputs, ids, stats):
    """The whole step with the torch modules in float64."""
    z = t_tokens = None
    if fx.tactile:
        tactile = torch.from_numpy(inputs["tactile6"])[None]
        enc_out = m["tactile"].forward_features(tactile)[0]
        t_tokens = enc_out[m["tactile"].num_prefix_tokens:]
        z = t_tokens.mean(0)

    film = {name: {} for name in TOWER_NAMES}
    if fx.fusion == "film":
        for tname in TOWER_NAMES:
            for n, gen in getattr(m["fusion"].film, tname).blocks.items():
                film[tname][int(n)] = gen(z)

    lm = m["llm"]
    ka = CHUNK * ACTION_DIM
    ids_t = torch.tensor(ids)
    n_prompt = len(ids) - ka - 1                                  # len(P), BOS included
    debug = {}
    language = None
    if fx.oftplus:
        # OFT's predict_action: the embeddings of every id outside the action mask (P and
        # </s>), before the action slots are zeroed, averaged over the sequence.
        emb_all = lm.model.embed_tokens(ids_t)
        keep = torch.ones(len(ids), dtype=torch.bool)
        keep[n_prompt:n_prompt + ka] = False
        language = emb_all[keep][None].mean(dim=1)               # [1, llm_dim]
        debug["language_mean_head"] = language[0, :8].tolist()

    patch_tokens = []
    for i, img in enumerate(inputs["images"]):
        x = torch.from_numpy(img).to(F64).permute(2, 0, 1)[None] / 255.0
        feats = []
        for tname, tcfg in zip(TOWER_NAMES, VISION_TOWERS):
            mean = torch.tensor(tcfg["mean"], dtype=F64)[:, None, None]
            std = torch.tensor(tcfg["std"], dtype=F64)[:, None, None]
            if fx.oftplus:
                vit = getattr(m["oftplus"].vision_backbone, tname)
                feats.append(oftplus_tower_forward(vit, (x - mean) / std, language))
            else:
                feats.append(tower_forward(m[tname], (x - mean) / std, film[tname],
                                           fx.film.get("placement")))
            if i == 0:
                debug[f"{tname}_out_row0"] = feats[-1][0, :8].tolist()
        fused = torch.cat(feats, dim=-1)                          # [4, 56]
        if fx.fusion == "cross_attn":
            t = m["fusion"].cross_attn.tactile_proj(t_tokens)
            for blk in m["fusion"].cross_attn.blocks:
                fused = blk(fused, t)
            if i == 0:
                debug["cross_attn_out_row0"] = fused[0, :8].tolist()
        patch_tokens.append(m["projector"](fused))
    extra = patch_tokens
    debug["projected_row0"] = patch_tokens[0][0, :8].tolist()

    if fx.use_proprio:
        lo, hi = bounds(stats["proprio"], fx.normalization)
        mask = np.asarray(stats["proprio"].get("mask", [True] * PROPRIO_DIM))
        p = np.clip(normalize(inputs["proprio"], lo, hi, mask), -1.0, 1.0)
        extra = extra + [m["proprio"](torch.from_numpy(p))[None]]
        debug["proprio_normalized"] = p.tolist()
    if fx.fusion == "concat":
        src = z[None] if fx.concat["tokens"] == "pooled" else t_tokens
        extra = extra + [m["fusion"].tactile_projector(src)]
    patches = torch.cat(extra, dim=0)
    num_patches = patches.shape[0]

    emb = lm.model.embed_tokens(ids_t).clone()
    emb[n_prompt:n_prompt + ka] = 0.0
    seq = torch.cat([emb[:1], patches, emb[1:]], dim=0)[None]

    hidden = llm_forward(lm, seq)
    assert_bidirectional(lm, seq, hidden)
    start = num_patches + (n_prompt - 1)
    act_hidden = hidden[0, start:start + ka]
    normed = m["head"].predict_action(act_hidden)
    debug["action_hidden_row0"] = act_hidden[0, :8].tolist()
    debug["llm_input_sum"] = float(seq.sum())
    return dict(z=z, normalized=normed, num_patches=num_patches, seq_len=seq.shape[1],
                num_prompt_tokens=n_prompt - 1, debug=debug)


def llm_forward(lm, seq):
    cfg = lm.config
    L = seq.shape[1]
    positions = torch.arange(L)
    theta = cfg.rope_parameters["rope_theta"]
    cos, sin = rope_cos_sin(cfg.hidden_size // cfg.num_attention_heads, theta, positions)
    ref_cos, ref_sin = lm.model.rotary_emb(seq.float(), positions[None])
    assert torch.allclose(ref_cos.double(), cos, atol=1e-5)
    assert torch.allclose(ref_sin.double(), sin, atol=1e-5)
    # An explicit all-zero additive mask: SDPA then never takes its is_causal shortcut.
    mask = torch.zeros(1, 1, L, L, dtype=F64)
    h = seq
    for layer in lm.model.layers:
        h = layer(h, attention_mask=mask, position_ids=positions[None],
                  position_embeddings=(cos, sin))
    return lm.model.norm(h)


def assert_bidirectional(lm, seq, hidden):
    poked = seq.clone()
    poked[0, -1] += 1.0
    first = llm_forward(lm, poked)[0, 0]
    assert (first - hidden[0, 0]).abs().max() > 1e-6, "LLM attention is causal"


# ---------------------------------------------------------------------------------------------
# The policy step again, from the files alone (numpy float64)
# ---------------------------------------------------------------------------------------------

def _np(t):
    return t.to(F64).numpy()


def np_load_dir(d):
    idx = json.loads((d / "model.safetensors.index.json").read_text())
    W = {}
    for shard in sorted(set(idx["weight_map"].values())):
        for k, v in load_file(d / shard).items():
            assert idx["weight_map"][k] == shard
            W[k] = _np(v)
    assert set(W) == set(idx["weight_map"])
    tact = ({k: _np(v) for k, v in load_file(d / "tactile_encoder.safetensors").items()}
            if (d / "tactile_encoder.safetensors").exists() else {})
    fusion = ({k: _np(v) for k, v in load_file(d / "fusion.safetensors").items()}
              if (d / "fusion.safetensors").exists() else {})

    def pt(name):
        sd = torch.load(d / name, map_location="cpu", weights_only=True)
        return {k.removeprefix("module."): _np(v) for k, v in sd.items()}

    head = pt("action_head--100_checkpoint.pt")
    proprio = (pt("proprio_projector--100_checkpoint.pt")
               if (d / "proprio_projector--100_checkpoint.pt").exists() else None)
    backbone = (pt("vision_backbone--100_checkpoint.pt")
                if (d / "vision_backbone--100_checkpoint.pt").exists() else None)
    return W, tact, fusion, head, proprio, backbone


def np_ln(x, w, b, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


_erf = np.vectorize(math.erf)


def np_gelu(x):
    return 0.5 * x * (1 + _erf(x / math.sqrt(2)))


def np_gelu_tanh(x):
    return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x ** 3)))


def np_lin(W, p, x):
    y = x @ W[p + ".weight"].T
    return y + W[p + ".bias"] if p + ".bias" in W else y


def np_softmax(s):
    s = s - s.max(-1, keepdims=True)
    e = np.exp(s)
    return e / e.sum(-1, keepdims=True)


def np_patchify(x, w, b):
    D, C, p, _ = w.shape
    _, H, Wd = x.shape
    gh, gw = H // p, Wd // p
    cols = x.reshape(C, gh, p, gw, p).transpose(1, 3, 0, 2, 4).reshape(gh * gw, C * p * p)
    return cols @ w.reshape(D, -1).T + b


def np_vit_block(W, p, x, heads, act, ls, film=None, placement=None, eps=1e-6):
    D = x.shape[-1]
    h = np_ln(x, W[p + "norm1.weight"], W[p + "norm1.bias"], eps)
    if film is not None and placement == "pre_attn":
        h = h * (1 + film[0]) + film[1]
    qkv = np_lin(W, p + "attn.qkv", h).reshape(-1, 3, heads, D // heads).transpose(1, 2, 0, 3)
    q, k, v = qkv
    a = np_softmax(q @ k.transpose(0, 2, 1) / math.sqrt(D // heads)) @ v
    a = np_lin(W, p + "attn.proj", a.transpose(1, 0, 2).reshape(-1, D))
    x = x + (W[p + ls[0]] * a if ls else a)
    if film is not None and placement == "post_attn":
        x = x * (1 + film[0]) + film[1]
    h = np_ln(x, W[p + "norm2.weight"], W[p + "norm2.bias"], eps)
    mlp = np_lin(W, p + "mlp.fc2", act(np_lin(W, p + "mlp.fc1", h)))
    return x + (W[p + ls[1]] * mlp if ls else mlp)


def np_tower(W, pfx, cfg, img_u8, film, placement):
    x = img_u8.astype(np.float64).transpose(2, 0, 1) / 255.0
    x = (x - np.array(cfg["mean"])[:, None, None]) / np.array(cfg["std"])[:, None, None]
    tok = np_patchify(x, W[pfx + "patch_embed.proj.weight"], W[pfx + "patch_embed.proj.bias"])
    tok = tok + W[pfx + "pos_embed"][0]
    prefix = []
    if cfg["class_token"]:
        prefix.append(W[pfx + "cls_token"][0])
    if cfg["reg_tokens"]:
        prefix.append(W[pfx + "reg_token"][0])
    x = np.concatenate(prefix + [tok], axis=0)
    act = np_gelu if cfg["act"] == "gelu" else np_gelu_tanh
    ls = ("ls1.scale_factor", "ls2.scale_factor") if cfg["layerscale"] else None
    for i in range(cfg["depth"] - 1):
        x = np_vit_block(W, f"{pfx}blocks.{i}.", x, cfg["num_heads"], act, ls,
                         film.get(i), placement)
    return x[len(x) - PATCHES_PER_IMAGE:]


def np_sparsh(T, t6):
    c = TACTILE
    tok = np_patchify(t6, T["patch_embed.proj.weight"], T["patch_embed.proj.bias"])
    tok = tok + sparsh_sinpos(c["img_size"] // c["patch_size"], c["embed_dim"])
    x = np.concatenate([T["register_tokens"][0], tok], axis=0)
    for i in range(c["depth"]):
        x = np_vit_block(T, f"blocks.{i}.", x, c["num_heads"], np_gelu,
                         ("ls1.gamma", "ls2.gamma"))
    x = np_ln(x, T["norm.weight"], T["norm.bias"], 1e-6)
    tokens = x[c["num_register_tokens"]:]
    return tokens, tokens.mean(0)


def np_rms(x, w, eps):
    return x / np.sqrt((x ** 2).mean(-1, keepdims=True) + eps) * w


def np_llama(W, tc, x):
    nh, nkv = tc["num_attention_heads"], tc["num_key_value_heads"]
    hd = tc["hidden_size"] // nh
    eps = tc["rms_norm_eps"]
    L = x.shape[0]
    inv = 1.0 / (tc["rope_theta"] ** (np.arange(0, hd, 2) / hd))
    ang = np.arange(L)[:, None] * inv[None]
    cos, sin = np.cos(np.concatenate([ang, ang], 1)), np.sin(np.concatenate([ang, ang], 1))

    def rope(t):                                   # t: [heads, L, hd]
        rot = np.concatenate([-t[..., hd // 2:], t[..., :hd // 2]], axis=-1)
        return t * cos + rot * sin

    for i in range(tc["num_hidden_layers"]):
        p = f"language_model.model.layers.{i}."
        h = np_rms(x, W[p + "input_layernorm.weight"], eps)
        q = rope((h @ W[p + "self_attn.q_proj.weight"].T).reshape(L, nh, hd).transpose(1, 0, 2))
        k = rope((h @ W[p + "self_attn.k_proj.weight"].T).reshape(L, nkv, hd).transpose(1, 0, 2))
        v = (h @ W[p + "self_attn.v_proj.weight"].T).reshape(L, nkv, hd).transpose(1, 0, 2)
        kv_of = np.arange(nh) // (nh // nkv)
        att = np_softmax(q @ k[kv_of].transpose(0, 2, 1) / math.sqrt(hd)) @ v[kv_of]
        x = x + att.transpose(1, 0, 2).reshape(L, -1) @ W[p + "self_attn.o_proj.weight"].T
        h = np_rms(x, W[p + "post_attention_layernorm.weight"], eps)
        g = h @ W[p + "mlp.gate_proj.weight"].T
        u = h @ W[p + "mlp.up_proj.weight"].T
        x = x + ((g / (1 + np.exp(-g))) * u) @ W[p + "mlp.down_proj.weight"].T
    return np_rms(x, W["language_model.model.norm.weight"], eps)


def np_oftplus(W, VB, language, ablate=None):
    """Apply an OFT+ vision_backbone file: every tower tensor it holds replaces the one in
    model.safetensors (`blocks.n.block.` is the wrapped block), LoRA merged as
    W = base + (alpha/r)·B·A with r read from lora_A and alpha = min(r, 16), and the language
    FiLM (gamma, beta) = (scale(a), shift(a)) of every block. `ablate` perturbs the step:
    "no_lora" (B = 0), "no_film", "no_replace" (the non-block tower tensors of
    model.safetensors kept)."""
    W = dict(W)
    film = {t: {} for t in TOWER_NAMES}
    seen = set()
    for k, v in VB.items():
        tname, rest = re.fullmatch(r"vision_backbone\.(featurizer|fused_featurizer)\.(.+)",
                                   k).groups()
        fm = re.fullmatch(r"blocks\.(\d+)\.(scale|shift)\.(weight|bias)", rest)
        if fm or ".lora_A." in rest or ".lora_B." in rest:
            continue
        name = re.sub(r"^blocks\.(\d+)\.block\.", r"blocks.\1.", rest)
        if ".base_layer." in rest:
            name = name.replace(".base_layer.", ".")
            if rest.endswith(".weight"):
                stem = k[: -len(".base_layer.weight")]
                A, B = VB[stem + ".lora_A.default.weight"], VB[stem + ".lora_B.default.weight"]
                r = A.shape[0]
                if ablate != "no_lora":
                    v = v + (min(r, 16) / r) * (B @ A)
        key = f"vision_backbone.{tname}.{name}"
        assert key in W, f"{k} replaces nothing in model.safetensors ({key})"
        assert W[key].shape == v.shape, key
        seen.add(key)
        if ablate == "no_replace" and not name.startswith("blocks."):
            continue
        W[key] = v
    missing = [k for k in W if k.startswith("vision_backbone.") and k not in seen]
    assert not missing, f"tower tensors the vision_backbone file lacks: {missing[:4]}"
    if ablate != "no_film":
        for k in VB:
            fm = re.fullmatch(r"vision_backbone\.(\w+)\.blocks\.(\d+)\.scale\.weight", k)
            if fm:
                p = k[: -len("scale.weight")]
                film[fm.group(1)][int(fm.group(2))] = (np_lin(VB, p + "scale", language),
                                                       np_lin(VB, p + "shift", language))
    return W, film


def run_numpy(d, ids, swap_frames=False, fusion=None, oftplus_ablate=None):
    """Recompute the step from the directory's files as a runtime would read them.
    `swap_frames`, `fusion` and `oftplus_ablate` perturb the step, to check the fixture is
    sensitive to them."""
    cfg = json.loads((d / "config.json").read_text())
    tac = json.loads((d / "tacfilm.json").read_text())
    stats = json.loads((d / "dataset_statistics.json").read_text())[tac["unnorm_key"]]
    exp = json.loads((d / "expected.json").read_text())
    W, T, Fu, H, P, VB = np_load_dir(d)
    tc = cfg["text_config"]
    K, A = tac["num_actions_chunk"], tac["action_dim"]
    n_prompt = len(ids) - K * A - 1

    t_tokens = z = None
    if "tactile_encoder" in tac:
        frames = [load_png(d / exp["tactile"]), load_png(d / exp["tactile_prev"])]
        t6 = (np.concatenate(frames[::-1] if swap_frames else frames, axis=-1)
              .astype(np.float64).transpose(2, 0, 1) / 255.0)
        t_tokens, z = np_sparsh(T, t6)

    film = {n: {} for n in TOWER_NAMES}
    placement = tac.get("film", {}).get("placement")
    if VB is not None:
        rows = np.asarray(ids[:n_prompt] + ids[n_prompt + K * A:])
        language = W["language_model.model.embed_tokens.weight"][rows].mean(0)
        W, film = np_oftplus(W, VB, language, oftplus_ablate)
        placement = "post_attn"
    fusion = fusion or tac["fusion"]
    if fusion == "film":
        for tname, tcfg in zip(TOWER_NAMES, tac["vision_towers"]):
            D = tcfg["embed_dim"]
            for n in tac["film"]["blocks"][tname]:
                p = f"film.{tname}.blocks.{n}."
                out = (np_lin(Fu, p + "proj", z) if tac["film"]["hidden_dim"] == 0 else
                       np_lin(Fu, p + "fc2", np_gelu(np_lin(Fu, p + "fc1", z))))
                film[tname][n] = (out[:D], out[D:])

    tokens = []
    for name in exp["images"]:
        img = load_png(d / name)
        fused = np.concatenate([
            np_tower(W, f"vision_backbone.{tname}.", tcfg, img, film[tname], placement)
            for tname, tcfg in zip(TOWER_NAMES, tac["vision_towers"])], axis=-1)
        if fusion == "cross_attn":
            ca = tac["cross_attn"]
            t = np_lin(Fu, "cross_attn.tactile_proj", t_tokens)
            for i in range(ca["num_blocks"]):
                p = f"cross_attn.blocks.{i}."
                hq = np_ln(fused, Fu[p + "norm_q.weight"], Fu[p + "norm_q.bias"], 1e-5)
                hk = np_ln(t, Fu[p + "norm_kv.weight"], Fu[p + "norm_kv.bias"], 1e-5)
                nh = ca["num_heads"]
                hd = fused.shape[-1] // nh
                q = np_lin(Fu, p + "attn.q_proj", hq).reshape(-1, nh, hd).transpose(1, 0, 2)
                k = np_lin(Fu, p + "attn.k_proj", hk).reshape(-1, nh, hd).transpose(1, 0, 2)
                v = np_lin(Fu, p + "attn.v_proj", hk).reshape(-1, nh, hd).transpose(1, 0, 2)
                a = np_softmax(q @ k.transpose(0, 2, 1) / math.sqrt(hd)) @ v
                fused = fused + np_lin(Fu, p + "attn.out_proj",
                                       a.transpose(1, 0, 2).reshape(len(fused), -1))
                hm = np_ln(fused, Fu[p + "norm_mlp.weight"], Fu[p + "norm_mlp.bias"], 1e-5)
                fused = fused + np_lin(Fu, p + "mlp.fc2", np_gelu(np_lin(Fu, p + "mlp.fc1", hm)))
        x = np_gelu(np_lin(W, "projector.fc1", fused))
        x = np_gelu(np_lin(W, "projector.fc2", x))
        tokens.append(np_lin(W, "projector.fc3", x))

    lo, hi = bounds(stats["proprio"], tac["normalization"])
    if exp["proprio"] is not None:
        mask = np.asarray(stats["proprio"].get("mask", [True] * len(lo)))
        p = np.clip(normalize(exp["proprio"], lo, hi, mask), -1, 1)
        tokens.append(np_lin(P, "fc2", np_gelu(np_lin(P, "fc1", p)))[None])
    if fusion == "concat":
        src = z[None] if tac["concat"]["tokens"] == "pooled" else t_tokens
        tokens.append(np_lin(Fu, "tactile_projector.fc2",
                             np_gelu(np_lin(Fu, "tactile_projector.fc1", src))))
    patches = np.concatenate(tokens, axis=0)

    emb = W["language_model.model.embed_tokens.weight"][np.asarray(ids)].copy()
    emb[n_prompt:n_prompt + K * A] = 0.0
    seq = np.concatenate([emb[:1], patches, emb[1:]], axis=0)
    hidden = np_llama(W, tc, seq)
    start = len(patches) + n_prompt - 1
    x = hidden[start:start + K * A].reshape(K, -1)

    x = np_ln(x, H["model.layer_norm1.weight"], H["model.layer_norm1.bias"], 1e-5)
    x = np.maximum(np_lin(H, "model.fc1", x), 0)
    for j in range(2):
        p = f"model.mlp_resnet_blocks.{j}.ffn."
        h = np_ln(x, H[p + "0.weight"], H[p + "0.bias"], 1e-5)
        x = x + np.maximum(np_lin(H, p + "1", h), 0)
    x = np_ln(x, H["model.layer_norm2.weight"], H["model.layer_norm2.bias"], 1e-5)
    normed = np_lin(H, "model.fc2", x)

    a_lo, a_hi = bounds(stats["action"], tac["normalization"])
    a_mask = np.asarray(stats["action"].get("mask", [True] * A))
    actions = np.where(a_mask, 0.5 * (normed + 1) * (np.asarray(a_hi) - np.asarray(a_lo) + 1e-8)
                       + np.asarray(a_lo), normed)
    return dict(z=z, normalized=normed, actions=actions, num_patches=len(patches),
                seq_len=len(seq))


# ---------------------------------------------------------------------------------------------
# Writing one fixture
# ---------------------------------------------------------------------------------------------

def prefixed(prefix, sd):
    return {prefix + k: v for k, v in sd.items()}


def storage(t, dtype):
    return t.detach().to(dtype).contiguous().clone()


def tower_state(tower):
    sd = tower.state_dict()
    # OpenVLA-OFT's checkpoints name timm's LayerScale parameter `scale_factor`.
    return {re.sub(r"\.ls([12])\.gamma$", r".ls\1.scale_factor", k): v for k, v in sd.items()}


def write_sharded(d, tensors):
    """Two shards like a published checkpoint: the vision side, the projector and the first
    half of the LLM in the first, the rest in the second."""
    first_prefixes = ("vision_backbone.", "projector.", "language_model.model.embed_tokens.",
                      "language_model.model.layers.0.")
    shards = [{}, {}]
    for k in sorted(tensors):
        shards[0 if k.startswith(first_prefixes) else 1][k] = tensors[k]
    names = [f"model-0000{i + 1}-of-00002.safetensors" for i in range(2)]
    weight_map, total = {}, 0
    for name, shard in zip(names, shards):
        save_file(shard, d / name, metadata={"format": "pt"})
        for k, v in shard.items():
            weight_map[k] = name
            total += v.numel() * v.element_size()
    index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
    write_json(d / "model.safetensors.index.json", index)


def write_json(path, obj):
    path.write_text(json.dumps(obj, indent=2, ensure_ascii=False) + "\n")


def build_fixture(fx: Fixture, out_root: Path, tok_text, tokenizer, vocab):
    d = out_root / fx.name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    sdtype = torch.bfloat16 if fx.dtype == "bf16" else torch.float32

    torch.manual_seed(fx.seed)
    m = {}
    for tname, tcfg in zip(TOWER_NAMES, VISION_TOWERS):
        m[tname] = make_tower(tcfg)
    m["projector"] = FusedProjector(VISION_DIM, LLM_DIM)
    m["llm"] = make_llm(fx.kv_heads, len(vocab))
    m["head"] = L1RegressionActionHead(LLM_DIM, ACTION_DIM)
    m["proprio"] = ProprioProjector(PROPRIO_DIM, LLM_DIM)
    m["tactile"] = make_tactile_encoder()
    m["fusion"] = make_fusion(fx)
    if fx.oftplus:
        m["oftplus"] = make_oftplus_backbone(fx)

    # The base model is the same in every fixture (each module from its own generator, so a
    # shape change in one, like the GQA LLM, leaves the others alone): fixtures then differ only
    # in what they test, and identical weight files are stored once by git. The fusion
    # weights, statistics and inputs come from the fixture's own seed.
    for i, key in enumerate(BASE_MODULES):
        randomize(m[key], torch.Generator().manual_seed(BASE_SEED + i),
                  linear_gain=0.3 if key == "head" else 1.0,
                  skip=("pos_embed",) if key == "tactile" else ())
    randomize(m["fusion"], torch.Generator().manual_seed(fx.seed), linear_gain=1.0)
    for mod in m.values():
        quantize_(mod, sdtype)
        mod.eval()
    # The position table is computed, never stored: keep it exact rather than rounded.
    grid = TACTILE["img_size"] // TACTILE["patch_size"]
    with torch.no_grad():
        m["tactile"].pos_embed.copy_(
            torch.from_numpy(sparsh_sinpos(grid, TACTILE["embed_dim"]))[None])

    # ---- weights
    model_tensors = {}
    for tname in TOWER_NAMES:
        model_tensors.update(prefixed(f"vision_backbone.{tname}.", tower_state(m[tname])))
    model_tensors.update(prefixed("projector.", m["projector"].state_dict()))
    model_tensors.update(prefixed("language_model.", m["llm"].state_dict()))
    write_sharded(d, {k: storage(v, sdtype) for k, v in model_tensors.items()})

    if fx.tactile:
        tact = {k: v for k, v in m["tactile"].state_dict().items() if k != "pos_embed"}
        tact["register_tokens"] = tact.pop("reg_token")
        nb = math.ceil(TACTILE["embed_dim"] / 4)
        tact["pos_embed.frequency_bands"] = 10000.0 ** (-torch.arange(nb, dtype=F64) / nb)
        save_file({k: storage(v, sdtype) for k, v in sorted(tact.items())},
                  d / "tactile_encoder.safetensors", metadata={"format": "pt"})
    if fx.fusion != "none":
        save_file({k: storage(v, sdtype) for k, v in sorted(m["fusion"].state_dict().items())},
                  d / "fusion.safetensors", metadata={"format": "pt"})

    def save_pt(module, name):
        wrapped = DDPWrapper(module) if fx.ddp_prefix else module
        sd = wrapped.state_dict()
        meta = getattr(sd, "_metadata", None)
        # LayerScale's `gamma` is `scale_factor` in OFT's patched towers.
        out = collections.OrderedDict(
            (re.sub(r"\.ls([12])\.gamma$", r".ls\1.scale_factor", k), storage(v, sdtype))
            for k, v in sd.items())
        if meta is not None:
            out._metadata = meta
        torch.save(out, d / name)

    save_pt(m["head"], "action_head--100_checkpoint.pt")
    if fx.use_proprio:
        save_pt(m["proprio"], "proprio_projector--100_checkpoint.pt")
    if fx.oftplus:
        save_pt(m["oftplus"], "vision_backbone--100_checkpoint.pt")

    # ---- configs
    rng = np.random.default_rng(fx.seed)
    block = make_stats_block(rng)
    stats = {UNNORM_KEY: {
        "action": block(ACTION_DIM, [True, True, False]),
        "proprio": block(PROPRIO_DIM, fx.proprio_mask),
        "num_transitions": 12345,
        "num_trajectories": 67,
    }}
    write_json(d / "dataset_statistics.json", stats)
    text_config = dict(TEXT_CONFIG_BASE, num_key_value_heads=fx.kv_heads, vocab_size=len(vocab),
                       model_type="llama", max_position_embeddings=2048,
                       torch_dtype="bfloat16" if fx.dtype == "bf16" else "float32")
    config = {
        "architectures": ["OpenVLAForActionPrediction"],
        "model_type": "openvla",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "timm_model_ids": TIMM_MODEL_IDS,
        "timm_override_act_layers": [None, None],
        "image_sizes": [VISION_TOWERS[0]["img_size"], VISION_TOWERS[1]["img_size"]],
        "use_fused_vision_backbone": True,
        "llm_max_length": 2048,
        "n_action_bins": 256,
        "pad_to_multiple_of": 0,
        "output_projector_states": False,
        "norm_stats": stats,
        "text_config": text_config,
        "torch_dtype": "bfloat16" if fx.dtype == "bf16" else "float32",
    }
    write_json(d / "config.json", config)
    (d / "tokenizer.json").write_text(tok_text)
    write_json(d / "tokenizer_config.json", TOKENIZER_CONFIG)

    tacfilm = {
        "fusion": fx.fusion,
        "num_actions_chunk": CHUNK,
        "action_dim": ACTION_DIM,
        "proprio_dim": PROPRIO_DIM,
        "num_images": fx.num_images,
        "normalization": fx.normalization,
        "unnorm_key": UNNORM_KEY,
        "tactile_encoder": TACTILE,
        "vision_towers": VISION_TOWERS,
    }
    if not fx.tactile:
        del tacfilm["tactile_encoder"]
    for key in ("film", "concat", "cross_attn"):
        if fx.fusion == key:
            tacfilm[key] = getattr(fx, key)
    write_json(d / "tacfilm.json", tacfilm)

    # ---- inputs
    images = [make_image(rng, VISION_TOWERS[0]["img_size"]) for _ in range(fx.num_images)]
    size = TACTILE["img_size"]
    if fx.tactile:
        tac_now = make_tactile_frame(rng, size, 0.4 * size, 0.6 * size)
        tac_prev = make_tactile_frame(rng, size, 0.5 * size, 0.5 * size)
    image_names = [f"image{i}.png" for i in range(fx.num_images)]
    for name, img in zip(image_names, images):
        save_png(d / name, img)
    if fx.tactile:
        save_png(d / "tactile.png", tac_now)
        save_png(d / "tactile_prev.png", tac_prev)
    lo, hi = np.asarray(stats[UNNORM_KEY]["proprio"]["q01"]), \
        np.asarray(stats[UNNORM_KEY]["proprio"]["q99"])
    proprio = rng.uniform(lo, hi)
    proprio[1] = hi[1] + 0.3           # outside the bounds: exercises the clip
    proprio = [float(round(v, 6)) for v in proprio]
    inputs = dict(
        images=[load_png(d / n) for n in image_names],
        tactile6=(np.concatenate([load_png(d / "tactile.png"), load_png(d / "tactile_prev.png")],
                                 axis=-1).astype(np.float64).transpose(2, 0, 1) / 255.0
                  if fx.tactile else None),
        proprio=np.asarray(proprio),
    )

    prompt, p_ids = prompt_ids(tokenizer, vocab, fx.instruction)
    ids = p_ids + [PLACEHOLDER_ID] * (CHUNK * ACTION_DIM) + [STOP_ID]

    with torch.no_grad():
        res = run_modules(m, fx, inputs, ids, stats[UNNORM_KEY])
    normed = res["normalized"].numpy()
    a_stats = stats[UNNORM_KEY]["action"]
    a_lo, a_hi = map(np.asarray, bounds(a_stats, fx.normalization))
    actions = np.where(a_stats["mask"], 0.5 * (normed + 1) * (a_hi - a_lo + 1e-8) + a_lo, normed)

    expected = {
        "prompt": prompt,
        "images": image_names,
        "tactile": "tactile.png" if fx.tactile else None,
        "tactile_prev": "tactile_prev.png" if fx.tactile else None,
        "proprio": proprio if fx.use_proprio else None,
        "input_ids": ids,
        "num_patches": res["num_patches"],
        "num_prompt_tokens": res["num_prompt_tokens"],
        "normalized_actions": normed.tolist(),
        "actions": actions.tolist(),
        "weights_dtype": fx.dtype,
        "tactile_z": res["z"].tolist() if fx.tactile else None,
        "notes": fx.notes,
        "debug": res["debug"],
    }
    write_json(d / "expected.json", expected)

    # ---- the independent check, from the files just written
    ref = run_numpy(d, ids)
    assert ref["num_patches"] == res["num_patches"] and ref["seq_len"] == res["seq_len"]
    compared = [("normalized_actions", ref["normalized"], normed),
                ("actions", ref["actions"], actions)]
    if fx.tactile:
        compared.append(("tactile_z", ref["z"], res["z"].numpy()))
    for key, a, b in compared:
        err = np.abs(a - b).max()
        assert err < 1e-10, f"{fx.name}: {key} differs between the two references by {err}"
    # A runtime that drops the fusion or feeds the two tactile frames in the wrong order must
    # fail this fixture by a clear margin.
    checks = []
    if fx.tactile:
        swapped = np.abs(run_numpy(d, ids, swap_frames=True)["normalized"] - normed).max()
        if fx.fusion == "none":
            assert swapped < 1e-12, swapped
        else:
            assert swapped > 2e-3, f"{fx.name}: frame order changes the actions by only {swapped}"
        checks.append(f"frames swapped: {swapped:.1e}")
    if fx.fusion in ("film", "cross_attn"):
        unfused = np.abs(run_numpy(d, ids, fusion="none")["normalized"] - normed).max()
        assert unfused > 1e-2, f"{fx.name}: the fusion changes the actions by only {unfused}"
        checks.append(f"fusion off: {unfused:.1e}")
    if fx.oftplus:
        # Likewise a runtime that drops the LoRA, the language FiLM, or the file's
        # replacement of the non-block tower tensors.
        for ablate, what in (("no_lora", "LoRA B = 0"), ("no_film", "FiLM off"),
                             ("no_replace", "tower tensors not replaced")):
            dev = np.abs(run_numpy(d, ids, oftplus_ablate=ablate)["normalized"] - normed).max()
            assert dev > 1e-2, f"{fx.name}: {what} changes the actions by only {dev}"
            checks.append(f"{what}: {dev:.1e}")

    size_kb = sum(f.stat().st_size for f in d.iterdir()) / 1024
    print(f"{fx.name:20s} L={res['seq_len']:3d} K={CHUNK} A={ACTION_DIM} "
          f"num_patches={res['num_patches']} prompt={res['num_prompt_tokens']} "
          f"max|norm action|={np.abs(normed).max():.4f} size={size_kb:.0f} KiB "
          f"({', '.join(checks)})")


# ---------------------------------------------------------------------------------------------
# Training fixtures (--train): one step's gradients and three AdamW steps, from float64 autograd
# ---------------------------------------------------------------------------------------------
#
# Smaller shapes than the inference fixtures (each directory stays well under 1 MB): towers of
# width 16 and 12 with 7 px patches on 14 px images (2x2 patches, as above), a Sparsh encoder
# of width 16 with 8 px patches on 16 px frames, a Llama of width 32. K, A and P are the
# inference fixtures' (4, 3, 5).

TRAIN_DIR = "train"
TRAIN_BASE_SEED = 2000
TRAIN_B = 2
TRAIN_LORA_R = 4
TRAIN_LORA_ALPHA = min(TRAIN_LORA_R, 16)     # OFT's rule
TRAIN_STEPS = 3
TRAIN_OPT = dict(lr=5e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01)
TRAIN_LLM_DIM = 32
TRAIN_TOWERS = [
    dict(embed_dim=16, depth=3, num_heads=2, mlp_hidden=32, patch_size=7, img_size=14,
         class_token=True, reg_tokens=4, layerscale=True, act="gelu",
         mean=DINO_MEAN, std=DINO_STD),
    dict(embed_dim=12, depth=3, num_heads=2, mlp_hidden=24, patch_size=7, img_size=14,
         class_token=False, reg_tokens=0, layerscale=False, act="gelu_tanh",
         mean=SIGLIP_MEAN, std=SIGLIP_STD),
]
TRAIN_VISION_DIM = sum(t["embed_dim"] for t in TRAIN_TOWERS)   # 28
TRAIN_TACTILE = dict(kind="sparsh", embed_dim=16, depth=2, num_heads=2, patch_size=8,
                     img_size=16, in_chans=6, mlp_ratio=4.0, num_register_tokens=1,
                     layerscale=True, frame_stride=5)
TRAIN_TEXT = dict(hidden_size=TRAIN_LLM_DIM, num_hidden_layers=2, num_attention_heads=4,
                  intermediate_size=64, rms_norm_eps=1e-6, rope_theta=10000.0)
TRAIN_TOWER_LINEARS = ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
TRAIN_LLAMA_LINEARS = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj",
                       "self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")


@dataclass
class TrainCase:
    name: str
    seed: int
    fusion: str
    instructions: tuple               # one per sample; they tokenize to the same length
    num_images: int = 1
    kv_heads: int = 4
    dtype: str = "f32"                # storage dtype of the base and every weight file
    tactile: bool = True
    head_ext: str = "pt"              # action head / proprio projector: .pt or .safetensors
    film: dict = field(default_factory=dict)
    concat: dict = field(default_factory=dict)
    cross_attn: dict = field(default_factory=dict)
    notes: str = ""


# Pairs of instructions whose prompts have the same number of ids (18, 19, 25).
_P18 = ("Insert the peg into the hole", "Pick up the red block")
_P19 = ("Push the BLUE cube to the left", "Wipe the table with the sponge")
_P25 = ("Turn the knob to 90\u00b0", "slide the block towards the robot")
_FILM_PRE = dict(placement="pre_attn", hidden_dim=0,
                 blocks={"featurizer": [0, 1], "fused_featurizer": [1]})

TRAIN_CASES = [
    TrainCase("none", 201, "none", _P18, tactile=False,
              notes="vision only with proprio: no tactile encoder, no fusion file, no "
                    "batch.tactile"),
    TrainCase("film_pre", 202, "film", _P19, num_images=2, film=_FILM_PRE,
              notes="TacFiLM pre_attn, hidden_dim 0, blocks featurizer [0, 1], "
                    "fused_featurizer [1]; 2 images share each sample's (gamma, beta)"),
    TrainCase("film_hidden", 203, "film", _P25, kv_heads=2, head_ext="safetensors",
              film=dict(placement="post_attn", hidden_dim=8,
                        blocks={"featurizer": [1], "fused_featurizer": [0, 1]}),
              notes="FiLM post_attn with a 2-layer generator (hidden 8); GQA (2 KV heads); "
                    "action head and proprio projector as .safetensors"),
    TrainCase("concat_pooled", 204, "concat", _P18,
              concat=dict(tokens="pooled", hidden_dim=24),
              notes="TactileConcat, the pooled embedding: 1 token after proprio"),
    TrainCase("concat_patches", 205, "concat", _P19, num_images=2,
              concat=dict(tokens="patches", hidden_dim=20),
              notes="TactileConcat, every tactile token (4) after proprio; 2 images"),
    TrainCase("cross_attn", 206, "cross_attn", _P25, num_images=2,
              cross_attn=dict(num_blocks=2, num_heads=2, mlp_ratio=2.0),
              notes="cross-attention from each image's fused patches to the projected "
                    "tactile tokens; 2 images"),
    TrainCase("film_pre_bf16", 202, "film", _P19, num_images=2, dtype="bf16",
              film=_FILM_PRE,
              notes="film_pre with every tensor of every weight file rounded to bf16 (the "
                    "adapter stays f32); references from the bf16 values widened to float64"),
]


def train_stats(rng):
    """Proprio and action statistics with min < q01 < q99 < max and the mask written out (all
    true for proprio, all but the gripper for actions), so model.md §5's and training.md §2's
    normalisation formulas agree."""
    def block(dim, mask):
        lo = rng.uniform(-1.0, -0.1, dim)
        hi = rng.uniform(0.1, 1.0, dim)
        return {"mean": ((lo + hi) / 2).tolist(), "std": ((hi - lo) / 4).tolist(),
                "max": (hi * 1.2).tolist(), "min": (lo * 1.2).tolist(),
                "q99": hi.tolist(), "q01": lo.tolist(), "mask": mask}
    return {"action": block(ACTION_DIM, [True] * (ACTION_DIM - 1) + [False]),
            "proprio": block(PROPRIO_DIM, [True] * PROPRIO_DIM),
            "num_transitions": 2, "num_trajectories": 1}


def train_normalize_proprio(p, s):
    """training.md §2 (bounds_q99): where(mask, clip(2(p - q01)/(q99 - q01 + 1e-8) - 1, -1, 1),
    p), then 0 where min == max. Checked against model.md §5's inference formula (clip on every
    dimension), which agrees for these statistics."""
    lo, hi = np.asarray(s["q01"]), np.asarray(s["q99"])
    mask = np.asarray(s["mask"])
    x = np.where(mask, np.clip(2 * (p - lo) / (hi - lo + 1e-8) - 1, -1, 1), p)
    x = np.where(np.asarray(s["min"]) == np.asarray(s["max"]), 0.0, x)
    assert np.array_equal(x, np.clip(normalize(p, lo, hi, mask), -1, 1))
    return x


def lora_modules(tc: TrainCase):
    """Every module training.md §1 puts LoRA on, by its checkpoint path."""
    mods = []
    for tname, t in zip(TOWER_NAMES, TRAIN_TOWERS):
        for i in range(t["depth"] - 1):
            mods += [f"vision_backbone.{tname}.blocks.{i}.{l}" for l in TRAIN_TOWER_LINEARS]
    mods += [f"projector.fc{i}" for i in (1, 2, 3)]
    for i in range(TRAIN_TEXT["num_hidden_layers"]):
        mods += [f"language_model.model.layers.{i}.{l}" for l in TRAIN_LLAMA_LINEARS]
    if tc.tactile:
        for i in range(TRAIN_TACTILE["depth"]):
            mods += [f"tactile_encoder.blocks.{i}.{l}" for l in TRAIN_TOWER_LINEARS]
    return mods


def _module_of(m, path):
    """The nn.Module (and its parent and attribute) of a checkpoint module path."""
    head, rest = path.split(".", 1)
    if head == "vision_backbone":
        tname, rest = rest.split(".", 1)
        root = m[tname]
    elif head == "projector":
        root = m["projector"]
    elif head == "language_model":
        root = m["llm"]
    else:
        assert head == "tactile_encoder"
        root = m["tactile"]
    *parents, last = rest.split(".")
    parent = root
    for p in parents:
        parent = parent[int(p)] if p.isdigit() else getattr(parent, p)
    return parent, last


def attach_lora(m, mods, gen):
    """Wrap every target Linear in a PEFT-style LoraLinear with random, non-zero A and B
    (f32 values: the adapter file is f32), widened to float64. Returns {module: LoraLinear}."""
    out = {}
    for path in mods:
        parent, attr = _module_of(m, path)
        base = getattr(parent, attr)
        assert isinstance(base, nn.Linear), path
        lora = LoraLinear(base, TRAIN_LORA_R, TRAIN_LORA_ALPHA).double()
        a, b = lora.lora_A["default"].weight, lora.lora_B["default"].weight
        with torch.no_grad():
            a.copy_((torch.randn(a.shape, generator=gen) / math.sqrt(a.shape[1])).double())
            b.copy_((0.5 * torch.randn(b.shape, generator=gen) / math.sqrt(b.shape[1]))
                    .double())
        setattr(parent, attr, lora)
        out[path] = lora
    return out


def train_forward_modules(m, tc: TrainCase, batch, stats):
    """The batched step through the timm / transformers modules, float64. batch: the f32 /
    u8 / i64 tensors as train.safetensors stores them."""
    images = batch["images"]
    B, N = images.shape[:2]
    z = t_tokens = None
    if tc.tactile and tc.fusion != "none":
        enc = m["tactile"].forward_features(batch["tactile"].to(F64))
        t_tokens = enc[:, m["tactile"].num_prefix_tokens:]
        z = t_tokens.mean(1)
    film = {name: {} for name in TOWER_NAMES}
    if tc.fusion == "film":
        for tname in TOWER_NAMES:
            for n, gen in getattr(m["fusion"].film, tname).blocks.items():
                out = gen.proj(z) if hasattr(gen, "proj") else gen.fc2(F.gelu(gen.fc1(z)))
                out = out.repeat_interleave(N, dim=0)[:, None]          # [B*N, 1, 2D]
                film[tname][int(n)] = (out[..., :gen.dim], out[..., gen.dim:])
    x = images.reshape(B * N, *images.shape[2:]).to(F64).permute(0, 3, 1, 2) / 255.0
    feats = []
    for tname, tcfg in zip(TOWER_NAMES, TRAIN_TOWERS):
        mean = torch.tensor(tcfg["mean"], dtype=F64)[:, None, None]
        std = torch.tensor(tcfg["std"], dtype=F64)[:, None, None]
        feats.append(tower_forward_batch(m[tname], (x - mean) / std, film[tname],
                                         tc.film.get("placement")))
    fused = torch.cat(feats, dim=-1)                                 # [B*N, P, 28]
    if tc.fusion == "cross_attn":
        t = m["fusion"].cross_attn.tactile_proj(t_tokens).repeat_interleave(N, dim=0)
        rows = []
        for j in range(B * N):
            f = fused[j]
            for blk in m["fusion"].cross_attn.blocks:
                f = blk(f, t[j])
            rows.append(f)
        fused = torch.stack(rows)
    extra = [m["projector"](fused).reshape(B, -1, TRAIN_LLM_DIM)]
    p = torch.from_numpy(np.stack([train_normalize_proprio(v, stats["proprio"])
                                   for v in batch["proprio"].to(F64).numpy()]))
    extra.append(m["proprio"](p)[:, None])
    if tc.fusion == "concat":
        src = z[:, None] if tc.concat["tokens"] == "pooled" else t_tokens
        extra.append(m["fusion"].tactile_projector(src))
    patches = torch.cat(extra, dim=1)
    num_patches = patches.shape[1]

    lm = m["llm"]
    ka = CHUNK * ACTION_DIM
    P = batch["prompt_ids"]
    n_prompt = P.shape[1]
    ids = torch.cat([P, torch.full((B, ka), PLACEHOLDER_ID), torch.full((B, 1), STOP_ID)], 1)
    keep = torch.ones(ids.shape[1], 1, dtype=F64)
    keep[n_prompt:n_prompt + ka] = 0.0
    emb = lm.model.embed_tokens(ids) * keep
    seq = torch.cat([emb[:, :1], patches, emb[:, 1:]], dim=1)
    hidden = llm_forward(lm, seq)
    start = num_patches + n_prompt - 1
    act = hidden[:, start:start + ka].reshape(B, CHUNK, -1)
    return m["head"].model(act), dict(num_patches=num_patches, seq_len=seq.shape[1])


def _adamw_run(params, loss_fn, steps):
    """steps AdamW steps on a fixed batch. Returns the first step's loss and gradients, the
    loss before each step, and the parameters after the last step."""
    opt = torch.optim.AdamW(list(params.values()), **TRAIN_OPT)
    losses, grads0, loss0 = [], None, None
    for s in range(steps):
        opt.zero_grad(set_to_none=True)
        loss = loss_fn()
        loss.backward()
        losses.append(float(loss.detach()))
        if s == 0:
            loss0 = loss.detach().clone()
            grads0 = {k: v.grad.detach().clone() for k, v in params.items()}
        opt.step()
    after = {k: v.detach().clone() for k, v in params.items()}
    return loss0, grads0, losses, after


def _max_rel(a, b):
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def build_train_case(tc: TrainCase, out_root: Path, tok_src: Path, tokenizer, vocab):

    d = out_root / tc.name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    sdtype = torch.bfloat16 if tc.dtype == "bf16" else torch.float32
    torch.manual_seed(tc.seed)
    m = {}
    for tname, tcfg in zip(TOWER_NAMES, TRAIN_TOWERS):
        m[tname] = make_tower(tcfg)
    m["projector"] = FusedProjector(TRAIN_VISION_DIM, TRAIN_LLM_DIM)
    m["llm"] = make_llm(tc.kv_heads, len(vocab), TRAIN_TEXT)
    m["proprio"] = ProprioProjector(PROPRIO_DIM, TRAIN_LLM_DIM)
    m["tactile"] = make_tactile_encoder(TRAIN_TACTILE)
    m["head"] = L1RegressionActionHead(TRAIN_LLM_DIM, ACTION_DIM)
    m["fusion"] = make_fusion(tc, TRAIN_TACTILE, TRAIN_TOWERS, TRAIN_LLM_DIM)
    for i, key in enumerate(BASE_MODULES):
        randomize(m[key], torch.Generator().manual_seed(TRAIN_BASE_SEED + i),
                  linear_gain=0.3 if key == "head" else 1.0,
                  skip=("pos_embed",) if key == "tactile" else ())
    randomize(m["fusion"], torch.Generator().manual_seed(tc.seed), linear_gain=1.0)
    for mod in m.values():
        quantize_(mod, sdtype)
        mod.eval()
    grid = TRAIN_TACTILE["img_size"] // TRAIN_TACTILE["patch_size"]
    with torch.no_grad():
        m["tactile"].pos_embed.copy_(
            torch.from_numpy(sparsh_sinpos(grid, TRAIN_TACTILE["embed_dim"]))[None])

    # ---- base weights (written before LoRA wraps the Linears, so the keys are the base's)
    model_tensors = {}
    for tname in TOWER_NAMES:
        model_tensors.update(prefixed(f"vision_backbone.{tname}.", tower_state(m[tname])))
    model_tensors.update(prefixed("projector.", m["projector"].state_dict()))
    model_tensors.update(prefixed("language_model.", m["llm"].state_dict()))
    save_file({k: storage(v, sdtype) for k, v in sorted(model_tensors.items())},
              d / "model.safetensors", metadata={"format": "pt"})
    if tc.tactile:
        tact = {k: v for k, v in m["tactile"].state_dict().items() if k != "pos_embed"}
        tact["register_tokens"] = tact.pop("reg_token")
        nb = math.ceil(TRAIN_TACTILE["embed_dim"] / 4)
        tact["pos_embed.frequency_bands"] = 10000.0 ** (-torch.arange(nb, dtype=F64) / nb)
        save_file({k: storage(v, sdtype) for k, v in sorted(tact.items())},
                  d / "tactile_encoder.safetensors", metadata={"format": "pt"})
    else:
        m["tactile"] = None
    if tc.fusion != "none":
        save_file({k: storage(v, sdtype) for k, v in sorted(m["fusion"].state_dict().items())},
                  d / "fusion.safetensors", metadata={"format": "pt"})

    def save_head(module, stem):
        sd = {k: storage(v, sdtype) for k, v in module.state_dict().items()}
        name = f"{stem}--100_checkpoint.{tc.head_ext}"
        if tc.head_ext == "pt":
            torch.save(collections.OrderedDict(sd), d / name)
        else:
            save_file(dict(sorted(sd.items())), d / name, metadata={"format": "pt"})
        return name

    head_name = save_head(m["head"], "action_head")
    proprio_name = save_head(m["proprio"], "proprio_projector")

    # ---- LoRA (random, non-zero A and B), written in peft's layout
    mods = lora_modules(tc)
    loras = attach_lora(m, mods, torch.Generator().manual_seed(tc.seed * 1000 + 7))
    save_file({f"base_model.model.{p}.lora_{ab}.weight":
               storage(getattr(l, f"lora_{ab}")["default"].weight, torch.float32)
               for p, l in sorted(loras.items()) for ab in "AB"},
              d / "adapter_model.safetensors", metadata={"format": "pt"})
    write_json(d / "adapter_config.json", {
        "peft_type": "LORA", "task_type": None, "base_model_name_or_path": None,
        "r": TRAIN_LORA_R, "lora_alpha": TRAIN_LORA_ALPHA, "lora_dropout": 0.0,
        "bias": "none", "fan_in_fan_out": False, "init_lora_weights": "gaussian",
        "use_rslora": False, "use_dora": False, "inference_mode": False,
        "target_modules": mods,
    })

    # ---- configs
    rng = np.random.default_rng(tc.seed)
    stats = train_stats(rng)
    all_stats = {UNNORM_KEY: stats}
    write_json(d / "dataset_statistics.json", all_stats)
    torch_dtype = "bfloat16" if tc.dtype == "bf16" else "float32"
    text_config = dict(TRAIN_TEXT, num_key_value_heads=tc.kv_heads, vocab_size=len(vocab),
                       model_type="llama", max_position_embeddings=2048,
                       torch_dtype=torch_dtype)
    config = {
        "architectures": ["OpenVLAForActionPrediction"], "model_type": "openvla",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "vision_backbone_id": "dinosiglip-vit-so-224px", "llm_backbone_id": "llama2-7b-pure",
        "hf_llm_id": "meta-llama/Llama-2-7b-hf", "image_resize_strategy": "resize-naive",
        "timm_model_ids": TIMM_MODEL_IDS, "timm_override_act_layers": [None, None],
        "image_sizes": [TRAIN_TOWERS[0]["img_size"], TRAIN_TOWERS[1]["img_size"]],
        "use_fused_vision_backbone": True, "llm_max_length": 2048, "n_action_bins": 256,
        "pad_to_multiple_of": 0, "output_projector_states": False, "norm_stats": all_stats,
        "text_config": text_config, "torch_dtype": torch_dtype,
    }
    write_json(d / "config.json", config)
    shutil.copyfile(tok_src, d / "tokenizer.json")
    write_json(d / "tokenizer_config.json", TOKENIZER_CONFIG)
    tacfilm = {
        "fusion": tc.fusion, "num_actions_chunk": CHUNK, "action_dim": ACTION_DIM,
        "proprio_dim": PROPRIO_DIM, "num_images": tc.num_images,
        "normalization": "bounds_q99", "unnorm_key": UNNORM_KEY,
        "tactile_encoder": TRAIN_TACTILE, "vision_towers": TRAIN_TOWERS,
    }
    if not tc.tactile:
        del tacfilm["tactile_encoder"]
    for key in ("film", "concat", "cross_attn"):
        if tc.fusion == key:
            tacfilm[key] = getattr(tc, key)
    write_json(d / "tacfilm.json", tacfilm)

    # ---- the batch (training.md §4 --dump-batch layout)
    B, S, St = TRAIN_B, TRAIN_TOWERS[0]["img_size"], TRAIN_TACTILE["img_size"]
    ids = [prompt_ids(tokenizer, vocab, ins)[1] for ins in tc.instructions]
    assert len(ids) == B and len({len(i) for i in ids}) == 1, [len(i) for i in ids]
    batch = {
        "images": torch.from_numpy(rng.integers(0, 256, (B, tc.num_images, S, S, 3),
                                                dtype=np.uint8)),
        "prompt_ids": torch.tensor(ids, dtype=torch.int64),
    }
    if tc.tactile:
        frames = []
        for _ in range(B):
            now = make_tactile_frame(rng, St, rng.uniform(0.3, 0.7) * St,
                                     rng.uniform(0.3, 0.7) * St)
            prev = make_tactile_frame(rng, St, 0.5 * St, 0.5 * St)
            t6 = np.concatenate([now, prev], axis=-1).transpose(2, 0, 1) / 255.0
            frames.append(t6)
        batch["tactile"] = torch.from_numpy(np.stack(frames)).float()
    lo = np.asarray(stats["proprio"]["q01"])
    hi = np.asarray(stats["proprio"]["q99"])
    prop = rng.uniform(lo, hi, (B, PROPRIO_DIM))
    prop[0, 1] = hi[1] + 0.3            # above q99: clips to 1
    prop[1, 3] = lo[3] - 0.25           # below q01: clips to -1
    batch["proprio"] = torch.from_numpy(prop).float()
    batch["targets"] = torch.from_numpy(rng.uniform(-1, 1, (B, CHUNK, ACTION_DIM))).float()
    targets = batch["targets"].to(F64)

    # ---- reference 1: the modules, float64 autograd, AdamW
    params = {}
    for p in mods:
        l = loras[p]
        params[f"adapter_model/base_model.model.{p}.lora_A.weight"] = l.lora_A["default"].weight
        params[f"adapter_model/base_model.model.{p}.lora_B.weight"] = l.lora_B["default"].weight
    for stem, mod in (("fusion", m["fusion"]), ("action_head", m["head"]),
                      ("proprio_projector", m["proprio"])):
        for k, v in mod.state_dict(keep_vars=True).items():
            params[f"{stem}/{k}"] = v
    for key, mod in m.items():
        if mod is not None:
            for v in mod.parameters():
                v.requires_grad_(False)
    for v in params.values():
        assert v.dtype == F64
        v.requires_grad_(True)

    residuals = []
    info = {}

    def loss_modules():
        pred, inf = train_forward_modules(m, tc, batch, stats)
        info.update(inf)
        residuals.append(float((pred - targets).detach().abs().min()))
        return (pred - targets).abs().mean()

    initial = {k: v.detach().clone() for k, v in params.items()}
    loss, grads, losses, after = _adamw_run(params, loss_modules, TRAIN_STEPS)
    # The L1 loss's gradient is sign(residual): keep every residual clear of 0 so a float32
    # implementation takes the same signs in all three steps.
    assert min(residuals) > 1e-3, f"{tc.name}: a residual is {min(residuals)}"
    for k, g in grads.items():
        # A key bias adds q·b to every score of a query: softmax ignores it, so its gradient
        # is zero (float64 rounding, ~1e-17). Every other gradient must be a real one.
        if k.endswith(".attn.k_proj.bias"):
            assert float(g.abs().max()) < 1e-12, (k, float(g.abs().max()))
        else:
            assert float(g.abs().max()) > 1e-9, f"{tc.name}: the gradient of {k} is zero"

    # ---- reference 2: the file-level functional model (python/tacfilm_torch/functional.py)
    ck = tacfilm_torch.Checkpoint.load(d, dtype=F64)
    fparams = ck.trainable()
    assert set(fparams) == set(params), sorted(set(fparams) ^ set(params))[:6]
    for k in params:
        assert torch.equal(fparams[k].detach(), initial[k]), f"{tc.name}: {k} as read back"
    f_batch = dict(batch)

    def loss_files():
        return (ck.forward(f_batch) - targets).abs().mean()

    # Start from the file values (identical to the modules' before the steps).
    floss, fgrads, flosses, fafter = _adamw_run(fparams, loss_files, TRAIN_STEPS)
    worst = {"loss": abs(float(floss) - float(loss)) / abs(float(loss))}
    worst["grad"] = max(_max_rel(fgrads[k], grads[k]) if not k.endswith(".attn.k_proj.bias")
                        else float((fgrads[k] - grads[k]).abs().max()) * 1e4 for k in grads)
    worst["after3"] = max(float((fafter[k] - after[k]).abs().max()) for k in after)
    # after3 is compared absolutely: an element whose gradient is near AdamW's eps (1e-8)
    # moves by lr·g/(|g| + eps), so float64 rounding in g shows up scaled by lr/eps.
    assert worst["loss"] < 1e-12 and worst["grad"] < 1e-9 and worst["after3"] < 1e-10, \
        (tc.name, worst)

    # ---- how far a float32 PyTorch step lands from the float64 reference (what a float32
    # runtime can hope for), recorded in the metadata
    ck32 = tacfilm_torch.Checkpoint.load(d, dtype=torch.float32)
    p32 = ck32.trainable()
    t32 = batch["targets"]
    loss32, g32, l32, a32 = _adamw_run(p32, lambda: (ck32.forward(f_batch) - t32).abs().mean(),
                                       TRAIN_STEPS)
    f32_dev = {
        "loss_rel": abs(float(loss32) - float(loss)) / abs(float(loss)),
        "grad_max_rel": max(float((g32[k].double() - grads[k]).abs().max()
                                  / grads[k].abs().max()) for k in grads
                            if not k.endswith(".attn.k_proj.bias")),
        "after3_max_abs": max(float((a32[k].double() - after[k]).abs().max()) for k in after),
        "after3_elems_over_1e-5": sum(int(((a32[k].double() - after[k]).abs() > 1e-5).sum())
                                      for k in after),
        "after3_elems": sum(v.numel() for v in after.values()),
    }
    assert np.allclose(flosses, losses, rtol=1e-12, atol=0), (flosses, losses)

    # ---- a few central differences on the file-level model (autograd sanity)
    ck2 = tacfilm_torch.Checkpoint.load(d, dtype=F64)
    p2 = ck2.trainable()
    gen = np.random.default_rng(tc.seed + 99)
    probe = [k for k in sorted(p2) if "lora_A" in k][:: max(1, len(p2) // 12)][:3]
    probe += [k for k in sorted(p2) if not k.startswith("adapter_model/")][:: 7][:3]
    fd_worst = 0.0
    for k in probe:
        v = p2[k]
        idx = tuple(int(gen.integers(0, s)) for s in v.shape)
        h = 1e-6
        with torch.no_grad():
            old = float(v[idx])
            v[idx] = old + h
            up = float((ck2.forward(f_batch) - targets).abs().mean())
            v[idx] = old - h
            dn = float((ck2.forward(f_batch) - targets).abs().mean())
            v[idx] = old
        fd = (up - dn) / (2 * h)
        g = float(grads[k][idx])
        fd_worst = max(fd_worst, abs(fd - g) / max(abs(g), 1e-6))
        assert abs(fd - g) <= 1e-5 * max(abs(g), 1e-3) + 1e-9, (tc.name, k, idx, fd, g)

    # ---- train.safetensors
    out = {f"batch.{k}": v.contiguous() for k, v in batch.items()}
    out["loss"] = torch.tensor([float(loss)], dtype=torch.float32)
    for k, g in grads.items():
        out[f"grad.{k}"] = g.float().contiguous()
    for k, v in after.items():
        out[f"after3.{k}"] = v.float().contiguous()
    config_used = {
        "fusion": tc.fusion, "film": tc.film or None, "concat": tc.concat or None,
        "cross_attn": tc.cross_attn or None, "num_images": tc.num_images,
        "kv_heads": tc.kv_heads, "weights_dtype": tc.dtype, "tactile": tc.tactile,
        "action_head": head_name, "proprio_projector": proprio_name,
        "lora": {"r": TRAIN_LORA_R, "alpha": TRAIN_LORA_ALPHA,
                 "scale": TRAIN_LORA_ALPHA / TRAIN_LORA_R},
        "optimizer": dict(TRAIN_OPT, name="AdamW", betas=list(TRAIN_OPT["betas"]),
                          steps=TRAIN_STEPS, clip_grad=None, warmup=0),
        "loss": "mean |pred - targets| over B x K x A, normalised space",
        "normalization": "bounds_q99",
        "num_patches": info["num_patches"], "seq_len": info["seq_len"],
        "prompt_len": len(ids[0]), "instructions": list(tc.instructions),
    }
    meta = {"case": tc.name, "B": str(B), "config": json.dumps(config_used),
            "losses": json.dumps(losses), "notes": tc.notes,
            "float32_torch_deviation": json.dumps(f32_dev),
            "reference": "float64 autograd (timm/transformers modules), checked against "
                         "tools/tacfilm_torch.py and central differences"}
    save_file_stable(dict(sorted(out.items())), d / "train.safetensors", meta)

    size_kb = sum(f.stat().st_size for f in d.iterdir()) / 1024
    print(f"train/{tc.name:15s} L={info['seq_len']:3d} num_patches={info['num_patches']} "
          f"trainable={len(params)} losses={[round(l, 6) for l in losses]} "
          f"min|resid|={min(residuals):.1e} two refs: grad {worst['grad']:.1e}, "
          f"fd {fd_worst:.1e}; f32 torch: grad {f32_dev['grad_max_rel']:.1e} after3 "
          f"{f32_dev['after3_max_abs']:.1e} ({f32_dev['after3_elems_over_1e-5']}/"
          f"{f32_dev['after3_elems']} > 1e-5); size={size_kb:.0f} KiB")


def save_file_stable(tensors, path, metadata):
    """save_file, then the header rewritten with the metadata keys sorted: safetensors writes
    a metadata map of more than one key in hash order, which would change the file on every
    run. The tensor entries and the data are left as they are."""
    save_file(tensors, path, metadata=metadata)
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(len(text).to_bytes(8, "little") + text + raw[8 + n:])
    assert load_file(path).keys() == tensors.keys()


def build_train(out_root: Path, only):
    tok_src = out_root / "none_1img" / "tokenizer.json"
    tokenizer = Tokenizer.from_file(str(tok_src))
    vocab = tokenizer.get_vocab()
    root = out_root / TRAIN_DIR
    root.mkdir(parents=True, exist_ok=True)
    chosen = [c for c in TRAIN_CASES if not only or c.name in only]
    if only and len(chosen) != len(set(only)):
        sys.exit(f"unknown training case in {only}")
    for tc in chosen:
        build_train_case(tc, root, tok_src, tokenizer, vocab)


def check_tokenizer(tokenizer, vocab):
    from transformers import PreTrainedTokenizerFast
    hf = PreTrainedTokenizerFast(tokenizer_object=tokenizer)
    for fx in FIXTURES:
        prompt = PROMPT_TEMPLATE.format(fx.instruction.lower())
        assert hf(prompt)["input_ids"] == tokenizer.encode(prompt).ids
    assert tokenizer.encode("\n").ids[1:] == [vocab[SPIECE], vocab["<0x0A>"]]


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
