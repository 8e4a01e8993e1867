#!/usr/bin/env python3
"""Fixtures for the published tactile encoders, under tests/fixtures/tactile/.

1. `preprocess/`: real-size DIGIT frames (320x240 landscape: a background without contact, a
   frame with contact and the one `frame_stride` before it) and the encoder inputs the upstream
   code paths compute from them, in `expected.safetensors`:
   - Sparsh (facebookresearch/sparsh `tactile_ssl/data/digit/utils.py`): `compute_diff` in
     numpy (int32 difference, /255 + 0.5, clip, np.uint8), the 90 degree clockwise rotation of a
     landscape frame (cv2.ROTATE_90_CLOCKWISE, here np.rot90(k=-1), the same permutation), then
     torchvision `Resize((S, S), antialias=True)` on the PIL image and `ToTensor`; the pair
     concatenated current first (`sparsh_<S>`, [6, S, S]).
   - T3 (alanzjl/t3 `t3/data_loader.py`, evaluation branch): torchvision
     `Resize(floor(S*256/224), BILINEAR, antialias=True)`, `CenterCrop(S)`, `ToTensor`,
     `Normalize(mean, std)` on the PIL image of one frame (`t3_<S>`, [3, S, S]).
   for S = 224 (the published encoders) and S = 32 (the policy fixtures below).

2. One small policy per published encoder, its tactile encoder in the *released* layout
   (`released/`), to be converted by `tacfilm convert-tactile`: T3 (`encoders/digit.pth` +
   `trunk.pth`, plain state dicts) with FiLM, Sparsh-DINO (`dino.ckpt`: a training
   checkpoint, teacher under `teacher_encoder.backbone.`, student beside it, optimiser state,
   a scheduler object holding the optimiser, hyper-parameters as an omegaconf-like object)
   with FiLM, Sparsh-MAE (`mae.pth`, `encoder.` plus a decoder, no register tokens) with
   concat of the patch tokens, Sparsh-I-JEPA (`ijepa.ckpt`: context `encoder.` and
   `target_encoder.` with different weights, no register tokens) with cross-attention. The
   rest of each checkpoint is built by tools/make_fixtures.py's code; the expected chunk is the
   float64 torch step on the upstream-preprocessed input of real-size frames. The encoder is
   cross-checked against a numpy float64 forward written from the released tensors alone.

Usage: /work/fixture-venv/bin/python tools/make_tactile_fixtures.py
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from PIL import Image
from safetensors.torch import save_file
from timm.models.vision_transformer import Block, VisionTransformer
from torchvision import transforms

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_fixtures as mf  # noqa: E402

F64 = torch.float64
OUT = mf.REPO / "tests" / "fixtures" / "tactile"
IMAGENET = ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])
DIGIT_W, DIGIT_H = 320, 240
STRIDE = 5

# ---------------------------------------------------------------------------------------------
# Real-size DIGIT frames
# ---------------------------------------------------------------------------------------------


def digit_background(rng):
    yy, xx = np.mgrid[0:DIGIT_H, 0:DIGIT_W].astype(np.float64)
    # DIGIT's LED illumination: a colour gradient across the gel, plus sensor noise.
    base = np.stack([90 + 60 * xx / DIGIT_W, 110 + 50 * yy / DIGIT_H,
                     150 - 40 * (xx + yy) / (DIGIT_W + DIGIT_H)], axis=-1)
    return np.clip(np.round(base + rng.normal(0, 3, base.shape)), 0, 255).astype(np.uint8)


def digit_contact(rng, bg, cy, cx, strength):
    yy, xx = np.mgrid[0:DIGIT_H, 0:DIGIT_W].astype(np.float64)
    blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * 35.0 ** 2))
    ring = np.exp(-((np.hypot(yy - cy, xx - cx) - 45) ** 2) / (2 * 6.0 ** 2))
    tint = np.array([strength, -0.6 * strength, 0.4 * strength])
    img = bg.astype(np.float64) + blob[..., None] * tint - 25 * ring[..., None]
    img += rng.normal(0, 2, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def sparsh_compute_diff(img, bg):
    # tactile_ssl/data/digit/utils.py compute_diff(img1, img2, offset=0.5)
    diff = np.int32(img) - np.int32(bg)
    diff = diff / 255.0 + 0.5
    diff = np.clip(diff, 0.0, 1.0)
    return np.uint8(diff * 255.0)


def sparsh_input(frames, bg, size):
    out = []
    for f in frames:
        d = sparsh_compute_diff(f, bg)
        h, w, _ = d.shape
        if h < w:
            d = np.ascontiguousarray(np.rot90(d, k=-1))     # cv2.ROTATE_90_CLOCKWISE
        t = transforms.Compose([transforms.Resize((size, size), antialias=True),
                                transforms.ToTensor()])
        out.append(t(Image.fromarray(d).convert("RGB")))
    return torch.cat(out, dim=0)


def t3_input(frame, size, mean, std):
    t = transforms.Compose([
        transforms.Resize(size * 256 // 224, interpolation=transforms.InterpolationMode.BILINEAR,
                          antialias=True),
        transforms.CenterCrop(size),
        transforms.ToTensor(),
        transforms.Normalize(mean=mean, std=std),
    ])
    return t(Image.fromarray(frame).convert("RGB"))


def make_frames(rng):
    bg = digit_background(rng)
    cur = digit_contact(rng, bg, 0.45 * DIGIT_H, 0.6 * DIGIT_W, 70)
    prev = digit_contact(rng, bg, 0.5 * DIGIT_H, 0.5 * DIGIT_W, 40)
    return bg, cur, prev


# ---------------------------------------------------------------------------------------------
# Encoders in their upstream module structure
# ---------------------------------------------------------------------------------------------

class T3Encoder(nn.Module):
    """alanzjl/t3 ViTEncoder (timm VisionTransformer without head and final norm) followed by
    TransformerTrunk (timm Blocks with nn.LayerNorm's default eps, final norm)."""

    def __init__(self, c):
        super().__init__()
        # T3 also replaces the blocks with its own (timm Blocks, LN eps 1e-6): the same here.
        enc = VisionTransformer(
            img_size=c["img_size"], patch_size=c["patch_size"], in_chans=3, num_classes=0,
            embed_dim=c["embed_dim"], depth=c["depth"], num_heads=c["num_heads"],
            mlp_ratio=c["mlp_ratio"], qkv_bias=True, class_token=True, no_embed_class=False,
            norm_layer=lambda d, **kw: nn.LayerNorm(d, eps=1e-6, **kw))
        del enc.head
        del enc.norm
        self.encoder = enc
        trunk = nn.Module()
        trunk.blocks = nn.ModuleList([
            Block(c["embed_dim"], c["num_heads"], c["mlp_ratio"], qkv_bias=True,
                  norm_layer=nn.LayerNorm) for _ in range(c["trunk_depth"])])
        trunk.norm = nn.LayerNorm(c["embed_dim"])
        self.trunk = trunk
        self.num_prefix_tokens = 1

    def forward_features(self, x):
        e = self.encoder
        x = e.patch_embed(x)
        x = torch.cat([e.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + e.pos_embed
        for blk in e.blocks:
            x = blk(x)
        for blk in self.trunk.blocks:
            x = blk(x)
        return self.trunk.norm(x)


def sparsh_module(c):
    return mf.make_tactile_encoder(c)


def sparsh_state(enc, c):
    sd = {k: v for k, v in enc.state_dict().items() if k != "pos_embed"}
    if "reg_token" in sd:
        sd["register_tokens"] = sd.pop("reg_token")
    nb = math.ceil(c["embed_dim"] / 4)
    sd["pos_embed.frequency_bands"] = 10000.0 ** (-torch.arange(nb, dtype=F64) / nb)
    return sd


def f32(sd):
    return {k: (v.detach().to(torch.float32).contiguous().clone()
                if v.dtype != F64 or not k.endswith("frequency_bands") else v.clone())
            for k, v in sd.items()}


# Non-tensor objects a training checkpoint pickles whole. They live in modules named as the
# real ones (Sparsh's scheduler, omegaconf's DictConfig) so the pickle names those globals.
def _fake_module(name, **attrs):
    mod = types.ModuleType(name)
    for k, v in attrs.items():
        v.__module__ = name
        v.__qualname__ = k
        setattr(mod, k, v)
    sys.modules[name] = mod
    parts = name.split(".")
    for i in range(1, len(parts)):
        sys.modules.setdefault(".".join(parts[:i]), types.ModuleType(".".join(parts[:i])))
    for i in range(1, len(parts)):
        setattr(sys.modules[".".join(parts[:i])], parts[i], sys.modules[".".join(parts[:i + 1])])
    return mod


class WarmupCosineScheduler:
    def __init__(self, optimizer, warmup_steps, T_max):
        self.optimizer = optimizer
        self.warmup_steps = warmup_steps
        self.T_max = T_max
        self.base_lrs = {0.001, 0.0005}
        self._step = 7


class DictConfig:
    def __init__(self, content):
        self._content = content
        self._flags = {"readonly": False}


_fake_module("tactile_ssl.model.custom_scheduler", WarmupCosineScheduler=WarmupCosineScheduler)
_fake_module("omegaconf.dictconfig", DictConfig=DictConfig)


def training_state(modules, gen):
    params = [p for m in modules for p in m.parameters()]
    opt = torch.optim.AdamW(params, lr=1e-3)
    loss = sum((p.float() ** 2).sum() for p in params)
    loss.backward()
    opt.step()
    opt.zero_grad()
    sched = WarmupCosineScheduler(opt, 10, 100)
    return {
        "optim": opt.state_dict(),
        "scheduler": {"scheduler": sched, "interval": "step", "frequency": 1},
        "wd_scheduler": WarmupCosineScheduler(opt, 0, 100),
        "hparams": DictConfig({"lr": 1e-3, "betas": (0.9, 0.999), "img_sz": [224, 224]}),
        "global_step": 1234,
        "current_epoch": 7,
    }


# ---------------------------------------------------------------------------------------------
# numpy float64 encoders from the released tensors alone
# ---------------------------------------------------------------------------------------------

def _np(sd, prefix=""):
    return {k[len(prefix):]: v.detach().to(F64).numpy() for k, v in sd.items()
            if k.startswith(prefix)}


def np_t3(E, T, c, x):
    tok = mf.np_patchify(x, E["patch_embed.proj.weight"], E["patch_embed.proj.bias"])
    h = np.concatenate([E["cls_token"][0], tok], axis=0) + E["pos_embed"][0]
    for i in range(c["depth"]):
        h = mf.np_vit_block(E, f"blocks.{i}.", h, c["num_heads"], mf.np_gelu, None, eps=1e-6)
    for i in range(c["trunk_depth"]):
        h = mf.np_vit_block(T, f"blocks.{i}.", h, c["num_heads"], mf.np_gelu, None, eps=1e-5)
    h = mf.np_ln(h, T["norm.weight"], T["norm.bias"], 1e-5)
    return h[1:]


def np_sparsh(S, c, x):
    tok = mf.np_patchify(x, S["patch_embed.proj.weight"], S["patch_embed.proj.bias"])
    tok = tok + mf.sparsh_sinpos(c["img_size"] // c["patch_size"], c["embed_dim"])
    reg = [S["register_tokens"][0]] if "register_tokens" in S else []
    h = np.concatenate(reg + [tok], axis=0)
    for i in range(c["depth"]):
        h = mf.np_vit_block(S, f"blocks.{i}.", h, c["num_heads"], mf.np_gelu,
                            ("ls1.gamma", "ls2.gamma"))
    h = mf.np_ln(h, S["norm.weight"], S["norm.bias"], 1e-6)
    return h[len(reg):]


# ---------------------------------------------------------------------------------------------
# Cases
# ---------------------------------------------------------------------------------------------

SPARSH = dict(kind="sparsh", embed_dim=32, depth=2, num_heads=2, patch_size=16, img_size=32,
              in_chans=6, mlp_ratio=4.0, layerscale=True, frame_stride=STRIDE)
T3 = dict(kind="t3", embed_dim=32, depth=1, trunk_depth=2, num_heads=2, patch_size=16,
          img_size=32, in_chans=3, mlp_ratio=4.0,
          img_mean=[0.52, 0.47, 0.44], img_std=[0.21, 0.25, 0.23])

CASES = [
    dict(name="t3_film", kind="t3", seed=301,
         fx=mf.Fixture("t3_film", 301, "film", "Insert the peg into the hole",
                       film=dict(placement="pre_attn", hidden_dim=0,
                                 blocks={"featurizer": [0, 1], "fused_featurizer": [0, 1]}))),
    dict(name="sparsh_dino_film", kind="dino", seed=302, reg=1,
         fx=mf.Fixture("sparsh_dino_film", 302, "film", "Push the BLUE cube to the left",
                       film=dict(placement="pre_attn", hidden_dim=0,
                                 blocks={"featurizer": [0, 1], "fused_featurizer": [0, 1]}))),
    dict(name="sparsh_mae_concat", kind="mae", seed=303, reg=0,
         fx=mf.Fixture("sparsh_mae_concat", 303, "concat", "Wipe the table with the sponge",
                       concat=dict(tokens="patches", hidden_dim=40))),
    dict(name="sparsh_ijepa_cross_attn", kind="ijepa", seed=304, reg=0,
         fx=mf.Fixture("sparsh_ijepa_cross_attn", 304, "cross_attn", "Open the drawer slowly",
                       cross_attn=dict(num_blocks=2, num_heads=2, mlp_ratio=2.0))),
]


def build_preprocess(rng):
    d = OUT / "preprocess"
    d.mkdir(parents=True, exist_ok=True)
    bg, cur, prev = make_frames(rng)
    for n, a in (("bg.png", bg), ("frame.png", cur), ("frame_prev.png", prev)):
        mf.save_png(d / n, a)
    bg, cur, prev = (mf.load_png(d / n) for n in ("bg.png", "frame.png", "frame_prev.png"))
    out = {}
    for s in (224, 32):
        sp = sparsh_input([cur, prev], bg, s)
        # ToTensor's values are exactly k/255: stored as the 8-bit k to keep the file small.
        k = torch.round(sp * 255).to(torch.uint8)
        assert torch.equal(k.float() / 255, sp)
        out[f"sparsh_{s}_u8"] = k.contiguous()
        out[f"t3_{s}"] = t3_input(cur, s, *IMAGENET).contiguous()
    out["t3_stats_32"] = t3_input(cur, 32, T3["img_mean"], T3["img_std"]).contiguous()
    save_file(out, d / "expected.safetensors")
    mf.write_json(d / "expected.json", {
        "frames": ["frame.png", "frame_prev.png"], "background": "bg.png",
        "t3_stats": {"img_mean": T3["img_mean"], "img_std": T3["img_std"]},
        "notes": "320x240 DIGIT frames; sparsh_S_u8 (x255) from the upstream compute_diff, "
                 "rotation and torchvision Resize((S,S)); t3_S from torchvision Resize(S*256//224), "
                 "CenterCrop(S), ToTensor, Normalize (ImageNet statistics; t3_stats_S: "
                 "t3_stats). Values are float32 as torchvision returns them.",
    })
    print(f"preprocess: {', '.join(f'{k} {list(v.shape)}' for k, v in out.items())}")
    return bg, cur, prev


def build_case(case, frames, tok_text, tokenizer, vocab):
    fx = case["fx"]
    d = OUT / case["name"]
    if d.exists():
        shutil.rmtree(d)
    (d / "released").mkdir(parents=True)
    bg, cur, prev = frames
    kind = case["kind"]
    tcfg = dict(T3) if kind == "t3" else dict(SPARSH, num_register_tokens=case["reg"])

    torch.manual_seed(fx.seed)
    m = {}
    for tname, tc in zip(mf.TOWER_NAMES, mf.VISION_TOWERS):
        m[tname] = mf.make_tower(tc)
    m["projector"] = mf.FusedProjector(mf.VISION_DIM, mf.LLM_DIM)
    m["llm"] = mf.make_llm(fx.kv_heads, len(vocab))
    m["head"] = mf.L1RegressionActionHead(mf.LLM_DIM, mf.ACTION_DIM)
    m["proprio"] = mf.ProprioProjector(mf.PROPRIO_DIM, mf.LLM_DIM)
    m["tactile"] = T3Encoder(tcfg) if kind == "t3" else sparsh_module(tcfg)
    m["fusion"] = mf.make_fusion(fx, tactile=tcfg)
    for i, key in enumerate(mf.BASE_MODULES):
        mf.randomize(m[key], torch.Generator().manual_seed(mf.BASE_SEED + i),
                     linear_gain=0.3 if key == "head" else 1.0,
                     skip=("pos_embed",) if key == "tactile" and kind != "t3" else ())
    # The encoder's weights are the case's own (its seed), so no two cases share them.
    mf.randomize(m["tactile"], torch.Generator().manual_seed(fx.seed + 50),
                 skip=("pos_embed",) if kind != "t3" else ())
    mf.randomize(m["fusion"], torch.Generator().manual_seed(fx.seed), linear_gain=1.0)
    # Decoys beside the encoder in the released file: same shapes, other weights.
    decoy = None
    if kind in ("dino", "ijepa"):
        decoy = sparsh_module(tcfg)
        mf.randomize(decoy, torch.Generator().manual_seed(fx.seed + 77), skip=("pos_embed",))
    for mod in list(m.values()) + ([decoy] if decoy is not None else []):
        mf.quantize_(mod, torch.float32)
        mod.eval()
    if kind != "t3":
        grid = tcfg["img_size"] // tcfg["patch_size"]
        with torch.no_grad():
            m["tactile"].pos_embed.copy_(
                torch.from_numpy(mf.sparsh_sinpos(grid, tcfg["embed_dim"]))[None])

    # ---- the base checkpoint (everything but the tactile encoder)
    model_tensors = {}
    for tname in mf.TOWER_NAMES:
        model_tensors.update(mf.prefixed(f"vision_backbone.{tname}.", mf.tower_state(m[tname])))
    model_tensors.update(mf.prefixed("projector.", m["projector"].state_dict()))
    model_tensors.update(mf.prefixed("language_model.", m["llm"].state_dict()))
    mf.write_sharded(d, {k: mf.storage(v, torch.float32) for k, v in model_tensors.items()})
    save_file({k: mf.storage(v, torch.float32) for k, v in sorted(m["fusion"].state_dict().items())},
              d / "fusion.safetensors", metadata={"format": "pt"})
    torch.save({k: mf.storage(v, torch.float32) for k, v in m["head"].state_dict().items()},
               d / "action_head--100_checkpoint.pt")
    torch.save({k: mf.storage(v, torch.float32) for k, v in m["proprio"].state_dict().items()},
               d / "proprio_projector--100_checkpoint.pt")

    # ---- the released encoder files
    gen = torch.Generator().manual_seed(fx.seed + 99)
    if kind == "t3":
        (d / "released" / "encoders").mkdir()
        torch.save(f32(m["tactile"].encoder.state_dict()), d / "released/encoders/digit.pth")
        torch.save(f32(m["tactile"].trunk.state_dict()), d / "released/trunk.pth")
        released = dict(encoder="released/encoders/digit.pth", trunk="released/trunk.pth")
    else:
        enc_sd = f32(sparsh_state(m["tactile"], tcfg))
        model = {}
        if kind == "mae":
            model.update(mf.prefixed("encoder.", enc_sd))
            model["decoder.decoder_embed.weight"] = torch.randn(16, 32, generator=gen)
            model["decoder.mask_token"] = torch.randn(1, 1, 16, generator=gen)
            obj = {"model": model, "epoch": 40}
            fname = "mae.pth"
        elif kind == "ijepa":
            model.update(mf.prefixed("encoder.", f32(sparsh_state(decoy, tcfg))))
            model.update(mf.prefixed("target_encoder.", enc_sd))
            model["predictor.predictor_embed.weight"] = torch.randn(16, 32, generator=gen)
            obj = {"model": model, **training_state([decoy], gen)}
            fname = "ijepa.ckpt"
        else:
            model.update(mf.prefixed("student_encoder.backbone.", f32(sparsh_state(decoy, tcfg))))
            model["student_encoder.head.weight"] = torch.randn(8, 32, generator=gen)
            model.update(mf.prefixed("teacher_encoder.backbone.", enc_sd))
            model["teacher_encoder.head.weight"] = torch.randn(8, 32, generator=gen)
            obj = {"model": model, **training_state([decoy], gen)}
            fname = "dino.ckpt"
        torch.save(obj, d / "released" / fname)
        released = dict(ckpt=f"released/{fname}")

    # ---- configs
    rng = np.random.default_rng(fx.seed)
    block = mf.make_stats_block(rng)
    stats = {mf.UNNORM_KEY: {"action": block(mf.ACTION_DIM, [True, True, False]),
                             "proprio": block(mf.PROPRIO_DIM, None),
                             "num_transitions": 100, "num_trajectories": 3}}
    mf.write_json(d / "dataset_statistics.json", stats)
    text_config = dict(mf.TEXT_CONFIG_BASE, num_key_value_heads=fx.kv_heads, vocab_size=len(vocab),
                       model_type="llama", max_position_embeddings=2048, torch_dtype="float32")
    mf.write_json(d / "config.json", {
        "architectures": ["OpenVLAForActionPrediction"], "model_type": "openvla",
        "timm_model_ids": mf.TIMM_MODEL_IDS,
        "image_sizes": [mf.VISION_TOWERS[0]["img_size"], mf.VISION_TOWERS[1]["img_size"]],
        "use_fused_vision_backbone": True, "norm_stats": stats, "text_config": text_config,
        "torch_dtype": "float32"})
    (d / "tokenizer.json").write_text(tok_text)
    mf.write_json(d / "tokenizer_config.json", mf.TOKENIZER_CONFIG)
    # The block `tacfilm convert-tactile` prints for these files (the test checks it does).
    if kind == "t3":
        tblock = dict(kind="t3", embed_dim=32, depth=1, trunk_depth=2, num_heads=2, patch_size=16,
                      img_size=32, in_chans=3, mlp_ratio=4.0,
                      img_mean=T3["img_mean"], img_std=T3["img_std"])
    else:
        tblock = dict(kind="sparsh", embed_dim=32, depth=2, num_heads=2, patch_size=16,
                      img_size=32, in_chans=6, mlp_ratio=4.0,
                      num_register_tokens=case["reg"], layerscale=True, frame_stride=STRIDE,
                      variant=kind)
    tacfilm = {"fusion": fx.fusion, "num_actions_chunk": mf.CHUNK, "action_dim": mf.ACTION_DIM,
               "proprio_dim": mf.PROPRIO_DIM, "num_images": 1, "normalization": "bounds_q99",
               "unnorm_key": mf.UNNORM_KEY, "tactile_encoder": tblock,
               "vision_towers": mf.VISION_TOWERS}
    for key in ("film", "concat", "cross_attn"):
        if fx.fusion == key:
            tacfilm[key] = getattr(fx, key)
    mf.write_json(d / "tacfilm.json", tacfilm)

    # ---- inputs: real-size DIGIT frames, preprocessed by the upstream code paths
    image = mf.make_image(rng, mf.VISION_TOWERS[0]["img_size"])
    mf.save_png(d / "image0.png", image)
    if kind == "t3":
        tin = t3_input(cur, 32, T3["img_mean"], T3["img_std"])
    else:
        tin = sparsh_input([cur, prev], bg, 32)
    proprio = [float(round(v, 6)) for v in rng.uniform(-0.5, 0.5, mf.PROPRIO_DIM)]
    inputs = dict(images=[mf.load_png(d / "image0.png")], tactile6=tin.to(F64).numpy(),
                  proprio=np.asarray(proprio))
    prompt, p_ids = mf.prompt_ids(tokenizer, vocab, fx.instruction)
    ids = p_ids + [mf.PLACEHOLDER_ID] * (mf.CHUNK * mf.ACTION_DIM) + [mf.STOP_ID]
    with torch.no_grad():
        res = mf.run_modules(m, fx, inputs, ids, stats[mf.UNNORM_KEY])
        tokens = m["tactile"].forward_features(torch.from_numpy(inputs["tactile6"])[None])[0]
        tokens = tokens[m["tactile"].num_prefix_tokens:].numpy()
    normed = res["normalized"].numpy()
    a_stats = stats[mf.UNNORM_KEY]["action"]
    a_lo, a_hi = map(np.asarray, mf.bounds(a_stats, "bounds_q99"))
    actions = np.where(a_stats["mask"], 0.5 * (normed + 1) * (a_hi - a_lo + 1e-8) + a_lo, normed)

    # ---- the independent encoder check, from the released files alone
    x = inputs["tactile6"]
    if kind == "t3":
        E = _np(torch.load(d / "released/encoders/digit.pth", weights_only=True))
        T = _np(torch.load(d / "released/trunk.pth", weights_only=True))
        ref = np_t3(E, T, tcfg, x)
    else:
        obj = torch.load(d / released["ckpt"], weights_only=False)
        S = _np(obj["model"], {"mae": "encoder.", "ijepa": "target_encoder.",
                               "dino": "teacher_encoder.backbone."}[kind])
        ref = np_sparsh(S, tcfg, x)
    err = np.abs(ref - tokens).max()
    assert err < 1e-10, f"{case['name']}: numpy and torch encoders differ by {err}"
    # Loading the decoy (I-JEPA's context encoder, DINO's student) must fail the fixture.
    if decoy is not None:
        with torch.no_grad():
            wrong = decoy.forward_features(torch.from_numpy(x)[None])[0][case["reg"]:].numpy()
        assert np.abs(wrong - tokens).max() > 1e-2

    mf.write_json(d / "expected.json", {
        "prompt": prompt, "images": ["image0.png"], "tactile": "../preprocess/frame.png",
        "tactile_prev": "../preprocess/frame_prev.png", "tactile_bg": "../preprocess/bg.png",
        "released": released, "proprio": proprio, "input_ids": ids,
        "num_patches": res["num_patches"], "normalized_actions": normed.tolist(),
        "actions": actions.tolist(), "tactile_z": res["z"].tolist(),
        "notes": f"{case['name']}: encoder from released/ in its published layout; the "
                 "tactile input is the upstream preprocessing of the 320x240 frames",
    })
    print(f"{case['name']:26s} seq={res['seq_len']} encoder check {err:.1e} "
          f"max|a|={np.abs(normed).max():.3f}")


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    frames = build_preprocess(np.random.default_rng(7))
    tok_text = (mf.DEFAULT_OUT / "none_1img" / "tokenizer.json").read_text()
    tok_text_, tokenizer, vocab = mf.build_tokenizer()
    assert tok_text_ == tok_text, "rebuild the inference fixtures first"
    for case in CASES:
        build_case(case, frames, tok_text, tokenizer, vocab)


if __name__ == "__main__":
    main()
