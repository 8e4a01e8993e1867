"""tacfilm_torch: the TacFiLM / OpenVLA-OFT policy in PyTorch, and its fine-tuning under torchrun.

- `tacfilm_torch.functional`: the training step as plain torch functions over a checkpoint
  directory's tensors (`Checkpoint`, `load_batch`); needs only torch and safetensors.
- `tacfilm_torch.modules`: the policy's parts as timm / transformers modules with the
  checkpoint's key names.
- `tacfilm_torch.policy`: the assembled policy, loading and saving the checkpoint layout of
  model.md, LoRA through peft.
- `tacfilm_torch.data`: samples from our MCAP episodes or a LeRobot dataset, the statistics,
  normalisation and augmentation of training.md.
- `tacfilm_torch.train`: `torchrun --nproc_per_node N -m tacfilm_torch.train BASE --data DS
  --out DIR` (console script `tacfilm-torch-train`).
"""

from .functional import (KNOWN_TOWERS, LLAMA_DEFAULTS, STOP_ID, TOWER_NAMES,  # noqa: F401
                         Checkpoint, load_batch, lora_targets, sparsh_sinpos)

__version__ = "0.1.0"
