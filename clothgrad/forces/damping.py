"""Stiffness-proportional damping (ARCSim's ``damping``; DESIGN §2.1).

``f_d = γ K v`` with ``K = ∂f/∂x`` of the internal (stretching + bending) forces and γ [s]; its
velocity Jacobian is ``γ K``.
"""

from __future__ import annotations

import torch

from clothgrad.solver.blocks import block_matvec


def damping_forces(
    internal_jacobian: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, v: torch.Tensor, gamma: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Damping force [N] [V, 3] and velocity-Jacobian blocks [N·s/m] [B, 3, 3].

    Args:
        internal_jacobian: ``∂f/∂x`` blocks of the internal forces [N/m], [B, 3, 3].
        rows, cols: Block coordinates, int64 [B].
        v: Vertex velocities [m/s], [V, 3].
        gamma: Damping coefficient γ [s], [].
    """
    jv = gamma * internal_jacobian
    return block_matvec(jv, rows, cols, v), jv
