"""Zone QPs too large for dense matrices: a sparse interior-point solve and sparse backward modes.

The problem is the zone QP of ``response.qp``,

    minimize ½ (z − x̃)ᵀ W (z − x̃)   subject to   G z + h ≤ 0,

with ``G`` a SciPy sparse matrix [m, n] (an impact row has at most 12 nonzeros). A crumpled 64 × 64
cloth makes zones of n ≈ 3,000–8,000 coordinates and m ≈ 14,000–96,000 impacts, where the dense
solvers would need a 43M–790M-entry ``G`` and DAQP's dual an m × m matrix.

**Forward.** Mehrotra's predictor–corrector primal–dual interior-point method (Nocedal & Wright,
*Numerical Optimization*, §16.6) with slacks ``s = −(G z + h) ≥ 0`` and multipliers ``λ ≥ 0``. Each
Newton system is reduced to the coordinates:

    (W + δ₁ I + Gᵀ (S Λ⁻¹ + δ₂ I)⁻¹ G) dz = …,

an n × n sparse symmetric positive definite matrix factorized by CHOLMOD (symbolic analysis once per
problem). The small regularizations δ₁, δ₂ keep it well conditioned when dependent constraints are
active and ``S Λ⁻¹ → 0`` (without them the plain normal equations stall at a relative KKT residual
of ~2e-10 on the 64 × 64 pyramid's zones); iterative refinement against the unregularized Newton
system recovers the exact step (the approach of Clarabel and OSQP). On the pyramid's zones it
reaches a relative KKT residual of ~1e-14 in 21–30 iterations (1.0–1.6 s for n = 3,090,
m = 13,867 on the loaded 2-core machine), where Clarabel's full KKT factorization takes 9 s for
the same zone. The solution is accepted with the dense path's test (relative KKT residual
≤ 1e-10) and its active set is read off (``_active_set``). Infeasible constraints make the
multipliers grow without bound; ``λ / Σλ`` is then a Farkas certificate (``Gᵀ y ≈ 0``,
``hᵀ y > 0``), and the solve raises an infeasible ``QPError``.

**Working sets.** Between impact-zone passes a zone's QP gains a few to a few thousand rows and its
solution moves little, so with a ``guess`` (the previous pass's positions) the interior point runs
on a working set of rows (those violated or nearly tight at the guess, ~3,000 of 29,000 on the
diffsim 64 × 64 pyramid) that grows until its solution violates no other row
(``_working_set_solve``). A solve that, nearly converged, already violates an outside row stops
early and the next one starts warm from its iterate. Measured on 14 sparse QPs of steps 2–3 of
that pyramid (loaded 2-core machine): 23.5 s against 37.1 s for the whole problems, and about half
the time of working sets that join only violated rows after each full cold solve (4–6 solves
each, 1 to 9 rows joining in the last). Measured and not kept:
warm starts from the previous pass alone (21 instead of 23 iterations); Gondzio's centrality
correctors (10 % fewer iterations, each an extra refined solve: slower in all); Mehrotra's
least-squares starting point (no fewer iterations); a primal–dual active-set method on
``G W⁻¹ Gᵀ`` from the guess's tight rows (those rows are dependent: it did not converge).

**Backward.** The kept (active) constraints couple only the coordinates they touch: the adjoint
system of the QR method (comment above ``qp_backward_qr``) splits into independent blocks, one per
connected component of the kept constraints, each solved by the dense QR method on its own small
block (``qr_adjoint``; the 1,565 active constraints of the pyramid's first large zone form 513
components).
The KKT baseline solves the paper's eq. 13 as one sparse system (SuperLU), or, where that matrix is
singular (dependent active constraints), per component by the dense baseline.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.sparse.csgraph import connected_components
from torch.autograd.function import once_differentiable

from clothgrad.response.constraints import ZoneConstraints
from clothgrad.response.qp import (
    ADJOINTS,
    BackwardMode,
    QPError,
    QPGradient,
    QPSolution,
    _as_problem,
    kkt_adjoint,
    kkt_residual,
    qr_adjoint,
    save_zone_solution,
    zone_gradients,
)
from clothgrad.solver.cholesky import CholeskyPattern, cholesky_solve
from clothgrad.solver.patterns import unique_inverse

SPARSE_MAX_ITERATIONS = 100
"""Default cap on interior-point iterations (the pyramid's zones need 21–26)."""

_TARGET_RESIDUAL = 1e-14
_ACCEPTED_RESIDUAL = 1e-10
_STALL = 3
"""Iterations without halving the residual after which an accepted residual is final."""
_REGULARIZATION = 1e-9
"""δ₁ = 1e-9 · max w and δ₂ = 1e-9 / max w (relative to the problem's own scales)."""
_REFINEMENTS = 10
_REFINED = 1e-14
"""Iterative refinement of a Newton step stops at this residual relative to its right-hand side
(or at 1e-3 of the current relative KKT residual, if larger)."""
_PREDICTOR_ACCURACY = 1e-2
"""The predictor (affine) step only sets the centering and the corrector's second-order term: it is
refined to this share of its right-hand side (10,300 instead of 15,700 solves and the same 1,930
iterations on 48 zone QPs of the diffsim 64 × 64 pyramid's steps 0–4)."""
_STAGNATION = 1e-2
"""Refinement also stops when a round cuts the residual less than this many times: it has then
reached a rounding floor (1e-8 to 1e-4 relative on the pyramid's zones, where 168 of 934 Newton
steps of 12 zone QPs used to run all ``_REFINEMENTS`` rounds without gaining anything)."""
_STEP_TO_BOUNDARY = 0.995
_ACTIVE_RATIO = 1e3
"""An active constraint's multiplier exceeds its slack this many times (both relative; see ``_active_set``)."""
_WORKING_MARGIN = 1e-6
"""Rows of a working set start with a slack below this share of the constraint scale at the guess."""
_WORKING_SHARE = 0.5
"""A working set of more than this share of the rows saves less than its extra rounds cost: the
whole problem is solved instead."""
_WORKING_ROUNDS = 10
"""Rounds of joining rows before all rows join (a bound on the work; the pyramid's zones need 1–5)."""
_SCREEN_RESIDUAL = 1e-8
"""From this relative KKT residual on, a working-set solve also tests the rows outside the set
and stops early when the iterate violates one of them clearly (``_SCREEN_FACTOR``)."""
_SCREEN_FACTOR = 10.0
"""An outside row is violated clearly when by more than this times the iterate's own largest
violation of its working rows."""
_ANTICIPATE = 1e-4
"""After such an early stop the rows violated or within this share of the constraint scale of
tight join (they would likely be violated by the next solution)."""
_WARM_SHIFT = 1e-2
"""A warm start lifts the last slacks and multipliers to this share of a cold start's."""
_DIVERGENCE = 1e4
"""Multipliers this many times their start may be diverging: from then on each iteration tests
them as a certificate of infeasibility (cheap: one product with Gᵀ)."""


def solve_sparse_zone_qp(
    x_tilde, w_diag, G, h, *, max_iterations: int = SPARSE_MAX_ITERATIONS, guess=None
) -> QPSolution:
    """Solve the zone QP with a sparse ``G`` by the interior-point method above.

    With a ``guess`` of the solution (the previous impact-zone pass's positions of the zone) the
    interior point runs on a working set of constraints, those violated or nearly tight at the
    guess, and the constraints its solution violates join until it violates none (see
    ``_working_set_solve``): the solution of the full problem, found from a fraction of its rows.

    Args:
        x_tilde: Target positions x̃ [n], m.
        w_diag: Positive weights w [n].
        G: Constraint matrix [m, n], SciPy sparse.
        h: Constraint offsets [m], m.
        max_iterations: Cap on interior-point iterations (of each solve on a working set).
        guess: Optional positions [n] near the solution (only the choice of rows depends on it).

    Returns:
        The solution (``iterations``: interior-point iterations, summed over the working sets),
        relative KKT residual ≤ 1e-10.

    Raises:
        ValueError: Wrong shapes, NaN/inf, or non-positive weights.
        QPError: Infeasible constraints (``infeasible=True``), the iteration cap, or a result less
            accurate than 1e-10.
    """
    if not sp.issparse(G):
        raise TypeError(f"G must be a SciPy sparse matrix, got {type(G).__name__}")
    x_tilde, w_diag, G, h = _as_problem(x_tilde, w_diag, G, h)
    m, n = G.shape
    lam = np.zeros(m)
    if m == 0:
        return QPSolution(z=x_tilde.copy(), lam=lam, active=lam > 0, iterations=0, kkt_residual=0.0)
    row_nonzeros = np.diff(G.indptr)
    empty = row_nonzeros == 0
    if np.any(empty & (h > 0)):
        bad = int(np.flatnonzero(empty & (h > 0))[0])
        raise QPError(
            f"infeasible: constraint {bad} has a zero row of G and h > 0 ({h[bad]:.3g})",
            n=n, m=m, iterations=0, residual=np.inf, infeasible=True,
        )
    if np.all(G @ x_tilde + h <= 0):  # x̃ is feasible: the solution, with no active constraint
        return QPSolution(z=x_tilde.copy(), lam=lam, active=lam > 0, iterations=0, kkt_residual=0.0)
    live = np.flatnonzero(~empty)
    if guess is None:
        z, lam_live, iterations, _ = _interior_point(x_tilde, w_diag, G[live], h[live], max_iterations)
        lam[live] = lam_live
    else:
        guess = np.asarray(guess, dtype=np.float64)
        z, lam, iterations = _working_set_solve(x_tilde, w_diag, G, h, live, guess, max_iterations)
    residual = kkt_residual(x_tilde, w_diag, G, h, z, lam).max
    if residual > _ACCEPTED_RESIDUAL:
        raise QPError(
            "interior-point solution not accurate enough", n=n, m=m, iterations=iterations, residual=residual
        )
    active = _active_set(G, h, z, lam, abs(G))
    return QPSolution(z=z, lam=lam, active=active, iterations=iterations, kkt_residual=residual)


def _working_set_solve(x_tilde, w, G: sp.csr_matrix, h, live: np.ndarray, guess: np.ndarray, max_iterations: int):
    """The interior point on a growing working set of the rows ``live``; returns (z, λ [m], iterations).

    A convex QP's solution on a subset of its constraints that satisfies all the others solves the
    whole problem (the others' multipliers are 0; its KKT conditions are those of the whole
    problem). Between impact-zone passes a zone gains a few to a few thousand impacts of tens of
    thousands and keeps most of its active constraints, so the working set starts with the rows
    violated or within ``_WORKING_MARGIN`` of tight at the guess (the previous solution: its
    active rows are tight there). A solve ends either converged, and the rows its solution violates
    (by more than ``_TARGET_RESIDUAL`` of the constraint scale, the interior point's own accuracy)
    join, or early, once nearly converged it clearly violates an outside row
    (``_SCREEN_RESIDUAL``, ``_SCREEN_FACTOR``): then the rows within ``_ANTICIPATE`` of tight
    join too, and the next solve starts warm from its iterate. After ``_WORKING_ROUNDS`` rounds
    the remaining rows all join. Only a converged solve that violates no row ends the loop.
    """
    m = G.shape[0]
    scale = max((abs(G) @ np.abs(x_tilde) + np.abs(h)).max(), np.finfo(np.float64).tiny)
    candidate = np.zeros(m, dtype=bool)
    candidate[live] = True
    working = candidate & (G @ guess + h >= -_WORKING_MARGIN * scale)
    if working.sum() > _WORKING_SHARE * live.size:  # e.g. the first pass: its guess x̃ violates nearly all
        z, lam_live, iterations, _ = _interior_point(x_tilde, w, G[live], h[live], max_iterations)
        lam = np.zeros(m)
        lam[live] = lam_live
        return z, lam, iterations
    if not working.any():  # x̃ violates some row (see solve_sparse_zone_qp)
        working = candidate & (G @ x_tilde + h > 0)
    iterations = 0
    lam = np.zeros(m)
    warm = None
    for round_index in range(_WORKING_ROUNDS + 1):
        if round_index == _WORKING_ROUNDS:
            working = candidate
        rows = np.flatnonzero(working)
        outside = np.flatnonzero(candidate & ~working)
        G_outside, h_outside = G[outside], h[outside]

        def clearly_violates_outside(z: np.ndarray, own_violation: float) -> bool:
            limit = max(_TARGET_RESIDUAL * scale, _SCREEN_FACTOR * own_violation)
            return bool(np.any(G_outside @ z + h_outside > limit))

        z, lam_rows, count, converged = _interior_point(
            x_tilde, w, G[rows], h[rows], max_iterations,
            warm=None if warm is None else (warm[0], warm[1][rows]),
            screen=clearly_violates_outside if outside.size else None,
        )
        iterations += count
        lam = np.zeros(m)
        lam[rows] = lam_rows
        margin = _TARGET_RESIDUAL if converged else -_ANTICIPATE
        joining = candidate & ~working & (G @ z + h > margin * scale)
        if converged and not joining.any():
            break
        working |= joining
        warm = (z, lam)
    return z, lam, iterations


class _NormalMatrix:
    """``W + δ₁ I + Gᵀ D G`` for changing diagonal ``D`` on a fixed pattern, factorized by CHOLMOD.

    Its lower triangle is a sum over the rows j of G of ``D_j g_ja g_jb`` (a ≥ b): the products of
    every row's nonzero pairs and their places in the matrix are computed once. The pattern is
    found on blocks of columns: a zone's rows hold all three coordinates of each of their
    vertices, so its pattern is made of 3 × 3 blocks, found from the 10 vertex pairs of a row
    instead of its 78 coordinate pairs (the sort of their keys was ~40 % of the setup in a
    profile of the 64 × 64 pyramid's zone QPs);
    any other ``G`` is read with blocks of one column.
    """

    def __init__(self, G: sp.csr_matrix, diagonal: np.ndarray):
        m, n = G.shape
        b = _block_size(G)
        counts = np.diff(G.indptr)
        width = int(counts.max(initial=0))
        # the rows padded to one width: slot k of row j is its k-th nonzero (sorted by column)
        slot = np.arange(width)
        valid = slot[None, :] < counts[:, None]
        entry = np.where(valid, G.indptr[:-1, None] + slot[None, :], 0)
        first, second = np.tril_indices(width)  # slot pairs with first >= second: column a >= b
        pair_valid = valid[:, first] & valid[:, second]
        pair_first, pair_second = entry[:, first][pair_valid], entry[:, second][pair_valid]
        # the same on blocks: block slot k of row j holds its slots b k … b k + b − 1
        blocks = n // b
        block_valid = valid[:, ::b]
        block_of = np.where(block_valid, G.indices[entry[:, ::b]] // b, 0)
        block_first, block_second = np.tril_indices(block_valid.shape[1])
        block_pair_valid = block_valid[:, block_first] & block_valid[:, block_second]
        # blocks (A, B), A >= B, keyed column-major (B, A): sorted, a block column's diagonal first
        keys = np.concatenate([
            (block_of[:, block_second] * blocks + block_of[:, block_first])[block_pair_valid],
            np.arange(blocks) * (blocks + 1),  # every diagonal block, for W's diagonal
        ])
        unique, target = unique_inverse(keys)
        block_pair = np.zeros(block_pair_valid.shape, dtype=np.int64)  # 0 where no pair (masked below)
        block_pair[block_pair_valid] = target[: keys.size - blocks]
        # a block (A, B) holds b² entries (row-major), a diagonal one (A, A) its b (b + 1) / 2
        # lower ones
        block_cols, block_rows = np.divmod(unique, blocks)
        off_r, off_c = np.divmod(np.arange(b * b), b)
        diag_r, diag_c = np.tril_indices(b)
        diagonal_block = block_rows == block_cols
        sizes = np.where(diagonal_block, diag_r.size, b * b)
        offset = np.concatenate([[0], np.cumsum(sizes)])
        in_block_r = np.where(diagonal_block[:, None], np.pad(diag_r, (0, b * b - diag_r.size)), off_r)
        in_block_c = np.where(diagonal_block[:, None], np.pad(diag_c, (0, b * b - diag_c.size)), off_c)
        within = np.arange(b * b)[None, :] < sizes[:, None]
        # the place of each entry in CHOLMOD's column-major order, in closed form: block column B
        # (n_B blocks, its diagonal first) starts after the entries of the columns before it; its
        # scalar column b B + c holds b − c entries of the diagonal block, then b of each other
        # block in row order. Entries given in that order are what CHOLMOD stores (cvxopt builds
        # the matrix from sorted triplets twice as fast).
        column_blocks = np.bincount(block_cols, minlength=blocks)
        column_first_block = np.concatenate([[0], np.cumsum(column_blocks)])[:-1]
        column_entries = b * (b + 1) // 2 + b * b * (column_blocks - 1)
        column_start = np.concatenate([[0], np.cumsum(column_entries)])[:-1]
        rank = (np.arange(unique.size) - column_first_block[block_cols])[:, None]  # 0: the diagonal
        others = column_blocks[block_cols][:, None] - 1
        col = in_block_c
        before = column_start[block_cols][:, None] + col * b - col * (col - 1) // 2 + col * b * others
        in_column = np.where(diagonal_block[:, None], in_block_r - col, (b - col) + b * (rank - 1) + in_block_r)
        place = (before + in_column)[within]
        rows, cols = np.empty_like(place), np.empty_like(place)
        rows[place] = (b * block_rows[:, None] + in_block_r)[within]
        cols[place] = (b * block_cols[:, None] + in_block_c)[within]
        self._pattern = CholeskyPattern(rows, cols, n)
        # each coordinate pair's entry: its block pair's first entry plus its place in the block,
        # which depends on the slots alone (a row's two block slots hold distinct blocks)
        first_block, second_block = first // b, second // b
        r, c = first % b, second % b
        local = np.where(first_block == second_block, r * (r + 1) // 2 + c, b * r + c)
        block_offset = offset[block_pair]
        pair_entry = (block_offset[:, first_block * (first_block + 1) // 2 + second_block] + local)[pair_valid]
        # the matrix values in CHOLMOD's order are ``products @ D`` plus the diagonal; column j of
        # ``products`` holds the pairs of row j, which come row by row: it is built as it is
        pairs_per_row = np.concatenate([[0], np.cumsum(pair_valid.sum(1))])
        self._products = sp.csc_matrix(
            (G.data[pair_first] * G.data[pair_second], place[pair_entry], pairs_per_row),
            shape=(offset[-1], m),
        )
        coordinate_r = np.arange(n) % b
        diagonal_blocks = target[keys.size - blocks :][np.arange(n) // b]
        self._diagonal_place = place[offset[diagonal_blocks] + coordinate_r * (coordinate_r + 1) // 2 + coordinate_r]
        self._diagonal = diagonal
        self._factor = self._pattern.analyse()

    def factorize(self, weights: np.ndarray) -> None:
        """Factorize ``diag(self._diagonal) + Gᵀ diag(weights) G``."""
        values = self._products @ weights
        values[self._diagonal_place] += self._diagonal
        self._pattern.load(values)
        self._pattern.factorize(self._factor)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        return cholesky_solve(self._factor, rhs)


def _block_size(G: sp.csr_matrix) -> int:
    """3 where every row of ``G`` holds whole aligned column triples (3 k … 3 k + 2, a zone's
    vertex coordinates), else 1."""
    if G.shape[1] % 3 or np.any(G.indptr % 3):
        return 1
    triples = G.indices.reshape(-1, 3)
    aligned = np.all(triples[:, 0] % 3 == 0) and np.all(triples[:, 1:] == triples[:, :1] + np.arange(1, 3))
    return 3 if aligned else 1


def _interior_point(
    x_tilde, w, G: sp.csr_matrix, h, max_iterations: int, *,
    warm: tuple[np.ndarray, np.ndarray] | None = None, screen: Callable[[np.ndarray, float], bool] | None = None,
) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Mehrotra's predictor–corrector method on rows of G that are not zero.

    Args:
        warm: Optional start (z [n], λ [m]), e.g. an earlier working set's iterate (its rows'
            multipliers, 0 for rows that joined since): slacks and multipliers are lifted to
            ``_WARM_SHIFT`` of a cold start's, which keeps the start interior and near the path.
        screen: Optional test ``screen(z, own_violation)`` called from a relative KKT residual of
            ``_SCREEN_RESIDUAL`` on; when it is true the method stops early.

    Returns:
        (z, λ, iterations, converged): ``converged`` is false after an early stop.
    """
    m, n = G.shape
    Gt = G.T.tocsr()
    abs_G, abs_Gt = abs(G), abs(Gt)
    z = x_tilde.copy() if warm is None else warm[0].copy()
    violation = G @ x_tilde + h
    scale = max(float(np.abs(violation).max()), np.finfo(np.float64).tiny)
    lam_scale = scale * float(w.mean())
    # the cold start's complementarity and multipliers set the scales of the tests below
    mu_start = lam_scale * float(np.mean(np.maximum(-violation, 0.0) + scale))
    start = lam_scale
    if warm is None:
        s = np.maximum(-violation, 0.0) + scale
        lam = np.full(m, lam_scale)
    else:
        s = np.maximum(-(G @ z + h), 0.0) + _WARM_SHIFT * scale
        lam = np.maximum(warm[1], _WARM_SHIFT * lam_scale)
    delta_z = _REGULARIZATION * float(w.max())
    delta_lam = _REGULARIZATION / float(w.max())
    normal = _NormalMatrix(G, w + delta_z)
    tiny = np.finfo(np.float64).tiny
    residuals = []
    previous_lam = lam
    for iteration in range(max_iterations + 1):
        dual = w * (z - x_tilde) + Gt @ lam
        primal = G @ z + h + s
        residuals.append(_relative_residual(x_tilde, w, h, z, lam, dual, primal - s, abs_G, abs_Gt))
        if not np.isfinite(residuals[-1]):
            _raise_if_infeasible(G, Gt, h, previous_lam, m, n, iteration)
            raise QPError("numerical breakdown of the interior point", n=n, m=m, iterations=iteration, residual=np.inf)
        # done at the target, or once an acceptable residual stops falling (rounding)
        stalled = len(residuals) > _STALL and residuals[-1] > 0.5 * residuals[-1 - _STALL]
        if residuals[-1] <= _TARGET_RESIDUAL or (stalled and residuals[-1] <= _ACCEPTED_RESIDUAL):
            return z, lam, iteration, True
        if screen is not None and residuals[-1] <= _SCREEN_RESIDUAL and screen(z, max(float((primal - s).max()), 0.0)):
            return z, lam, iteration, False
        if float(lam.max()) > _DIVERGENCE * start:
            _raise_if_infeasible(G, Gt, h, lam, m, n, iteration)
        if iteration == max_iterations:
            break
        previous_lam = lam.copy()
        mu = s @ lam / m
        slack_ratio = s / lam
        weights = 1.0 / (slack_ratio + delta_lam)
        normal.factorize(weights)

        # an inexact Newton step is enough far from the solution
        accuracy = max(_REFINED, 1e-3 * residuals[-1])

        def newton(complementarity: np.ndarray, tolerance: float):
            # W dz + Gᵀ dλ = −r_d,  G dz − (S/Λ) dλ = −r_p + r_c/λ,  ds = −r_p − G dz
            # (refined to ``tolerance`` of the right-hand side, or to its rounding floor)
            b1, b2 = -dual, -primal + complementarity / lam
            size1, size2 = max(tolerance * np.abs(b1).max(), tiny), max(tolerance * np.abs(b2).max(), tiny)
            dz, dl = np.zeros(n), np.zeros(m)
            G_dz, Gt_dl = np.zeros(m), np.zeros(n)  # G dz and Gᵀ dλ, summed with the corrections
            e1, e2 = b1, b2
            error = np.inf
            for _ in range(_REFINEMENTS):
                cz = normal.solve(e1 + Gt @ (weights * e2))
                G_cz = G @ cz
                cl = weights * (G_cz - e2)
                dz += cz
                dl += cl
                G_dz += G_cz
                Gt_dl += Gt @ cl
                e1 = b1 - w * dz - Gt_dl
                e2 = b2 - G_dz + slack_ratio * dl
                previous, error = error, max(np.abs(e1).max() / size1, np.abs(e2).max() / size2)
                if error <= 1.0 or error > _STAGNATION * previous:
                    break
            return dz, dl, -primal - G_dz

        dz, dl, ds = newton(lam * s, max(accuracy, _PREDICTOR_ACCURACY))
        step = min(_step_to_boundary(s, ds), _step_to_boundary(lam, dl))
        mu_affine = (s + step * ds) @ (lam + step * dl) / m
        sigma = (mu_affine / mu) ** 3
        dz, dl, ds = newton(lam * s + dl * ds - sigma * mu, accuracy)
        # close to the solution the full step is nearly safe; a fixed fraction would stall there
        fraction = _STEP_TO_BOUNDARY if mu > 1e-8 * mu_start else 1.0 - 1e-5
        step = fraction * min(_step_to_boundary(s, ds), _step_to_boundary(lam, dl))
        z += step * dz
        lam += step * dl
        s += step * ds
    _raise_if_infeasible(G, Gt, h, lam, m, n, max_iterations)
    raise QPError(
        f"iteration cap {max_iterations} reached", n=n, m=m, iterations=max_iterations, residual=residuals[-1]
    )


def _step_to_boundary(value: np.ndarray, change: np.ndarray) -> float:
    """Largest α ≤ 1 with ``value + α change >= 0`` (``value > 0``)."""
    falling = change < 0
    if not np.any(falling):
        return 1.0
    return min(1.0, float((-value[falling] / change[falling]).min()))


def _relative_residual(x_tilde, w, h, z, lam, dual, slack, abs_G, abs_Gt) -> float:
    """``kkt_residual(...).max`` from the dual residual ``dual = W (z − x̃) + Gᵀ λ`` and
    ``slack = G z + h`` (the interior point's stopping test; ``|G|`` precomputed)."""
    tiny = np.finfo(np.float64).tiny
    stationarity = np.abs(dual).max() / max(
        np.abs(w * x_tilde).max(), np.abs(w * z).max(), (abs_Gt @ np.abs(lam)).max(), tiny
    )
    scale = max((abs_G @ np.abs(z) + np.abs(h)).max(), tiny)
    lam_scale = max(np.abs(lam).max(), tiny)
    return float(max(
        stationarity,
        np.maximum(slack, 0.0).max() / scale,
        np.maximum(-lam, 0.0).max() / lam_scale,
        np.abs(lam * slack).max() / (lam_scale * scale),
    ))


def _active_set(G, h, z, lam, abs_G) -> np.ndarray:
    """The active constraints of an interior-point solution, bool [m].

    Each constraint has a tiny slack (relative to the constraint scale) and a multiplier that is
    not (relative to the largest), or the other way round, or, where it is degenerate (touching
    with a zero multiplier), both at the square root of the duality gap. Active are those whose
    relative multiplier exceeds their relative slack ``_ACTIVE_RATIO`` times; degenerate ones
    count as inactive, the dense path's convention (their one-sided derivative is the inactive
    one). The backward modes use the multipliers of these alone: a kept constraint enters the
    QR method's projection however small its multiplier. (Setting the others' multipliers, about
    1e-10 of the largest, to 0 in the solution itself would move its stationarity by about that
    much: the solution keeps them, and its residual is the interior point's.)
    """
    slack = np.maximum(-(G @ z + h), 0.0)
    scale = max((abs_G @ np.abs(z) + np.abs(h)).max(), np.finfo(np.float64).tiny)
    relative_lam = lam / max(lam.max(), np.finfo(np.float64).tiny)
    return relative_lam > _ACTIVE_RATIO * slack / scale


def _raise_if_infeasible(G, Gt, h, lam, m: int, n: int, iterations: int) -> None:
    """Raise an infeasible ``QPError`` when ``y = λ / Σλ`` is a Farkas certificate: ``y >= 0``,
    ``Gᵀ y ≈ 0`` (relative to ``|G|ᵀ y``) and ``hᵀ y > 0`` prove that no z has ``G z + h <= 0``."""
    y = np.maximum(lam, 0.0)
    y = y / y.sum()
    combined = np.abs(Gt @ y).max()
    size = (abs(Gt) @ y).max()
    if combined <= 1e-8 * size and h @ y > 1e-8 * (np.abs(h) @ y):
        raise QPError(
            "infeasible: the constraints are inconsistent (no z satisfies G z + h <= 0)",
            n=n, m=m, iterations=iterations, residual=np.inf, infeasible=True,
        )


def _components(G_kept: sp.csr_matrix) -> tuple[int, np.ndarray]:
    """Connected components of kept constraints that share a coordinate: (count, label [k])."""
    k, n = G_kept.shape
    incidence = sp.csr_matrix((np.ones(G_kept.nnz), G_kept.indices, G_kept.indptr), shape=(k, n))
    graph = sp.bmat([[None, incidence], [incidence.T, None]], format="csr")
    count, label = connected_components(graph, directed=False)
    return count, label[:k]


def _block_adjoints(adjoint, sol: QPSolution, lam, x_tilde, w, G: sp.csr_matrix, h, grad_z, kept: np.ndarray) -> QPGradient:
    """A dense adjoint applied to each connected component of the kept constraints (multipliers
    ``lam``).

    Coordinates that no kept constraint touches have ``d_z = ḡ / w``; the constraints that are not
    kept have zero gradient. ``G``'s gradient is returned on G's own pattern (a CSR matrix).
    """
    dz = grad_z / w
    grad_h = np.zeros(G.shape[0])
    grad_G = sp.csr_matrix((np.zeros(G.nnz), G.indices.copy(), G.indptr.copy()), shape=G.shape)
    system_size = 0
    if kept.size:
        G_kept = G[kept]
        count, label = _components(G_kept)
        order = np.argsort(label, kind="stable")
        bounds = np.searchsorted(label[order], np.arange(count + 1))
        for c in range(count):
            rows = kept[order[bounds[c] : bounds[c + 1]]]
            block = G[rows]
            cols = np.unique(block.indices)
            dense = block[:, cols].toarray()
            part = QPSolution(z=sol.z[cols], lam=lam[rows], active=lam[rows] > 0, iterations=0, kkt_residual=sol.kkt_residual)
            result = adjoint(part, x_tilde[cols], w[cols], dense, h[rows], grad_z[cols])
            dz[cols] = result.x_tilde / w[cols]
            grad_h[rows] = result.h
            system_size += result.system_size
            # this component's rows of grad_G, read at G's nonzeros (G[rows] keeps their order)
            entry_rows = np.repeat(np.arange(rows.size), np.diff(block.indptr))
            grad_G.data[_row_entries(G.indptr, rows)] = result.G[entry_rows, np.searchsorted(cols, block.indices)]
    return QPGradient(x_tilde=w * dz, G=grad_G, h=grad_h, w_diag=-dz * (sol.z - x_tilde), system_size=system_size)


def _row_entries(indptr: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Positions in a CSR matrix's data of all entries of ``rows``, row after row."""
    lengths = indptr[rows + 1] - indptr[rows]
    offsets = np.repeat(indptr[rows] - (np.cumsum(lengths) - lengths), lengths)
    return offsets + np.arange(lengths.sum())


def sparse_qr_adjoint(sol: QPSolution, x_tilde, w, G: sp.csr_matrix, h, grad_z, *, active_tol: float = 1e-12, rank_tol: float = 1e-10) -> QPGradient:
    """The QR backward (``qr_adjoint``) of a sparse zone QP, one dense block per component of the
    kept constraints (those of ``sol.active`` with ``λ_j > active_tol · max λ``); ``system_size``
    is the sum of the blocks' ranks."""
    lam = np.where(sol.active, sol.lam, 0.0)
    kept = np.flatnonzero(lam > active_tol * lam.max()) if lam.size else np.zeros(0, dtype=np.int64)

    def block_qr(part, *problem):
        return qr_adjoint(part, *problem, active_tol=0.0, rank_tol=rank_tol)

    return _block_adjoints(block_qr, sol, lam, x_tilde, w, G, h, grad_z, kept)


def sparse_kkt_adjoint(sol: QPSolution, x_tilde, w, G: sp.csr_matrix, h, grad_z) -> QPGradient:
    """The KKT baseline of a sparse zone QP: eq. 13's (n + m) × (n + m) system (as ``kkt_adjoint``,
    with the multipliers of ``sol.active``) by SuperLU; where that matrix is singular, per component of the constraints with λ > 0 by the
    dense baseline (constraints with λ = 0 have zero gradient there: their rows of the adjoint
    system only fix their own d_λ). ``system_size`` is n + m."""
    n, m = x_tilde.shape[0], G.shape[0]
    lam, z = np.where(sol.active, sol.lam, 0.0), sol.z
    slack = G @ z + h
    K = sp.bmat(
        [[sp.diags(w), (G.multiply(lam[:, None])).T], [G, sp.diags(slack)]], format="csc"
    )
    rhs = np.concatenate([grad_z, np.zeros(m)])
    try:
        adjoint = spla.splu(K).solve(rhs)
    except RuntimeError:  # SuperLU: "Factor is exactly singular"
        adjoint = None
    # singular to working precision shows in the residual (the dense baseline reads it off gecon)
    if adjoint is None or not np.all(np.isfinite(adjoint)) or np.abs(K @ adjoint - rhs).max() > 1e-10 * (
        abs(K) @ np.abs(adjoint) + np.abs(rhs)
    ).max():
        result = _block_adjoints(kkt_adjoint, sol, lam, x_tilde, w, G, h, grad_z, np.flatnonzero(lam > 0))
        return QPGradient(x_tilde=result.x_tilde, G=result.G, h=result.h, w_diag=result.w_diag, system_size=n + m)
    d_z, mu = adjoint[:n], lam * adjoint[n:]
    # −μ z*ᵀ − λ d_zᵀ at G's nonzeros
    rows = np.repeat(np.arange(m), np.diff(G.indptr))
    data = -mu[rows] * z[G.indices] - lam[rows] * d_z[G.indices]
    grad_G = sp.csr_matrix((data, G.indices.copy(), G.indptr.copy()), shape=G.shape)
    return QPGradient(x_tilde=w * d_z, G=grad_G, h=-mu, w_diag=-d_z * (z - x_tilde), system_size=n + m)


class SparseZoneQP(torch.autograd.Function):
    """The zone QP with a sparse ``G`` as a differentiable map ``(x̃, G's nonzeros, h, w) ↦ z*``
    (float64; solved on the CPU). ``sparse_zone_qp`` is the call with keywords."""

    @staticmethod
    def forward(ctx, x_tilde, values, h, w_diag, structure, mode, max_iterations, guess):  # type: ignore[override]
        indptr, indices, shape = structure
        G = sp.csr_matrix((values.detach().cpu().numpy(), indices, indptr), shape=shape)
        problem = (x_tilde.detach().cpu().numpy(), w_diag.detach().cpu().numpy(), G, h.detach().cpu().numpy())
        sol = solve_sparse_zone_qp(*problem, max_iterations=max_iterations, guess=guess)
        save_zone_solution(ctx, sol, problem, mode)
        return torch.as_tensor(sol.z, dtype=x_tilde.dtype, device=x_tilde.device)

    # The adjoint is derived above qp.qp_backward_qr; the sparse modes split it by components.
    @staticmethod
    @once_differentiable
    def backward(ctx, grad_z):  # type: ignore[override]
        grads = zone_gradients(ctx, grad_z)
        like = dict(dtype=grad_z.dtype, device=grad_z.device)
        return (
            torch.as_tensor(grads.x_tilde, **like),
            torch.as_tensor(grads.G.data, **like),
            torch.as_tensor(grads.h, **like),
            torch.as_tensor(grads.w_diag, **like),
            None,
            None,
            None,
            None,
        )


def sparse_zone_qp(
    x_tilde: torch.Tensor,
    constraints: ZoneConstraints,
    w_diag: torch.Tensor,
    *,
    mode: BackwardMode = "qr",
    max_iterations: int = SPARSE_MAX_ITERATIONS,
    guess: torch.Tensor | None = None,
) -> torch.Tensor:
    """Solve a zone QP given by its constraints' nonzeros, differentiably (``SparseZoneQP``).

    Args:
        x_tilde: Target positions x̃ [n], float64, m.
        constraints: ``G`` (by its nonzeros, float64) and ``h`` [m].
        w_diag: Positive weights w [n], float64 (differentiated).
        mode: Backward method: ``"qr"`` (the paper's, per component) or ``"kkt"`` (eq. 13, sparse).
        max_iterations: Cap on interior-point iterations.
        guess: Optional positions [n] near the solution, e.g. the previous impact-zone pass's
            (a constant: the solution does not depend on it; see ``solve_sparse_zone_qp``).

    Returns:
        The optimal positions z* [n], float64, on the device of ``x_tilde``.

    Raises:
        QPError: See ``solve_sparse_zone_qp``.
    """
    if mode not in ADJOINTS:
        raise ValueError(f"mode must be one of {sorted(ADJOINTS)}, got {mode!r}")
    m, n = constraints.shape
    rows = constraints.rows.cpu().numpy()
    indptr = np.searchsorted(rows, np.arange(m + 1)).astype(np.int64)
    structure = (indptr, constraints.columns.cpu().numpy(), (m, n))
    start = None if guess is None else guess.detach().cpu().numpy().astype(np.float64)
    return SparseZoneQP.apply(
        x_tilde, constraints.values, constraints.h, w_diag, structure, mode, max_iterations, start
    )
