"""The sparse solve and its adjoint; the scatter-sum used for assembly."""

from __future__ import annotations

import numpy as np
import torch

from clothgrad.model import BlockPattern
from clothgrad.solver.blocks import Scatter, block_matvec
from clothgrad.solver.linear import block_solve

F64 = torch.float64


def random_spd_blocks(pattern: BlockPattern, seed: int = 0) -> torch.Tensor:
    """Symmetric, diagonally dominant blocks on ``pattern``."""
    g = torch.Generator().manual_seed(seed)
    blocks = torch.randn(pattern.block_count, 3, 3, generator=g, dtype=F64)
    # symmetrize: the block (i, j) must be the transpose of (j, i)
    key = {(int(r), int(c)): k for k, (r, c) in enumerate(zip(pattern.rows, pattern.cols))}
    for (r, c), k in key.items():
        if r > c:
            blocks[k] = blocks[key[(c, r)]].T
        elif r == c:
            blocks[k] = blocks[k] + blocks[k].T + 20 * torch.eye(3, dtype=F64)
    return blocks


def chain_pattern(vertex_count: int) -> BlockPattern:
    rows = np.concatenate([np.arange(vertex_count), np.arange(vertex_count - 1), np.arange(1, vertex_count)])
    cols = np.concatenate([np.arange(vertex_count), np.arange(1, vertex_count), np.arange(vertex_count - 1)])
    return BlockPattern.from_pairs(rows, cols, vertex_count)[0]


def dense(blocks: torch.Tensor, pattern: BlockPattern) -> torch.Tensor:
    n = pattern.vertex_count
    out = torch.zeros(n, 3, n, 3, dtype=F64)
    out[pattern.rows, :, pattern.cols, :] = blocks
    return out.reshape(3 * n, 3 * n)


def test_block_solve_matches_a_dense_solve():
    """The SuperLU solve on the block pattern equals a dense solve of the same matrix."""
    pattern = chain_pattern(6)
    blocks = random_spd_blocks(pattern)
    rhs = torch.randn(6, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    z = block_solve(blocks, rhs, pattern)
    expected = torch.linalg.solve(dense(blocks, pattern), rhs.reshape(-1)).reshape(6, 3)
    torch.testing.assert_close(z, expected, rtol=1e-12, atol=1e-14)


def test_block_solve_adjoint_gradcheck():
    """The adjoint solve (∂L/∂b = A⁻ᵀ ḡ, ∂L/∂A_ij = −d_i z_jᵀ) matches finite differences."""
    pattern = chain_pattern(4)
    blocks = random_spd_blocks(pattern).requires_grad_(True)
    rhs = torch.randn(4, 3, generator=torch.Generator().manual_seed(2), dtype=F64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: block_solve(a, b, pattern), (blocks, rhs), eps=1e-6, atol=1e-8)


def test_scatter_sums_rows_and_its_adjoint_gathers():
    """Scatter equals index_add, and its gradient passes gradcheck."""
    index = torch.tensor([2, 0, 2, 1, 2, 0])
    values = torch.randn(6, 3, 3, generator=torch.Generator().manual_seed(3), dtype=F64, requires_grad=True)
    scatter = Scatter(index, 4)
    expected = torch.zeros(4, 3, 3, dtype=F64).index_add(0, index, values)
    torch.testing.assert_close(scatter(values), expected, rtol=0, atol=1e-15)
    assert not scatter(values)[3].any()
    assert torch.autograd.gradcheck(scatter, (values,))


def test_block_matvec_matches_dense_product():
    """The block-sparse mat-vec equals the dense product."""
    pattern = chain_pattern(5)
    blocks = random_spd_blocks(pattern)
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
    y = block_matvec(blocks, pattern.cols, Scatter(pattern.rows, 5), x)
    torch.testing.assert_close(y.reshape(-1), dense(blocks, pattern) @ x.reshape(-1), rtol=1e-13, atol=1e-13)
