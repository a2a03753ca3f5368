"""Input checks shared by the torch-facing API: clear errors before any kernel runs."""

from __future__ import annotations

import torch


def check_tensor(
    name: str,
    value: object,
    shape: tuple[int, ...],
    *,
    dtype: torch.dtype,
    device: torch.device,
) -> torch.Tensor:
    """Check that ``value`` is a finite tensor of the given shape, dtype and device.

    Raises:
        TypeError: Not a tensor, or the wrong dtype.
        ValueError: Wrong shape or device, or NaN/inf entries.
    """
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if value.dtype != dtype:
        raise TypeError(f"{name} must have dtype {dtype} (the simulator's), got {value.dtype}")
    if tuple(value.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(value.shape)}")
    if value.device != device:
        raise ValueError(f"{name} must be on device {device} (the simulator's), got {value.device}")
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return value
