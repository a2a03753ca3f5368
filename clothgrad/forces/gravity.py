"""Gravity: ``f_i = m_i g`` on every vertex (no matrix block)."""

from __future__ import annotations

import torch


def gravity_forces(mass: torch.Tensor, gravity: torch.Tensor) -> torch.Tensor:
    """Gravitational forces [N], [V, 3], from vertex masses [kg] [V] and g [m/s²] [3]."""
    return mass[:, None] * gravity
