"""The trainable policy: the checkpoint directory of model.md as one `nn.Module`, LoRA by peft.

    pol = Policy.load(BASE)                      # towers, projector, Llama, tactile, fusion, heads
    model = pol.add_lora(rank=32, seed=7)        # peft.get_peft_model; the base's adapters kept
    pred = model(images, tactile, proprio, ids)  # [B, K, A] normalised actions
    pol.save(OUT, step, ...)                     # the layout `tacfilm train` writes

Every module sits at its checkpoint path (`vision_backbone.featurizer.blocks.0.attn.qkv`,
`language_model.model.layers.0.mlp.down_proj`, `tactile_encoder.blocks.0.mlp.fc1`,
`film.featurizer.blocks.0.proj`, `action_head.model.fc1`), so peft's `target_modules` are the
module names of training.md §1 and its adapter keys are `base_model.model.<module>.lora_A.weight`
as `tacfilm train` writes them.
"""

from __future__ import annotations

import glob
import json
import math
import re
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from safetensors.torch import load_file
from torch.utils.checkpoint import checkpoint as _ckpt

from . import modules as M
from .functional import KNOWN_TOWERS, LLAMA_DEFAULTS, STOP_ID, TOWER_NAMES

TOWER_LINEARS = ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
LLAMA_LINEARS = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj",
                 "self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")
# Where a Sparsh file keeps the encoder to load (model.md §3: target / teacher over the
# context / student encoders).
SPARSH_PREFIXES = ("", "teacher_encoder.backbone.", "target_encoder.", "encoder.")
# Base files the output writes itself (never linked in from the base).
REPLACED = ("fusion.safetensors", "adapter_model.safetensors", "adapter_config.json",
            "dataset_statistics.json", "tacfilm.json", "training_state.safetensors",
            "train_log.csv", "loss.png")


def _newest(d: Path, stem: str):
    hits = [h for h in glob.glob(str(d / f"{stem}--*_checkpoint.*"))
            if h.endswith((".pt", ".safetensors"))]
    hits.sort(key=lambda p: int(re.search(r"--(\d+)_checkpoint", p).group(1)))
    return Path(hits[-1]) if hits else None


def _read(path: Path):
    if path.suffix == ".safetensors":
        return load_file(path)
    sd = torch.load(path, map_location="cpu", weights_only=True)
    return {k.removeprefix("module."): v for k, v in sd.items()}


def _set_module(root, path, mod):
    *parents, last = path.split(".")
    for p in parents:
        if not hasattr(root, p):
            root.add_module(p, nn.Module())
        root = getattr(root, p)
    root.add_module(last, mod)


def _get(root, path):
    for p in path.split("."):
        root = root[int(p)] if p.isdigit() and isinstance(root, (nn.ModuleList, nn.Sequential)) \
            else getattr(root, p)
    return root


class Config:
    """The policy's shape from config.json and tacfilm.json (model.md §1)."""

    def __init__(self, d):
        d = Path(d)
        cfg = json.loads((d / "config.json").read_text())
        self.text = dict(LLAMA_DEFAULTS, **cfg.get("text_config", {}))
        self.text.setdefault("num_key_value_heads", self.text["num_attention_heads"])
        self.text.setdefault("vocab_size", 32000)
        p = d / "tacfilm.json"
        self.tac = json.loads(p.read_text()) if p.exists() else {"fusion": "none"}
        towers = self.tac.get("vision_towers") or [dict(t) for t in KNOWN_TOWERS]
        for t, base in zip(towers, KNOWN_TOWERS):
            t.setdefault("mean", base["mean"])
            t.setdefault("std", base["std"])
            t.setdefault("act", "gelu")
        self.towers = towers
        self.fusion = self.tac.get("fusion", "none")
        self.tactile = self.tac.get("tactile_encoder")
        if self.tactile is not None:
            self.tactile.setdefault("frame_stride", 5)
            self.tactile.setdefault("in_chans", 6)
            self.tactile.setdefault("mlp_ratio", 4.0)
        self.chunk = self.tac.get("num_actions_chunk", 8)
        self.action_dim = self.tac.get("action_dim", 7)
        self.proprio_dim = self.tac.get("proprio_dim", 8)
        self.num_images = self.tac.get("num_images", 1)
        self.normalization = self.tac.get("normalization", "bounds_q99")
        self.unnorm_key = self.tac.get("unnorm_key") or ""
        self.llm_dim = self.text["hidden_size"]
        self.img_size = self.towers[0]["img_size"]
        self.uses_touch = self.tactile is not None and self.fusion != "none"


class Policy(nn.Module):
    """The whole policy with the checkpoint's module paths. `key_of[param name]` is the
    `(file stem, key)` each tensor is loaded from and saved to."""

    def __init__(self, cfg: Config, tactile_prefix="", head_blocks=2, has_proprio=True):
        super().__init__()
        self.cfg = cfg
        self.tactile_prefix = tactile_prefix
        self.checkpointing = False
        vb = nn.Module()
        for name, t in zip(TOWER_NAMES, cfg.towers):
            vb.add_module(name, M.make_tower(t))
        self.vision_backbone = vb
        vd = sum(t["embed_dim"] for t in cfg.towers)
        self.projector = M.FusedProjector(vd, cfg.llm_dim)
        self.language_model = M.make_llm(dict(cfg.text, tie_word_embeddings=False))
        if cfg.tactile is not None:
            kind = cfg.tactile.get("kind", "sparsh")
            if kind not in ("sparsh", "t3"):
                raise NotImplementedError(f"tactile encoder kind {kind!r}")
            _set_module(self, self.tactile_module_path(),
                        M.make_t3_encoder(cfg.tactile) if kind == "t3"
                        else M.make_tactile_encoder(cfg.tactile))
        z = cfg.tactile["embed_dim"] if cfg.tactile else 0
        if cfg.fusion == "film":
            fc = cfg.tac["film"]
            self.film = nn.Module()
            for name, t in zip(TOWER_NAMES, cfg.towers):
                tower = nn.Module()
                tower.blocks = nn.ModuleDict({
                    str(n): M.FilmGenerator(z, t["embed_dim"], fc.get("hidden_dim", 0))
                    for n in fc["blocks"].get(name, [])})
                self.film.add_module(name, tower)
        elif cfg.fusion == "concat":
            self.tactile_projector = M.TwoLayer(z, cfg.tac["concat"]["hidden_dim"], cfg.llm_dim)
        elif cfg.fusion == "cross_attn":
            ca = cfg.tac["cross_attn"]
            self.cross_attn = nn.Module()
            self.cross_attn.tactile_proj = nn.Linear(z, vd)
            self.cross_attn.blocks = nn.ModuleList([
                M.CrossAttnBlock(vd, ca["num_heads"], ca.get("mlp_ratio", 4.0))
                for _ in range(ca["num_blocks"])])
        self.action_head = M.L1RegressionActionHead(cfg.llm_dim, cfg.action_dim, head_blocks)
        if has_proprio and cfg.proprio_dim > 0:
            self.proprio_projector = M.ProprioProjector(cfg.proprio_dim, cfg.llm_dim)
        self.key_of = {}

    # ---- parts ---------------------------------------------------------------------------

    @property
    def tactile_vit(self):
        return _get(self, self.tactile_module_path())

    def tactile_module_path(self):
        """The tactile encoder's path: `tactile_encoder` and the file's own prefix (a Sparsh
        file's `target_encoder.`, ...), as adapter keys name its modules."""
        return ("tactile_encoder." + self.tactile_prefix).rstrip(".")

    def lora_targets(self, tactile=True):
        """training.md §1, in `tacfilm train`'s order (its fresh factors draw in this order)."""
        c = self.cfg
        mods = []
        for name, t in zip(TOWER_NAMES, c.towers):
            for i in range(t["depth"] - 1):           # the last block never runs
                mods += [f"vision_backbone.{name}.blocks.{i}.{l}" for l in TOWER_LINEARS]
        if tactile and c.uses_touch:
            if c.tactile.get("kind") == "t3":
                blocks = ([f"tactile_encoder.encoder.blocks.{i}" for i in range(c.tactile["depth"])]
                          + [f"tactile_encoder.trunk.blocks.{i}"
                             for i in range(c.tactile.get("trunk_depth", 0))])
            else:
                blocks = [f"{self.tactile_module_path()}.blocks.{i}"
                          for i in range(c.tactile["depth"])]
            mods += [f"{b}.{l}" for b in blocks for l in TOWER_LINEARS]
        mods += [f"projector.fc{i}" for i in (1, 2, 3)]
        for i in range(c.text["num_hidden_layers"]):
            mods += [f"language_model.model.layers.{i}.{l}" for l in LLAMA_LINEARS]
        return mods

    # ---- loading ---------------------------------------------------------------------------

    @classmethod
    def load(cls, d, base_dtype=torch.float32):
        """The directory's weights: the base shards, the tactile encoder, fusion, the head and
        the proprio projector (fresh ones, as PyTorch initialises them, where absent: FiLM's
        last Linear at zero). The frozen base is cast to `base_dtype`; the rest is f32.
        Adapters are read by `add_lora`."""
        d = Path(d)
        cfg = Config(d)
        tactile_sd, prefix = {}, ""
        if cfg.tactile is not None and cfg.tactile.get("kind") == "t3":
            tactile_sd = load_file(d / "tactile_encoder.safetensors")
        elif cfg.tactile is not None:
            raw = load_file(d / "tactile_encoder.safetensors")
            for p in SPARSH_PREFIXES:
                if p + "patch_embed.proj.weight" in raw:
                    prefix = p
                    break
            else:
                raise ValueError(f"{d}/tactile_encoder.safetensors: no Sparsh encoder found")
            tactile_sd = {k[len(prefix):]: v for k, v in raw.items() if k.startswith(prefix)}
            # The register-token count is what the file holds (none in Sparsh-MAE / I-JEPA).
            reg = tactile_sd.get("register_tokens")
            cfg.tactile["num_register_tokens"] = 0 if reg is None else reg.shape[1]
        head_file = _newest(d, "action_head")
        head_sd = _read(head_file) if head_file else None
        proprio_file = _newest(d, "proprio_projector")
        proprio_sd = _read(proprio_file) if proprio_file else None
        head_blocks = (len({k.split(".")[2] for k in head_sd if ".mlp_resnet_blocks." in k})
                       if head_sd else 2)
        has_proprio = proprio_sd is not None or cfg.proprio_dim > 0
        with torch.device("meta"):
            pol = cls(cfg, prefix, head_blocks, has_proprio)
        # Heads and fusion are small: real tensors with PyTorch's default init.
        fresh = [n for n in ("film", "tactile_projector", "cross_attn", "action_head",
                             "proprio_projector") if hasattr(pol, n)]
        for n in fresh:
            getattr(pol, n).to_empty(device="cpu")
            for mod in getattr(pol, n).modules():
                if hasattr(mod, "reset_parameters"):
                    mod.reset_parameters()
        if hasattr(pol, "film"):
            with torch.no_grad():
                for gen in pol.film.modules():
                    if isinstance(gen, M.FilmGenerator):
                        last = gen.proj if hasattr(gen, "proj") else gen.fc2
                        last.weight.zero_()
                        last.bias.zero_()

        # Every file tensor by the parameter it fills.
        want = {}
        index = d / "model.safetensors.index.json"
        shards = (sorted(set(json.loads(index.read_text())["weight_map"].values()))
                  if index.exists() else ["model.safetensors"])
        for s in shards:
            for k, v in load_file(d / s).items():
                name = re.sub(r"\.ls([12])\.scale_factor$", r".ls\1.gamma", k)
                want[name] = (v, "model", k)
        tpath = pol.tactile_module_path() + "."
        for k, v in tactile_sd.items():
            if k == "pos_embed.frequency_bands":
                continue
            name = "reg_token" if k == "register_tokens" else k
            want[tpath + name] = (v, "tactile_encoder", prefix + k)
        f = d / "fusion.safetensors"
        if cfg.fusion != "none" and f.exists():
            for k, v in load_file(f).items():
                want[k] = (v, "fusion", k)
        for stem, sd in (("action_head", head_sd), ("proprio_projector", proprio_sd)):
            for k, v in (sd or {}).items():
                want[f"{stem}.{k}"] = (v, stem, k)

        trainable_stems = {"fusion", "action_head", "proprio_projector"}
        fresh_stems = {"film", "tactile_projector", "cross_attn", "action_head",
                       "proprio_projector"}
        with torch.no_grad():
            for name, p in list(pol.named_parameters()) + list(pol.named_buffers()):
                stem = name.split(".")[0]
                hit = want.get(name)
                if hit is not None:
                    v, fstem, fkey = hit
                    if tuple(v.shape) != tuple(p.shape):
                        raise ValueError(f"{d}: {fkey} is {list(v.shape)}, the policy "
                                         f"expects {list(p.shape)}")
                    dt = torch.float32 if fstem in trainable_stems else (
                        base_dtype if v.is_floating_point() else v.dtype)
                    _assign(pol, name, v.to(dt).contiguous(), isinstance(p, nn.Parameter))
                    pol.key_of[name] = (fstem, fkey)
                    continue
                if p.device.type != "meta":
                    if stem in fresh_stems:
                        pol.key_of[name] = (_stem_of(stem), _key_in(stem, name))
                    continue
                if name == tpath + "pos_embed":
                    c = cfg.tactile
                    grid = c["img_size"] // c["patch_size"]
                    t = torch.from_numpy(M.sparsh_sinpos(grid, c["embed_dim"]))[None]
                    _assign(pol, name, t.to(base_dtype), True)
                elif name.endswith("rotary_emb.inv_freq") or name.endswith("original_inv_freq"):
                    pass                                    # rebuilt below
                elif _unused(name, cfg):
                    # In no file and never run (the towers' last block and final norm,
                    # SigLIP's pooling head, lm_head): zeros.
                    _assign(pol, name, torch.zeros(p.shape, dtype=base_dtype),
                            isinstance(p, nn.Parameter))
                else:
                    raise ValueError(f"{d}: no tensor for {name} in the checkpoint")
        from transformers.models.llama.modeling_llama import LlamaRotaryEmbedding
        with torch.device("cpu"):
            pol.language_model.model.rotary_emb = LlamaRotaryEmbedding(pol.language_model.config)
        for p in pol.parameters():
            p.requires_grad_(False)
        pol.base_dir = d
        return pol

    # ---- LoRA ------------------------------------------------------------------------------

    def add_lora(self, rank=32, seed=7, tactile=True, init="tacfilm"):
        """peft's LoRA on training.md §1's modules: `LoraConfig(r, lora_alpha=min(r, 16),
        target_modules=...)`. Factors the base already holds (`adapter_model.safetensors`) are
        loaded and keep their rank; fresh ones are peft's gaussian init drawn from the same
        seeded stream as `tacfilm train` (`init="tacfilm"`), or from torch's (`"peft"`)."""
        from peft import LoraConfig, get_peft_model
        targets = self.lora_targets(tactile)
        existing = {}
        ad = self.base_dir / "adapter_model.safetensors"
        if ad.exists():
            for k, v in load_file(ad).items():
                m = re.match(r"base_model\.model\.(.+)\.lora_([AB])\.weight$", k)
                if m:
                    existing.setdefault(m.group(1), {})[m.group(2)] = v
        ranks = {v["A"].shape[0] for v in existing.values()}
        if len(ranks) > 1:
            raise ValueError(f"{ad}: adapters of several ranks {sorted(ranks)}")
        r = ranks.pop() if ranks else rank
        self.lora_rank = r
        torch.manual_seed(seed)
        cfg = LoraConfig(r=r, lora_alpha=min(r, 16), lora_dropout=0.0,
                         target_modules=targets, init_lora_weights="gaussian", bias="none")
        model = get_peft_model(self, cfg)
        fresh = [m for m in targets if m not in existing]
        draws = _tacfilm_gaussian(self, fresh, r, seed) if init == "tacfilm" else {}
        with torch.no_grad():
            for m in targets:
                lin = _get(self, m)
                a, b = lin.lora_A["default"].weight, lin.lora_B["default"].weight
                if m in existing:
                    a.copy_(existing[m]["A"].float())
                    b.copy_(existing[m]["B"].float())
                elif m in draws:
                    a.copy_(draws[m])
                    b.zero_()
        self.lora_modules = targets
        self.mark_trainable(lora=True)
        return model

    def mark_trainable(self, lora=True, full=False, tactile_mode="lora"):
        """training.md §1: LoRA factors, fusion, head and proprio projector (`full`: every
        weight; `tactile_mode` full|lora|frozen for the tactile encoder)."""
        for name, p in self.named_parameters():
            stem = name.split(".")[0]
            is_lora = ".lora_A." in name or ".lora_B." in name
            tac = stem == "tactile_encoder"
            if is_lora:
                on = lora and not (tac and tactile_mode != "lora")
            elif stem == "film":
                on = not self._film_never_runs(name)
            elif stem in ("tactile_projector", "cross_attn", "action_head",
                          "proprio_projector"):
                on = True
            elif tac:
                on = tactile_mode == "full" and not name.endswith("pos_embed")
            else:
                on = full
            p.requires_grad_(on)

    def _film_never_runs(self, name):
        """`film.<tower>.blocks.<n>....` of a tower's last block: that block never runs (the
        output of block depth-2 is taken), so its generator gets no gradient and is frozen, as
        in `tacfilm train` (training.md §1 freezes the towers' unused last block)."""
        m = re.match(r"film\.(\w+)\.blocks\.(\d+)\.", name)
        if not m:
            return False
        depth = dict(zip(TOWER_NAMES, (t["depth"] for t in self.cfg.towers)))[m.group(1)]
        return int(m.group(2)) == depth - 1

    def trainable(self):
        """{--dump-grads name: parameter} of everything trained."""
        out = {}
        for name, p in self.named_parameters():
            if p.requires_grad:
                out[self.dump_name(name)] = p
        return out

    def dump_name(self, name):
        """`<file stem>/<key>` of a parameter (training.md §4's --dump-grads names)."""
        n = name.removeprefix("base_model.model.")
        m = re.match(r"(.+)\.lora_([AB])\.default\.weight$", n)
        if m:
            mod = m.group(1)
            return f"adapter_model/base_model.model.{mod}.lora_{m.group(2)}.weight"
        n = n.replace(".base_layer.", ".")
        stem, key = self.key_of[n]
        return f"{stem}/{key}"

    # ---- forward -----------------------------------------------------------------------------

    def _run(self, fn, *args, **kw):
        if self.checkpointing and torch.is_grad_enabled():
            return _ckpt(fn, *args, use_reentrant=False, **kw)
        return fn(*args, **kw)

    @staticmethod
    def _vit_block(blk, x, film=None, placement=None):
        if film is None:
            return blk(x)
        g, b = film
        if placement == "pre_attn":
            x = x + blk.ls1(blk.attn(blk.norm1(x) * (1 + g) + b))
        else:
            x = x + blk.ls1(blk.attn(blk.norm1(x)))
            x = x * (1 + g) + b
        return x + blk.ls2(blk.mlp(blk.norm2(x)))

    def _tower(self, vit, depth, pix, film, placement):
        x = vit.norm_pre(vit._pos_embed(vit.patch_embed(pix)))
        for i in range(depth - 1):                  # the output of block depth-2
            f = film.get(i)
            if f is None:
                x = self._run(self._vit_block, vit.blocks[i], x)
            else:
                x = self._run(self._vit_block, vit.blocks[i], x, f, placement)
        return x[:, vit.num_prefix_tokens:]

    def _tactile(self, t6):
        if self.cfg.tactile.get("kind") == "t3":
            enc, trunk = self.tactile_encoder.encoder, self.tactile_encoder.trunk
            x = enc._pos_embed(enc.patch_embed(t6))          # CLS first, position on it too
            for blk in list(enc.blocks) + list(trunk.blocks):
                x = self._run(self._vit_block, blk, x)
            tokens = trunk.norm(x)[:, 1:]
            return tokens, tokens.mean(1)
        enc = self.tactile_vit
        x = enc.norm_pre(enc._pos_embed(enc.patch_embed(t6)))
        for blk in enc.blocks:
            x = self._run(self._vit_block, blk, x)
        x = enc.norm(x)
        tokens = x[:, enc.num_prefix_tokens:]
        return tokens, tokens.mean(1)

    def forward(self, images, tactile, proprio, prompt_ids):
        """images u8 [B, N, S, S, 3], tactile [B, C, St, St] or None, proprio [B, P]
        (normalised) or None, prompt_ids i64 [B, L] (−1 padding where prompts differ in
        length). Returns [B, K, A] normalised actions."""
        lens = (prompt_ids >= 0).sum(1)
        if bool((lens == lens[0]).all()):
            return self._forward(images, tactile, proprio, prompt_ids[:, : int(lens[0])])
        out = [None] * images.shape[0]
        for L in sorted(set(lens.tolist())):
            idx = (lens == L).nonzero().flatten()
            sub = self._forward(images[idx], None if tactile is None else tactile[idx],
                                None if proprio is None else proprio[idx], prompt_ids[idx, :L])
            for j, i in enumerate(idx.tolist()):
                out[i] = sub[j]
        return torch.stack(out)

    def _forward(self, images, tactile, proprio, ids):
        c = self.cfg
        dev = ids.device
        B, N = images.shape[:2]
        K, A = c.chunk, c.action_dim
        wdt = self.projector.fc1.weight.dtype
        tokens = z = None
        if c.uses_touch:
            tokens, z = self._tactile(tactile.to(dev, wdt))
        film = {n: {} for n in TOWER_NAMES}
        placement = None
        if c.fusion == "film":
            placement = c.tac["film"].get("placement", "pre_attn")
            for name in TOWER_NAMES:
                for n, gen in getattr(self.film, name).blocks.items():
                    if self._film_never_runs(f"film.{name}.blocks.{n}."):
                        continue
                    out = gen.raw(z).repeat_interleave(N, dim=0)[:, None]   # [B*N, 1, 2D]
                    film[name][int(n)] = (out[..., :gen.dim], out[..., gen.dim:])
        x = images.reshape(B * N, *images.shape[2:]).permute(0, 3, 1, 2).to(torch.float32) / 255.0
        feats = []
        for name, t in zip(TOWER_NAMES, c.towers):
            mean = torch.tensor(t["mean"], dtype=torch.float32, device=dev)[:, None, None]
            std = torch.tensor(t["std"], dtype=torch.float32, device=dev)[:, None, None]
            pix = ((x - mean) / std).to(wdt)
            feats.append(self._tower(getattr(self.vision_backbone, name), t["depth"], pix,
                                     film[name], placement))
        fused = torch.cat(feats, dim=-1)                            # [B*N, P, Dv]
        if c.fusion == "cross_attn":
            tt = self.cross_attn.tactile_proj(tokens).repeat_interleave(N, dim=0)
            for blk in self.cross_attn.blocks:
                fused = self._run(blk, fused, tt)
        patches = [self.projector(fused).reshape(B, -1, c.llm_dim)]
        if hasattr(self, "proprio_projector") and proprio is not None:
            patches.append(self.proprio_projector(proprio.to(dev, torch.float32))[:, None])
        if c.fusion == "concat":
            src = z[:, None] if c.tac["concat"]["tokens"] == "pooled" else tokens
            patches.append(self.tactile_projector(src))
        lm = self.language_model.model
        e_ids = lm.embed_tokens(ids)
        patches = torch.cat([p.to(e_ids.dtype) for p in patches], dim=1)
        num_patches = patches.shape[1]
        stop = lm.embed_tokens(torch.full((B, 1), STOP_ID, dtype=ids.dtype, device=dev))
        zeros = torch.zeros(B, K * A, e_ids.shape[-1], dtype=e_ids.dtype, device=dev)
        seq = torch.cat([e_ids[:, :1], patches, e_ids[:, 1:], zeros, stop], 1)
        L = seq.shape[1]
        pos = torch.arange(L, device=dev)[None].expand(B, -1)
        cos_sin = lm.rotary_emb(seq, pos)
        h = seq
        for layer in lm.layers:
            # No mask and is_causal off: OFT's bidirectional attention.
            h = self._run(layer, h, attention_mask=None, position_ids=pos,
                          position_embeddings=cos_sin)
        h = lm.norm(h)
        start = num_patches + ids.shape[1] - 1
        act = h[:, start:start + K * A]
        if not torch.is_autocast_enabled(act.device.type):
            act = act.to(torch.float32)
        return self.action_head(act)


def _assign(root, name, value, param):
    *parents, last = name.split(".")
    mod = root
    for p in parents:
        mod = mod[int(p)] if p.isdigit() and isinstance(mod, (nn.ModuleList, nn.Sequential)) \
            else getattr(mod, p)
    if param:
        setattr(mod, last, nn.Parameter(value, requires_grad=False))
    else:
        mod.register_buffer(last, value)


def _stem_of(stem):
    return "fusion" if stem in ("film", "tactile_projector", "cross_attn") else stem


def _key_in(stem, name):
    return name if _stem_of(stem) == "fusion" else name[len(stem) + 1:]


def _unused(name, cfg):
    if ".attn_pool." in name or name.startswith("language_model.lm_head"):
        return True
    if name.startswith("tactile_encoder.encoder.norm."):      # T3's encoder: the trunk's norm
        return True
    for tname, t in zip(TOWER_NAMES, cfg.towers):
        p = f"vision_backbone.{tname}."
        if name.startswith(p + "norm.") or name.startswith(p + f"blocks.{t['depth'] - 1}."):
            return True
        if name.startswith(p + "fc_norm") or name.startswith(p + "head"):
            return True
    return False


# ---- `tacfilm train`'s fresh LoRA factors ---------------------------------------------------

_M64 = (1 << 64) - 1
_GAMMA = 0x9E3779B97F4A7C15


def splitmix_stream(seed, n, start=0):
    """Draws `start+1 .. start+n` of the project's SplitMix64 (src/rng.rs) seeded `seed`, as
    uint64 numpy (the generator's state advances by a constant, so the stream vectorises)."""
    s0 = np.uint64((seed ^ _GAMMA) & _M64)
    k = np.arange(start + 1, start + n + 1, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = s0 + k * np.uint64(_GAMMA)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def _tacfilm_gaussian(pol, mods, r, seed):
    """`A ~ N(0, (1/r)²)` as `tacfilm train` draws it (Box–Muller over SplitMix64 seeded
    `seed ^ 0x104A`, the targets in its order), so the same seed gives the same factors."""
    out, used = {}, 0
    for m in mods:
        lin = _get(pol, m)
        inp = lin.in_features
        n = r * inp
        z = splitmix_stream(seed ^ 0x104A, 2 * n, used)
        used += 2 * n
        u1 = ((z[0::2] >> np.uint64(11)).astype(np.float64) + 0.5) / float(1 << 53)
        u2 = (z[1::2] >> np.uint64(11)).astype(np.float64) / float(1 << 53)
        g = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * math.pi * u2)
        out[m] = torch.from_numpy((g * (1.0 / r)).astype(np.float32)).reshape(r, inp)
    return out
