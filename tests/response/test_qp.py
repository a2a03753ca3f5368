"""The impact-zone QP: forward accuracy, degenerate zones, both backward modes, the torch wrapper."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import clothgrad.response.qp as qp_module
from clothgrad.response import (
    QPError,
    QPSolution,
    kkt_residual,
    qp_backward_kkt,
    qp_backward_qr,
    solve_zone_qp,
    zone_qp,
)

BACKWARDS = {"qr": qp_backward_qr, "kkt": qp_backward_kkt}


@pytest.fixture
def nnls_only(monkeypatch):
    """Solve with the exact Lawson–Hanson method alone (as without DAQP, or where DAQP fails)."""
    monkeypatch.setattr(qp_module, "_solve_with_daqp", lambda *args: None)


@pytest.fixture(params=["daqp", "nnls"])
def forward_path(request):
    """Each forward test runs twice: the default path (DAQP first) and the exact NNLS method alone."""
    if request.param == "daqp":
        pytest.importorskip("daqp", reason="daqp is the default forward solver")
    else:
        request.getfixturevalue("nnls_only")
    return request.param


def impact_rows(rng: np.random.Generator, m: int, n: int, window: int | None = None) -> np.ndarray:
    """Rows shaped like impacts: −[w_k n] over 4 distinct vertices, weights (1, −b1, −b2, −b3);
    with a ``window``, 4 of ``window`` consecutive vertices (local contacts, as on a cloth)."""
    G = np.zeros((m, n))
    for j in range(m):
        if window is None:
            vertices = rng.choice(n // 3, size=4, replace=False)
        else:
            vertices = rng.integers(0, n // 3 - window + 1) + rng.choice(window, size=4, replace=False)
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        weights = np.concatenate([[1.0], -rng.dirichlet(np.ones(3))])
        for vertex, weight in zip(vertices, weights):
            G[j, 3 * vertex : 3 * vertex + 3] = -weight * normal
    return G


@dataclasses.dataclass
class Problem:
    """A zone QP with its known solution."""

    x_tilde: np.ndarray
    w_diag: np.ndarray
    G: np.ndarray
    h: np.ndarray
    z: np.ndarray  # known solution
    lam: np.ndarray  # known multipliers

    @property
    def data(self):
        return self.x_tilde, self.w_diag, self.G, self.h

    @property
    def data_xghw(self):
        return self.x_tilde, self.G, self.h, self.w_diag


def known_problem(
    seed: int, n: int, m: int, *, active: int, degenerate: int = 0, impacts: bool = True, window: int | None = None
) -> Problem:
    """A QP built backwards from chosen z*, λ* and slacks, so its solution is known exactly
    (``window``: local impact rows, see ``impact_rows``)."""
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.5, 2.0, n)
    G = impact_rows(rng, m, n, window) if impacts and n >= 12 else rng.normal(size=(m, n))
    z = rng.normal(size=n)
    order = rng.permutation(m)
    lam = np.zeros(m)
    lam[order[:active]] = rng.uniform(0.1, 2.0, active)
    slack = -rng.uniform(0.05, 1.0, m)
    slack[order[: active + degenerate]] = 0.0
    h = slack - G @ z
    return Problem(z + (G.T @ lam) / w, w, G, h, z, lam)


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


SIZES_AND_ACTIVE = [
    (6, 1, 1),
    (6, 4, 4),
    (6, 4, 2),
    (9, 20, 6),
    (12, 5, 3),
    (30, 12, 12),
    (30, 40, 10),
    (60, 40, 40),
    (90, 40, 17),
    (300, 40, 25),
    (300, 1, 0),
    (300, 40, 0),
]


@pytest.mark.parametrize("n, m, active", SIZES_AND_ACTIVE)
@pytest.mark.parametrize("impacts", [True, False])
def test_forward_recovers_known_solution_to_kkt_accuracy(n, m, active, impacts, forward_path):
    """All-inactive, all-active and mixed zones (up to m > 2n): KKT residual ≤ 1e-10, z* and λ* recovered."""
    p = known_problem(n + m + active, n, m, active=active, impacts=impacts)
    sol = solve_zone_qp(*p.data)
    assert sol.kkt_residual <= 1e-10
    assert kkt_residual(*p.data, sol.z, sol.lam).max == sol.kkt_residual
    assert relative_error(sol.z, p.z) <= 1e-9
    assert np.abs(sol.lam - p.lam).max() <= 1e-9 * max(p.lam.max(), 1.0)
    np.testing.assert_array_equal(sol.active, p.lam > 0)
    if active == 0:
        np.testing.assert_array_equal(sol.z, p.x_tilde)
        assert forward_path == "daqp" or sol.iterations == 0


@pytest.mark.parametrize("seed", range(12))
def test_forward_matches_quadprog(seed, forward_path):
    """z and λ agree with quadprog (Goldfarb–Idnani) to 1e-8 on random feasible problems."""
    quadprog = pytest.importorskip("quadprog", reason="quadprog is the independent QP oracle (test extra)")
    rng = np.random.default_rng(100 + seed)
    n = int(rng.choice([6, 12, 30, 90, 300]))
    m = int(rng.integers(1, 41))
    G = impact_rows(rng, m, n) if seed % 2 and n >= 12 else rng.normal(size=(m, n))
    feasible = rng.normal(size=n)
    h = -G @ feasible - rng.uniform(0.0, 1.0, m) * (rng.random(m) < 0.7)
    x_tilde = feasible + rng.normal(size=n)
    w = rng.uniform(0.5, 2.0, n)
    sol = solve_zone_qp(x_tilde, w, G, h)
    z_ref, _, _, _, lam_ref, _ = quadprog.solve_qp(np.diag(w), w * x_tilde, -G.T, h)
    assert sol.kkt_residual <= 1e-10
    assert relative_error(sol.z, z_ref) <= 1e-8
    assert np.abs(sol.lam - lam_ref).max() <= 1e-8 * max(np.abs(lam_ref).max(), 1.0)


def with_extra_rows(p: Problem, G_extra: np.ndarray, h_extra: np.ndarray) -> Problem:
    """The same zone with extra constraints that leave z* unchanged (multipliers padded with 0)."""
    return Problem(
        p.x_tilde, p.w_diag, np.vstack([p.G, G_extra]), np.concatenate([p.h, h_extra]), p.z,
        np.concatenate([p.lam, np.zeros(len(h_extra))]),
    )


def rank_deficient_zones() -> dict[str, Problem]:
    """Zones whose G has dependent rows, each with its known z*."""
    p = known_problem(7, 36, 10, active=6)
    act = np.flatnonzero(p.lam > 0)
    i, j = act[0], act[1]
    loose = -np.abs(p.G[i] @ p.z + p.h[i]) - 0.3  # a larger offset: the same plane, moved back
    return {
        "duplicate rows": with_extra_rows(p, p.G[act[:3]], p.h[act[:3]]),
        "combination of rows": with_extra_rows(
            p, (0.7 * p.G[i] + 1.9 * p.G[j])[None], np.array([0.7 * p.h[i] + 1.9 * p.h[j]])
        ),
        "same primitives, two offsets": with_extra_rows(p, p.G[i][None], np.array([p.h[i] + loose])),
        "same primitives, opposite sides": with_extra_rows(p, -p.G[i][None], -p.h[i][None]),
    }


def vertex_against_obstacles(seed: int) -> tuple[np.ndarray, ...]:
    """One free vertex (n = 3) hit by 8 obstacle impacts: m > n, rank ≤ 3."""
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(8, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals[:, 2] = np.abs(normals[:, 2]) + 0.5  # all push upwards: a feasible cone
    G = -normals
    h = rng.uniform(0.0, 0.01, 8)
    return np.array([0.0, 0.0, -0.02]), np.array([1.0, 1.0, 1.0]), G, h


@pytest.mark.parametrize("case", list(rank_deficient_zones()))
def test_forward_rank_deficient_constraints(case, forward_path):
    """Duplicate, combined, re-detected and opposite rows: z* unchanged, residual ≤ 1e-10, Gᵀλ kept."""
    p = rank_deficient_zones()[case]
    sol = solve_zone_qp(*p.data)
    assert sol.kkt_residual <= 1e-10
    assert relative_error(sol.z, p.z) <= 1e-9
    assert relative_error(p.G.T @ sol.lam, p.G.T @ p.lam) <= 1e-9
    assert np.linalg.matrix_rank(p.G[sol.active]) == sol.active.sum()


def test_forward_vertex_against_many_obstacles(forward_path):
    """A single free vertex with 8 impacts (m > n) matches quadprog and keeps ≤ 3 independent actives."""
    data = vertex_against_obstacles(3)
    sol = solve_zone_qp(*data)
    assert sol.kkt_residual <= 1e-10
    assert sol.active.sum() <= 3
    quadprog = pytest.importorskip("quadprog", reason="quadprog is the independent QP oracle (test extra)")
    x_tilde, w, G, h = data
    z_ref = quadprog.solve_qp(np.diag(w), w * x_tilde, -G.T, h)[0]
    assert relative_error(sol.z, z_ref) <= 1e-8


def test_forward_fixed_vertices_keep_their_targets(forward_path):
    """Coordinates with zero G columns (obstacle vertices folded into h) stay at x̃, and pass ḡ through."""
    p = known_problem(11, 30, 8, active=5)
    fixed = np.arange(12, 21)
    p.G[:, fixed] = 0.0
    p.h[:] = np.where(p.lam > 0, 0.0, -0.5) - p.G @ p.z
    p.x_tilde[:] = p.z + (p.G.T @ p.lam) / p.w_diag
    sol = solve_zone_qp(*p.data)
    assert sol.kkt_residual <= 1e-10
    np.testing.assert_array_equal(sol.z[fixed], p.x_tilde[fixed])
    grad_z = np.random.default_rng(0).normal(size=30)
    for backward in BACKWARDS.values():
        grads = backward(sol, *p.data, grad_z)
        np.testing.assert_allclose(grads.x_tilde[fixed], grad_z[fixed], rtol=1e-12)


def test_forward_degenerate_touching_constraints(forward_path):
    """Constraints tight at z* with λ = 0 are left out of the working set; z* and λ* are recovered."""
    p = known_problem(5, 45, 14, active=5, degenerate=4)
    sol = solve_zone_qp(*p.data)
    touching = (p.lam == 0) & np.isclose(p.G @ p.z + p.h, 0.0, atol=1e-14)
    assert touching.sum() == 4
    assert sol.kkt_residual <= 1e-10
    assert relative_error(sol.z, p.z) <= 1e-9
    assert np.all(sol.lam[touching] == 0.0) and not sol.active[touching].any()


def test_forward_without_constraints_returns_the_target(forward_path):
    """A zone with m = 0 returns z = x̃, and both backward modes return ḡ for x̃."""
    x_tilde, w = np.arange(6.0), np.full(6, 2.0)
    sol = solve_zone_qp(x_tilde, w, np.zeros((0, 6)), np.zeros(0))
    np.testing.assert_array_equal(sol.z, x_tilde)
    grad_z = np.ones(6)
    for backward in BACKWARDS.values():
        grads = backward(sol, x_tilde, w, np.zeros((0, 6)), np.zeros(0), grad_z)
        np.testing.assert_allclose(grads.x_tilde, grad_z, rtol=1e-15)
        assert grads.G.shape == (0, 6) and grads.h.shape == (0,)


def test_infeasible_constraints_raise_qperror(forward_path):
    """g·z ≤ −1 with −g·z ≤ −1, or a zero row with h > 0, raise QPError naming infeasibility and sizes."""
    g = np.array([0.3, -1.0, 0.2, 0.0, 0.5, 0.1])
    with pytest.raises(QPError, match="infeasible: the constraints are inconsistent") as info:
        solve_zone_qp(np.zeros(6), np.ones(6), np.vstack([g, -g]), np.array([1.0, 1.0]))
    assert (info.value.n, info.value.m) == (6, 2)
    with pytest.raises(QPError, match="constraint 1 has a zero row of G"):
        solve_zone_qp(np.zeros(6), np.ones(6), np.vstack([g, np.zeros(6)]), np.array([1.0, 0.5]))


def test_iteration_cap_raises_qperror_with_residual(nnls_only):
    """Hitting the NNLS iteration cap raises QPError carrying n, m, iterations and a residual."""
    p = known_problem(2, 30, 12, active=8)
    with pytest.raises(QPError, match=r"n=30 variables, m=12 constraints.*iteration cap 2") as info:
        solve_zone_qp(*p.data, max_iterations=2)
    assert info.value.iterations == 2 and info.value.residual > 1e-10


def bad_inputs():
    x, w, G, h = np.zeros(6), np.ones(6), np.ones((2, 6)), -np.ones(2)
    nan_G = G.copy()
    nan_G[1, 3] = np.nan
    return {
        "x_tilde contains NaN": (np.full(6, np.nan), w, G, h),
        "G contains NaN": (x, w, nan_G, h),
        "h contains NaN": (x, w, G, np.array([np.inf, 0.0])),
        "w_diag contains NaN": (x, np.full(6, np.nan), G, h),
        "w_diag must be positive": (x, np.array([1, 1, 0, 1, 1, 1.0]), G, h),
        r"w_diag must have shape \[6\]": (x, np.ones(5), G, h),
        r"G must have shape \[m, 6\]": (x, w, np.ones((2, 5)), h),
        r"h must have shape \[2\]": (x, w, G, np.ones(3)),
        r"x_tilde must have shape \[n\]": (np.zeros((2, 3)), w, G, h),
    }


@pytest.mark.parametrize("message", list(bad_inputs()))
def test_invalid_input_raises_valueerror(message):
    """NaN/inf, non-positive weights and wrong shapes raise ValueError naming the problem."""
    with pytest.raises(ValueError, match=message):
        solve_zone_qp(*bad_inputs()[message])


def test_backward_rejects_mismatched_gradient():
    """A ∂L/∂z of the wrong shape or with NaN raises ValueError in both modes."""
    p = known_problem(0, 12, 3, active=2)
    sol = solve_zone_qp(*p.data)
    for backward in BACKWARDS.values():
        with pytest.raises(ValueError, match=r"grad_z must have shape \(12,\)"):
            backward(sol, *p.data, np.ones(11))
        with pytest.raises(ValueError, match="grad_z contains NaN"):
            backward(sol, *p.data, np.full(12, np.nan))


@pytest.mark.parametrize("n, m, active", [s for s in SIZES_AND_ACTIVE if s[2] > 0])
def test_backward_qr_matches_kkt(n, m, active):
    """qr and kkt give the same ∂L/∂x̃, ∂L/∂G, ∂L/∂h, ∂L/∂w to 1e-8 (inactive constraints included)."""
    p = known_problem(3 * n + m, n, m, active=active)
    sol = solve_zone_qp(*p.data)
    grad_z = np.random.default_rng(n).normal(size=n)
    qr = qp_backward_qr(sol, *p.data, grad_z)
    kkt = qp_backward_kkt(sol, *p.data, grad_z)
    assert qr.system_size == active and kkt.system_size == n + m
    for field in ("x_tilde", "G", "h", "w_diag"):
        assert relative_error(getattr(qr, field), getattr(kkt, field)) <= 1e-8, field
    assert np.all(qr.h[~sol.active] == 0.0) and np.all(qr.G[~sol.active] == 0.0)


def central_difference(
    p: Problem,
    a: np.ndarray,
    direction: tuple[np.ndarray | float, ...],
    *,
    dependent: bool = False,
    step: float = 1e-6,
) -> float:
    """Central difference of L = aᵀ z* along (δx̃, δG, δh, δw), checking that the active set is the same
    at ±step. With dependent rows the solver's pick among them is arbitrary: the tight set is compared."""
    solutions, tight = [], []
    for sign in (1.0, -1.0):
        x, G, h, w = (v + sign * step * d for v, d in zip(p.data_xghw, direction))
        solutions.append(solve_zone_qp(x, w, G, h))
        tight.append(np.abs(G @ solutions[-1].z + h) <= 1e-10)
    if dependent:
        assert np.array_equal(tight[0], tight[1]), "tight set changed within ±step"
    else:
        assert np.array_equal(solutions[0].active, solutions[1].active), "active set changed within ±step"
    return (a @ solutions[0].z - a @ solutions[1].z) / (2 * step)


@pytest.mark.parametrize("mode", ["qr", "kkt"])
@pytest.mark.parametrize("n, m, active", [(12, 5, 3), (30, 12, 12), (30, 40, 10), (90, 40, 17)])
def test_backward_matches_central_differences(mode, n, m, active):
    """Both modes match central differences of L = aᵀ z* along random δx̃, δG, δh, δw (rel ≤ 1e-6)."""
    p = known_problem(n * m, n, m, active=active)
    sol = solve_zone_qp(*p.data)
    rng = np.random.default_rng(m)
    a = rng.normal(size=n)
    grads = BACKWARDS[mode](sol, *p.data, a)
    for which in range(4):
        direction = [np.zeros_like(v) for v in p.data_xghw]
        direction[which] = rng.normal(size=direction[which].shape) * (0.1 if which == 3 else 1.0)
        gradient = (grads.x_tilde, grads.G, grads.h, grads.w_diag)
        analytic = sum(float(np.sum(g * d)) for g, d in zip(gradient, direction))
        numeric = central_difference(p, a, tuple(direction))
        assert abs(numeric - analytic) <= 1e-6 * abs(analytic), (which, numeric, analytic)


def split_duplicate_multipliers(p: Problem, sol: QPSolution, copies: np.ndarray) -> QPSolution:
    """The same solution with each duplicated row's λ split 30/70 with its copy (an equally valid λ)."""
    lam = sol.lam.copy()
    duplicates = np.arange(len(p.h) - len(copies), len(p.h))
    total = lam[copies] + lam[duplicates]
    lam[copies], lam[duplicates] = 0.3 * total, 0.7 * total
    return dataclasses.replace(sol, lam=lam, active=lam > 0)


def test_backward_rank_deficient_transfers_multipliers(forward_path):
    """Duplicated active rows with λ split either way: qr keeps k independent rows, and qr and kkt agree
    with each other and with central differences along perturbations that keep the duplicates equal."""
    base = known_problem(21, 36, 10, active=6)
    copies = np.flatnonzero(base.lam > 0)[:3]
    p = with_extra_rows(base, base.G[copies], base.h[copies])
    rng = np.random.default_rng(4)
    a = rng.normal(size=36)
    sol = solve_zone_qp(*p.data)
    split = split_duplicate_multipliers(p, sol, copies)
    assert split.active.sum() == 9
    # a perturbation that moves each duplicate with its original
    dG, dh = rng.normal(size=p.G.shape), rng.normal(size=p.h.shape)
    dG[10:], dh[10:] = dG[copies], dh[copies]
    dx = rng.normal(size=36)
    numeric = central_difference(p, a, (dx, dG, dh, 0.0), dependent=True)
    reference = None
    pair_sums = []
    for solution in (sol, split):
        for mode, backward in BACKWARDS.items():
            grads = backward(solution, *p.data, a)
            if mode == "qr":
                assert grads.system_size == 6
                assert np.count_nonzero(np.any(grads.G != 0.0, axis=1)) == 6
                # one row of each duplicate pair carries the pair's whole (transferred) gradient
                pair_sums.append(np.column_stack([grads.G[copies] + grads.G[10:], grads.h[copies] + grads.h[10:]]))
            analytic = grads.x_tilde @ dx + np.sum(grads.G * dG) + grads.h @ dh
            assert abs(numeric - analytic) <= 1e-6 * abs(analytic), (mode, numeric, analytic)
            if reference is None:
                reference = grads.x_tilde
            assert relative_error(grads.x_tilde, reference) <= 1e-8
    assert relative_error(pair_sums[1], pair_sums[0]) <= 1e-10


def test_backward_rank_deficient_combination_row(forward_path):
    """An active row that is a positive combination of two others: qr and kkt agree along perturbations
    that keep the combination, and both match central differences."""
    p = rank_deficient_zones()["combination of rows"]
    sol = solve_zone_qp(*p.data)
    act = np.flatnonzero(p.lam > 0)
    i, j = act[0], act[1]
    lam = sol.lam.copy()
    lam[-1] = 0.5 * min(lam[i] / 0.7, lam[j] / 1.9)  # move part of λ_i, λ_j onto the combination
    lam[i] -= 0.7 * lam[-1]
    lam[j] -= 1.9 * lam[-1]
    moved = dataclasses.replace(sol, lam=lam, active=lam > 0)
    assert np.allclose(p.G.T @ moved.lam, p.G.T @ sol.lam, rtol=1e-12, atol=1e-14)
    rng = np.random.default_rng(8)
    a = rng.normal(size=len(p.x_tilde))
    dG, dh = rng.normal(size=p.G.shape), rng.normal(size=p.h.shape)
    dG[-1], dh[-1] = 0.7 * dG[i] + 1.9 * dG[j], 0.7 * dh[i] + 1.9 * dh[j]
    dx = rng.normal(size=len(p.x_tilde))
    numeric = central_difference(p, a, (dx, dG, dh, 0.0), dependent=True)
    for solution in (sol, moved):
        for backward in BACKWARDS.values():
            grads = backward(solution, *p.data, a)
            analytic = grads.x_tilde @ dx + np.sum(grads.G * dG) + grads.h @ dh
            assert abs(numeric - analytic) <= 1e-6 * abs(analytic)


def test_backward_qr_degenerate_is_the_inactive_one_sided_derivative(forward_path):
    """At a touching constraint (λ = 0, tight), qr gives the one-sided derivative where it stays inactive."""
    p = known_problem(5, 45, 14, active=5, degenerate=4)
    sol = solve_zone_qp(*p.data)
    touching = np.flatnonzero((p.lam == 0) & (np.abs(p.G @ p.z + p.h) < 1e-12))
    rng = np.random.default_rng(1)
    a = rng.normal(size=45)
    direction = rng.normal(size=45)
    # Jacobian-vector products of the touching constraints' values G_j z*(x̃) from vector-Jacobian ones
    rates = np.array([qp_backward_qr(sol, *p.data, p.G[j]).x_tilde @ direction for j in touching])
    # loosen the touching rows' offsets faster than z* approaches them, so they stay slack
    dh = np.zeros(14)
    dh[touching] = -(np.abs(rates) + 1.0)
    grads = qp_backward_qr(sol, *p.data, a)
    analytic = grads.x_tilde @ direction + grads.h @ dh
    step = 1e-6
    stepped = solve_zone_qp(p.x_tilde + step * direction, p.w_diag, p.G, p.h + step * dh)
    assert not stepped.active[touching].any()
    assert np.all(p.G[touching] @ stepped.z + (p.h + step * dh)[touching] < 0)
    numeric = (a @ stepped.z - a @ sol.z) / step
    assert abs(numeric - analytic) <= 1e-6 * abs(analytic)


@pytest.mark.parametrize("mode", ["qr", "kkt"])
def test_zone_qp_gradcheck(mode):
    """torch.autograd.gradcheck passes for ZoneQP in x̃, G, h and w on a small non-degenerate zone."""
    p = known_problem(9, 12, 5, active=3)
    inputs = tuple(torch.tensor(v, dtype=torch.float64, requires_grad=True) for v in p.data_xghw)
    assert torch.autograd.gradcheck(
        lambda x, G, h, w: zone_qp(x, G, h, w, mode=mode), inputs, eps=1e-6, atol=1e-8, rtol=1e-6
    )


def test_zone_qp_rejects_bad_arguments():
    """zone_qp refuses float32 tensors and unknown modes; a numpy w_diag is a constant."""
    p = known_problem(0, 12, 3, active=2)
    x, G, h = (torch.tensor(v, dtype=torch.float64) for v in (p.x_tilde, p.G, p.h))
    with pytest.raises(TypeError, match="x_tilde must be a float64 torch tensor"):
        zone_qp(x.float(), G, h, p.w_diag)
    with pytest.raises(ValueError, match="mode must be one of"):
        zone_qp(x, G, h, p.w_diag, mode="lu")
    with pytest.raises(TypeError, match="w_diag must be a float64 torch tensor or a numpy array"):
        zone_qp(x, G, h, torch.tensor(p.w_diag, dtype=torch.float32))
    x.requires_grad_(True)
    z = zone_qp(x, G, h, p.w_diag)
    torch.testing.assert_close(z, torch.tensor(p.z), rtol=1e-9, atol=1e-12)
    (grad_x,) = torch.autograd.grad(z.sum(), x)
    expected = qp_backward_qr(solve_zone_qp(*p.data), *p.data, np.ones(12)).x_tilde
    torch.testing.assert_close(grad_x, torch.tensor(expected), rtol=1e-12, atol=0.0)


def test_nested_backward_recordings_each_see_their_calls():
    """``record_backwards`` blocks nest: the outer one sees every backward call, the inner one
    only those inside it; leaving them in order works even while both are empty."""
    from clothgrad.response import record_backwards

    x = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    G = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    h = torch.tensor([0.1], dtype=torch.float64)
    w = np.ones(3)
    with record_backwards() as outer:
        with record_backwards() as inner:
            pass
        with record_backwards() as second:
            zone_qp(x, G, h, w).sum().backward()
        zone_qp(x, G, h, w).sum().backward()
    assert len(inner) == 0 and len(second) == 1 and len(outer) == 2
