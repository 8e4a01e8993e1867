#!/usr/bin/env python3
"""Write small torch.save checkpoints plus the values the Rust `.pt` reader must recover.

Usage: python tools/make_pt_samples.py [out_dir]   (default: tests/fixtures/pt)

sample.json maps each file name to {tensor name: {dtype, shape, values, hex}}, where `hex` is
the contiguous little-endian bytes of the tensor, so the comparison is bit-exact.
"""
import collections
import json
import pathlib
import sys

import torch

DTYPE_NAMES = {torch.float32: "f32", torch.float16: "f16", torch.bfloat16: "bf16"}


def expected(state, prefix=""):
    """Flatten like the reader does: nested dicts joined with '.', non-tensor leaves dropped."""
    out = {}
    for key, value in state.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, torch.Tensor):
            t = value.detach().contiguous()
            raw = t.view(-1).view(torch.uint8) if t.numel() else torch.empty(0, dtype=torch.uint8)
            out[name] = {
                "dtype": DTYPE_NAMES[t.dtype],
                "shape": list(t.shape),
                "values": [float(v) for v in t.float().reshape(-1).tolist()],
                "hex": bytes(raw.tolist()).hex(),
            }
        elif isinstance(value, dict):
            out.update(expected(value, name))
    return out


def main():
    out_dir = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/pt")
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)

    # A flat OrderedDict with views that share one storage (torch.save keeps the sharing:
    # one data/<key> entry, several tensors with their own offset and strides).
    base = torch.arange(12, dtype=torch.float32).reshape(3, 4) * 0.25 - 1.0
    sample = collections.OrderedDict()
    sample["fc1.weight"] = torch.tensor([[1.0, -2.5, 3.25], [0.5, 0.0, -7.0]], dtype=torch.float32)
    sample["fc1.bias"] = torch.tensor([1.5, -2.25, 3.0], dtype=torch.bfloat16)
    sample["module.proj.weight"] = torch.tensor([0.125, -4.0, 6.5, 100.0], dtype=torch.float32)
    sample["half"] = torch.tensor([[0.5, -1.0], [2.0, 65504.0]], dtype=torch.float16)
    sample["base"] = base
    sample["base_view"] = base[1:, 1::2]  # offset 5, stride (4, 2): not contiguous
    sample["base_t"] = base.t()  # stride (1, 4)
    sample["scale"] = torch.tensor(2.0)  # 0-d
    torch.save(sample, out_dir / "sample.pt")

    # A training-style checkpoint: a module's state_dict (Parameters, `_metadata` BUILD)
    # nested under "model" with scalar leaves beside it, written with protocol 4
    # (FRAME, MEMOIZE, STACK_GLOBAL, SHORT_BINUNICODE).
    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.LayerNorm(2)).to(torch.bfloat16)
    nested = {"model": net.state_dict(), "step": 3, "lr": 1e-4, "tag": "oft", "done": True, "none": None}
    # A bare Parameter pickles through torch._utils._rebuild_parameter.
    nested["extra"] = {"param": torch.nn.Parameter(torch.tensor([0.75, -0.5]))}
    torch.save(nested, out_dir / "nested.pt", pickle_protocol=4)

    want = {"sample.pt": expected(sample), "nested.pt": expected(nested)}
    (out_dir / "sample.json").write_text(json.dumps(want, indent=1, sort_keys=True) + "\n")
    for name in want:
        print(f"{out_dir / name}: {(out_dir / name).stat().st_size} bytes, {len(want[name])} tensors")


if __name__ == "__main__":
    main()
