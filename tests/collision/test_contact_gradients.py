"""Gradients through contact against central finite differences in float64.

Scenes: a sheet thrown onto a plane (cloth–obstacle impacts in the first step, then repulsion
and friction while it slides on the plane) and a sheet dropped onto another (cloth–cloth impacts).
Start positions and velocities are jittered (1 mm, 0.1 m/s) so that no constraint is degenerate:
a perfectly flat sheet landing flat on a plane makes many constraints tight at once with zero
multipliers, where the response has one-sided derivatives only and a central difference averages
them.

Tolerance 1e-4 relative, difference step 1e-4 relative to each input's scale: the errors
measured are 1e-9 to 1e-5. Larger steps change which pairs are in contact (the stacked sheets'
v0 at 1e-3: 2e-2; their x0, perturbed on a 1 cm scale, already at 1e-4: 5e-2, so x0 uses 1e-5),
smaller ones meet the forward solvers' round-off (~1e-12 of the loss); the thrown sheet's
obstacle positions use 3e-6: a friction pair of its second step crosses from sliding to sticking
(its Coulomb drag reaches the drag that stops it) within larger perturbations (measured: 4e-3 at
1e-4, 2e-4 at 1e-5, then 7e-7 at 3e-6 and 2e-6 at 1e-6, converging to autograd's value). The
bending stiffness barely matters in three steps (derivative 7e-6 against 1e-3 for the others), so
its step is 1e-3 (error 6e-5; 4e-4 at 1e-4, round-off). A missing term (e.g. the original code's
cuts, tested below) shows up at 1e-1 or worse.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

import clothgrad as cg

import scenes

STEPS = 3
TOLERANCE = 1e-4
PARAMS = [f.name for f in dataclasses.fields(cg.Params)]


def jittered_start(sim: cg.Simulator) -> cg.State:
    state = sim.initial_state()
    g = torch.Generator().manual_seed(1)
    x = state.x + 1e-3 * torch.randn(state.x.shape, generator=g, dtype=torch.float64)
    v = state.v + 0.1 * torch.randn(state.v.shape, generator=g, dtype=torch.float64)
    return cg.State(x=x, v=v)


def make_loss(sim: cg.Simulator):
    """A loss of the whole rollout's positions; keyword inputs override the start state, Params
    fields, control forces and obstacle positions."""
    g = torch.Generator().manual_seed(2)
    weights = torch.randn(STEPS + 1, sim.num_vertices, 3, generator=g, dtype=torch.float64)
    start = jittered_start(sim)

    def loss(**inputs: torch.Tensor) -> torch.Tensor:
        params = sim.default_params()
        for name in PARAMS:
            if name in inputs:
                setattr(params, name, inputs[name])
        xs = sim.rollout(
            STEPS,
            state=cg.State(x=inputs.get("x0", start.x), v=inputs.get("v0", start.v)),
            params=params,
            forces=inputs.get("forces"),
            obstacle_vertices=inputs.get("obstacle_vertices"),
        )
        return (weights * xs).sum()

    return loss, start


def point(sim: cg.Simulator, start: cg.State) -> dict[str, torch.Tensor]:
    p = sim.default_params()
    g = torch.Generator().manual_seed(3)
    inputs = {name: getattr(p, name) for name in ("density", "stretching", "bending", "gravity")}
    inputs.update(x0=start.x, v0=start.v, forces=1e-3 * torch.randn(STEPS, sim.num_vertices, 3, generator=g, dtype=torch.float64))
    if sim.num_obstacle_vertices:
        inputs["obstacle_vertices"] = sim.obstacle_trajectory(STEPS)
    return inputs


# positions are perturbed on the scale of the motion (1 cm), not of their coordinates
SCALES = {"x0": 0.01, "obstacle_vertices": 0.01, "v0": 1.0, "forces": 1e-3}
STEPS_FD = {"bending": 1e-3, "x0": 1e-5, "obstacle_vertices": 3e-6}


@pytest.fixture(scope="module", params=["throw", "stacked"])
def case(request):
    scene = scenes.fast_throw() if request.param == "throw" else scenes.stacked_sheets()
    sim = cg.Simulator(scene)
    loss, start = make_loss(sim)
    return request.param, sim, loss, start


@pytest.mark.parametrize("name", ["v0", "x0", "density", "stretching", "bending", "gravity", "forces", "obstacle_vertices"])
def test_gradient_through_contact_matches_finite_differences(case, name):
    """Directional derivatives through impacts, repulsion and friction, for every input."""
    kind, sim, loss, start = case
    inputs = point(sim, start)
    if name not in inputs:
        pytest.skip(f"{kind} has no obstacles")
    loss(**inputs)
    stats = sim.stats()
    assert stats["impacts"][0] > 0, "the first step must have impacts"
    if kind == "throw":
        assert sum(stats["proximity_pairs"][1:]) > 0, "the sheet must then touch the plane (repulsion, friction)"
    report = cg.gradcheck(loss, {name: inputs[name]}, scales=SCALES, step=STEPS_FD.get(name, 1e-4), tolerance=TOLERANCE)
    check = report.checks[name][0]
    assert abs(check.analytic) > 1e-8, f"{name}: derivative vanishes, the test would prove nothing"
    assert report.ok, f"{kind}\n{report}"


def test_qr_and_kkt_backward_agree_on_whole_rollouts(case):
    """The paper's QR backward and the dense KKT baseline give one gradient (≤ 1e-8 relative)."""
    kind, sim, _, start = case
    grads = []
    for mode in ("qr", "kkt"):
        other = cg.Simulator(sim.scene, collision_backward=mode)
        loss, _ = make_loss(other)
        v0 = start.v.clone().requires_grad_(True)
        density = other.default_params().density.requires_grad_(True)
        grads.append(torch.autograd.grad(loss(v0=v0, density=density), (v0, density)))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-8 * float(a.abs().max()))


def test_original_cuts_change_the_gradient(case):
    """``contact_gradients="original"`` (impact times constant, repulsion and friction detached)
    gives a measurably different, wrong, gradient: what the full gradient adds is not noise."""
    kind, sim, _, start = case
    original = cg.Simulator(sim.scene, contact_gradients="original")
    loss, _ = make_loss(original)
    report = cg.gradcheck(loss, {"v0": start.v}, scales=SCALES, step=1e-4)
    assert report.max_error("v0") > 1e-2, f"{kind}\n{report}"


def test_long_contact_rich_rollout_has_finite_gradients():
    """100 steps of the crumpled cloth in the pyramid: every gradient entry is finite (and the
    checkpointed segments recomputed in backward do not record their steps twice)."""
    sim = cg.Simulator(cg.load_scene("pyramid", resolution=8))
    state = sim.initial_state()
    v0 = state.v.clone().requires_grad_(True)
    params = sim.default_params()
    params.density.requires_grad_(True)
    xs = sim.rollout(100, state=cg.State(x=state.x, v=v0), params=params, checkpoint_every=10)
    assert sum(sim.stats()["impacts"]) > 0
    xs[-1].abs().mean().backward()
    assert len(sim.stats()["impacts"]) == 100
    assert bool(torch.isfinite(v0.grad).all()) and bool(torch.isfinite(params.density.grad))
    assert float(v0.grad.abs().max()) > 0


def test_checkpointing_through_contact_gives_the_same_gradient(case):
    """Recomputing checkpointed segments in backward re-runs detection and zone QPs: same impacts,
    same gradient (to round-off)."""
    kind, sim, _, start = case
    grads = []
    for every in (None, 1, 2):
        v0 = start.v.clone().requires_grad_(True)
        xs = sim.rollout(STEPS, state=cg.State(x=start.x, v=v0), checkpoint_every=every)
        (grad,) = torch.autograd.grad(xs[-1].abs().mean(), v0)
        grads.append(grad)
    assert sum(sim.stats()["impacts"]) > 0
    for other in grads[1:]:
        torch.testing.assert_close(other, grads[0], rtol=1e-10, atol=1e-12 * float(grads[0].abs().max()))


@pytest.mark.parametrize("name", ["v0", "x0", "density", "gravity", "forces", "obstacle_vertices"])
def test_gradient_through_the_step_impulse_friction_bound(name):
    """A sheet sliding into contact (arcsim: friction bounded by μ × the normal force the step
    applies, read off a frictionless solve): directional derivatives match central differences.
    The bound matters here: with the start-of-step repulsion force as the bound the sheet ends
    at 0.54 m/s instead of 1.74 m/s. Measured errors 1e-8 to 2e-6."""
    sim = cg.Simulator(scenes.touchdown())
    loss, start = make_loss(sim)
    inputs = point(sim, start)
    with torch.no_grad():
        sliding = sim.rollout(STEPS, state=start)
        original = cg.Simulator(dataclasses.replace(sim.scene, friction_bound="start")).rollout(STEPS, state=start)
    assert sum(sim.stats()["proximity_pairs"]) > 0 and sum(sim.stats()["impacts"]) == 0
    speed = lambda xs: float((xs[-1, :, 0] - xs[-2, :, 0]).mean()) / sim.dt  # noqa: E731
    assert speed(sliding) - speed(original) > 0.9
    report = cg.gradcheck(loss, {name: inputs[name]}, scales=SCALES, step=STEPS_FD.get(name, 1e-4), tolerance=TOLERANCE)
    assert abs(report.checks[name][0].analytic) > 1e-8
    assert report.ok, str(report)


@pytest.mark.parametrize("name", ["v0", "x0", "density"])
def test_gradient_through_the_sparse_zone_path_matches_finite_differences(case, name, monkeypatch):
    """With every zone QP on the sparse path (interior point forward, per-component QR backward)
    the gradient through contact still matches central differences, as on the dense path."""
    import clothgrad.response.impact_zones as impact_zones

    monkeypatch.setattr(impact_zones, "DENSE_QP_ENTRIES", 0)
    kind, sim, loss, start = case
    inputs = point(sim, start)
    loss(**inputs)
    assert set(sum(sim.stats()["qp_solvers"], [])) == {"sparse"}
    report = cg.gradcheck(loss, {name: inputs[name]}, scales=SCALES, step=STEPS_FD.get(name, 1e-4), tolerance=TOLERANCE)
    assert abs(report.checks[name][0].analytic) > 1e-8
    assert report.ok, f"{kind}\n{report}"
