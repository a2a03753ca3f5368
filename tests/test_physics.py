"""Physical invariants of the implicit step: free fall, rest, momentum, equilibrium, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import clothgrad as cg

from conftest import hanging_sheet

F64 = torch.float64


def test_free_fall_follows_the_discrete_backward_euler_law():
    """An undeformed sheet without air falls exactly as v_n = v0 + n h g, x_n = x0 + n h v0 + h² g n(n+1)/2."""
    scene = hanging_sheet(3, wind=(0.0, 0.0, 0.0), handles=False)
    sim = cg.Simulator(scene)
    params = sim.default_params()
    params.wind_density = torch.tensor(0.0, dtype=F64)
    state = sim.initial_state()
    v0 = torch.tensor([0.3, -0.2, 1.0], dtype=F64)
    state.v = v0.expand_as(state.v).clone()
    steps, h, g = 25, scene.dt, params.gravity
    xs = sim.rollout(steps, state=state, params=params)
    n = torch.arange(steps + 1, dtype=F64)[:, None, None]
    expected = state.x + n * h * v0 + h * h * g * n * (n + 1) / 2
    torch.testing.assert_close(xs, expected, rtol=0, atol=1e-13)


def test_rest_state_stays_at_rest():
    """An undeformed, motionless sheet with no gravity, wind or handles does not move."""
    sim = cg.Simulator(hanging_sheet(3, wind=(0.0, 0.0, 0.0), gravity=(0.0, 0.0, 0.0), handles=False))
    xs = sim.rollout(10)
    torch.testing.assert_close(xs, xs[:1].expand_as(xs), rtol=0, atol=1e-15)


def test_momentum_is_conserved_without_external_forces():
    """Internal forces (stretching, bending, damping) conserve linear momentum in a deformed, moving sheet."""
    sim = cg.Simulator(hanging_sheet(4, wind=(0.0, 0.0, 0.0), gravity=(0.0, 0.0, 0.0), handles=False))
    params = sim.default_params()
    params.wind_density = torch.tensor(0.0, dtype=F64)
    params.damping = torch.tensor(0.01, dtype=F64)
    g = torch.Generator().manual_seed(5)
    state = sim.initial_state()
    state.x = state.x * 1.05 + 0.01 * torch.randn(state.x.shape, generator=g, dtype=F64)
    state.v = 0.5 * torch.randn(state.v.shape, generator=g, dtype=F64)
    mass = params.density * sim.model.vertex_area
    momentum0 = (mass[:, None] * state.v).sum(0)
    for _ in range(20):
        state = sim.step(state, params=params)
    momentum = (mass[:, None] * state.v).sum(0)
    torch.testing.assert_close(momentum, momentum0, rtol=0, atol=1e-12 * mass.sum().item())
    assert (state.x - sim.initial_state().x).abs().max() > 1e-2, "the sheet must actually move"


def test_hanging_sheet_converges_to_static_equilibrium():
    """A sheet hanging from two corners comes to rest: velocities vanish and forces balance."""
    sim = cg.Simulator(hanging_sheet(4, wind=(0.0, 0.0, 0.0), dt=0.02, tilt=0.0))
    params = sim.default_params()
    params.damping = torch.tensor(0.01, dtype=F64)
    state = sim.initial_state()
    speeds = []
    for _ in range(400):
        state = sim.step(state, params=params)
        speeds.append(float(state.v.norm(dim=1).max()))
    assert speeds[-1] < 1e-4
    assert max(speeds[-50:]) < 1e-3
    # the corners are held near their anchors, the rest sags below them
    sag = sim.model.handle_anchors[:, 2].min() - state.x[:, 2].min()
    assert sag > 0.01


def test_damping_dissipates_energy():
    """With damping, the total mechanical energy of a swinging sheet decreases."""
    sim = cg.Simulator(hanging_sheet(3, wind=(0.0, 0.0, 0.0), gravity=(0.0, 0.0, 0.0), handles=False))
    g = torch.Generator().manual_seed(2)
    state = sim.initial_state()
    state.x = state.x * 1.1
    state.v = 0.2 * torch.randn(state.v.shape, generator=g, dtype=F64)
    params = sim.default_params()
    params.wind_density = torch.tensor(0.0, dtype=F64)
    params.damping = torch.tensor(0.05, dtype=F64)
    mass = params.density * sim.model.vertex_area

    def kinetic(s):
        return 0.5 * (mass * (s.v**2).sum(1)).sum().item()

    energies = [kinetic(state)]
    for _ in range(30):
        state = sim.step(state, params=params)
        energies.append(kinetic(state))
    assert energies[-1] < 0.5 * energies[0]


def test_rollouts_are_bitwise_deterministic():
    """Two identical rollouts (and their gradients) are bitwise equal on CPU."""
    sim = cg.Simulator(hanging_sheet(3))
    results = []
    for _ in range(2):
        params = sim.default_params()
        params.stretching.requires_grad_(True)
        xs = sim.rollout(5, params=params)
        (grad,) = torch.autograd.grad(xs.square().sum(), params.stretching)
        results.append((xs.detach(), grad))
    assert torch.equal(results[0][0], results[1][0])
    assert torch.equal(results[0][1], results[1][1])


def test_rollouts_with_contacts_do_not_depend_on_earlier_rollouts():
    """The wind scene with self-contact (tango, paper's dialect): a second rollout of the same
    simulator gives the bits of the first and of a fresh simulator's, though the first grew the
    matrix pattern by its contact blocks."""
    scene = cg.load_scene("wind", material="tango-red-jet-set", dialect="diffsim")
    sim = cg.Simulator(scene)
    with torch.no_grad():
        first = sim.rollout(60)
        assert sum(sim.stats()["proximity_pairs"]) > 0
        second = sim.rollout(60)
        fresh = cg.Simulator(scene).rollout(60)
    assert torch.equal(first, second) and torch.equal(first, fresh)


def test_a_recorded_rollout_meeting_the_patterns_of_an_earlier_one_analyses_nothing_again():
    """With gradients (every step keeps its own factor for the adjoint solve): the second of two
    identical rollouts with self-contact reuses the analysed contact patterns and the factors
    the first one's backward released, and gives the same bits and gradients."""
    sim = cg.Simulator(cg.load_scene("wind", material="tango-red-jet-set", dialect="diffsim"))
    results, analysis_seconds = [], []
    for _ in range(2):
        params = sim.default_params()
        params.density.requires_grad_(True)
        xs = sim.rollout(40, params=params)
        (grad,) = torch.autograd.grad(xs[-1].square().sum(), params.density)
        stats = sim.stats()
        results.append((xs.detach(), grad))
        analysis_seconds.append(sum(stats["analysis_seconds"]))
        del xs
    assert sum(stats["proximity_pairs"]) > 0
    assert analysis_seconds[0] > 0 and analysis_seconds[1] == 0
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][1], results[1][1])


@pytest.mark.parametrize("dialect", ["diffsim", "arcsim"])
def test_proximity_pairs_taken_from_the_last_impact_search_give_the_same_bits(dialect, monkeypatch):
    """The wind scene with self-contact: steps whose proximity pairs come out of the previous
    step's impact search (searched again only around the vertices the response moved) give the
    trajectory and gradient of a simulator whose every step runs its own proximity broad phase."""
    from clothgrad.collision.broadphase import BroadPhase

    calls = []
    own = BroadPhase._pairs
    def counted(self, x0, x1, *args, **kwargs):  # records whether this is a full motionless (proximity) search
        calls.append(kwargs["moved"] is None and x0 is x1)
        return own(self, x0, x1, *args, **kwargs)

    monkeypatch.setattr(BroadPhase, "_pairs", counted)
    scene = cg.load_scene("wind", material="tango-red-jet-set", dialect=dialect)
    results = []
    for collected in (True, False):
        sim = cg.Simulator(scene)
        if not collected:
            sim._detector.proximity_thickness = None
        calls.clear()
        params = sim.default_params()
        params.density.requires_grad_(True)
        xs = sim.rollout(40, params=params)
        (grad,) = torch.autograd.grad(xs[-1].square().sum(), params.density)
        results.append((xs.detach(), grad, sum(calls), sum(sim.stats()["proximity_pairs"])))
    (xs, grad, own_searches, pairs), (xs_own, grad_own, every_step, pairs_own) = results
    assert pairs > 0 and pairs == pairs_own
    assert every_step == 40 and own_searches == 1  # the first step's, before any impact search
    assert torch.equal(xs, xs_own) and torch.equal(grad, grad_own)


def test_blow_up_raises_with_the_step_number():
    """A runaway simulation raises SimulationError naming the step, never returns NaN silently."""
    sim = cg.Simulator(hanging_sheet(3), max_speed=50.0)
    forces = torch.zeros(10, sim.num_vertices, 3, dtype=F64)
    forces[3, 0] = 1e6
    with pytest.raises(cg.SimulationError, match="step 3") as info:
        sim.rollout(10, forces=forces)
    assert info.value.step == 3


def test_float32_rollout_tracks_float64():
    """The float32 kernels give the float64 trajectory to single-precision accuracy."""
    scene = hanging_sheet(3)
    xs64 = cg.Simulator(scene, dtype=torch.float64).rollout(5)
    xs32 = cg.Simulator(scene, dtype=torch.float32).rollout(5)
    assert xs32.dtype == torch.float32
    np.testing.assert_allclose(xs32.numpy(), xs64.numpy(), atol=1e-5)
