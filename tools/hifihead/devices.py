"""Which device a stage computes on: the ``--device auto|cpu|cuda`` of optimize
(``--set device=...``) and refine-maps. auto = CUDA when torch sees a CUDA device, else CPU."""

from __future__ import annotations

import os
import sys

DEVICES = ("auto", "cpu", "cuda")
# what an NVIDIA driver makes visible (Linux; /dev/dxg: WSL)
DRIVER_PATHS = ("/proc/driver/nvidia/version", "/dev/nvidiactl", "/dev/dxg")


def cuda_possible() -> bool:
    """False when no CUDA device can be there (no NVIDIA driver visible, macOS, or
    CUDA_VISIBLE_DEVICES empty or -1), so that auto needs no torch import (~2 s) to say cpu."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None and visible.strip() in ("", "-1"):
        return False
    if sys.platform == "darwin":
        return False
    return sys.platform == "win32" or any(os.path.exists(p) for p in DRIVER_PATHS)


def precheck(name: str) -> None:
    """ValueError now, without torch, for a device that cannot work: not auto, cpu or cuda,
    or cuda where no CUDA device can be there (``cuda_possible``). Torch's own check comes
    when the stage has imported it."""
    if name not in DEVICES:
        raise ValueError(f"device: expected auto, cpu or cuda, got {name!r}")
    if name == "cuda" and not cuda_possible():
        raise ValueError("device cuda requested but torch sees no CUDA device (no NVIDIA driver visible)")


def resolve(name: str) -> str:
    """auto | cpu | cuda -> "cpu" or "cuda"; ValueError for cuda when torch sees no CUDA
    device. Imports torch only where a CUDA device may be there."""
    precheck(name)
    if name == "cpu" or (name == "auto" and not cuda_possible()):
        return "cpu"
    return torch_device(name).type


def torch_device(name: str):
    """auto | cpu | cuda -> torch.device; ValueError for cuda when torch sees no CUDA device."""
    import torch

    if name not in DEVICES:
        raise ValueError(f"device: expected auto, cpu or cuda, got {name!r}")
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise ValueError("device cuda requested but torch sees no CUDA device")
        return torch.device("cuda")
    return torch.device("cpu")
