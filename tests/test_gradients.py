"""Rollout gradients against central finite differences in float64 (DESIGN §5: ≤ 1e-6 relative).

Directional derivatives along seeded random directions, each scaled to its input's magnitude, so
that one step size suits every input. Tolerance 1e-6: with h = 1e-5 relative, the O(h²)
truncation and the O(ε/h) round-off of the central difference are both ~1e-10 of the derivative,
so 1e-6 leaves room for the kinks of the piecewise-linear material lookups without hiding a
wrong adjoint (a missing term shows up at 1e-2 or worse).
"""

from __future__ import annotations

import dataclasses
import zlib

import pytest
import torch

import clothgrad as cg

from conftest import hanging_sheet

STEPS = 4
REL_STEP = 1e-5
TOLERANCE = 1e-6


@pytest.fixture(scope="module")
def sim() -> cg.Simulator:
    scene = hanging_sheet(3, wind=(1.0, 4.0, 0.5))
    return cg.Simulator(scene, dtype=torch.float64)


@pytest.fixture(scope="module")
def weights(sim) -> torch.Tensor:
    g = torch.Generator().manual_seed(7)
    return torch.randn(STEPS + 1, sim.num_vertices, 3, generator=g, dtype=torch.float64)


def base_inputs(sim) -> dict[str, torch.Tensor]:
    p = sim.default_params()
    p.wind_drag = torch.tensor(1.0, dtype=torch.float64)
    p.damping = torch.tensor(0.002, dtype=torch.float64)
    s = sim.initial_state()
    g = torch.Generator().manual_seed(11)
    inputs = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}
    inputs["x0"] = s.x + 1e-3 * torch.randn(s.x.shape, generator=g, dtype=torch.float64)
    inputs["v0"] = 0.05 * torch.randn(s.v.shape, generator=g, dtype=torch.float64)
    inputs["forces"] = 1e-3 * torch.randn(STEPS, sim.num_vertices, 3, generator=g, dtype=torch.float64)
    targets = torch.stack([sim.handle_targets(k) for k in range(STEPS)])
    inputs["handle_targets"] = targets + 1e-3 * torch.randn(targets.shape, generator=g, dtype=torch.float64)
    return inputs


def loss(sim, weights, inputs, checkpoint_every=None) -> torch.Tensor:
    names = [f.name for f in dataclasses.fields(cg.Params)]
    params = cg.Params(**{n: inputs[n] for n in names})
    state = cg.State(x=inputs["x0"], v=inputs["v0"])
    xs = sim.rollout(
        STEPS, state=state, params=params, forces=inputs["forces"],
        handle_targets=inputs["handle_targets"], checkpoint_every=checkpoint_every,
    )
    return (weights * xs).sum()


POSITIONS = ("x0", "handle_targets")
INPUTS = ["density", "stretching", "bending", "wind_velocity", "gravity", "wind_density", "wind_drag",
          "damping", "x0", "v0", "forces", "handle_targets"]


@pytest.mark.parametrize("name", INPUTS)
def test_directional_derivative_matches_finite_differences(sim, weights, name):
    """Autograd's directional derivative equals the central difference for this input."""
    inputs = base_inputs(sim)
    value = inputs[name].clone().requires_grad_(True)
    grad = torch.autograd.grad(loss(sim, weights, {**inputs, name: value}), value)[0]

    g = torch.Generator().manual_seed(zlib.crc32(name.encode()))
    # Positions are perturbed on the scale of the deformation (1 cm), not of their coordinates.
    scale = torch.tensor(0.01) if name in POSITIONS else inputs[name].abs().mean().clamp(min=1e-3)
    direction = scale * torch.randn(value.shape, generator=g, dtype=torch.float64)
    with torch.no_grad():
        plus = loss(sim, weights, {**inputs, name: inputs[name] + REL_STEP * direction})
        minus = loss(sim, weights, {**inputs, name: inputs[name] - REL_STEP * direction})
    numeric = (plus - minus) / (2 * REL_STEP)
    analytic = (grad * direction).sum()
    assert analytic.abs() > 1e-8, f"{name}: derivative vanishes, the test would prove nothing"
    assert abs(analytic - numeric) <= TOLERANCE * abs(numeric), (name, analytic.item(), numeric.item())


def test_checkpointed_rollout_gives_the_same_gradient(sim, weights):
    """Segment checkpointing reproduces the gradient (to round-off of the summation order)."""
    inputs = base_inputs(sim)
    grads = []
    for every in (None, 1, 3):
        leaves = {k: v.clone().requires_grad_(True) for k, v in inputs.items()}
        total = loss(sim, weights, leaves, checkpoint_every=every)
        grads.append(torch.autograd.grad(total, list(leaves.values())))
    for other in grads[1:]:
        for a, b in zip(grads[0], other):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14 * a.abs().max().item())
