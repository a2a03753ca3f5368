"""PyTorch integration: pickling the simulator, the ``clothgrad.nn.ClothSimulator`` module, and
clear errors for what the simulator's autograd does not support (double backward, torch.func)."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch

import clothgrad as cg
from clothgrad.nn import ClothSimulator

from conftest import hanging_sheet

F64 = torch.float64


def test_simulator_pickles_and_deep_copies_to_the_same_rollout():
    """pickle and deepcopy rebuild the Warp objects: the copies roll out bitwise the same,
    through contact (the basket cloth settling on the table)."""
    sim = cg.Simulator(cg.load_scene("basket"), collision_backward="kkt")
    expected = sim.rollout(3)
    for clone in (pickle.loads(pickle.dumps(sim)), copy.deepcopy(sim)):
        assert clone.options() == sim.options() and clone.collision_backward == "kkt"
        assert torch.equal(clone.rollout(3), expected)


def test_module_parameters_print_and_gradients():
    """The learned Params are nn.Parameters (the others buffers), listed by print(module), and
    a rollout through the module gives them gradients."""
    model = ClothSimulator(hanging_sheet(2), learn=("density", "wind_velocity"))
    assert [name for name, _ in model.named_parameters()] == ["density", "wind_velocity"]
    assert {name for name, _ in model.named_buffers()} == {
        "stretching", "bending", "gravity", "wind_density", "wind_drag", "damping"
    }
    text = str(model)
    assert text.startswith("ClothSimulator(") and "learn=(density[], wind_velocity[3])" in text
    assert "vertices=9" in text and "dtype=torch.float64" in text
    model(3)[-1, :, 0].sum().backward()
    assert model.density.grad is not None and model.wind_velocity.grad.abs().sum() > 0
    assert model.stretching.grad is None
    with pytest.raises(ValueError, match="unknown parameters \\['mass'\\]"):
        ClothSimulator(hanging_sheet(2), learn=("mass",))


def test_module_round_trips_through_torch_save(tmp_path):
    """torch.save/torch.load of the whole module and of its state_dict give the same rollout,
    with the trained parameter values."""
    model = ClothSimulator(hanging_sheet(2))
    with torch.no_grad():
        model.density.mul_(1.5)
    expected = model(4)
    torch.save(model, tmp_path / "model.pt")
    loaded = torch.load(tmp_path / "model.pt", weights_only=False)
    assert torch.equal(loaded(4), expected) and torch.equal(loaded.density, model.density)
    torch.save(model.state_dict(), tmp_path / "state.pt")
    fresh = ClothSimulator(hanging_sheet(2))
    fresh.load_state_dict(torch.load(tmp_path / "state.pt"))
    assert torch.equal(fresh(4), expected)


def test_module_to_dtype_rebuilds_the_simulator_or_refuses_clearly():
    """.to(float32) converts parameters and simulator alike; .half() raises a TypeError naming
    the supported dtypes and leaves the module as it was."""
    model = ClothSimulator(hanging_sheet(2))
    reference = model(2)
    model.to(torch.float32)
    assert model.density.dtype == torch.float32 and model.simulator.dtype == torch.float32
    xs = model(2)
    assert xs.dtype == torch.float32 and torch.allclose(xs.double(), reference, atol=1e-5)
    with pytest.raises(TypeError, match="cannot move to torch.float16.*float32 or torch.float64"):
        model.half()
    assert model.density.dtype == torch.float32 and model.simulator.dtype == torch.float32
    model.double()  # the parameters went through float32: equal to round-off
    assert model(2).dtype == F64 and torch.allclose(model(2), reference, atol=1e-6)


def test_double_backward_is_refused_clearly():
    """create_graph=True (e.g. a gradient penalty or a Hessian) raises a NotImplementedError
    that says double backward is not supported; first-order gradients still work."""
    sim = cg.Simulator(hanging_sheet(2))
    params = sim.params
    params.density.requires_grad_(True)
    loss = sim.rollout(2, params=params)[-1, :, 2].sum()
    with pytest.raises(NotImplementedError, match=r"double backward \(create_graph=True\) is not supported"):
        torch.autograd.grad(loss, params.density, create_graph=True)
    (grad,) = torch.autograd.grad(sim.rollout(2, params=params)[-1, :, 2].sum(), params.density)
    assert torch.isfinite(grad)


@pytest.mark.parametrize("transform", ["grad", "vmap", "jacrev", "jvp", "forward_ad"])
def test_torch_func_transforms_are_refused_clearly(transform):
    """torch.func.grad / vmap / jacrev / jvp and forward-mode dual tensors raise a
    NotImplementedError naming the transform, before any simulation runs."""
    sim = cg.Simulator(hanging_sheet(2))
    density = sim.params.density

    def final_height(d):
        params = sim.params
        params.density = d
        return sim.step(sim.initial_state(), params=params).x[:, 2].sum()

    runs = {
        "grad": lambda: torch.func.grad(final_height)(density),
        "vmap": lambda: torch.vmap(final_height)(density.repeat(2)),
        "jacrev": lambda: torch.func.jacrev(final_height)(density),
        "jvp": lambda: torch.func.jvp(final_height, (density,), (torch.ones_like(density),)),
    }
    if transform == "forward_ad":
        with torch.autograd.forward_ad.dual_level():
            dual = torch.autograd.forward_ad.make_dual(density, torch.ones_like(density))
            with pytest.raises(NotImplementedError, match=r"forward-mode AD \(dual tensors\) is not supported"):
                final_height(dual)
        return
    with pytest.raises(NotImplementedError, match=r"a torch.func transform .* is not supported"):
        runs[transform]()
