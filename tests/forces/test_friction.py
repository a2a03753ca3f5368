"""Coulomb friction: the force law, and a sheet sliding on a plane decelerating at about μ g."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest
import torch

import clothgrad as cg
from clothgrad.forces.friction import friction_forces

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "collision"))
import scenes  # noqa: E402

F64 = torch.float64


def one_pair(velocity, normal_force=2.0, mu=0.5, mass=1.0, dt=0.01):
    """A free vertex sliding over a fixed triangle (vertices 1–3 are obstacle vertices)."""
    velocities = torch.zeros(4, 3, dtype=F64)
    velocities[0] = torch.tensor(velocity, dtype=F64)
    inverse_mass = torch.tensor([1 / mass, 0.0, 0.0, 0.0], dtype=F64)
    weights = torch.tensor([[1.0, -0.2, -0.3, -0.5]], dtype=F64)
    normal = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    return friction_forces(
        velocities, torch.tensor([[0, 1, 2, 3]]), weights, normal, torch.tensor([normal_force], dtype=F64),
        torch.tensor([mu], dtype=F64), inverse_mass, dt,
    )


def test_fast_sliding_feels_the_coulomb_bound_against_the_tangential_velocity():
    """|f| = μ f_n, opposite to the tangential velocity; the normal velocity does not count."""
    force, jac = one_pair([3.0, 4.0, -2.0])
    f = force[0, 0]
    torch.testing.assert_close(f.norm(), torch.tensor(0.5 * 2.0, dtype=F64))
    torch.testing.assert_close(f / f.norm(), -torch.tensor([0.6, 0.8, 0.0], dtype=F64))
    c = 1.0 / 5.0  # μ f_n / |v_t|
    torch.testing.assert_close(jac[0, 0, 0], -c * torch.diag(torch.tensor([1.0, 1.0, 0.0], dtype=F64)))


def test_slow_sliding_is_stopped_not_reversed():
    """Below μ f_n h / m the drag is capped at the one that stops the sliding within the step."""
    force, _ = one_pair([0.01, 0.0, 0.0])
    torch.testing.assert_close(force[0, 0], torch.tensor([-0.01 / 0.01, 0.0, 0.0], dtype=F64))


def test_no_normal_force_no_friction():
    """Without repulsion (f_n = 0) there is no friction."""
    force, jac = one_pair([1.0, 0.0, 0.0], normal_force=0.0)
    assert not force.any() and not jac.any()


@pytest.mark.parametrize(("mu", "low", "high"), [(0.3, 0.3, 0.6), (0.0, 0.97, 1.01)])
def test_sheet_sliding_on_a_plane_decelerates_at_mu_g(mu, low, high):
    """A sheet resting on a plane and pushed at 1 m/s slows to ≈ 1 − μ g t after 0.2 s."""
    scene = scenes.scene(scenes.sheet(4, 0.2, origin=(-0.1, -0.1, 0.0049), velocity=(1.0, 0.0, 0.0)), obstacles=[scenes.plane()])
    scene = dataclasses.replace(scene, obstacle_friction=mu)
    sim = cg.Simulator(scene)
    state = sim.initial_state()
    for _ in range(20):
        state = sim.step(state)
    speed = float(state.v[:, 0].mean())
    print(f"mu={mu}: mean x-velocity after 0.2 s = {speed:.3f} m/s")
    assert low < speed < high, speed


def _basket_thrown(dialect: str, vz: float = 0.0) -> tuple[cg.Simulator, cg.State]:
    """The basket scene's cloth thrown at (2, 0, vz) m/s: it falls 1.7 cm onto the table and
    slides (touchdown in the 6th step for vz = 0)."""
    sim = cg.Simulator(cg.load_scene("basket", dialect=dialect))
    start = sim.initial_state()
    v0 = torch.zeros_like(start.v)
    v0[:, 0], v0[:, 2] = 2.0, vz
    return sim, cg.State(x=start.x, v=v0)


def _sliding_losses(sim: cg.Simulator, state: cg.State, steps: int) -> list[tuple[float, float]]:
    """Per step from the first contact on: (loss of the mean x-velocity [m/s], Coulomb's bound
    μ × the normal impulse per unit mass the step applied, from the change of the mean
    z-velocity less gravity's [m/s])."""
    mu, h, g = sim.scene.obstacle_friction, sim.dt, float(sim.scene.gravity[2])
    rows = []
    with torch.no_grad():
        while len(rows) < steps:
            after = sim.step(state)
            if sim.stats()["proximity_pairs"][-1]:
                normal = float(after.v[:, 2].mean() - state.v[:, 2].mean()) - g * h
                rows.append((float(state.v[:, 0].mean() - after.v[:, 0].mean()), mu * normal))
            state = after
    return rows


def test_fast_touchdown_friction_obeys_coulomb_with_the_step_impulse():
    """arcsim: in the four steps from touchdown the sliding speed drops by at most μ × the
    normal impulse those steps apply, and by at least 90 % of it (it slides, 2 → 1.75 m/s).
    Bounded by the repulsion force at the start of the step (the original rule) the speed
    halved each step instead (2 → 1 → 0.5 → 0.29 m/s against allowed losses of 0.21, 0.013,
    0.019 m/s)."""
    sim, state = _basket_thrown("arcsim")
    rows = _sliding_losses(sim, state, 4)
    print("loss, bound [m/s]:", [(round(a, 4), round(b, 4)) for a, b in rows])
    for loss, bound in rows:
        assert 0.9 * bound <= loss <= bound * (1 + 1e-6), rows
    assert rows[0][1] > 0.15  # the touchdown step's normal impulse: stopping 0.7 m/s of fall


def test_diffsim_dialect_keeps_the_start_of_step_bound():
    """diffsim keeps the original code's rule (μ × the repulsion force at the start of the
    step): at the same touchdown its first contact step halves the sliding speed."""
    sim, state = _basket_thrown("diffsim")
    assert sim.scene.friction_bound == "start"
    (loss, bound), = _sliding_losses(sim, state, 1)
    assert loss == pytest.approx(1.0, abs=1e-3) and loss > 4 * bound
