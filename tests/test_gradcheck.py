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
    with pytest.raises(TypeError, match=r"scalar tensor .* got a tensor of shape \[3\]"):
        cg.gradcheck(lambda x: x * 2, {"x": x})
    with pytest.raises(ValueError, match="at least one input"):
        cg.gradcheck(lambda: torch.zeros(()), {})
    with pytest.raises(ValueError, match="scale"):
        cg.gradcheck(lambda x: x.sum(), {"x": x}, scales={"x": 0.0})
    with pytest.raises(ValueError, match="directions"):
        cg.gradcheck(lambda x: x.sum(), {"x": x}, directions=True)


class _NanSquare(torch.autograd.Function):
    """x² with a NaN backward."""

    @staticmethod
    def forward(ctx, x):
        return x * x

    @staticmethod
    def backward(ctx, grad):
        return torch.full_like(grad, float("nan"))


def test_nan_gradient_fails_and_constant_loss_passes():
    x = torch.linspace(0.5, 2.0, 5, dtype=torch.float64)
    assert not cg.gradcheck(lambda x: _NanSquare.apply(x).sum(), {"x": x}).ok
    constant = cg.gradcheck(lambda x: torch.tensor(1.0, dtype=torch.float64), {"x": x})
    assert constant.ok and constant.checks["x"][0].analytic == 0.0


def test_absolute_tolerance_near_an_optimum():
    """Near an optimum the gradient is ~1e-9 and the difference quotient's round-off (~1e-11
    here, from the loss's offset of 1) makes the relative error large: the relative test fails
    spuriously, ``atol`` accepts it, and a wrong gradient still fails."""
    x = torch.full((4,), 1.0 + 1e-9, dtype=torch.float64)

    def loss(x):
        return 1.0 + ((x - 1.0) ** 2).sum()

    strict = cg.gradcheck(loss, {"x": x})
    assert not strict.ok and strict.checks["x"][0].absolute_error < 1e-8
    assert cg.gradcheck(loss, {"x": x}, atol=1e-8).ok
    assert not cg.gradcheck(lambda x: _WrongSquare.apply(x).sum(), {"x": x}, atol=1e-8).ok
    with pytest.raises(ValueError, match="atol"):
        cg.gradcheck(loss, {"x": x}, atol=-1.0)


def test_verbose_prints_the_table(capsys):
    """``verbose=True`` prints the report's table: a header, one row per direction and the
    pass rule; the default prints nothing."""
    x = torch.linspace(0.5, 2.0, 5, dtype=torch.float64)
    cg.gradcheck(lambda x: (x * x).sum(), {"x": x}, directions=2)
    assert capsys.readouterr().out == ""
    report = cg.gradcheck(lambda x: (x * x).sum(), {"x": x}, directions=2, verbose=True)
    out = capsys.readouterr().out
    assert out.strip() == str(report)
    lines = out.strip().splitlines()
    assert "autograd" in lines[0] and "abs. error" in lines[0] and len(lines) == 4 and "pass:" in lines[-1]
