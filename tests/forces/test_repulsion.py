"""Repulsion forces and blocks against autograd of the penalty energy (closest points held fixed)."""

from __future__ import annotations

import torch

from clothgrad.collision.proximity import edge_edge, point_triangle
from clothgrad.forces.repulsion import ContactPairs, repulsion_forces

F64 = torch.float64
THICKNESS = 5e-3


def _outputs(result):
    return result.force, result.jacobian


def close_pairs():
    """One vertex–face pair 2 mm above a triangle, one edge–edge pair 3 mm apart."""
    positions = torch.tensor(
        [[0.2, 0.2, 0.002], [0, 0, 0], [1, 0, 0], [0, 1, 0],
         [0.3, -0.5, 0.003], [0.3, 0.5, 0.003], [-0.5, 0.1, 0.0], [0.5, 0.1, 0.0]],
        dtype=F64,
    )
    contacts = ContactPairs(
        vertices=torch.tensor([[0, 1, 2, 3], [4, 5, 6, 7]]),
        edge_edge=torch.tensor([False, True]),
        stiffness=torch.tensor([1e3, 2e3], dtype=F64),
    )
    return positions, contacts


def test_repulsion_force_is_minus_the_penalty_gradient():
    """f = −∂E/∂x with E = k v³/(6 δ), v = δ − n·Σ w x, for w and n held at their values."""
    positions, contacts = close_pairs()
    result = repulsion_forces(positions, contacts, THICKNESS)
    force, jac = result.force, result.jacobian
    x = positions[contacts.vertices]
    fixed = [point_triangle(x[:1]), edge_edge(x[1:])]
    for p, cp in enumerate(fixed):
        xp = x[p].clone().requires_grad_(True)

        def energy(xp, cp=cp, p=p):
            d = (cp.normal[0] * (cp.weights[0][:, None] * xp).sum(0)).sum()
            v = torch.clamp(THICKNESS - d, min=0)
            return contacts.stiffness[p] * v**3 / (6 * THICKNESS)

        (grad,) = torch.autograd.grad(energy(xp), xp)
        torch.testing.assert_close(force[p], -grad, rtol=1e-12, atol=1e-15)
        hess = torch.autograd.functional.hessian(energy, x[p]).permute(0, 2, 1, 3)
        torch.testing.assert_close(jac[p], -hess, rtol=1e-12, atol=1e-12)
    assert force.abs().max() > 0


def test_pairs_beyond_the_thickness_feel_nothing():
    """A pair farther apart than δ_r gets zero force and zero blocks."""
    positions, contacts = close_pairs()
    positions = positions.clone()
    positions[0, 2] = 0.01
    result = repulsion_forces(positions, contacts, THICKNESS)
    force, jac = result.force, result.jacobian
    assert not force[0].any() and not jac[0].any()


def test_repulsion_derivative_matches_finite_differences():
    """Directional derivatives of forces and blocks (closest points included) match central
    differences to 1e-6 relative (step 1e-7 m; the blocks are ~1e3 N/m, so round-off is ~1e-9)."""
    positions, contacts = close_pairs()
    g = torch.Generator().manual_seed(0)
    direction = 1e-3 * torch.randn(positions.shape, generator=g, dtype=F64)
    for output in (0, 1):
        weights = torch.randn(_outputs(repulsion_forces(positions, contacts, THICKNESS))[output].shape, generator=g, dtype=F64)
        x = positions.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad((_outputs(repulsion_forces(x, contacts, THICKNESS))[output] * weights).sum(), x)
        step = 1e-4
        value = lambda e: (_outputs(repulsion_forces(positions + e * direction, contacts, THICKNESS))[output] * weights).sum()  # noqa: E731
        numeric = (value(step) - value(-step)) / (2 * step)
        analytic = (grad * direction).sum()
        assert abs(analytic - numeric) <= 1e-6 * abs(numeric), (output, analytic.item(), numeric.item())
