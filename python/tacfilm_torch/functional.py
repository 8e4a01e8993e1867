"""The TacFiLM / OpenVLA-OFT training step as plain torch functions over a checkpoint directory.

Written from ../shared/reference/model.md and training.md alone (no timm, no transformers): the
checkpoint's tensors are read into dicts under their file key names and the step is a batched
function of them, so autograd gives the gradients of exactly what the files describe. It is the
second, independent reference of `tools/make_fixtures.py --train` (whose first reference runs
the timm / transformers modules of `tacfilm_torch.modules`) and the model of
`benches/torch_train_peer.py`.

    ck = Checkpoint.load(DIR, dtype=torch.float64)      # adapter_model.safetensors if present
    params = ck.trainable()                             # {dump-grads name: leaf tensor}
    pred = ck.forward(batch)                            # [B, K, A] normalised actions
    loss = (pred - batch["targets"]).abs().mean()

Only `torch` and `safetensors` are needed. Sparsh tactile encoders are supported, T3 is not.
"""

from __future__ import annotations

import glob
import json
import math
import re
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file

STOP_ID = 2  # </s>

# model.md §2: the real towers, for checkpoints without tacfilm.json "vision_towers".
KNOWN_TOWERS = [
    dict(embed_dim=1024, depth=24, num_heads=16, mlp_hidden=4096, patch_size=14, img_size=224,
         class_token=True, reg_tokens=4, layerscale=True, act="gelu",
         mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225]),
    dict(embed_dim=1152, depth=27, num_heads=16, mlp_hidden=4304, patch_size=14, img_size=224,
         class_token=False, reg_tokens=0, layerscale=False, act="gelu_tanh",
         mean=[0.5, 0.5, 0.5], std=[0.5, 0.5, 0.5]),
]
TOWER_NAMES = ["featurizer", "fused_featurizer"]
DINO_MEAN, DINO_STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
SIGLIP_MEAN, SIGLIP_STD = [0.5, 0.5, 0.5], [0.5, 0.5, 0.5]

LLAMA_DEFAULTS = dict(hidden_size=4096, num_hidden_layers=32, num_attention_heads=32,
                      intermediate_size=11008, rms_norm_eps=1e-6, rope_theta=10000.0)

TOWER_LINEARS = ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
LLAMA_LINEARS = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj",
                 "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")


def _load_tensors(path: Path):
    if path.suffix == ".safetensors":
        return load_file(path)
    sd = torch.load(path, map_location="cpu", weights_only=True)
    return {k.removeprefix("module."): v for k, v in sd.items()}


def _find(d: Path, stem: str):
    """`<stem>--<step>_checkpoint.pt` or `.safetensors` (the newest step if several)."""
    hits = sorted(glob.glob(str(d / f"{stem}--*_checkpoint.*")),
                  key=lambda p: int(re.search(r"--(\d+)_checkpoint", p).group(1)))
    hits = [h for h in hits if h.endswith((".pt", ".safetensors"))]
    return Path(hits[-1]) if hits else None


def sparsh_sinpos(grid, dim, dtype):
    nb = math.ceil(dim / 4)
    f = 10000.0 ** (-torch.arange(nb, dtype=torch.float64) / nb)
    r = torch.arange(grid, dtype=torch.float64).repeat_interleave(grid)[:, None] * f
    c = torch.arange(grid, dtype=torch.float64).repeat(grid)[:, None] * f
    return torch.cat([r.sin(), r.cos(), c.sin(), c.cos()], dim=1)[:, :dim].to(dtype)


def lora_targets(tac, towers, text_config, tactile_cfg):
    """training.md §1: every module that gets an adapter, by its checkpoint path."""
    mods = []
    for name, t in zip(TOWER_NAMES, towers):
        for i in range(t["depth"] - 1):            # the last block never runs
            mods += [f"vision_backbone.{name}.blocks.{i}.{l}" for l in TOWER_LINEARS]
    mods += [f"projector.fc{i}" for i in (1, 2, 3)]
    for i in range(text_config["num_hidden_layers"]):
        mods += [f"language_model.model.layers.{i}.{l}" for l in LLAMA_LINEARS]
    if tactile_cfg is not None:
        for i in range(tactile_cfg["depth"]):
            mods += [f"tactile_encoder.blocks.{i}.{l}" for l in TOWER_LINEARS]
    return mods


class Checkpoint:
    """A loaded checkpoint: frozen `base` tensors (model.safetensors keys, and the tactile
    encoder's under `tactile_encoder.`), trainable `train[stem][key]` (fusion, action_head,
    proprio_projector) and `lora[module] = (A, B)`."""

    @classmethod
    def load(cls, d, dtype=torch.float32, device="cpu", lora_rank=32, adapter=True, seed=0):
        self = cls()
        d = Path(d)
        self.dir = d
        self.dtype, self.device = dtype, device
        cfg = json.loads((d / "config.json").read_text())
        self.text = dict(LLAMA_DEFAULTS, **cfg.get("text_config", {}))
        self.text.setdefault("num_key_value_heads", self.text["num_attention_heads"])
        tac_path = d / "tacfilm.json"
        self.tac = json.loads(tac_path.read_text()) if tac_path.exists() else {"fusion": "none"}
        self.towers = self.tac.get("vision_towers", KNOWN_TOWERS)
        for t, mean, std in zip(self.towers, (DINO_MEAN, SIGLIP_MEAN), (DINO_STD, SIGLIP_STD)):
            t.setdefault("mean", mean)
            t.setdefault("std", std)
        self.fusion = self.tac.get("fusion", "none")
        self.tactile_cfg = self.tac.get("tactile_encoder")
        if self.tactile_cfg is not None and self.tactile_cfg.get("kind", "sparsh") != "sparsh":
            raise NotImplementedError("only Sparsh tactile encoders")
        stats = json.loads((d / "dataset_statistics.json").read_text())
        key = self.tac.get("unnorm_key") or next(iter(stats))
        self.stats = stats[key]
        self.normalization = self.tac.get("normalization", "bounds_q99")

        def put(t):
            return t.to(device=device, dtype=dtype)

        base = {}
        index = d / "model.safetensors.index.json"
        shards = (sorted(set(json.loads(index.read_text())["weight_map"].values()))
                  if index.exists() else ["model.safetensors"])
        for s in shards:
            base.update({k: put(v) for k, v in load_file(d / s).items()})
        if self.tactile_cfg is not None:
            for k, v in load_file(d / "tactile_encoder.safetensors").items():
                if k != "pos_embed.frequency_bands":
                    base["tactile_encoder." + k] = put(v)
        self.base = base
        self.train = {}
        if self.fusion != "none":
            self.train["fusion"] = {k: put(v) for k, v in
                                    load_file(d / "fusion.safetensors").items()}
        self.head_file = _find(d, "action_head")
        self.train["action_head"] = {k: put(v) for k, v in
                                     _load_tensors(self.head_file).items()}
        self.proprio_file = _find(d, "proprio_projector")
        if self.proprio_file is not None:
            self.train["proprio_projector"] = {k: put(v) for k, v in
                                               _load_tensors(self.proprio_file).items()}
        self.num_chunk = self.tac.get("num_actions_chunk", 8)
        self.action_dim = self.tac.get("action_dim", 7)

        self.targets = lora_targets(self.tac, self.towers, self.text, self.tactile_cfg)
        self.lora = {}
        ad = d / "adapter_model.safetensors"
        if adapter and ad.exists():
            acfg = json.loads((d / "adapter_config.json").read_text())
            sd = load_file(ad)
            for m in self.targets:
                a = sd[f"base_model.model.{m}.lora_A.weight"]
                b = sd[f"base_model.model.{m}.lora_B.weight"]
                self.lora[m] = (put(a), put(b))
            self.lora_scale = acfg["lora_alpha"] / acfg["r"]
        else:
            # training.md §1: A ~ N(0, (1/r)^2), B = 0, alpha = min(r, 16).
            g = torch.Generator().manual_seed(seed)
            r = lora_rank
            for m in self.targets:
                w = base[m + ".weight"]
                a = torch.randn(r, w.shape[1], generator=g, dtype=torch.float32) / r
                self.lora[m] = (put(a), torch.zeros(w.shape[0], r, dtype=dtype, device=device))
            self.lora_scale = min(r, 16) / r
        return self

    # ---- parameters -------------------------------------------------------------------------

    def trainable(self):
        """Every trainable tensor as a leaf with requires_grad, under its --dump-grads name."""
        out = {}
        for m, (a, b) in self.lora.items():
            a.requires_grad_(True)
            b.requires_grad_(True)
            out[f"adapter_model/base_model.model.{m}.lora_A.weight"] = a
            out[f"adapter_model/base_model.model.{m}.lora_B.weight"] = b
        for stem, sd in self.train.items():
            for k, v in sd.items():
                v.requires_grad_(True)
                out[f"{stem}/{k}"] = v
        return out

    # ---- building blocks --------------------------------------------------------------------

    def lin(self, src, key, x):
        y = F.linear(x, src[key + ".weight"], src.get(key + ".bias"))
        if src is self.base and key in self.lora:
            a, b = self.lora[key]
            y = y + self.lora_scale * F.linear(F.linear(x, a), b)
        return y

    @staticmethod
    def ln(src, key, x, eps):
        return F.layer_norm(x, x.shape[-1:], src[key + ".weight"], src[key + ".bias"], eps)

    @staticmethod
    def attention(q, k, v):
        """q [B, H, Tq, hd], k/v [B, H, Tk, hd], no mask."""
        if q.dtype == torch.float64:
            s = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
            return s.softmax(-1) @ v
        return F.scaled_dot_product_attention(q, k, v)

    def vit_block(self, p, x, heads, act, ls, film=None, placement=None, eps=1e-6):
        W = self.base
        Bn, T, D = x.shape
        h = self.ln(W, p + "norm1", x, eps)
        if film is not None and placement == "pre_attn":
            h = h * (1 + film[0]) + film[1]
        qkv = self.lin(W, p + "attn.qkv", h).reshape(Bn, T, 3, heads, D // heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        a = self.attention(q, k, v).transpose(1, 2).reshape(Bn, T, D)
        a = self.lin(W, p + "attn.proj", a)
        x = x + (W[p + ls[0]] * a if ls else a)
        if film is not None and placement == "post_attn":
            x = x * (1 + film[0]) + film[1]
        h = self.ln(W, p + "norm2", x, eps)
        m = self.lin(W, p + "mlp.fc2", act(self.lin(W, p + "mlp.fc1", h)))
        return x + (W[p + ls[1]] * m if ls else m)

    def tower(self, name, t, pix, film, placement):
        """pix [B', 3, S, S] normalised -> [B', patches, D] (output of block depth-2)."""
        W, p = self.base, f"vision_backbone.{name}."
        x = F.conv2d(pix, W[p + "patch_embed.proj.weight"], W[p + "patch_embed.proj.bias"],
                     stride=t["patch_size"]).flatten(2).transpose(1, 2)
        x = x + W[p + "pos_embed"]
        prefix = []
        if t["class_token"]:
            prefix.append(W[p + "cls_token"].expand(x.shape[0], -1, -1))
        if t["reg_tokens"]:
            prefix.append(W[p + "reg_token"].expand(x.shape[0], -1, -1))
        n_pre = sum(q.shape[1] for q in prefix)
        x = torch.cat(prefix + [x], dim=1)
        act = ((lambda v: F.gelu(v)) if t.get("act", "gelu") == "gelu"
               else (lambda v: F.gelu(v, approximate="tanh")))
        ls = ("ls1.scale_factor", "ls2.scale_factor") if t["layerscale"] else None
        for i in range(t["depth"] - 1):
            x = self.vit_block(f"{p}blocks.{i}.", x, t["num_heads"], act, ls,
                               film.get(i), placement)
        return x[:, n_pre:]

    def tactile(self, t6):
        """Sparsh: t6 [B, C, S, S] in [0, 1] -> tokens [B, T, D], z [B, D]."""
        c, W, p = self.tactile_cfg, self.base, "tactile_encoder."
        x = F.conv2d(t6, W[p + "patch_embed.proj.weight"], W[p + "patch_embed.proj.bias"],
                     stride=c["patch_size"]).flatten(2).transpose(1, 2)
        x = x + sparsh_sinpos(c["img_size"] // c["patch_size"], c["embed_dim"],
                              x.dtype).to(x.device)
        R = 0
        if p + "register_tokens" in W:
            reg = W[p + "register_tokens"]
            R = reg.shape[1]
            x = torch.cat([reg.expand(x.shape[0], -1, -1), x], dim=1)
        ls = ("ls1.gamma", "ls2.gamma") if c.get("layerscale", True) else None
        for i in range(c["depth"]):
            x = self.vit_block(f"{p}blocks.{i}.", x, c["num_heads"], F.gelu, ls)
        x = self.ln(W, p + "norm", x, 1e-6)
        tokens = x[:, R:]
        return tokens, tokens.mean(1)

    def normalize_proprio(self, p):
        """training.md §2 (bounds_q99 or bounds): where(mask, clip(2(p-lo)/(hi-lo+1e-8)-1,
        -1, 1), p), then 0 where min == max."""
        s = self.stats["proprio"]
        lo_k, hi_k = ("q01", "q99") if self.normalization == "bounds_q99" else ("min", "max")
        as_t = lambda v: torch.tensor(v, dtype=p.dtype, device=p.device)
        lo, hi = as_t(s[lo_k]), as_t(s[hi_k])
        mask = torch.tensor(s.get("mask", [True] * p.shape[-1]), device=p.device)
        x = torch.where(mask, (2 * (p - lo) / (hi - lo + 1e-8) - 1).clamp(-1, 1), p)
        same = as_t(s["min"]) == as_t(s["max"])
        return torch.where(same, torch.zeros_like(x), x)

    def llama(self, x):
        tc, W = self.text, self.base
        nh, nkv = tc["num_attention_heads"], tc["num_key_value_heads"]
        hd = tc["hidden_size"] // nh
        eps = tc["rms_norm_eps"]
        B, L, _ = x.shape
        inv = 1.0 / (tc["rope_theta"] ** (torch.arange(0, hd, 2, dtype=torch.float64) / hd))
        ang = torch.arange(L, dtype=torch.float64)[:, None] * inv[None]
        ang = torch.cat([ang, ang], dim=-1)
        cos, sin = ang.cos().to(x.dtype).to(x.device), ang.sin().to(x.dtype).to(x.device)

        def rms(v, key):
            return v * torch.rsqrt(v.pow(2).mean(-1, keepdim=True) + eps) * W[key]

        def rope(t):
            rot = torch.cat([-t[..., hd // 2:], t[..., : hd // 2]], dim=-1)
            return t * cos + rot * sin

        for i in range(tc["num_hidden_layers"]):
            p = f"language_model.model.layers.{i}."
            h = rms(x, p + "input_layernorm.weight")
            q = rope(self.lin(W, p + "self_attn.q_proj", h).reshape(B, L, nh, hd).transpose(1, 2))
            k = rope(self.lin(W, p + "self_attn.k_proj", h).reshape(B, L, nkv, hd).transpose(1, 2))
            v = self.lin(W, p + "self_attn.v_proj", h).reshape(B, L, nkv, hd).transpose(1, 2)
            k = k.repeat_interleave(nh // nkv, dim=1)
            v = v.repeat_interleave(nh // nkv, dim=1)
            a = self.attention(q, k, v).transpose(1, 2).reshape(B, L, nh * hd)
            x = x + self.lin(W, p + "self_attn.o_proj", a)
            h = rms(x, p + "post_attention_layernorm.weight")
            g = self.lin(W, p + "mlp.gate_proj", h)
            u = self.lin(W, p + "mlp.up_proj", h)
            x = x + self.lin(W, p + "mlp.down_proj", F.silu(g) * u)
        return rms(x, "language_model.model.norm.weight")

    def head(self, x):
        H = self.train["action_head"]
        x = self.ln(H, "model.layer_norm1", x, 1e-5)
        x = F.relu(self.lin(H, "model.fc1", x))
        j = 0
        while f"model.mlp_resnet_blocks.{j}.ffn.0.weight" in H:
            p = f"model.mlp_resnet_blocks.{j}.ffn."
            x = x + F.relu(self.lin(H, p + "1", self.ln(H, p + "0", x, 1e-5)))
            j += 1
        x = self.ln(H, "model.layer_norm2", x, 1e-5)
        return self.lin(H, "model.fc2", x)

    # ---- the step ---------------------------------------------------------------------------

    def forward(self, batch):
        """batch: images u8 [B, N, S, S, 3], tactile [B, C, St, St] (with touch), proprio [B, P]
        raw (when the checkpoint has a proprio projector), prompt_ids i64 [B, L] (P: BOS first,
        ending in the empty piece; one length for the whole batch). Returns [B, K, A]."""
        dt, dev = self.dtype, self.device
        images = batch["images"].to(dev)
        B, N = images.shape[:2]
        ids = batch["prompt_ids"].to(dev)
        if (ids < 0).any():
            raise ValueError("padded prompts (-1) are not supported: give one prompt length")
        K, A = self.num_chunk, self.action_dim
        Fu = self.train.get("fusion")

        tokens = z = None
        if self.tactile_cfg is not None and self.fusion != "none":
            tokens, z = self.tactile(batch["tactile"].to(dev, dt))

        film = {n: {} for n in TOWER_NAMES}
        placement = None
        if self.fusion == "film":
            fc = self.tac["film"]
            placement = fc.get("placement", "pre_attn")
            for name, t in zip(TOWER_NAMES, self.towers):
                D = t["embed_dim"]
                for n in fc["blocks"][name]:
                    if n >= t["depth"] - 1:
                        continue    # the tower's last block never runs: no generator is stored
                    p = f"film.{name}.blocks.{n}."
                    out = (self.lin(Fu, p + "proj", z) if fc.get("hidden_dim", 0) == 0 else
                           self.lin(Fu, p + "fc2", F.gelu(self.lin(Fu, p + "fc1", z))))
                    # one (gamma, beta) per sample, shared by its N images
                    out = out.repeat_interleave(N, dim=0)[:, None]
                    film[name][n] = (out[..., :D], out[..., D:])

        x = images.reshape(B * N, *images.shape[2:]).permute(0, 3, 1, 2).to(dt) / 255.0
        feats = []
        for name, t in zip(TOWER_NAMES, self.towers):
            mean = torch.tensor(t["mean"], dtype=dt, device=dev)[:, None, None]
            std = torch.tensor(t["std"], dtype=dt, device=dev)[:, None, None]
            feats.append(self.tower(name, t, (x - mean) / std, film[name], placement))
        fused = torch.cat(feats, dim=-1)                        # [B*N, P, Dv]
        if self.fusion == "cross_attn":
            ca = self.tac["cross_attn"]
            tt = self.lin(Fu, "cross_attn.tactile_proj", tokens).repeat_interleave(N, dim=0)
            nh = ca["num_heads"]
            Bn, P, Dv = fused.shape
            hd = Dv // nh
            for i in range(ca["num_blocks"]):
                p = f"cross_attn.blocks.{i}."
                hq = self.ln(Fu, p + "norm_q", fused, 1e-5)
                hk = self.ln(Fu, p + "norm_kv", tt, 1e-5)
                q = self.lin(Fu, p + "attn.q_proj", hq).reshape(Bn, P, nh, hd).transpose(1, 2)
                k = self.lin(Fu, p + "attn.k_proj", hk).reshape(Bn, -1, nh, hd).transpose(1, 2)
                v = self.lin(Fu, p + "attn.v_proj", hk).reshape(Bn, -1, nh, hd).transpose(1, 2)
                a = self.attention(q, k, v).transpose(1, 2).reshape(Bn, P, Dv)
                fused = fused + self.lin(Fu, p + "attn.out_proj", a)
                hm = self.ln(Fu, p + "norm_mlp", fused, 1e-5)
                fused = fused + self.lin(Fu, p + "mlp.fc2",
                                         F.gelu(self.lin(Fu, p + "mlp.fc1", hm)))
        W = self.base
        h = F.gelu(self.lin(W, "projector.fc1", fused))
        h = F.gelu(self.lin(W, "projector.fc2", h))
        patches = [self.lin(W, "projector.fc3", h).reshape(B, -1, self.text["hidden_size"])]
        if "proprio_projector" in self.train:
            Pp = self.train["proprio_projector"]
            pn = self.normalize_proprio(batch["proprio"].to(dev, dt))
            patches.append(self.lin(Pp, "fc2", F.gelu(self.lin(Pp, "fc1", pn)))[:, None])
        if self.fusion == "concat":
            src = z[:, None] if self.tac["concat"]["tokens"] == "pooled" else tokens
            patches.append(self.lin(Fu, "tactile_projector.fc2",
                                    F.gelu(self.lin(Fu, "tactile_projector.fc1", src))))
        patches = torch.cat(patches, dim=1)
        num_patches = patches.shape[1]

        emb = W["language_model.model.embed_tokens.weight"]
        e_ids = emb[ids]                                        # [B, L, H]
        stop = emb[STOP_ID].expand(B, 1, -1)
        zeros = torch.zeros(B, K * A, emb.shape[1], dtype=dt, device=dev)
        seq = torch.cat([e_ids[:, :1], patches, e_ids[:, 1:], zeros, stop], dim=1)
        hidden = self.llama(seq)
        start = num_patches + ids.shape[1] - 1
        act = hidden[:, start:start + K * A].reshape(B, K, -1)
        return self.head(act)


def load_batch(path, prefix="batch."):
    t = load_file(path)
    return {k[len(prefix):]: v for k, v in t.items() if k.startswith(prefix)}


def main():                                                  # a smoke test on one directory
    import sys
    ck = Checkpoint.load(sys.argv[1], dtype=torch.float64)
    batch = load_batch(Path(sys.argv[1]) / "train.safetensors")
    pred = ck.forward(batch)
    print(json.dumps({"loss": float((pred - batch["targets"].double()).abs().mean()),
                      "trainable": len(ck.trainable())}))


if __name__ == "__main__":
    main()
