"""Stiffness-proportional damping (ARCSim's ``damping``; docs/method.md §1.4).

``f_d = γ K v`` with ``K = ∂f/∂x`` of the internal (stretching + bending) forces and γ [s]; its
velocity Jacobian is ``γ K``.
"""

from __future__ import annotations

import torch

from clothgrad.solver.blocks import Scatter, block_matvec


def damping_forces(
    internal_jacobian: torch.Tensor, cols: torch.Tensor, row_scatter: Scatter, v: torch.Tensor, gamma: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Damping force [N] [V, 3] and velocity-Jacobian blocks [N·s/m] [B, 3, 3].

    Args:
        internal_jacobian: ``∂f/∂x`` blocks of the internal forces [N/m], [B, 3, 3].
        cols: Block columns, int64 [B]; ``row_scatter`` sums over block rows.
        v: Vertex velocities [m/s], [V, 3].
        gamma: Damping coefficient γ [s], [].
    """
    jv = gamma * internal_jacobian
    return block_matvec(jv, cols, row_scatter, v), jv
