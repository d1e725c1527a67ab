"""Choice of the PyTorch device from the ``device`` config key (auto | cpu | cuda)."""

from __future__ import annotations

from .errors import ConfigError


def resolve_device(name: str):
    """``auto``: cuda if available, else cpu. ``cuda`` without a GPU is a :class:`ConfigError`."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device=cuda is not available: no CUDA GPU is visible to PyTorch; use device=cpu or device=auto")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"device={name!r} is not allowed: must be one of auto, cpu, cuda")
    return torch.device(name)
