"""Handle schedules as ARCSim evaluates them: at the end of each step, with a quartic fade-out."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

import clothgrad as cg
from clothgrad.scene.spec import HandleSpec

from conftest import hanging_sheet


def scheduled_sheet(start: float, end: float, fade: float) -> cg.Scene:
    scene = hanging_sheet(2, wind=(0.0, 0.0, 0.0), gravity=(0.0, 0.0, 0.0))
    nodes = scene.handles[0].nodes
    return dataclasses.replace(scene, handles=(HandleSpec(nodes=nodes, start_time=start, end_time=end, fade_time=fade),))


def test_strength_is_one_in_the_window_then_fades_as_a_fourth_power():
    """Weights 0 before ``start``, 1 until ``end``, ``(1 − (t − end)/(fade + 1e-6))⁴`` during the
    fade, 0 after it."""
    model = cg.Simulator(scheduled_sheet(0.05, 0.3, 0.1)).model
    for time, expected in [(0.04, 0.0), (0.05, 1.0), (0.3, 1.0), (0.35, (1 - 0.05 / (0.1 + 1e-6)) ** 4),
                           (0.39, (1 - 0.09 / (0.1 + 1e-6)) ** 4), (0.41, 0.0)]:
        np.testing.assert_allclose(model.handle_weights(time).numpy(), expected, rtol=1e-12)


def test_a_step_sees_the_handle_strength_at_its_end():
    """A handle starting at 0.045 s acts first in the step ending at 0.05 s (the fifth step of
    0.01 s): until then the rollout equals one without the handle, bit for bit."""
    scene = scheduled_sheet(0.045, float("inf"), 0.0)
    with_handle, free = cg.Simulator(scene), cg.Simulator(dataclasses.replace(scene, handles=()))
    state = with_handle.initial_state()
    x = state.x.clone()
    x[int(with_handle.handle_nodes[0]), 0] += 0.01  # 1 cm from its anchor
    start = cg.State(x=x, v=state.v)
    difference = (with_handle.rollout(5, state=start) - free.rollout(5, state=start)).abs().amax((1, 2))
    assert difference[:5].max() == 0 and difference[5] > 1e-5, difference.tolist()
