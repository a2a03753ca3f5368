"""The original scene files run through the simulator (issue 2: wind targets, 100 steps)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import clothgrad as cg

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
WIND_TARGETS = sorted((DATA / "scenes" / "wind_targets").glob("*.json"))


@pytest.mark.skipif(not WIND_TARGETS, reason="shared/data/scenes/wind_targets not present")
@pytest.mark.parametrize("path", WIND_TARGETS, ids=lambda p: p.stem)
def test_wind_target_scene_runs_100_steps_in_diffsim_dialect(path):
    """Each ground-truth wind scene (DiffSim conventions) runs 100 steps and stays a hanging cloth."""
    sim = cg.Simulator(cg.load_scene(path, dialect="diffsim"))
    assert sim.scene.stretching_lookup == "tabulated" and sim.scene.bending_lookup == "signed"
    xs = sim.rollout(100)
    assert torch.isfinite(xs).all()
    corners = sim.handle_nodes
    # handles hold the top corners within a few centimetres of their anchors
    assert (xs[-1, corners] - xs[0, corners]).norm(dim=1).max() < 0.05
    # the wind (+x) blows the cloth downstream, gravity keeps it below the handles
    assert xs[-1, :, 0].mean() > xs[0, :, 0].mean()
    assert (xs[-1, :, 2] <= xs[0, corners, 2].max() + 0.05).all()


def test_builtin_wind_scene_matches_its_diffsim_file_at_the_first_step():
    """The built-in wind scene in diffsim dialect and the shipped gray target give the same step."""
    path = DATA / "scenes" / "wind_targets" / "gray.json"
    if not path.exists():
        pytest.skip("shared data not present")
    scene_file = cg.load_scene(path, dialect="diffsim")
    builtin = cg.load_scene("wind", material="gray-interlock", dialect="diffsim")
    a, b = cg.Simulator(scene_file), cg.Simulator(builtin)
    state = b.initial_state()  # the built-in starts at rest; use the same state for both
    torch.testing.assert_close(a.step(state).x, b.step(state).x, rtol=0, atol=0)
