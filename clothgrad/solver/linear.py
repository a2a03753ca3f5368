"""Sparse direct solve of the implicit system and its adjoint (paper §3.2, docs/method.md §2, §5.3).

The matrix ``A = M − h ∂f/∂v − h² ∂f/∂x`` is given by its 3 × 3 blocks on a ``BlockPattern``. With
the positive semidefinite element blocks it is symmetric positive definite, and it is factorized
by CHOLMOD's supernodal Cholesky (SuiteSparse, through ``cvxopt.cholmod``); the same factor
solves the adjoint system (``Aᵀ = A``). The symbolic analysis (fill-reducing ordering, supernodes)
depends only on the pattern: it is done once per pattern and reused by every step; the pattern
of steps with contacts (grown by the blocks between the vertices of cloth–cloth pairs) is kept
from step to step and grows only when contacts reach new blocks (``solver.patterns``), so it is
analysed again only then; a rollout that meets a pattern of an earlier one gets the same object
(``PatternCache``), and with it that pattern's analysis and idle factors.
A matrix that is not symmetric (to rounding) or not positive definite is factorized by SciPy's
SuperLU instead, and the step's ``SolveReport`` says so and why.

Measured on the project's 2-core EPYC machine (one thread; hanging 64 × 64 sheet, 12,675
unknowns, 409k nonzeros): SuperLU factorization 127 ms + solve 2.7 ms; CHOLMOD supernodal
numeric factorization 26–37 ms + solve 1.8 ms, symbolic analysis 8 ms (13 ms on a pyramid matrix
with repulsion blocks); at 32 × 32 SuperLU 24.5 ms, CHOLMOD 4.3 ms. Simplicial CHOLMOD, cholespy
and Jacobi- or AMG-preconditioned CG were slower than SuperLU. Two BLAS threads did not speed up
the numeric factorization (25.6 vs 25.8 ms): the supernodes of a cloth mesh are small.
"""

from __future__ import annotations

import collections
import time
import weakref
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from clothgrad.model import BlockPattern
from clothgrad.solver.cholesky import CholeskyPattern, cholesky_solve
from clothgrad.solver.patterns import block_keys

SolveMethod = Literal["auto", "lu"]

_SYMMETRY_TOLERANCE = 1e-12
"""Largest ``|A_ij − A_ji|`` relative to ``max |A|`` for the Cholesky path (assembled matrices
are symmetric to the last bit or to ~1e-25; a user's non-symmetric force model is not)."""

_POOL_BYTES = 128 * 2**20
"""Memory budget [bytes] of the idle numeric factors a solver keeps for reuse, over all its
analyses (see ``_Analysis``)."""

_FILL_ESTIMATE = 8.0
"""Assumed ratio of nonzeros in the Cholesky factor to nonzeros in the lower triangle of A (about
8.4 on the 64 × 64 sheet, 3.6 on the wind mesh), for sizing the pool without reading a factor."""

_REPORTS_KEPT = 8
_ANALYSES_KEPT = 9
"""Analyses kept per solver (most recently used): the static pattern and the contact patterns
a simulator's ``PatternCache`` keeps (``solver.patterns._PATTERNS_KEPT``)."""


@dataclass
class SolveReport:
    """How the last factorization was done (for ``Simulator.stats()``).

    Attributes:
        method: ``"cholesky"`` (CHOLMOD supernodal) or ``"lu"`` (SuperLU).
        reason: Why SuperLU ran (``None`` for Cholesky): the matrix is not symmetric, not positive
            definite, cvxopt is missing, or SuperLU was requested.
        analysed: Whether a symbolic analysis ran for this factorization (a new pattern, or no
            idle factor of the pattern to reuse).
        analysis_seconds: Time of the pattern's analysis [s] (0 when reused).
        factorization_seconds: Time of the numeric factorization [s] (SuperLU: all of it).
        solve_seconds: Time of the forward solve [s].
    """

    method: str
    reason: str | None = None
    analysed: bool = False
    analysis_seconds: float = 0.0
    factorization_seconds: float = 0.0
    solve_seconds: float = 0.0


class Factorization:
    """A factorization of one block-sparse matrix, for ``A z = b`` and ``Aᵀ d = g``.

    Attributes:
        pattern: The block pattern of the matrix.
        report: How it was factorized.
    """

    def __init__(self, pattern: BlockPattern, report: SolveReport, solve, solve_transposed):
        self.pattern = pattern
        self.report = report
        self._solve, self._solve_transposed = solve, solve_transposed

    def solve(self, rhs: np.ndarray, *, transpose: bool = False) -> np.ndarray:
        """Solve with a right-hand side of shape [V, 3]; returns [V, 3]."""
        flat = np.ascontiguousarray(rhs.reshape(-1), dtype=np.float64)
        return (self._solve_transposed if transpose else self._solve)(flat).reshape(-1, 3)


class LinearSolver:
    """Factorizes the implicit matrices of one simulator, keeping the symbolic analyses.

    Args:
        method: ``"auto"`` (Cholesky, SuperLU where the matrix is not symmetric positive
            definite) or ``"lu"`` (SuperLU always, the reference).

    Attributes:
        last_report: The ``SolveReport`` of the latest factorization (``None`` before any).
        reports: The reports since the last ``step_record`` (a step may factorize twice: the
            ``arcsim`` dialect's friction bound reads the normal forces off a first solve; the
            latest ``_REPORTS_KEPT`` when nobody reads them).
    """

    def __init__(self, *, method: SolveMethod = "auto"):
        if method not in ("auto", "lu"):
            raise ValueError(f"method must be 'auto' or 'lu', got {method!r}")
        self.method = method
        self._analyses: dict[int, _Analysis] = {}
        self._idle = _IdleBudget(_POOL_BYTES)
        self.last_report: SolveReport | None = None
        self.reports: collections.deque[SolveReport] = collections.deque(maxlen=_REPORTS_KEPT)

    def factorize(self, pattern: BlockPattern, blocks: np.ndarray) -> Factorization:
        """Factorize the matrix with ``blocks`` [B, 3, 3] (float64) on ``pattern``."""
        if self.method == "lu":
            factorization = _lu(pattern, blocks, "requested")
        else:
            factorization = self._cholesky_or_lu(pattern, blocks)
        self.last_report = factorization.report
        self.reports.append(factorization.report)
        return factorization

    def step_record(self) -> dict[str, object]:
        """The ``reports`` since the last call as one step's statistics (then cleared):
        ``linear_solver`` (``"cholesky"``, or ``"lu (<reason>)"`` if any factorization fell back),
        and the summed ``analysis_seconds``, ``factorization_seconds`` and ``solve_seconds``."""
        reports = list(self.reports)
        self.reports.clear()
        fallback = next((r for r in reports if r.method == "lu"), None)
        return {
            "linear_solver": "cholesky" if fallback is None else f"lu ({fallback.reason})",
            "analysis_seconds": sum(r.analysis_seconds for r in reports),
            "factorization_seconds": sum(r.factorization_seconds for r in reports),
            "solve_seconds": sum(r.solve_seconds for r in reports),
        }

    def _cholesky_or_lu(self, pattern: BlockPattern, blocks: np.ndarray) -> Factorization:
        try:
            import cvxopt  # noqa: F401
        except ImportError:
            return _lu(pattern, blocks, "cvxopt is not installed")
        report = SolveReport(method="cholesky")
        analysis = self._analysis_for(pattern, report)
        flat = blocks.reshape(-1)
        lower, upper = flat[analysis.lower_order], flat[analysis.upper_order]
        scale = np.abs(flat).max(initial=0.0)
        if np.abs(lower - upper).max(initial=0.0) > _SYMMETRY_TOLERANCE * scale:
            return _lu(pattern, blocks, "not symmetric")
        clock = time.perf_counter()
        factor = analysis.lease(lower)
        if factor is None:
            factor = analysis.cholesky.analyse()
            report.analysed = True
            report.analysis_seconds += time.perf_counter() - clock
        clock = time.perf_counter()
        try:
            analysis.cholesky.factorize(factor)
        except ArithmeticError:
            analysis.release(factor)
            return _lu(pattern, blocks, "not positive definite")
        report.factorization_seconds = time.perf_counter() - clock

        def solve(rhs: np.ndarray) -> np.ndarray:
            return cholesky_solve(factor, rhs)

        factorization = Factorization(pattern, report, solve, solve)
        weakref.finalize(factorization, analysis.release, factor)
        return factorization

    def _analysis_for(self, pattern: BlockPattern, report: SolveReport) -> "_Analysis":
        """The analysis of ``pattern`` (the patterns of a simulator are few and long-lived: the
        static one and the one grown by contacts, ``solver.patterns``)."""
        key = id(pattern)
        analysis = self._analyses.get(key)
        if analysis is not None and analysis.pattern is pattern:
            self._analyses[key] = self._analyses.pop(key)  # most recently used last
            return analysis
        clock = time.perf_counter()
        analysis = _Analysis(pattern, self._idle)
        self._analyses[key] = analysis
        while len(self._analyses) > _ANALYSES_KEPT:
            self._analyses.pop(next(iter(self._analyses))).close()
        report.analysed = True
        report.analysis_seconds = time.perf_counter() - clock
        return analysis


class _IdleBudget:
    """The bytes that idle factors may still take, shared by the analyses of one solver.

    Args:
        limit: The budget [bytes].
    """

    def __init__(self, limit: int):
        self.left = limit


class _Analysis:
    """The symbolic analysis of one pattern and a pool of numeric factors for it.

    CHOLMOD factorizes numerically into the object of the symbolic analysis, so every
    factorization that must live on (for its adjoint solve in backward) needs its own copy; the
    copies of finished factorizations return to a pool (while the solver's ``_IdleBudget``
    lasts), so a rollout recorded for backward analyses once per pattern and step the first
    time, and a rollout without gradients keeps reusing one factor.

    Args:
        pattern: The analysed pattern.
        idle: The solver's budget for idle factors.
    """

    def __init__(self, pattern: BlockPattern, idle: _IdleBudget):
        vertex_count = pattern.vertex_count
        self.pattern = pattern
        keys = block_keys(pattern)
        # the mirror (c, r) of each block (r, c)
        rows, cols = pattern.rows.numpy(), pattern.cols.numpy()
        mirror_key = cols * vertex_count + rows
        mirror_block = np.minimum(np.searchsorted(keys, mirror_key), keys.size - 1)
        if np.any(keys[mirror_block] != mirror_key):
            raise ValueError("the block pattern is not structurally symmetric")
        # scalar entries of the lower triangle, read off the pattern's CSC structure; each
        # one's position 9 b + 3 i + j in the flattened blocks, and that of its mirror
        scalar_col = np.repeat(np.arange(3 * vertex_count), np.diff(pattern.csc_indptr))
        scalar_row = pattern.csc_indices.astype(np.int64)
        lower = scalar_row >= scalar_col
        flat = pattern.csc_order[lower]
        block, within = np.divmod(flat, 9)
        i, j = np.divmod(within, 3)
        self.cholesky = CholeskyPattern(scalar_row[lower], scalar_col[lower], 3 * vertex_count)
        order = self.cholesky.order
        self.lower_order = flat[order]
        self.upper_order = (9 * mirror_block[block] + 3 * j + i)[order]
        self._free: list = []
        self._idle = idle
        self._factor_bytes = int(8.0 * _FILL_ESTIMATE * order.size)
        self._closed = False

    def lease(self, lower_values: np.ndarray):
        """Load the values of the lower triangle (in ``lower_order``) into the matrix and hand
        out an idle factor object for it (``None``: none is idle, ``cholesky.analyse`` makes one)."""
        self.cholesky.load(lower_values)
        if not self._free:
            return None
        self._idle.left += self._factor_bytes
        return self._free.pop()

    def release(self, factor) -> None:
        """Return a factor object that no factorization uses any more."""
        if not self._closed and (self._idle.left >= self._factor_bytes or not self._free):
            self._idle.left -= self._factor_bytes
            self._free.append(factor)

    def close(self) -> None:
        """Drop the idle factors (the solver no longer keeps this analysis)."""
        self._idle.left += self._factor_bytes * len(self._free)
        self._free.clear()
        self._closed = True


def _lu(pattern: BlockPattern, blocks: np.ndarray, reason: str) -> Factorization:
    """SuperLU factorization of the matrix (the fallback, and the reference)."""
    clock = time.perf_counter()
    n = 3 * pattern.vertex_count
    data = blocks.reshape(-1)[pattern.csc_order]
    matrix = sp.csc_matrix((data, pattern.csc_indices, pattern.csc_indptr), shape=(n, n))
    # for the (nearly always) symmetric matrices a symmetric ordering of A + Aᵀ with diagonal
    # pivots is the fastest SuperLU setting; threshold pivoting keeps it safe for the others
    lu = spla.splu(matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1, options={"SymmetricMode": True})
    report = SolveReport(method="lu", reason=reason, factorization_seconds=time.perf_counter() - clock)
    return Factorization(pattern, report, lambda rhs: lu.solve(rhs), lambda rhs: lu.solve(rhs, trans="T"))


class _BlockSolve(torch.autograd.Function):
    # The factorization (a non-tensor) rides on a saved empty tensor rather than on ctx: under
    # torch.utils.checkpoint the saved tensors of a segment are dropped after its forward and
    # recomputed in backward, which frees the factorizations with them and gives the
    # recomputed ones to backward; anything kept on ctx would stay alive for the whole rollout.
    @staticmethod
    def forward(ctx, blocks, rhs, pattern, solver):  # type: ignore[override]
        factorization = solver.factorize(pattern, blocks.detach().cpu().numpy().astype(np.float64, copy=False))
        clock = time.perf_counter()
        z = factorization.solve(rhs.detach().cpu().numpy())
        factorization.report.solve_seconds = time.perf_counter() - clock
        if not np.all(np.isfinite(z)):
            raise FloatingPointError("implicit solve produced non-finite values (singular or indefinite matrix)")
        solution = torch.as_tensor(z, dtype=rhs.dtype, device=rhs.device)
        carrier = torch.empty(0)
        carrier.factorization = factorization
        ctx.save_for_backward(solution, carrier)
        return solution

    # z = A⁻¹ b. For incoming ḡ = ∂L/∂z, solve Aᵀ d = ḡ (same factorization); then
    # ∂L/∂b = d and ∂L/∂A = −d zᵀ, of which only the stored blocks are needed:
    # ∂L/∂A_(i,j) = −d_i z_jᵀ (paper eq. 4–5).
    @staticmethod
    def backward(ctx, grad_solution):  # type: ignore[override]
        solution, carrier = ctx.saved_tensors
        factorization = carrier.factorization
        d = factorization.solve(grad_solution.detach().cpu().numpy(), transpose=True)
        d = torch.as_tensor(d, dtype=solution.dtype, device=solution.device)
        pattern = factorization.pattern
        rows = pattern.rows.to(solution.device)
        cols = pattern.cols.to(solution.device)
        grad_blocks = d.index_select(0, rows).neg_()[:, :, None] * solution.index_select(0, cols)[:, None, :]
        return grad_blocks, d, None, None


def block_solve(blocks: torch.Tensor, rhs: torch.Tensor, pattern: BlockPattern, solver: LinearSolver) -> torch.Tensor:
    """Solve ``A z = b`` for block-sparse ``A``, differentiably in both.

    Args:
        blocks: Matrix blocks [B, 3, 3] on ``pattern``.
        rhs: Right-hand side [V, 3].
        pattern: The block pattern.
        solver: The factorizing solver (keeps symbolic analyses between calls; its
            ``last_report`` describes this solve).

    Returns:
        The solution [V, 3].
    """
    return _BlockSolve.apply(blocks, rhs, pattern, solver)
