"""The policy's parts as PyTorch modules, under the key names of the checkpoint files.

The vision towers and the Sparsh tactile encoder are timm `VisionTransformer`s, the language
model is transformers' `LlamaForCausalLM`; the OFT / TacFiLM heads are small enough to restate
here with their upstream key names (model.md §2–5). `tools/make_fixtures.py` builds its
reference policies from these, and `tacfilm_torch.policy` assembles the trainable policy.
"""

from __future__ import annotations

import math
import types

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


class FusedProjector(nn.Module):
    """OFT's PrismaticProjector with a fused backbone: fc1, GELU, fc2, GELU, fc3."""

    def __init__(self, vision_dim, llm_dim):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)
        self.act_fn1, self.act_fn2 = nn.GELU(), nn.GELU()

    def forward(self, x):
        return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(x)))))


class ProprioProjector(nn.Module):
    def __init__(self, proprio_dim, llm_dim):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim)
        self.fc2 = nn.Linear(llm_dim, llm_dim)
        self.act_fn1 = nn.GELU()

    def forward(self, x):
        return self.fc2(self.act_fn1(self.fc1(x)))


class MLPResNetBlock(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x):
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    def __init__(self, num_blocks, input_dim, hidden_dim, output_dim):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim)
                                                for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    def __init__(self, llm_dim, action_dim, num_blocks=2):
        super().__init__()
        self.action_dim = action_dim
        self.model = MLPResNet(num_blocks, llm_dim * action_dim, llm_dim, action_dim)

    def predict_action(self, hidden):            # hidden: [K*A, llm_dim] -> [K, A]
        return self.model(hidden.reshape(-1, self.action_dim * hidden.shape[-1]))

    def forward(self, hidden):                   # hidden: [B, K*A, llm_dim] -> [B, K, A]
        B = hidden.shape[0]
        return self.model(hidden.reshape(B, -1, self.action_dim * hidden.shape[-1]))


class DDPWrapper(nn.Module):
    """Stands in for DistributedDataParallel so state_dict() gets the `module.` prefix (and
    the matching `_metadata`) that OFT's training checkpoints carry."""

    def __init__(self, module):
        super().__init__()
        self.module = module


class TwoLayer(nn.Module):
    def __init__(self, d_in, hidden, d_out):
        super().__init__()
        self.fc1 = nn.Linear(d_in, hidden)
        self.fc2 = nn.Linear(hidden, d_out)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class FilmGenerator(nn.Module):
    def __init__(self, z_dim, dim, hidden):
        super().__init__()
        if hidden:
            self.fc1 = nn.Linear(z_dim, hidden)
            self.fc2 = nn.Linear(hidden, 2 * dim)
        else:
            self.proj = nn.Linear(z_dim, 2 * dim)
        self.dim = dim

    def raw(self, z):
        return self.proj(z) if hasattr(self, "proj") else self.fc2(F.gelu(self.fc1(z)))

    def forward(self, z):
        out = self.raw(z)
        return out[..., : self.dim], out[..., self.dim:]


class CrossAttention(nn.Module):
    def __init__(self, dim, num_heads):
        super().__init__()
        self.q_proj, self.k_proj = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.v_proj, self.out_proj = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.num_heads = num_heads

    def forward(self, x, t):
        """x [..., N, D], t [..., T, D] (leading dims shared)."""
        h = self.num_heads
        q = self.q_proj(x).unflatten(-1, (h, -1)).transpose(-3, -2)   # [..., h, N, hd]
        k = self.k_proj(t).unflatten(-1, (h, -1)).transpose(-3, -2)
        v = self.v_proj(t).unflatten(-1, (h, -1)).transpose(-3, -2)
        o = F.scaled_dot_product_attention(q, k, v)
        return self.out_proj(o.transpose(-3, -2).flatten(-2))


class CrossAttnBlock(nn.Module):
    def __init__(self, dim, num_heads, mlp_ratio):
        super().__init__()
        self.norm_q, self.norm_kv = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = CrossAttention(dim, num_heads)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = TwoLayer(dim, int(dim * mlp_ratio), dim)

    def forward(self, x, t):
        kv = self.norm_kv(t)
        x = x + self.attn(self.norm_q(x), kv)
        return x + self.mlp(self.norm_mlp(x))


class LoraLinear(nn.Module):
    """PEFT's lora.Linear with its one adapter ("default"), as its state dict names it:
    base_layer.{weight,bias}, lora_A.default.weight [r, in], lora_B.default.weight [out, r]."""

    def __init__(self, base: nn.Linear, r, alpha):
        super().__init__()
        self.base_layer = base
        self.lora_A = nn.ModuleDict({"default": nn.Linear(base.in_features, r, bias=False)})
        self.lora_B = nn.ModuleDict({"default": nn.Linear(r, base.out_features, bias=False)})
        self.scaling = alpha / r

    def forward(self, x):
        return self.base_layer(x) + self.lora_B["default"](self.lora_A["default"](x)) * self.scaling


def add_lora(module, r, alpha):
    """PEFT's target_modules="all-linear" on a tower: every nn.Linear gets an adapter."""
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Linear):
            setattr(module, name, LoraLinear(child, r, alpha))
        else:
            add_lora(child, r, alpha)


class FiLMedVisionTransformerBlock(nn.Module):
    """OFT's language-FiLM block wrapper (prismatic/models/film_vit_wrapper.py): the FiLM
    affine sits between the attention and the MLP halves of the wrapped timm block."""

    def __init__(self, block, vision_dim, llm_dim):
        super().__init__()
        self.block = block
        self.scale = nn.Linear(llm_dim, vision_dim)
        self.shift = nn.Linear(llm_dim, vision_dim)

    def forward(self, x, average_language_embedding):
        gamma = self.scale(average_language_embedding)[:, None]
        beta = self.shift(average_language_embedding)[:, None]
        b = self.block
        x = x + b.drop_path1(b.ls1(b.attn(b.norm1(x))))
        x = x * (1 + gamma) + beta
        return x + b.drop_path2(b.ls2(b.mlp(b.norm2(x))))


def make_tower(cfg):
    """A vision tower as OFT builds it with timm (model.md §2), from a `vision_towers` entry."""
    from timm.models.vision_transformer import VisionTransformer
    mlp_ratio = cfg["mlp_hidden"] / cfg["embed_dim"]
    assert int(cfg["embed_dim"] * mlp_ratio) == cfg["mlp_hidden"]
    return VisionTransformer(
        img_size=cfg["img_size"], patch_size=cfg["patch_size"], in_chans=3, num_classes=0,
        # SigLIP keeps its (unused) attention-pool head, as the published files do.
        global_pool="token" if cfg["class_token"] else "map",
        embed_dim=cfg["embed_dim"], depth=cfg["depth"], num_heads=cfg["num_heads"],
        mlp_ratio=mlp_ratio, qkv_bias=True,
        init_values=1e-5 if cfg["layerscale"] else None,
        class_token=cfg["class_token"], reg_tokens=cfg["reg_tokens"], no_embed_class=True,
        act_layer=cfg.get("act", "gelu"))


def make_tactile_encoder(c):
    """The Sparsh encoder (model.md §3) as a timm ViT from a `tactile_encoder` block."""
    from timm.models.vision_transformer import VisionTransformer
    enc = VisionTransformer(
        img_size=c["img_size"], patch_size=c["patch_size"], in_chans=c["in_chans"],
        num_classes=0, global_pool="", embed_dim=c["embed_dim"], depth=c["depth"],
        num_heads=c["num_heads"], mlp_ratio=c["mlp_ratio"], qkv_bias=True,
        init_values=1e-5 if c.get("layerscale", True) else None, class_token=False,
        reg_tokens=c.get("num_register_tokens", 0), no_embed_class=True, act_layer="gelu")
    # Sparsh adds a fixed sinusoidal position to the patches only; timm's learned pos_embed
    # with no_embed_class does exactly that once it holds the table (it is not saved).
    grid = c["img_size"] // c["patch_size"]
    enc.pos_embed = nn.Parameter(torch.from_numpy(sparsh_sinpos(grid, c["embed_dim"]))[None]
                                 .float(), requires_grad=False)
    return enc


def make_t3_encoder(c):
    """T3 (alanzjl/t3, `t3_medium`; model.md §3) as one module: `encoder` (a timm ViT: CLS
    token with position, LN eps 1e-6, no LayerScale; its final norm unused) and `trunk`
    (blocks with LN eps 1e-5 and a final norm), under the file's `encoder.` / `trunk.` keys."""
    from functools import partial
    from timm.models.vision_transformer import Block, VisionTransformer
    root = nn.Module()
    root.encoder = VisionTransformer(
        img_size=c["img_size"], patch_size=c["patch_size"], in_chans=c.get("in_chans", 3),
        num_classes=0, global_pool="", embed_dim=c["embed_dim"], depth=c["depth"],
        num_heads=c["num_heads"], mlp_ratio=c.get("mlp_ratio", 4.0), qkv_bias=True,
        init_values=None, class_token=True, reg_tokens=0, no_embed_class=False,
        act_layer="gelu")
    root.trunk = nn.Module()
    root.trunk.blocks = nn.ModuleList([
        Block(c["embed_dim"], c["num_heads"], c.get("mlp_ratio", 4.0), qkv_bias=True,
              norm_layer=partial(nn.LayerNorm, eps=1e-5))
        for _ in range(c.get("trunk_depth", 0))])
    root.trunk.norm = nn.LayerNorm(c["embed_dim"], eps=1e-5)
    return root


def sparsh_sinpos(grid, dim):
    """Sparsh's SinusoidalEmbed over the patch grid (`ij` order), float64 numpy."""
    nb = math.ceil(dim / 4)
    freqs = 10000.0 ** (-np.arange(nb, dtype=np.float64) / nb)
    rows, cols = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    r = rows.reshape(-1, 1).astype(np.float64) * freqs
    c = cols.reshape(-1, 1).astype(np.float64) * freqs
    return np.concatenate([np.sin(r), np.cos(r), np.sin(c), np.cos(c)], axis=1)[:, :dim]


def make_llm(text_config, same_dtype_rmsnorm=False):
    """transformers' Llama with OFT's bidirectional attention (every layer's is_causal off)."""
    from transformers import LlamaConfig, LlamaForCausalLM
    from transformers.models.llama.modeling_llama import LlamaRMSNorm
    cfg = LlamaConfig(**dict(dict(attn_implementation="sdpa"), **text_config))
    lm = LlamaForCausalLM(cfg)
    for layer in lm.model.layers:
        # OFT decodes all action slots in parallel with full (bidirectional) attention.
        layer.self_attn.is_causal = False
    if same_dtype_rmsnorm:
        for mod in lm.modules():
            if isinstance(mod, LlamaRMSNorm):
                mod.forward = types.MethodType(_rmsnorm_same_dtype, mod)
    return lm


def _rmsnorm_same_dtype(self, x):
    # Upstream upcasts to float32 (a widening for bf16/f32 activations); for a float64
    # reference that would be a narrowing, so the same formula is evaluated in x's dtype.
    return self.weight * (x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.variance_epsilon))
