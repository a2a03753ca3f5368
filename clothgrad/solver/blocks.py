"""Block-sparse helpers in torch (differentiable): fixed-index scatter-sums, scaled block sums
and block mat-vecs.

``torch.index_add`` is slow on CPU for the ~10⁴-row scatters of assembly (about 1 ms each at
289 vertices); a precomputed 0/1 CSR matrix does the same sum about 9× faster, and the adjoint of
a scatter-sum is a plain gather. On the CPU the product runs in SciPy (single-threaded): torch's
sparse kernels use OpenMP threads, which slow down by 10–50× when another process keeps a core
busy (measured: 7 ms instead of 0.1 ms per scatter on the 2-core machine).

The contact blocks of a step change their targets every step (no matrix to precompute) and come
in millions at 64²: ``block_sums`` adds them in a Warp kernel (``torch.index_add`` with a scale:
359–536 ms for 1.8M blocks, the kernel 48 ms).
"""

import warnings
from functools import lru_cache

import numpy as np
import torch
import warp as wp

from clothgrad.forces._warp import warp_types  # (its import initializes Warp once, quietly)
from clothgrad.validation import check_index_range


class Scatter:
    """Sums the rows of a [N, ...] tensor into [M, ...] by a fixed target index.

    Args:
        index: Target row of each source row, int64 [N], values in [0, M).
        count: Number of target rows M.
    """

    def __init__(self, index: torch.Tensor, count: int):
        index = index.reshape(-1)
        n = index.shape[0]
        order = torch.argsort(index, stable=True)
        crow = torch.searchsorted(index[order], torch.arange(count + 1, device=index.device))
        self.index = index
        self.count = count
        self._crow, self._col, self._n = crow, order, n
        self._matrices: dict[torch.dtype, torch.Tensor] = {}
        self._host_matrix = None
        if index.device.type == "cpu":
            import scipy.sparse as sp

            ones = np.ones(n)
            self._host_matrix = sp.csr_matrix((ones, order.numpy(), crow.numpy()), shape=(count, n))

    def _matrix(self, dtype: torch.dtype) -> torch.Tensor:
        """The 0/1 CSR matrix [M, N] in ``dtype`` (built once per dtype)."""
        if dtype not in self._matrices:
            ones = torch.ones(self._n, dtype=dtype, device=self.index.device)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
                self._matrices[dtype] = torch.sparse_csr_tensor(
                    self._crow, self._col, ones, (self.count, self._n), check_invariants=False
                )
        return self._matrices[dtype]

    def __call__(self, values: torch.Tensor) -> torch.Tensor:
        """Scatter-sum ``values`` [N, ...] into [M, ...]."""
        tail = values.shape[1:]
        flat = _ScatterSum.apply(values.reshape(values.shape[0], -1), self)
        return flat.reshape(self.count, *tail)


class _ScatterSum(torch.autograd.Function):
    # Only the index is kept for backward, as a saved tensor: a per-step Scatter (of a contact
    # pattern) on ctx would live as long as the graph, even under checkpointing.
    @staticmethod
    def forward(ctx, values, scatter):  # type: ignore[override]
        ctx.save_for_backward(scatter.index)
        if scatter._host_matrix is not None and values.device.type == "cpu":
            summed = scatter._host_matrix @ values.detach().numpy()
            return torch.from_numpy(np.ascontiguousarray(summed, dtype=summed.dtype)).to(values.dtype)
        return scatter._matrix(values.dtype) @ values

    # y_m = Σ_{n: index[n] = m} x_n, so ∂L/∂x_n = ∂L/∂y_{index[n]}: a gather (index_select:
    # 2–3× faster than advanced indexing on CPU for these ~10⁵-row gathers).
    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        (index,) = ctx.saved_tensors
        return grad.index_select(0, index), None


class _BlockProducts(torch.autograd.Function):
    # y_b = A_b x_b, [B, 3]. Autograd's bmm backward forms ∂L/∂A_b = ȳ_b x_bᵀ as B matrix
    # products of inner size 1 (3 ms for 45k blocks); the same products broadcast take 0.4 ms.
    @staticmethod
    def forward(ctx, blocks, vectors):  # type: ignore[override]
        ctx.save_for_backward(blocks, vectors)
        return torch.bmm(blocks, vectors.unsqueeze(-1)).squeeze(-1)

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        blocks, vectors = ctx.saved_tensors
        grad_blocks = grad[:, :, None] * vectors[:, None, :] if ctx.needs_input_grad[0] else None
        grad_vectors = None
        if ctx.needs_input_grad[1]:
            grad_vectors = torch.bmm(blocks.transpose(1, 2), grad.unsqueeze(-1)).squeeze(-1)
        return grad_blocks, grad_vectors


def block_matvec(blocks: torch.Tensor, cols: torch.Tensor, row_scatter: Scatter, x: torch.Tensor) -> torch.Tensor:
    """``y = A x`` for block-sparse A (blocks [B, 3, 3] with block columns ``cols`` [B] and
    ``row_scatter`` summing over block rows) and x [V, 3]."""
    return row_scatter(_BlockProducts.apply(blocks, x[cols]))


@lru_cache(maxsize=None)
def _block_sum_kernel(dtype: torch.dtype):
    types = warp_types(dtype)
    scalar, mat33 = types.scalar, types.mat33
    fused = "fma" if dtype == torch.float64 else "fmaf"

    @wp.func_native(f"return {fused}(a, b, c);")
    def multiply_add(a: scalar, b: scalar, c: scalar) -> scalar: ...

    @wp.kernel(module="unique", enable_backward=False)
    def block_sum(blocks: wp.array(dtype=mat33), index: wp.array(dtype=wp.int64), factor: scalar,
                  total: wp.array(dtype=mat33)):
        # one thread adds every block (the CPU runs a kernel's elements in order): each entry
        # t ← fma(factor, b, t), one rounding per block, in the order of the blocks
        for k in range(blocks.shape[0]):
            target = int(index[k])
            block = blocks[k]
            summed = total[target]
            for r in range(3):
                for c in range(3):
                    summed[r, c] = multiply_add(factor, block[r, c], summed[r, c])
            total[target] = summed

    return block_sum


class _BlockSums(torch.autograd.Function):
    @staticmethod
    def forward(ctx, blocks, index, count, factor):  # type: ignore[override]
        ctx.save_for_backward(index)
        ctx.factor = factor
        total = blocks.new_zeros(count, 3, 3)
        if blocks.device.type != "cpu":
            return total.index_add(0, index, blocks, alpha=factor)
        mat33 = warp_types(blocks.dtype).mat33
        wp.launch(
            _block_sum_kernel(blocks.dtype), dim=1,
            inputs=[wp.from_torch(blocks.detach().contiguous(), dtype=mat33), wp.from_torch(index.contiguous()), factor],
            outputs=[wp.from_torch(total, dtype=mat33)], device="cpu",
        )
        return total

    # ∂L/∂block_k = factor · ∂L/∂total[index_k] (as torch's index_add backward: gather, then scale)
    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        (index,) = ctx.saved_tensors
        return grad.index_select(0, index) * ctx.factor, None, None, None


def block_sums(blocks: torch.Tensor, index: torch.Tensor, count: int, factor: float) -> torch.Tensor:
    """``factor ×`` the blocks summed by target: ``zeros(count, 3, 3).index_add(0, index,
    blocks, alpha=factor)``, differentiable in ``blocks``.

    On the CPU one Warp kernel thread adds the blocks in their order, each entry by a fused
    multiply–add (one rounding: what torch's vectorized CPU ``index_add`` computes, so the sums
    are its bits on this project's machines, and the same on every CPU); elsewhere torch's
    ``index_add`` (atomic adds in no fixed order).

    Args:
        blocks: Blocks [N, 3, 3] (float32 or float64).
        index: Target block of each, int64 [N] in [0, count).
        count: Number of target blocks.
        factor: Scale of every block.

    Returns:
        The sums [count, 3, 3].
    """
    if index.dtype != torch.int64 or index.shape != blocks.shape[:1]:
        raise ValueError(f"block_sums needs an int64 index of shape ({blocks.shape[0]},), got {index.dtype} {tuple(index.shape)}")
    check_index_range("block_sums index", index, count)
    return _BlockSums.apply(blocks.reshape(-1, 3, 3), index, count, float(factor))
