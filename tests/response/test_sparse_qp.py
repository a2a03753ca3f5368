"""The sparse zone QP: interior-point forward to KKT accuracy, per-component QR and sparse KKT backward."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from clothgrad.response import QPError, kkt_residual, qp_backward_kkt, qp_backward_qr, solve_zone_qp
from clothgrad.response.constraints import ZoneConstraints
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


@pytest.mark.parametrize("mode", ["qr", "kkt"])
def test_sparse_zone_qp_gradcheck(mode):
    """The sparse path's backward (SparseZoneQP, both modes) matches central differences in x̃,
    G's nonzeros, h and w (float64, a non-degenerate zone: the active set holds under ±1e-6)."""
    p = known_problem(5, 18, 12, active=5)
    constraints = zone_constraints_of(p.G, p.h)
    x = torch.tensor(p.x_tilde, requires_grad=True)
    w = torch.tensor(p.w_diag, requires_grad=True)

    def solve(x, values, h, w):
        c = ZoneConstraints(constraints.rows, constraints.columns, values, h, constraints.shape)
        return sparse_zone_qp(x, c, w, mode=mode)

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
