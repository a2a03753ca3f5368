"""The user-facing gradient check ``clothgrad.gradcheck``: it passes correct gradients, catches
wrong ones, and rejects inputs it cannot check."""

from __future__ import annotations

import pytest
import torch

import clothgrad as cg

from conftest import hanging_sheet


class _WrongSquare(torch.autograd.Function):
    """x² with a backward off by 1 %."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return x * x

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return grad * 2.02 * x


def test_correct_gradient_passes_and_wrong_one_is_caught():
    x = torch.linspace(0.5, 2.0, 5, dtype=torch.float64)
    good = cg.gradcheck(lambda x: (x * x).sum(), {"x": x}, directions=3)
    assert good.ok and good.max_error("x") < 1e-8
    bad = cg.gradcheck(lambda x: _WrongSquare.apply(x).sum(), {"x": x})
    assert not bad.ok and bad.max_error("x") > 5e-3
    assert "above tolerance" in str(bad)


def test_simulator_rollout_gradients_per_input():
    """A short rollout of a hanging sheet: every input's directional derivative checks out."""
    sim = cg.Simulator(hanging_sheet(2))
    state = sim.initial_state()

    def loss(v0, density, gravity):
        params = sim.default_params()
        params.density, params.gravity = density, gravity
        return sim.rollout(3, state=cg.State(x=state.x, v=v0), params=params)[-1, :, 2].sum()

    p = sim.default_params()
    report = cg.gradcheck(loss, {"v0": state.v + 0.1, "density": p.density, "gravity": p.gravity})
    assert report.ok, str(report)
    assert set(report.checks) == {"v0", "density", "gravity"}


def test_rejects_what_it_cannot_check():
    x = torch.ones(3, dtype=torch.float64)
    with pytest.raises(TypeError, match="float64"):
        cg.gradcheck(lambda x: x.sum(), {"x": x.float()})
    with pytest.raises(ValueError, match="NaN"):
        cg.gradcheck(lambda x: x.sum(), {"x": torch.full((2,), float("nan"), dtype=torch.float64)})
    with pytest.raises(TypeError, match="scalar"):
        cg.gradcheck(lambda x: x * 2, {"x": x})
    with pytest.raises(ValueError, match="at least one input"):
        cg.gradcheck(lambda: torch.zeros(()), {})
