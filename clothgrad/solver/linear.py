"""Sparse direct solve of the implicit system and its adjoint (paper §3.2, docs/method.md §2, §5.3).

The matrix is given by its 3 × 3 blocks on a fixed ``BlockPattern``; it is factorized once per
step with SuperLU (reused for the adjoint solve).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from clothgrad.model import BlockPattern


class Factorization:
    """An LU factorization of a block-sparse matrix, for ``A z = b`` and ``Aᵀ d = g``."""

    def __init__(self, pattern: BlockPattern, blocks: np.ndarray):
        n = 3 * pattern.vertex_count
        data = blocks.reshape(-1)[pattern.csc_order]
        matrix = sp.csc_matrix((data, pattern.csc_indices, pattern.csc_indptr), shape=(n, n))
        # The matrix is symmetric positive definite: a symmetric ordering of A + Aᵀ with
        # diagonal pivots is both the fastest SuperLU setting and numerically safe here.
        self._lu = spla.splu(
            matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )

    def solve(self, rhs: np.ndarray, *, transpose: bool = False) -> np.ndarray:
        """Solve with a right-hand side of shape [V, 3]; returns [V, 3]."""
        flat = self._lu.solve(np.ascontiguousarray(rhs.reshape(-1)), trans="T" if transpose else "N")
        return flat.reshape(-1, 3)


class _BlockSolve(torch.autograd.Function):
    @staticmethod
    def forward(ctx, blocks, rhs, pattern):  # type: ignore[override]
        factor = Factorization(pattern, blocks.detach().cpu().numpy())
        z = factor.solve(rhs.detach().cpu().numpy())
        if not np.all(np.isfinite(z)):
            raise FloatingPointError("implicit solve produced non-finite values (singular or indefinite matrix)")
        solution = torch.as_tensor(z, dtype=rhs.dtype, device=rhs.device)
        ctx.factor = factor
        ctx.pattern = pattern
        ctx.save_for_backward(solution)
        return solution

    # z = A⁻¹ b. For incoming ḡ = ∂L/∂z, solve Aᵀ d = ḡ (same factorization); then
    # ∂L/∂b = d and ∂L/∂A = −d zᵀ, of which only the stored blocks are needed:
    # ∂L/∂A_(i,j) = −d_i z_jᵀ (paper eq. 4–5).
    @staticmethod
    def backward(ctx, grad_solution):  # type: ignore[override]
        (solution,) = ctx.saved_tensors
        d = ctx.factor.solve(grad_solution.detach().cpu().numpy(), transpose=True)
        d = torch.as_tensor(d, dtype=solution.dtype, device=solution.device)
        pattern = ctx.pattern
        rows = pattern.rows.to(solution.device)
        cols = pattern.cols.to(solution.device)
        grad_blocks = -d[rows][:, :, None] * solution[cols][:, None, :]
        return grad_blocks, d, None


def block_solve(blocks: torch.Tensor, rhs: torch.Tensor, pattern: BlockPattern) -> torch.Tensor:
    """Solve ``A z = b`` for block-sparse ``A``, differentiably in both.

    Args:
        blocks: Matrix blocks [B, 3, 3] on ``pattern``.
        rhs: Right-hand side [V, 3].
        pattern: The block pattern.

    Returns:
        The solution [V, 3].
    """
    return _BlockSolve.apply(blocks, rhs, pattern)
