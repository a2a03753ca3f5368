"""The impact-zone QP (paper §3.4, docs/method.md §4, §5.4): an exact forward solve and two backward modes.

For one zone with ``n`` free coordinates and ``m`` impacts,

    minimize ½ (z − x̃)ᵀ W (z − x̃)   subject to   G z + h ≤ 0,       W = diag(w), w > 0.

**Forward.** With ``y = W^{1/2} (z − x̃)`` and ``A = W^{-1/2} Gᵀ`` [n, m] the problem is the least
distance problem ``min ½‖y‖²`` s.t. ``Aᵀ y + c ≤ 0``, ``c = G x̃ + h``, whose multipliers are the QP's:
``z = x̃ − W⁻¹ Gᵀ λ``. It is solved as in Lawson and Hanson, *Solving Least Squares Problems* (1974),
ch. 23: the nonnegative least-squares problem ``min_{u ≥ 0} ‖Ẽ u − e‖``, with ``Ẽ = [−A; cᵀ]``
[n + 1, m] and ``e`` the last unit vector, has the residual ``r = Ẽ u − e``; then
``λ = u / ‖r‖²``, and ``‖r‖ = 0`` exactly when the constraints are inconsistent. Only ``‖A u‖`` enters,
so ``A`` is replaced by the triangular factor of its QR decomposition: the active-set iterations
run on a (min(n, m) + 1) × m matrix, with rank-one QR updates, and never form an n × n matrix or
the normal equations. The nonnegative least-squares active set stays linearly independent (a
column in the span of the passive ones has zero gradient and cannot enter), which is what makes
dependent impacts (a singular ``G W⁻¹ Gᵀ``) harmless.

**Backward.** ``qp_backward_qr`` is the paper's method (a thin, column-pivoted QR of the kept
constraints, size k, on the coordinates they touch); ``qp_backward_kkt`` is the OptNet-style baseline, one dense solve of the full
(n + m) × (n + m) system of the paper's eq. 13. Both return the gradients with respect to ``x̃``,
``G``, ``h`` and the weights ``w``. ``ZoneQP`` wraps forward and backward as a
``torch.autograd.Function``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.linalg import lapack as _lapack
import torch
from torch.autograd.function import once_differentiable

BackwardMode = Literal["qr", "kkt"]

# A solution whose relative KKT residual (see ``kkt_residual``) is above this is refused.
_ACCEPTED_RESIDUAL = 1e-8
# ‖r‖² = 1 / (1 + ‖y‖²/σ²) in the least-distance form (σ the largest violation): below this the
# required displacement would exceed 10¹⁰ times the largest violation, i.e. the constraints are
# inconsistent up to rounding.
_INFEASIBLE_RESIDUAL = 1e-20


class QPError(RuntimeError):
    """A zone QP that has no solution or could not be solved to the required accuracy.

    Attributes:
        reason: What went wrong.
        n: Number of variables (3 × free vertices of the zone).
        m: Number of constraints (impacts).
        iterations: Iterations done.
        residual: Relative KKT residual of the last iterate (``inf`` where there is none).
        infeasible: The constraints are inconsistent (no z satisfies them); otherwise the solver
            failed (iteration cap, accuracy).
    """

    def __init__(self, reason: str, *, n: int, m: int, iterations: int, residual: float, infeasible: bool = False):
        super().__init__(
            f"impact-zone QP (n={n} variables, m={m} constraints) failed after {iterations} "
            f"iterations: {reason} (relative KKT residual {residual:.3g})"
        )
        self.reason = reason
        self.n = n
        self.m = m
        self.iterations = iterations
        self.residual = residual
        self.infeasible = infeasible


@dataclass(frozen=True)
class QPSolution:
    """The solution of a zone QP.

    Attributes:
        z: Optimal positions [n] (units of ``x̃``, m).
        lam: Lagrange multipliers λ ≥ 0 [m] (units of w × length). Unique when the active rows of
            ``G`` are independent; otherwise one valid choice, with linearly independent support.
        active: [m] bool, the working set of the solver: ``lam > 0``. Constraints that are tight
            with a zero multiplier (degenerate, "touching") are not in it.
        iterations: Active-set iterations (additions and removals).
        kkt_residual: Largest relative KKT residual (``KKTResidual.max``).
    """

    z: np.ndarray
    lam: np.ndarray
    active: np.ndarray
    iterations: int
    kkt_residual: float


@dataclass(frozen=True)
class KKTResidual:
    """Relative residuals of the KKT conditions of a zone QP (all dimensionless).

    Attributes:
        stationarity: ``‖W (z − x̃) + Gᵀ λ‖∞`` over ``max(‖W x̃‖∞, ‖W z‖∞, ‖|G|ᵀ λ‖∞)``.
        primal: ``max_j max(G_j z + h_j, 0)`` over the constraint scale
            ``L = max_j (|G_j|·|z| + |h_j|)``.
        dual: ``max_j max(−λ_j, 0) / ‖λ‖∞``.
        complementarity: ``max_j λ_j |G_j z + h_j|`` over ``‖λ‖∞ · L``.
    """

    stationarity: float
    primal: float
    dual: float
    complementarity: float

    @property
    def max(self) -> float:
        """The largest of the four residuals."""
        return max(self.stationarity, self.primal, self.dual, self.complementarity)


@dataclass(frozen=True)
class QPGradient:
    """Gradients of a scalar loss through a zone QP, given ``∂L/∂z``.

    Attributes:
        x_tilde: ∂L/∂x̃ [n].
        G: ∂L/∂G [m, n].
        h: ∂L/∂h [m].
        w_diag: ∂L/∂w [n].
        system_size: Size of the linear system the mode solved: the number k of kept, linearly
            independent constraints (the size of R) for ``qr``; ``n + m`` for ``kkt``.
    """

    x_tilde: np.ndarray
    G: np.ndarray
    h: np.ndarray
    w_diag: np.ndarray
    system_size: int


def _as_problem(x_tilde, w_diag, G, h) -> tuple[np.ndarray, np.ndarray, np.ndarray | sp.csr_matrix, np.ndarray]:
    """Checked float64 copies of the problem data (a sparse ``G`` as CSR with sorted indices);
    raises ``ValueError`` naming the problem."""
    x_tilde = np.asarray(x_tilde, dtype=np.float64)
    w_diag = np.asarray(w_diag, dtype=np.float64)
    if sp.issparse(G):
        G = sp.csr_matrix(G, dtype=np.float64)
        G.sum_duplicates()
        G.sort_indices()
        G_values = G.data
    else:
        G = np.asarray(G, dtype=np.float64)
        G_values = G
    h = np.asarray(h, dtype=np.float64)
    if x_tilde.ndim != 1 or x_tilde.shape[0] == 0:
        raise ValueError(f"x_tilde must have shape [n] with n >= 1, got {x_tilde.shape}")
    n = x_tilde.shape[0]
    if w_diag.shape != (n,):
        raise ValueError(f"w_diag must have shape [{n}], got {w_diag.shape}")
    if G.ndim != 2 or G.shape[1] != n:
        raise ValueError(f"G must have shape [m, {n}], got {G.shape}")
    m = G.shape[0]
    if h.shape != (m,):
        raise ValueError(f"h must have shape [{m}] (one entry per row of G), got {h.shape}")
    for name, value in (("x_tilde", x_tilde), ("w_diag", w_diag), ("G", G_values), ("h", h)):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{name} contains NaN or inf")
    if np.any(w_diag <= 0):
        raise ValueError(f"w_diag must be positive, its smallest entry is {w_diag.min():.3g}")
    return x_tilde, w_diag, G, h


def kkt_residual(x_tilde, w_diag, G, h, z, lam) -> KKTResidual:
    """Relative KKT residuals of a candidate solution of the zone QP.

    Args:
        x_tilde: Target positions x̃ [n].
        w_diag: Positive weights w [n] (the diagonal of W).
        G: Constraint matrix [m, n], dense or SciPy sparse.
        h: Constraint offsets [m].
        z: Candidate positions [n].
        lam: Candidate multipliers [m].

    Returns:
        The four residuals, each relative to the magnitude of the terms it compares.
    """
    x_tilde, w_diag, G, h = _as_problem(x_tilde, w_diag, G, h)
    z = np.asarray(z, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    tiny = np.finfo(np.float64).tiny
    force = G.T @ lam
    stationarity = np.abs(w_diag * (z - x_tilde) + force).max() / max(
        np.abs(w_diag * x_tilde).max(), np.abs(w_diag * z).max(), abs(G).T.dot(np.abs(lam)).max(), tiny
    )
    if G.shape[0] == 0:
        return KKTResidual(float(stationarity), 0.0, 0.0, 0.0)
    slack = G @ z + h
    scale = max((abs(G) @ np.abs(z) + np.abs(h)).max(), tiny)
    lam_scale = max(np.abs(lam).max(), tiny)
    return KKTResidual(
        stationarity=float(stationarity),
        primal=float(np.maximum(slack, 0.0).max() / scale),
        dual=float(np.maximum(-lam, 0.0).max() / lam_scale),
        complementarity=float(np.abs(lam * slack).max() / (lam_scale * scale)),
    )


def _nnls(E: np.ndarray, *, tol: float, max_iterations: int) -> tuple[np.ndarray, int, bool]:
    """Lawson–Hanson nonnegative least squares ``min_{u ≥ 0} ‖E u − e‖``, ``e`` the last unit vector.

    The passive-set least-squares problems are solved with a full QR of the passive columns kept
    up to date by ``scipy.linalg.qr_insert`` / ``qr_delete``.

    Args:
        E: Matrix [rows, k] with nonzero columns.
        tol: Optimality tolerance: stop when every column's cosine with ``−r`` is at most ``tol``.
        max_iterations: Cap on additions plus removals.

    Returns:
        ``(u [k], iterations, converged)``.
    """
    rows, k = E.shape
    target = np.zeros(rows)
    target[-1] = 1.0
    col_norms = np.linalg.norm(E, axis=0)
    u = np.zeros(k)
    passive: list[int] = []
    Q = np.eye(rows)
    R = np.zeros((rows, 0))
    residual = -target
    # Anti-cycling: a column whose least-squares coefficient comes out nonpositive right after it
    # entered adds nothing above rounding to the passive span; it is barred until the passive set
    # changes (in exact arithmetic this never happens and the objective falls at every addition).
    barred = np.zeros(k, dtype=bool)
    iterations = 0

    def passive_solution() -> np.ndarray:
        p = len(passive)
        return sla.solve_triangular(R[:p, :p], Q[-1, :p], check_finite=False)

    while len(passive) < rows and residual @ residual > _INFEASIBLE_RESIDUAL:
        score = -(E.T @ residual) / col_norms
        score[passive] = -np.inf
        score[barred] = -np.inf
        entering = int(np.argmax(score))
        if score[entering] <= tol * np.linalg.norm(residual):
            return u, iterations, True
        if iterations >= max_iterations:
            return u, iterations, False
        iterations += 1
        Q, R = sla.qr_insert(Q, R, E[:, entering], len(passive), which="col", check_finite=False)
        passive.append(entering)
        trial = passive_solution()
        if trial[-1] <= 0.0:
            Q, R = sla.qr_delete(Q, R, len(passive) - 1, 1, which="col", check_finite=False)
            passive.pop()
            barred[entering] = True
            continue
        barred[:] = False
        while trial.min() <= 0.0:
            if iterations >= max_iterations:
                return u, iterations, False
            iterations += 1
            current = u[passive]
            blocking = np.flatnonzero(trial <= 0.0)
            ratios = current[blocking] / (current[blocking] - trial[blocking])
            step = ratios.min()
            moved = current + step * (trial - current)
            leaving = set(np.flatnonzero(moved <= 0.0).tolist()) | {int(blocking[np.argmin(ratios)])}
            u[passive] = moved
            for position in sorted(leaving, reverse=True):
                u[passive[position]] = 0.0
                Q, R = sla.qr_delete(Q, R, position, 1, which="col", check_finite=False)
                del passive[position]
            trial = passive_solution()
        u[passive] = trial
        residual = E[:, passive] @ trial - target
    return u, iterations, True


_DAQP_PRIMAL_LIMIT = 1000
"""Largest n for which DAQP gets the primal problem (it takes W as a dense n × n matrix, 8 MB at
this size); larger zones get the m × m dual."""

DENSE_ENTRY_LIMIT = 25_000_000
"""Most entries (200 MB of float64) of a dense matrix the zone QP may form: ``G`` (m × n), the
dual's m × m matrix, the least-distance method's QR. A larger zone is refused (``QPError``; the
impact-zone loop gives such zones to the sparse solver, ``response.sparse_qp``)."""


def _solve_with_daqp(x_tilde, w_diag, G, h, max_iterations: int) -> "QPSolution | None":
    """Solve with DAQP (Arnström et al., a maintained dual active-set QP solver), if it succeeds.

    DAQP is 50–100× faster than the Lawson–Hanson iterations below on zones with hundreds of
    impacts (measured: 37 ms vs 2.1 s for n = 762, m = 648). Small zones get the primal problem,
    large ones the dual ``min_{λ >= 0} ½ λᵀ (G W⁻¹ Gᵀ) λ − (G x̃ + h)ᵀ λ`` (m × m, never n × n).
    The result is accepted only with a relative KKT residual below 1e-10; otherwise (or without
    the package) ``None`` lets the exact NNLS method run.
    """
    try:
        import daqp
    except ImportError:
        return None
    n, m = G.shape[1], G.shape[0]
    if m == 0 or (n > _DAQP_PRIMAL_LIMIT and m * m > DENSE_ENTRY_LIMIT):
        return None
    settings = dict(primal_tol=1e-12, dual_tol=1e-14, iter_limit=max_iterations)
    bupper = np.full(m, 1e30)
    if n <= _DAQP_PRIMAL_LIMIT:
        _, _, exitflag, info = daqp.solve(
            np.diag(w_diag), -(w_diag * x_tilde), np.ascontiguousarray(G), -h, np.full(m, -1e30),
            np.zeros(m, dtype=np.int32), **settings,
        )
        lam = np.maximum(np.asarray(info["lam"], dtype=float), 0.0)
    else:
        import scipy.sparse as sp

        Gs = sp.csr_matrix(G)
        M = (Gs.multiply(1.0 / w_diag[None, :]) @ Gs.T).toarray()
        lam, _, exitflag, info = daqp.solve(
            M, -(G @ x_tilde + h), np.zeros((0, m)), bupper, np.zeros(m), np.zeros(m, dtype=np.int32), **settings
        )
        lam = np.maximum(np.asarray(lam, dtype=float), 0.0)
    if exitflag != 1:
        return None
    z = x_tilde - (G.T @ lam) / w_diag
    residual = kkt_residual(x_tilde, w_diag, G, h, z, lam).max
    if residual > 1e-10:
        return None
    return QPSolution(z=z, lam=lam, active=lam > 0.0, iterations=int(info["iterations"]), kkt_residual=residual)


def solve_zone_qp(
    x_tilde, w_diag, G, h, *, tol: float = 1e-12, max_iterations: int | None = None
) -> QPSolution:
    """Solve ``min ½ (z − x̃)ᵀ W (z − x̃)`` s.t. ``G z + h ≤ 0`` exactly (active set, float64).

    DAQP runs first (see ``_solve_with_daqp``; its ``iterations`` are then DAQP's); when it is
    missing, fails or is not accurate enough, the Lawson–Hanson method below runs, to which
    ``tol`` applies. ``max_iterations`` caps both (each separately).

    Args:
        x_tilde: Target (pre-response) positions x̃ [n], m.
        w_diag: Positive weights w [n], the diagonal of W (per coordinate, e.g. m_i · mean(1/m)).
        G: Constraint matrix [m, n] (one row per impact; rows may be zero or linearly dependent).
        h: Constraint offsets [m], m.
        tol: Optimality tolerance of the active-set method (a cosine, dimensionless).
        max_iterations: Cap on active-set iterations (DAQP's, then NNLS's); default ``10 m + 100``.

    Returns:
        The solution, with ``kkt_residual`` at most 1e-8 (typically ~1e-15).

    Raises:
        ValueError: Wrong shapes, NaN/inf, or non-positive weights.
        QPError: Inconsistent constraints (no feasible z), the iteration cap, a solution less
            accurate than a relative KKT residual of 1e-8, or a zone larger than
            ``DENSE_ENTRY_LIMIT``.
    """
    x_tilde, w_diag, G, h = _as_problem(x_tilde, w_diag, G, h)
    n, m = G.shape[1], G.shape[0]
    if m * n > DENSE_ENTRY_LIMIT:
        raise QPError(
            f"zone too large for the dense solvers ({m} × {n} constraint matrix, limit {DENSE_ENTRY_LIMIT} entries)",
            n=n, m=m, iterations=0, residual=np.inf,
        )
    cap = 10 * m + 100 if max_iterations is None else max_iterations
    fast = _solve_with_daqp(x_tilde, w_diag, G, h, cap)
    if fast is not None:
        return fast
    lam = np.zeros(m)
    iterations = 0
    if m:
        # Constraint j in the least-distance form, scaled to a unit normal: ĉ_j is the signed
        # W-distance of x̃ beyond the hyperplane (positive: violated). Scaling a row of (G, h) leaves
        # z unchanged and divides λ_j by the same factor.
        A = G.T / np.sqrt(w_diag)[:, None]
        norms = np.linalg.norm(A, axis=0)
        c = G @ x_tilde + h
        if np.any((norms == 0.0) & (c > 0.0)):
            bad = int(np.flatnonzero((norms == 0.0) & (c > 0.0))[0])
            raise QPError(
                f"infeasible: constraint {bad} has a zero row of G and h > 0 ({h[bad]:.3g})",
                n=n, m=m, iterations=0, residual=np.inf, infeasible=True,
            )
        live = np.flatnonzero(norms > 0.0)
        distance = c[live] / norms[live]
        if live.size and distance.max() > 0.0:
            sigma = distance.max()
            top = sla.qr(A[:, live] / norms[live], mode="r", check_finite=False)[0][: min(n, live.size)]
            E = np.vstack([top, distance[None, :] / sigma])
            u, iterations, converged = _nnls(E, tol=tol, max_iterations=cap)
            residual = E @ u
            residual[-1] -= 1.0
            rho = residual @ residual
            if rho <= _INFEASIBLE_RESIDUAL:
                raise QPError(
                    "infeasible: the constraints are inconsistent (no z satisfies G z + h <= 0)",
                    n=n, m=m, iterations=iterations, residual=np.inf, infeasible=True,
                )
            lam[live] = sigma * u / rho / norms[live]
            if not converged:
                z = x_tilde - (G.T @ lam) / w_diag
                raise QPError(
                    f"iteration cap {cap} reached",
                    n=n, m=m, iterations=iterations, residual=kkt_residual(x_tilde, w_diag, G, h, z, lam).max,
                )
    z = x_tilde - (G.T @ lam) / w_diag
    residual_max = kkt_residual(x_tilde, w_diag, G, h, z, lam).max
    if residual_max > _ACCEPTED_RESIDUAL:
        raise QPError(
            "solution not accurate enough (nearly dependent or nearly inconsistent constraints)",
            n=n, m=m, iterations=iterations, residual=residual_max,
        )
    return QPSolution(z=z, lam=lam, active=lam > 0.0, iterations=iterations, kkt_residual=residual_max)


def _as_backward_inputs(sol: QPSolution, x_tilde, w_diag, G, h, grad_z):
    """Checked float64 problem data and ∂L/∂z, consistent with the solution's shapes."""
    x_tilde, w_diag, G, h = _as_problem(x_tilde, w_diag, G, h)
    grad_z = np.asarray(grad_z, dtype=np.float64)
    if grad_z.shape != x_tilde.shape:
        raise ValueError(f"grad_z must have shape {x_tilde.shape}, got {grad_z.shape}")
    if not np.all(np.isfinite(grad_z)):
        raise ValueError("grad_z contains NaN or inf")
    if sol.z.shape != x_tilde.shape or sol.lam.shape != h.shape:
        raise ValueError(
            f"solution shapes z {sol.z.shape}, lam {sol.lam.shape} do not match the problem "
            f"(n={x_tilde.shape[0]}, m={h.shape[0]})"
        )
    return x_tilde, w_diag, G, h, grad_z


# Derivation (paper §3.4.1–3.4.2, eqs. 10–21; docs/method.md §5.4). At the solution (z*, λ), with the slack
# s = G z* + h ≤ 0 and D(v) the diagonal matrix with the vector v on its diagonal (so D(λ) holds
# the multipliers themselves), the KKT conditions are
#     W (z* − x̃) + Gᵀ λ = 0,        D(λ) s = 0,        λ ≥ 0.
# Differentiating both at a fixed active set:
#     W dz + Gᵀ dλ          = W dx̃ − dW (z* − x̃) − dGᵀ λ,
#     D(λ) G dz + D(s) dλ   = −D(λ) (dG z* + dh),
# i.e. K [dz; dλ] = rhs with K = [[W, Gᵀ], [D(λ) G, D(s)]]. For ḡ = ∂L/∂z, dL = ḡᵀ dz = [d_z; d_λ]ᵀ rhs
# with the adjoint system Kᵀ [d_z; d_λ] = [ḡ; 0] (the paper's eq. 13):
#     W d_z + Gᵀ D(λ) d_λ = ḡ,        G d_z + D(s) d_λ = 0.
# Reading dL off term by term (λᵀ dG d_z and (D(λ) d_λ)ᵀ dG z*):
#     ∂L/∂x̃ = W d_z,    ∂L/∂G = −D(λ) d_λ z*ᵀ − λ d_zᵀ,    ∂L/∂h = −D(λ) d_λ,
# and, for the weights (masses) w, ∂L/∂w = −d_z ∘ (z* − x̃).
# Only μ = D(λ) d_λ appears, never d_λ alone, so a constraint with λ_j = 0 (inactive, or tight with a
# zero multiplier) contributes nothing and is dropped. For the kept ones λ_j > 0 forces s_j = 0, so
# with B = W^{-1/2} G_keptᵀ, p = W^{1/2} d_z and q = W^{-1/2} ḡ the adjoint system reads
#     p + B μ = q,    Bᵀ p = 0,
# and with the thin QR B = Q R: p = (I − Q Qᵀ) q and R μ = Qᵀ q, i.e.
#     d_z = W^{-1/2} (I − Q Qᵀ) W^{-1/2} ḡ,    μ = D(λ) d_λ = R⁻¹ Qᵀ W^{-1/2} ḡ   (eqs. 18–19),
# computed without dividing by λ. Sign check in one dimension (W = 1, G = 1, active): z* = −h, so
# ∂z*/∂h = −1, and the formula gives μ = ḡ, ∂L/∂h = −ḡ.
# Dependent constraints (rank k below the number kept): the pivoted QR B P = Q1 [R1 R2] writes the
# dependent columns as B2 = B1 T, T = R1⁻¹ R2, so G2 = Tᵀ G1, and Gᵀ λ = G1ᵀ (λ1 + T λ2): the paper's
# transfer λ1 ← λ1 + R1⁻¹ R2 λ2 (eq. 21) keeps the stationarity, z* is unchanged without the
# dependent rows, and the formulas above are used with Q1, R1 and the transferred λ1. The dependent
# constraints then get zero gradient and the kept ones carry the transferred multipliers. z* is not
# differentiable in the (G, h) of one dependent constraint alone (one side makes it inactive); along
# perturbations that keep the dependence (dG2 = Tᵀ dG1, dh2 = Tᵀ dh1) every solution of the singular
# eq. 13 gives the same derivative, the baseline's minimum-norm one included.
def qp_backward_qr(
    sol: QPSolution,
    x_tilde,
    w_diag,
    G,
    h,
    grad_z,
    *,
    active_tol: float = 1e-12,
    rank_tol: float = 1e-10,
) -> QPGradient:
    """Gradients through the zone QP by the paper's QR method (§3.4.1–3.4.2).

    Args:
        sol: The forward solution of this problem.
        x_tilde: Target positions x̃ [n].
        w_diag: Positive weights w [n].
        G: Constraint matrix [m, n].
        h: Constraint offsets [m] (only checked: the method needs ``z*`` and ``λ`` alone; taken so
            that both backward modes share one signature).
        grad_z: ∂L/∂z [n].
        active_tol: Constraints with ``λ_j <= active_tol · max(λ)`` are dropped.
        rank_tol: A kept constraint whose normalized column of ``W^{-1/2} Gᵀ`` lies within
            ``rank_tol`` (the size of |R_jj|) of the span of the preceding pivots is dependent.

    Returns:
        The gradients; ``system_size`` is k, the number of kept independent constraints.
    """
    x_tilde, w_diag, G, h, grad_z = _as_backward_inputs(sol, x_tilde, w_diag, G, h, grad_z)
    return qr_adjoint(sol, x_tilde, w_diag, G, h, grad_z, active_tol=active_tol, rank_tol=rank_tol)


def qr_adjoint(
    sol: QPSolution,
    x_tilde: np.ndarray,
    w_diag: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    grad_z: np.ndarray,
    *,
    active_tol: float = 1e-12,
    rank_tol: float = 1e-10,
) -> QPGradient:
    """``qp_backward_qr`` without the input checks (float64 arrays of a solved problem; a SciPy
    sparse ``G`` goes to ``sparse_qp.sparse_qr_adjoint``, which returns ``G``'s gradient on its
    pattern)."""
    if sp.issparse(G):
        from clothgrad.response.sparse_qp import sparse_qr_adjoint  # builds on this module

        return sparse_qr_adjoint(sol, x_tilde, w_diag, G, h, grad_z, active_tol=active_tol, rank_tol=rank_tol)
    m = G.shape[0]
    inv_sqrt_w = 1.0 / np.sqrt(w_diag)
    q = grad_z * inv_sqrt_w
    grad_G = np.zeros_like(G)
    grad_h = np.zeros(m)
    lam = sol.lam
    kept = np.flatnonzero(lam > active_tol * lam.max()) if m else np.zeros(0, dtype=np.int64)
    if kept.size == 0:
        dz = grad_z / w_diag
        return QPGradient(
            x_tilde=grad_z.copy(), G=grad_G, h=grad_h, w_diag=-dz * (sol.z - x_tilde), system_size=0
        )
    # Unit columns make the pivoting and rank_tol scale-free; a row of (G, h) scaled by d has its
    # λ and μ divided by d, undone below.
    B = G[kept].T * inv_sqrt_w[:, None]
    scale = np.sqrt(np.einsum("ij,ij->j", B, B))
    B /= scale
    lam_scaled = lam[kept] * scale
    # only the coordinates the kept constraints touch enter the QR (Q is zero on the others);
    # LAPACK's pivoted Householder QR, Q applied in factored form, never formed
    rows = np.flatnonzero(B.any(1))
    k = kept.size
    reflectors, pivots, tau, _, info = _lapack.dgeqp3(B[rows], lwork=2 * k + (k + 1) * 64, overwrite_a=1)
    _check_lapack("dgeqp3", info)
    pivots = pivots - 1
    # R is the upper triangle of the factored matrix
    diag = np.abs(reflectors.diagonal()[: min(rows.size, k)])
    rank = int(np.count_nonzero(diag > rank_tol * diag[0]))
    R1 = np.triu(reflectors[:rank, :rank])
    independent = pivots[:rank]
    rotated = _apply_q(reflectors, tau, q[rows], transpose=True)  # Qᵀ q
    if rank < k:
        R2 = reflectors[:rank, rank:k]
        solved = _solve_upper(R1, np.column_stack([rotated[:rank], R2 @ lam_scaled[pivots[rank:]]]))
        mu, lam_transferred = solved[:, 0], lam_scaled[independent] + solved[:, 1]
    else:
        mu, lam_transferred = _solve_upper(R1, rotated[:rank, None])[:, 0], lam_scaled[independent]
    rotated[rank:] = 0.0
    projected = q.copy()
    projected[rows] -= _apply_q(reflectors, tau, rotated, transpose=False)  # Q1 Q1ᵀ q
    dz = projected * inv_sqrt_w
    mu = mu / scale[independent]
    grad_G[kept[independent]] = -np.outer(mu, sol.z) - np.outer(lam_transferred / scale[independent], dz)
    grad_h[kept[independent]] = -mu
    return QPGradient(
        x_tilde=w_diag * dz, G=grad_G, h=grad_h, w_diag=-dz * (sol.z - x_tilde), system_size=rank
    )


# Derivation: the adjoint system Kᵀ [d_z; d_λ] = [ḡ; 0] and the read-off formulas written above
# qp_backward_qr, here solved as one dense (n + m) × (n + m) system with every constraint (OptNet,
# Amos & Kolter 2017). Kᵀ is singular when active rows of G are dependent: its solution is then not
# unique (LU's, or the minimum-norm least-squares one where LU reports the matrix singular to working
# precision), and the choices differ only in directions that break the dependence. It is singular
# too when a constraint is tight with a zero multiplier (a degenerate point, where z* has no
# derivative): while its slack is clearly above rounding LU treats it as inactive, like qr; at
# rounding size the least-squares solution also imposes G_j d_z = 0, which is exact when row j
# depends on active rows (an impact detected twice) and otherwise a compromise, not a one-sided
# derivative.
def qp_backward_kkt(sol: QPSolution, x_tilde, w_diag, G, h, grad_z) -> QPGradient:
    """Gradients through the zone QP by one dense solve of the full KKT system (baseline).

    Args:
        sol: The forward solution of this problem.
        x_tilde: Target positions x̃ [n].
        w_diag: Positive weights w [n].
        G: Constraint matrix [m, n].
        h: Constraint offsets [m].
        grad_z: ∂L/∂z [n].

    Returns:
        The gradients; ``system_size`` is n + m. ``scipy.linalg.solve`` (LU) is used, or
        ``scipy.linalg.lstsq`` (column-pivoted QR, LAPACK ``gelsy``) when the matrix is singular to
        working precision.
    """
    x_tilde, w_diag, G, h, grad_z = _as_backward_inputs(sol, x_tilde, w_diag, G, h, grad_z)
    return kkt_adjoint(sol, x_tilde, w_diag, G, h, grad_z)


def kkt_adjoint(
    sol: QPSolution, x_tilde: np.ndarray, w_diag: np.ndarray, G: np.ndarray, h: np.ndarray, grad_z: np.ndarray
) -> QPGradient:
    """``qp_backward_kkt`` without the input checks (float64 arrays of a solved problem; a SciPy
    sparse ``G`` goes to ``sparse_qp.sparse_kkt_adjoint``)."""
    if sp.issparse(G):
        from clothgrad.response.sparse_qp import sparse_kkt_adjoint  # builds on this module

        return sparse_kkt_adjoint(sol, x_tilde, w_diag, G, h, grad_z)
    n, m = x_tilde.shape[0], G.shape[0]
    lam, z = sol.lam, sol.z
    K = np.zeros((n + m, n + m))
    K[np.arange(n), np.arange(n)] = w_diag
    K[:n, n:] = G.T * lam
    K[n:, :n] = G
    K[np.arange(n, n + m), np.arange(n, n + m)] = G @ z + h
    rhs = np.concatenate([grad_z, np.zeros(m)])
    # LAPACK's LU (gesv); its reciprocal condition number (gecon) decides "singular to working
    # precision", as scipy.linalg.solve does
    norm = np.abs(K).sum(0).max()
    lu, _, solution, info = _lapack.dgesv(K, rhs[:, None])
    rcond = _lapack.dgecon(lu, norm, norm="1")[0] if info == 0 else 0.0
    if rcond > np.finfo(np.float64).eps:
        adjoint = solution[:, 0]
    else:
        adjoint = sla.lstsq(K, rhs, lapack_driver="gelsy", check_finite=False)[0]
    d_z, mu = adjoint[:n], lam * adjoint[n:]
    return QPGradient(
        x_tilde=w_diag * d_z,
        G=-np.outer(mu, z) - np.outer(lam, d_z),
        h=-mu,
        w_diag=-d_z * (z - x_tilde),
        system_size=n + m,
    )


def _apply_q(reflectors: np.ndarray, tau: np.ndarray, vector: np.ndarray, *, transpose: bool) -> np.ndarray:
    """``Q v`` or ``Qᵀ v`` for the Q of a Householder QR factorization (LAPACK ``ormqr``)."""
    result, _, info = _lapack.dormqr(
        "L", "T" if transpose else "N", reflectors[:, : tau.size], tau, vector[:, None], max(64, tau.size), overwrite_c=0
    )
    _check_lapack("dormqr", info)
    return result[:, 0]


def _solve_upper(R: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``R⁻¹ rhs`` for an upper-triangular, non-singular R (LAPACK ``trtrs``)."""
    if R.shape[0] == 0:
        return rhs
    solution, info = _lapack.dtrtrs(R, rhs)
    _check_lapack("dtrtrs", info)
    return solution


def _check_lapack(routine: str, info: int) -> None:
    if info != 0:
        raise RuntimeError(f"LAPACK {routine} failed with info={info}")


ADJOINTS = {"qr": qr_adjoint, "kkt": kkt_adjoint}
"""The two backward modes without input checks, by name (what ``ZoneQP`` and the ablation run)."""


@dataclass(frozen=True)
class RecordedBackward:
    """One zone QP's backward call: its solution, problem data and ``∂L/∂z``, enough to rerun
    either backward mode on the same data (``qp_backward_qr(sol, *problem, grad_z)``).

    Attributes:
        sol: The forward solution.
        problem: ``(x_tilde [n], w_diag [n], G [m, n], h [m])``, float64 numpy arrays.
        grad_z: ∂L/∂z [n], float64.
    """

    sol: QPSolution
    problem: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    grad_z: np.ndarray


_recordings: list[list[RecordedBackward]] = []


@contextmanager
def record_backwards() -> Iterator[list[RecordedBackward]]:
    """Collect every ``ZoneQP`` backward call made inside the ``with`` block (for benchmarks)."""
    recorded: list[RecordedBackward] = []
    _recordings.append(recorded)
    try:
        yield recorded
    finally:
        _recordings[:] = [r for r in _recordings if r is not recorded]


def save_zone_solution(ctx, sol: QPSolution, problem: tuple, mode: str) -> None:
    """Keep a zone QP's solution and problem data for its backward (``zone_gradients``).

    They ride on a saved empty tensor, as the implicit solve's factorization does (see
    ``solver.linear._BlockSolve``): freed with the saved tensors under checkpointing and
    recomputed for backward, where anything kept on ``ctx`` would live as long as the graph.
    """
    carrier = torch.empty(0)
    carrier.qp = (sol, problem)
    ctx.save_for_backward(carrier)
    ctx.mode = mode


def zone_gradients(ctx, grad_z: torch.Tensor) -> QPGradient:
    """The backward of a zone QP saved by ``save_zone_solution`` for ``∂L/∂z`` (recorded in every
    ``record_backwards`` block in progress); the adjoint is derived above ``qp_backward_qr``."""
    (carrier,) = ctx.saved_tensors
    sol, problem = carrier.qp
    grad = grad_z.detach().cpu().numpy()
    for recorded in _recordings:
        recorded.append(RecordedBackward(sol=sol, problem=problem, grad_z=grad.copy()))
    return ADJOINTS[ctx.mode](sol, *problem, grad)


class ZoneQP(torch.autograd.Function):
    """The zone QP as a differentiable map ``(x̃, G, h, w) ↦ z*`` (float64; solved on the CPU).

    ``ZoneQP.apply(x_tilde [n], G [m, n], h [m], w_diag [n], mode, tol)``: float64 tensors
    ``x_tilde``, ``G``, ``h``; ``w_diag`` a float64 tensor (differentiated) or a numpy array (a
    constant); ``mode`` ``"qr"`` or ``"kkt"``; ``tol`` as in ``solve_zone_qp``. ``zone_qp`` is the
    same call with keyword options.
    """

    @staticmethod
    def forward(ctx, x_tilde, G, h, w_diag, mode, tol, max_iterations=None):  # type: ignore[override]
        if mode not in ADJOINTS:
            raise ValueError(f"mode must be one of {sorted(ADJOINTS)}, got {mode!r}")
        for name, value in (("x_tilde", x_tilde), ("G", G), ("h", h)):
            if not isinstance(value, torch.Tensor) or value.dtype != torch.float64:
                found = getattr(value, "dtype", type(value))
                raise TypeError(f"{name} must be a float64 torch tensor, got {found}")
        ctx.w_is_tensor = isinstance(w_diag, torch.Tensor)
        if ctx.w_is_tensor:
            if w_diag.dtype != torch.float64:
                raise TypeError(f"w_diag must be a float64 torch tensor or a numpy array, got {w_diag.dtype}")
            w_diag = w_diag.detach().cpu().numpy()
        problem = (x_tilde.detach().cpu().numpy(), w_diag, G.detach().cpu().numpy(), h.detach().cpu().numpy())
        sol = solve_zone_qp(*problem, tol=tol, max_iterations=max_iterations)
        save_zone_solution(ctx, sol, problem, mode)
        return torch.as_tensor(sol.z, dtype=x_tilde.dtype, device=x_tilde.device)

    # The adjoint is derived in the comment above qp_backward_qr (both modes solve the same system).
    @staticmethod
    @once_differentiable
    def backward(ctx, grad_z):  # type: ignore[override]
        grads = zone_gradients(ctx, grad_z)
        like = dict(dtype=grad_z.dtype, device=grad_z.device)
        return (
            torch.as_tensor(grads.x_tilde, **like),
            torch.as_tensor(grads.G, **like),
            torch.as_tensor(grads.h, **like),
            torch.as_tensor(grads.w_diag, **like) if ctx.w_is_tensor else None,
            None,
            None,
            None,
        )


def zone_qp(
    x_tilde: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    w_diag: np.ndarray | torch.Tensor,
    *,
    mode: BackwardMode = "qr",
    tol: float = 1e-12,
    max_iterations: int | None = None,
) -> torch.Tensor:
    """Solve the zone QP differentiably in ``x_tilde``, ``G``, ``h`` and ``w_diag`` (``ZoneQP``, keywords).

    Args:
        x_tilde: Target positions x̃ [n], float64, m.
        G: Constraint matrix [m, n], float64.
        h: Constraint offsets [m], float64, m.
        w_diag: Positive weights w [n]: a float64 tensor (differentiated, e.g. through the masses) or
            a numpy array (a constant).
        mode: Backward method: ``"qr"`` (the paper's) or ``"kkt"`` (dense baseline).
        tol: Optimality tolerance of the forward active-set method.
        max_iterations: Cap on the forward's active-set iterations (see ``solve_zone_qp``).

    Returns:
        The optimal positions z* [n], float64, on the device of ``x_tilde``.

    Raises:
        TypeError: A tensor input that is not float64.
        ValueError: Unknown mode, or bad shapes/values.
        QPError: See ``solve_zone_qp``.
    """
    return ZoneQP.apply(x_tilde, G, h, w_diag, mode, tol, max_iterations)
