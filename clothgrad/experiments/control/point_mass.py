"""The point-mass baseline of Table 3: the cloth treated as one mass pushed to the goal.

A point mass with the cloth's mass starts at rest at the cloth's centre of mass. The control
that brings it to rest at the target at the end of the control window with the least effort
(∫ ‖a‖² dt; obstacles ignored) has the acceleration ``a(t) = 6 e / T² − 12 e t / T³``,
``e`` = target − start, ``T`` the window; the force ``m (a − g)`` (gravity compensated) is held
over each policy interval at its midpoint value (the interval's mean, so the point mass ends at
rest) and split equally over the four corners. No training: one rollout.
"""

from __future__ import annotations

import time

import torch

from clothgrad.experiments.control.task import CORNER_NODES, BasketTask, MethodResult


def point_mass_forces(task: BasketTask) -> torch.Tensor:
    """Corner forces [N], [control_steps / policy_interval_steps, 4, 3], one row per interval."""
    s, dt = task.settings, task.sim.dt
    window = s.control_steps * dt
    start = task.centre_of_mass(task.sim.initial_state().x)
    offset = task.target - start
    intervals = s.control_steps // s.policy_interval_steps
    midpoints = (torch.arange(intervals, dtype=offset.dtype) + 0.5) * s.policy_interval_steps * dt
    acceleration = 6 * offset / window**2 - 12 * offset * midpoints[:, None] / window**3
    total = task.total_mass * (acceleration - task.gravity)
    return (total / len(CORNER_NODES))[:, None, :].expand(intervals, len(CORNER_NODES), 3)


def run_point_mass(task: BasketTask) -> MethodResult:
    """Simulate the cloth under the point-mass forces and measure the error."""
    clock = time.perf_counter()
    forces = point_mass_forces(task)
    interval = task.settings.policy_interval_steps
    with torch.no_grad():
        positions = task.rollout_closed_loop(lambda step, state: forces[step // interval])
    error = task.error(positions)
    return MethodResult(
        error=error,
        samples=0,
        env_steps=0,
        simulated_steps=task.settings.horizon_steps,
        wall_s=time.perf_counter() - clock,
        curve=[[0, error]],
        positions=positions,
        details={"peak_corner_force_n": float(forces.norm(dim=-1).max())},
    )
