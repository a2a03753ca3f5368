"""Block-sparse helpers in torch (differentiable): scatter element blocks, block mat-vec."""

from __future__ import annotations

import torch


def scatter_blocks(block_count: int, targets: torch.Tensor, blocks: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Sum element blocks [N, 3, 3] into ``block_count`` pattern blocks at ``targets`` [N]."""
    if out is None:
        out = blocks.new_zeros(block_count, 3, 3)
    return out.index_add(0, targets, blocks.reshape(-1, 3, 3))


def scatter_vectors(count: int, targets: torch.Tensor, values: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Sum per-element vectors [N, 3] into ``count`` vertices at ``targets`` [N]."""
    if out is None:
        out = values.new_zeros(count, 3)
    return out.index_add(0, targets.reshape(-1), values.reshape(-1, 3))


def block_matvec(blocks: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``y = A x`` for block-sparse A (blocks [B, 3, 3] at (rows, cols)) and x [V, 3]."""
    products = torch.einsum("bij,bj->bi", blocks, x[cols])
    return x.new_zeros(x.shape).index_add(0, rows, products)
