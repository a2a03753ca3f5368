"""The ``diffsim`` dialect's cached geometry in the simulator, and its gradients.

Gradient tolerance 1e-6 relative, as in ``test_gradients.py`` (central differences at 1e-5
relative step in float64): the cached geometry makes a step depend on the positions of two steps
back, which autograd must follow through ``State.geometry_x``.
"""

from __future__ import annotations

import dataclasses
import zlib

import pytest
import torch

import clothgrad as cg
from clothgrad.scene.loader import dialect_options

from conftest import hanging_sheet

F64 = torch.float64
STEPS = 4


@pytest.fixture(scope="module")
def sim() -> cg.Simulator:
    return cg.Simulator(dataclasses.replace(hanging_sheet(3, wind=(2.0, 5.0, 0.5)), **dialect_options("diffsim")))


def test_cached_geometry_lags_the_positions(sim):
    """After a step without impacts the cache holds that step's start positions; a fresh state
    (``geometry_x=None``) reads its own positions; an explicit cache changes the step."""
    state = sim.initial_state()
    first = sim.step(state)
    assert first.geometry_x is state.x or torch.equal(first.geometry_x, state.x)
    second = sim.step(first)
    torch.testing.assert_close(second.geometry_x, first.x, rtol=0, atol=0)
    fresh = sim.step(dataclasses.replace(first, geometry_x=None))
    assert not torch.equal(fresh.x, second.x)
    arcsim = cg.Simulator(hanging_sheet(3, wind=(2.0, 5.0, 0.5)))
    assert arcsim.step(arcsim.initial_state()).geometry_x is None


def test_checkpointed_rollout_carries_the_cache(sim):
    """Segments of a checkpointed rollout pass the cached geometry on: same positions and
    gradient as one segment."""
    density = sim.params.density.clone().requires_grad_(True)
    results = []
    for every in (None, 3):
        params = dataclasses.replace(sim.params, density=density)
        xs = sim.rollout(7, params=params, checkpoint_every=every)
        (grad,) = torch.autograd.grad(xs[-1, :, 0].sum(), density)
        results.append((xs.detach(), grad))
    torch.testing.assert_close(results[0][0], results[1][0], rtol=0, atol=0)
    torch.testing.assert_close(results[0][1], results[1][1], rtol=1e-12, atol=0)


def loss(sim, inputs: dict[str, torch.Tensor], weights: torch.Tensor) -> torch.Tensor:
    params = dataclasses.replace(sim.params, **{k: v for k, v in inputs.items() if k not in ("x0", "v0")})
    xs = sim.rollout(STEPS, state=cg.State(x=inputs["x0"], v=inputs["v0"]), params=params)
    return (weights * xs).sum()


@pytest.mark.parametrize("name", ["density", "stretching", "bending", "wind_velocity", "x0", "v0"])
def test_diffsim_rollout_gradient_matches_finite_differences(sim, name):
    """Directional derivatives of a 4-step diffsim rollout equal central differences."""
    g = torch.Generator().manual_seed(3)
    state = sim.initial_state()
    inputs = {
        "density": sim.params.density, "stretching": sim.params.stretching, "bending": sim.params.bending,
        "wind_velocity": sim.params.wind_velocity,
        "x0": state.x + 1e-3 * torch.randn(state.x.shape, generator=g, dtype=F64),
        "v0": 0.05 * torch.randn(state.v.shape, generator=g, dtype=F64),
    }
    weights = torch.randn(STEPS + 1, sim.num_vertices, 3, generator=g, dtype=F64)
    value = inputs[name].clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(loss(sim, {**inputs, name: value}, weights), value)
    direction_gen = torch.Generator().manual_seed(zlib.crc32(name.encode()))
    scale = 0.01 if name == "x0" else inputs[name].abs().mean().clamp(min=1e-3)
    direction = scale * torch.randn(value.shape, generator=direction_gen, dtype=F64)
    step = 1e-5
    with torch.no_grad():
        plus = loss(sim, {**inputs, name: inputs[name] + step * direction}, weights)
        minus = loss(sim, {**inputs, name: inputs[name] - step * direction}, weights)
    numeric = (plus - minus) / (2 * step)
    analytic = (grad * direction).sum()
    assert analytic.abs() > 1e-8
    assert abs(analytic - numeric) <= 1e-6 * abs(numeric), (analytic.item(), numeric.item())
