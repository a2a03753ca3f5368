"""Repulsion against a moving obstacle, and friction on a pair at rest."""

from __future__ import annotations

import dataclasses

import torch

import clothgrad as cg

import scenes


def test_cloth_in_the_repulsion_layer_moves_with_a_rising_plane():
    """A sheet 3 mm above a plane rising at 0.2 m/s: the implicit step includes the plane's
    motion (∂f/∂x of the obstacle vertices times their velocity), so the sheet is carried to the
    edge of the 5 mm layer instead of letting the plane close in (without the term the gap
    shrank to 1.1 mm in 5 steps)."""
    sim = cg.Simulator(scenes.scene(scenes.sheet(4, 0.2, origin=(-0.1, -0.1, 0.003)), obstacles=[scenes.plane()],
                                    gravity=(0.0, 0.0, 0.0)))
    steps = 5
    lift = torch.arange(steps + 1, dtype=torch.float64)[:, None, None] * torch.tensor([0.0, 0.0, 0.2 * sim.dt])
    obstacles = sim.obstacle_trajectory(steps) + lift
    xs = sim.rollout(steps, obstacle_vertices=obstacles)
    gap = xs[:, :, 2].mean(1) - obstacles[:, 0, 2]
    assert gap[-1] > 4e-3, gap.tolist()
    assert sum(sim.stats()["impacts"]) == 0


def test_friction_resists_a_pair_that_starts_at_rest():
    """A sheet resting in a plane's repulsion layer and pushed sideways slides less in its first
    step with friction than without: at zero sliding speed the pair gets the drag that stops it
    (ARCSim's limit of min(μ f_n / |v_t|, 1 / (h Σ w²/m)))."""
    base = scenes.scene(scenes.sheet(4, 0.2, origin=(-0.1, -0.1, 0.002)), obstacles=[scenes.plane()])
    push = torch.zeros(1, 25, 3, dtype=torch.float64)
    push[..., 0] = 2e-3  # N per vertex, well inside μ × weight
    speeds = []
    for mu in (0.0, 0.3):
        sim = cg.Simulator(dataclasses.replace(base, obstacle_friction=mu))
        xs = sim.rollout(1, forces=push)
        speeds.append(float((xs[1, :, 0] - xs[0, :, 0]).mean()) / sim.dt)
    frictionless, with_friction = speeds
    assert frictionless > 0 and with_friction < 0.6 * frictionless, speeds
