"""The one place labkit picks a torch device: :func:`resolve_device` ("auto", "cpu", "cuda", "cuda:1", "mps").

Why one function: ``train``, ``evaluate``, both experiments and the command line (``--device``)
all ask the same question, and ``auto`` must mean the same everywhere: **CUDA if available, else
Apple's MPS, else the CPU**. An unknown name or a device this machine lacks is a ``ValueError``
that lists what is valid and what the machine has, before any work starts.

The precision a device trains at (bf16 / fp16 autocast or fp32) is the recipe's business:
:func:`labkit.training.autocast_dtype`. Under ``torchrun`` with CUDA each process then takes its
``LOCAL_RANK`` GPU (:func:`labkit.distributed.join`).
"""

from __future__ import annotations

import torch

__all__ = ["DEVICE_NAMES", "AUTO_PICKS", "resolve_device", "available_devices", "describe", "PRECISION_NAMES"]

#: What ``--device`` takes (``cuda:N`` picks the N-th GPU).
DEVICE_NAMES = ("auto", "cpu", "cuda", "mps")
#: What ``auto`` picks, in words (the CLI's help text).
AUTO_PICKS = "auto: CUDA if available, else Apple MPS, else the CPU"


def _mps_available() -> bool:
    mps = getattr(torch.backends, "mps", None)
    return bool(mps is not None and mps.is_available())


def available_devices() -> list[str]:
    """What this machine can train on, e.g. ``["cpu", "cuda:0", "cuda:1"]`` or ``["cpu", "mps"]``."""
    found = ["cpu"]
    if torch.cuda.is_available():
        found += [f"cuda:{i}" for i in range(torch.cuda.device_count())] or ["cuda"]
    if _mps_available():
        found.append("mps")
    return found


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """The torch device ``name`` asks for; ``"auto"`` (and ``None``) picks CUDA, then MPS, then the CPU.

    Explicit names: ``"cpu"``, ``"cuda"`` (the current GPU), ``"cuda:N"``, ``"mps"`` (or a
    ``torch.device``). Raises ``ValueError`` for an unknown name or a device this machine lacks.
    """
    if name is None or (isinstance(name, str) and name.strip().lower() == "auto"):
        if torch.cuda.is_available():
            return torch.device("cuda")
        if _mps_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        device = name if isinstance(name, torch.device) else torch.device(name.strip().lower())
    except (RuntimeError, ValueError, TypeError, AttributeError):
        device = None
    if device is None or device.type not in DEVICE_NAMES:
        raise ValueError(f"unknown device {name!r}; valid: {', '.join(DEVICE_NAMES)} (or cuda:N); "
                         f"this machine has: {', '.join(available_devices())}")
    missing = None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            missing = "no CUDA GPU is available"
        elif device.index is not None and device.index >= torch.cuda.device_count():
            missing = f"there are {torch.cuda.device_count()} CUDA GPU(s)"
    elif device.type == "mps" and not _mps_available():
        missing = "Apple MPS is not available"
    elif device.type == "cpu" and device.index not in (None, 0):
        missing = "the CPU is device cpu"
    if missing:
        raise ValueError(f"device {str(device)!r} is not available: {missing}; this machine has: "
                         f"{', '.join(available_devices())} ({AUTO_PICKS})")
    return device


#: Names of the precisions a run trains at, by autocast dtype (None: no autocast, fp32 throughout);
#: runs and the notebooks' cache record them (:func:`labkit.training.precision_name`).
PRECISION_NAMES = {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}


def describe(device: torch.device, autocast: torch.dtype | None) -> str:
    """``"cpu (bf16 autocast)"``, ``"cuda (fp16 autocast, gradient scaling)"``, ``"mps (fp32)"``: what a run uses."""
    if autocast is None:
        return f"{device} (fp32)"
    name = PRECISION_NAMES.get(autocast, str(autocast).replace("torch.", ""))
    return f"{device} ({name} autocast{', gradient scaling' if autocast == torch.float16 else ''})"
