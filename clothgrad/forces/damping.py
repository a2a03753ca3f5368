"""Stiffness-proportional damping (ARCSim's ``damping``; docs/method.md §1.4).

``f_d = γ K v`` with ``K = ∂f/∂x`` of the internal (stretching + bending) forces and γ [s]; its
velocity Jacobian is ``γ K``.
"""

from __future__ import annotations

import torch


def damping_forces(
    internal_jacobian: torch.Tensor, internal_jacobian_v: torch.Tensor, gamma: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Damping force [N] [V, 3] and velocity-Jacobian blocks [N·s/m] [B, 3, 3].

    Args:
        internal_jacobian: ``K = ∂f/∂x`` blocks of the internal forces [N/m], [B, 3, 3].
        internal_jacobian_v: ``K v`` [N/s], [V, 3] (the implicit step needs it too: computed once).
        gamma: Damping coefficient γ [s], [].
    """
    return gamma * internal_jacobian_v, gamma * internal_jacobian
