"""The sparse zone QP: interior-point forward to KKT accuracy, per-component QR and sparse KKT backward."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from clothgrad.response import QPError, kkt_residual, qp_backward_kkt, qp_backward_qr, solve_zone_qp
from clothgrad.response.constraints import ZoneConstraints
from clothgrad.response import sparse_qp
from clothgrad.response.sparse_qp import solve_sparse_zone_qp, sparse_zone_qp

from test_qp import known_problem, relative_error


@pytest.fixture(scope="module")
def large_zone():
    """A zone of 4,000 local impacts (each among 12 neighbouring vertices, as on a cloth) on 600
    vertices with a known solution (900 active constraints)."""
    return known_problem(21, 1800, 4000, active=900, window=12)


def test_large_zone_is_solved_to_kkt_accuracy(large_zone):
    """Thousands of impacts: the interior-point solve reaches a relative KKT residual <= 1e-10
    and recovers the known solution, multipliers and active set."""
    p = large_zone
    G = sp.csr_matrix(p.G)
    sol = solve_sparse_zone_qp(p.x_tilde, p.w_diag, G, p.h)
    assert sol.kkt_residual <= 1e-10
    assert kkt_residual(p.x_tilde, p.w_diag, G, p.h, sol.z, sol.lam).max <= 1e-10
    assert relative_error(sol.z, p.z) < 1e-10
    assert relative_error(np.where(sol.active, sol.lam, 0.0), p.lam) < 1e-8
    np.testing.assert_array_equal(sol.active, p.lam > 0)


def test_large_zone_qr_backward_equals_kkt_backward(large_zone):
    """On the large zone the per-component QR backward and the sparse KKT backward give the same
    gradients in x̃, G (at its nonzeros), h and w."""
    p = large_zone
    G = sp.csr_matrix(p.G)
    sol = solve_sparse_zone_qp(p.x_tilde, p.w_diag, G, p.h)
    grad_z = np.random.default_rng(3).normal(size=p.x_tilde.shape)
    qr = qp_backward_qr(sol, p.x_tilde, p.w_diag, G, p.h, grad_z)
    kkt = qp_backward_kkt(sol, p.x_tilde, p.w_diag, G, p.h, grad_z)
    assert sp.issparse(qr.G) and (qr.G.indices == G.indices).all()
    for name in ("x_tilde", "h", "w_diag"):
        assert relative_error(getattr(qr, name), getattr(kkt, name)) < 1e-9, name
    assert relative_error(qr.G.data, kkt.G.data) < 1e-9
    assert qr.system_size == 900 and kkt.system_size == 1800 + 4000


def _working_set_rounds(monkeypatch) -> list[int]:
    """Record the row count of each interior-point solve of the sparse path."""
    rows = []
    solve = sparse_qp._interior_point

    def recording(x_tilde, w, G, h, max_iterations, **options):
        rows.append(G.shape[0])
        return solve(x_tilde, w, G, h, max_iterations, **options)

    monkeypatch.setattr(sparse_qp, "_interior_point", recording)
    return rows


@pytest.mark.parametrize("spread", [0.05, 0.3])
def test_large_zone_with_a_guess_gives_the_same_solution_and_gradients(large_zone, monkeypatch, spread):
    """A guess near the solution (the known one, moved by ``spread``) makes the sparse path solve
    growing working sets of rows (several, each smaller than the zone); it returns the same
    solution, active set and QR and KKT gradients as the solve without a guess, with the KKT
    residual <= 1e-10 over all rows and the multipliers of rows never in a working set exactly 0."""
    p = large_zone
    G = sp.csr_matrix(p.G)
    full = solve_sparse_zone_qp(p.x_tilde, p.w_diag, G, p.h)
    guess = p.z + spread * np.random.default_rng(5).normal(size=p.z.shape)
    rounds = _working_set_rounds(monkeypatch)
    sol = solve_sparse_zone_qp(p.x_tilde, p.w_diag, G, p.h, guess=guess)
    assert len(rounds) >= 2 and max(rounds) < G.shape[0]
    assert kkt_residual(p.x_tilde, p.w_diag, G, p.h, sol.z, sol.lam).max <= 1e-10
    assert relative_error(sol.z, full.z) < 1e-10 and relative_error(sol.z, p.z) < 1e-10
    np.testing.assert_array_equal(sol.active, full.active)
    outside = sol.lam == 0
    assert G.shape[0] - max(rounds) == outside.sum() and not np.any(sol.active & outside)
    grad_z = np.random.default_rng(3).normal(size=p.x_tilde.shape)
    for backward in (qp_backward_qr, qp_backward_kkt):
        a, b = backward(sol, p.x_tilde, p.w_diag, G, p.h, grad_z), backward(full, p.x_tilde, p.w_diag, G, p.h, grad_z)
        for name in ("x_tilde", "h", "w_diag"):
            assert relative_error(getattr(a, name), getattr(b, name)) < 1e-9, (backward.__name__, name)
        assert relative_error(a.G.data, b.G.data) < 1e-9
    qr, kkt = (backward(sol, p.x_tilde, p.w_diag, G, p.h, grad_z) for backward in (qp_backward_qr, qp_backward_kkt))
    for name in ("x_tilde", "h", "w_diag"):
        assert relative_error(getattr(qr, name), getattr(kkt, name)) < 1e-9, name


@pytest.mark.parametrize("where", ["far", "unconstrained"])
def test_a_guess_far_from_the_solution_still_gives_the_solution(large_zone, where):
    """A guess far from the solution (all rows violated or none tight) still ends at the known
    solution with the KKT residual <= 1e-10."""
    p = large_zone
    G = sp.csr_matrix(p.G)
    if where == "far":
        guess = p.z + 50.0 * np.random.default_rng(7).normal(size=p.z.shape)
    else:
        guess = p.x_tilde - 1e3 * (G.T @ np.ones(G.shape[0]))
    sol = solve_sparse_zone_qp(p.x_tilde, p.w_diag, G, p.h, guess=guess)
    assert kkt_residual(p.x_tilde, p.w_diag, G, p.h, sol.z, sol.lam).max <= 1e-10
    assert relative_error(sol.z, p.z) < 1e-10
    np.testing.assert_array_equal(sol.active, p.lam > 0)


@pytest.mark.parametrize("guess", [False, True])
def test_a_feasible_target_is_the_solution(guess):
    """When the target x̃ meets every constraint it is the solution, with all multipliers 0, with
    or without a guess (one that violates rows included)."""
    p = known_problem(11, 60, 80, active=0, window=12)
    G = sp.csr_matrix(p.G)
    start = p.x_tilde - (G.T @ np.ones(80)) if guess else None
    assert np.any(G @ start + p.h > 0) if guess else True
    sol = solve_sparse_zone_qp(p.x_tilde, p.w_diag, G, p.h, guess=start)
    np.testing.assert_array_equal(sol.z, p.x_tilde)
    assert not sol.lam.any() and sol.iterations == 0 and sol.kkt_residual == 0.0


@pytest.mark.parametrize("n, m, active", [(30, 40, 10), (60, 40, 40), (90, 150, 30)])
def test_sparse_path_matches_the_dense_path(n, m, active):
    """Forward and both backward modes agree with the dense methods on the same problem."""
    p = known_problem(n + m, n, m, active=active)
    G = sp.csr_matrix(p.G)
    sparse, dense = solve_sparse_zone_qp(p.x_tilde, p.w_diag, G, p.h), solve_zone_qp(*p.data)
    assert relative_error(sparse.z, dense.z) < 1e-10
    grad_z = np.random.default_rng(n).normal(size=n)
    for backward in (qp_backward_qr, qp_backward_kkt):
        a, b = backward(sparse, p.x_tilde, p.w_diag, G, p.h, grad_z), backward(dense, *p.data, grad_z)
        for name in ("x_tilde", "h", "w_diag"):
            assert relative_error(getattr(a, name), getattr(b, name)) < 1e-8, (backward.__name__, name)
        assert relative_error(a.G.toarray()[p.G != 0], b.G[p.G != 0]) < 1e-8


def zone_constraints_of(G: np.ndarray, h: np.ndarray) -> ZoneConstraints:
    rows, cols = np.nonzero(G)
    return ZoneConstraints(
        rows=torch.as_tensor(rows), columns=torch.as_tensor(cols),
        values=torch.tensor(G[rows, cols], dtype=torch.float64, requires_grad=True),
        h=torch.tensor(h, dtype=torch.float64, requires_grad=True), shape=G.shape,
    )


@pytest.mark.parametrize("guess", [False, True])
@pytest.mark.parametrize("mode", ["qr", "kkt"])
def test_sparse_zone_qp_gradcheck(mode, guess):
    """The sparse path's backward (SparseZoneQP, both modes, with and without a guess: a working
    set) matches central differences in x̃, G's nonzeros, h and w (float64, a non-degenerate zone:
    the active set holds under ±1e-6)."""
    p = known_problem(5, 18, 12, active=5)
    constraints = zone_constraints_of(p.G, p.h)
    x = torch.tensor(p.x_tilde, requires_grad=True)
    w = torch.tensor(p.w_diag, requires_grad=True)
    start = torch.tensor(p.z) if guess else None

    def solve(x, values, h, w):
        c = ZoneConstraints(constraints.rows, constraints.columns, values, h, constraints.shape)
        return sparse_zone_qp(x, c, w, mode=mode, guess=start)

    assert torch.autograd.gradcheck(solve, (x, constraints.values, constraints.h, w), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_infeasible_constraints_are_reported_as_infeasible():
    """Two impacts pushing one vertex through each other (no z satisfies both) end in an
    infeasible ``QPError`` (the rigid fallback's case), not an iteration cap."""
    G = sp.csr_matrix(np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    h = np.array([0.1, 0.1])  # z_x >= 0.1 and z_x <= -0.1
    with pytest.raises(QPError, match="infeasible") as failure:
        solve_sparse_zone_qp(np.zeros(3), np.ones(3), G, h)
    assert failure.value.infeasible


def test_iteration_cap_raises_qperror():
    """The interior point is capped: a zone that needs more iterations raises a (non-infeasible)
    ``QPError`` naming the cap."""
    p = known_problem(4, 90, 150, active=30)
    with pytest.raises(QPError, match="iteration cap 3 reached") as failure:
        solve_sparse_zone_qp(p.x_tilde, p.w_diag, sp.csr_matrix(p.G), p.h, max_iterations=3)
    assert not failure.value.infeasible


def _vertex_rows(m: int, vertices: int, seed: int) -> sp.csr_matrix:
    """A zone-like G [m, 3 · vertices]: each row holds all three coordinates of 1–4 distinct
    vertices (some values exactly 0, stored, as a normal with a zero component gives)."""
    rng = np.random.default_rng(seed)
    rows, cols, values = [], [], []
    for j in range(m):
        for v in rng.choice(vertices, size=rng.integers(1, 5), replace=False):
            normal = rng.normal(size=3) * (rng.random(3) > 0.2)
            rows += [j] * 3
            cols += [3 * v, 3 * v + 1, 3 * v + 2]
            values += list(rng.random() * normal)
    return sp.csr_matrix((values, (rows, cols)), shape=(m, 3 * vertices))


@pytest.mark.parametrize("broken", [False, True])
def test_normal_matrix_on_vertex_blocks_is_the_normal_matrix(broken):
    """The interior point's ``W + Gᵀ D G`` built on 3 × 3 vertex blocks (a zone's rows) solves
    like the matrix assembled by SciPy; a G whose rows do not hold whole coordinate triples is
    read column by column, with the same result. Either way its entries reach CHOLMOD in
    CHOLMOD's own (column-major) order."""
    G = _vertex_rows(300, 80, seed=3)
    if broken:  # drop one stored entry: its row no longer holds whole triples
        G = sp.csr_matrix((np.delete(G.data, 4), np.delete(G.indices, 4), np.r_[G.indptr[:1], G.indptr[1:] - (G.indptr[1:] > 4)]),
                          shape=G.shape)
    assert sparse_qp._block_size(G) == (1 if broken else 3)
    rng = np.random.default_rng(4)
    diagonal, weights, rhs = rng.random(G.shape[1]) + 0.5, rng.random(G.shape[0]) + 0.1, rng.normal(size=G.shape[1])
    normal = sparse_qp._NormalMatrix(G, diagonal)
    assert np.array_equal(normal._pattern.order, np.arange(normal._pattern.order.size))
    normal.factorize(weights)
    expected = sp.linalg.spsolve((sp.diags(diagonal) + G.T @ sp.diags(weights) @ G).tocsc(), rhs)
    assert relative_error(normal.solve(rhs), expected) < 1e-12
