"""Handles: soft springs pulling vertices to targets (ARCSim node handles; docs/method.md §1.4).

``f_i = w_i k_h (t_i − x_i)`` per axis, with schedule weight ``w_i`` in [0, 1]; the matrix block
is the diagonal ``∂f_i/∂x_i = −w_i k_h I``.
"""

from __future__ import annotations

import torch


def handle_forces(
    x: torch.Tensor, nodes: torch.Tensor, targets: torch.Tensor, stiffness: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Spring forces on handled vertices and their diagonal stiffness.

    Args:
        x: Vertex positions [m], [V, 3].
        nodes: Handled vertex indices, int64 [N].
        targets: Target positions [m], [N, 3].
        stiffness: Effective stiffness ``w_i k_h`` [N/m], [N].

    Returns:
        ``(force [N, 3] N, block_coefficient [N] N/m)``: force on each handled vertex, and the
        scalar ``c`` of its diagonal block ``c I`` (``c = −w_i k_h``).
    """
    return stiffness[:, None] * (targets - x[nodes]), -stiffness
