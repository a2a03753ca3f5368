"""The ``diffsim`` dialect against the original simulator's own frames, and the fidelity command.

The frames (``tests/data/observed_wind_frames.npz``, frames 0–10 of two fabrics) print 6
significant digits, about 5e-7 m per coordinate: an exact reproduction of the original's model
agrees with them to ~4e-7 m of mean vertex distance, so the bound is 1e-6 m (and 2e-6 m/s for the
velocities, which print with the same relative precision). Each of the dialect's conventions is
necessary: switching one off moves frame 10 by 5e-6 m or more (proximity acts from frame 6 on,
navy's first impact is in frame 5).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import clothgrad as cg
from clothgrad.cli import main
from clothgrad.experiments.observed import read_observed_frames, simulation_error
from clothgrad.mesh import write_obj

FRAMES = Path(__file__).resolve().parents[1] / "data" / "observed_wind_frames.npz"
FABRICS = ("11oz-black-denim", "navy-sparkle-sweat")


def observed(fabric: str) -> tuple[torch.Tensor, torch.Tensor]:
    data = np.load(FRAMES)
    return torch.tensor(data[f"{fabric}/positions"]), torch.tensor(data[f"{fabric}/velocities"])


def simulate_frames(scene: cg.Scene, start: cg.State, frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions and velocities at frames 0 … frames (two steps per frame)."""
    sim = cg.Simulator(scene)
    xs, vs = [start.x], [start.v]
    state = start
    with torch.no_grad():
        for _ in range(frames):
            for _ in range(scene.frame_steps):
                state = sim.step(state)
            xs.append(state.x)
            vs.append(state.v)
    return torch.stack(xs), torch.stack(vs)


@pytest.mark.parametrize("fabric", FABRICS)
def test_diffsim_dialect_reproduces_the_original_frames(fabric):
    """Frames 1, 5 and 10 of the original's wind trajectory to its print precision (≤ 1e-6 m),
    with proximity pairs acting from frame 6 on; the velocities too until the first impact
    (navy's, in frame 5, is resolved to the original's QP tolerance only)."""
    positions, velocities = observed(fabric)
    scene = cg.load_scene("wind", material=fabric, dialect="diffsim")
    xs, vs = simulate_frames(scene, cg.State(x=positions[0], v=velocities[0]), 10)
    distance = (xs - positions).norm(dim=-1).mean(-1)
    speed_error = (vs - velocities).norm(dim=-1).mean(-1)
    assert distance[[1, 5, 10]].max() <= 1e-6, distance.tolist()
    assert speed_error[1:5].max() <= 2e-6, speed_error.tolist()


@pytest.mark.parametrize("convention", [
    {"cached_geometry": False},
    {"bending_lookup": "folded"},
    {"proximity_selection": "all", "project_outside": False},
    {"stretching_lookup": "direct"},
])
def test_each_diffsim_convention_is_needed(convention):
    """Switching off one convention of the dialect loses the match (frame 10 ≥ 5e-6 m off)."""
    positions, velocities = observed("11oz-black-denim")
    scene = dataclasses.replace(cg.load_scene("wind", material="11oz-black-denim", dialect="diffsim"), **convention)
    xs, _ = simulate_frames(scene, cg.State(x=positions[0], v=velocities[0]), 10)
    assert (xs[10] - positions[10]).norm(dim=-1).mean() >= 5e-6


def test_the_original_started_from_rest_as_the_builtin_scene_does():
    """The original's frame 0 has no velocities (it writes none for a cloth at rest), and the
    built-in wind scene starts at rest too (``demo_wind.obj``'s ``nv`` lines are not its start)."""
    positions, velocities = observed("navy-sparkle-sweat")
    assert velocities[0].abs().max() == 0 and velocities[1].abs().max() > 0.1
    start = cg.Simulator(cg.load_scene("wind", material="navy-sparkle-sweat", dialect="diffsim")).initial_state()
    assert start.v.abs().max() == 0
    torch.testing.assert_close(start.x, positions[0], rtol=0, atol=1e-12)


def write_frames(folder: Path, positions: torch.Tensor, mesh: cg.mesh.TriMesh) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for k, x in enumerate(positions.numpy()):
        write_obj(folder / f"{k:04d}_00.obj", dataclasses.replace(mesh, vertices=x, velocities=None))


def test_fidelity_command_on_the_original_frames(tmp_path):
    """``clothgrad experiment fidelity`` prints and saves per-frame errors, E(X) and frame 1's
    distances; on the original's frames every error is at the print precision."""
    positions, _ = observed("11oz-black-denim")
    sim = cg.Simulator(cg.load_scene("wind", material="11oz-black-denim", dialect="diffsim"))
    write_frames(tmp_path / "frames", positions[:4], sim.model.mesh)
    out = tmp_path / "fidelity.json"
    code = main(["experiment", "fidelity", "--scene", "wind", "--material", "11oz-black-denim",
                 "--observed-frames", str(tmp_path / "frames"), "--json", str(out)])
    assert code == 0
    result = json.loads(out.read_text())
    assert result["frames"] == 4 and len(result["frame_error"]) == 4 and result["frame_error"][0] == 0
    assert result["dialect"] == "diffsim" and result["cloth_size"] == pytest.approx(1.0)
    assert result["first_frame"]["mean_distance"] <= 1e-6 < result["first_frame"]["max_distance"] + 1e-6
    assert result["simulation_error"] == pytest.approx(np.mean(result["frame_error"][1:]))
    assert result["simulation_error"] <= 1e-6 and result["impact_frames"] == []
    assert out.with_suffix(".png").stat().st_size > 0


def test_fidelity_of_another_dialect_is_measured_not_assumed(tmp_path):
    """The same frames in the ``arcsim`` dialect are far off (the measurement can fail)."""
    from clothgrad.experiments.fidelity import run_fidelity

    positions, _ = observed("11oz-black-denim")
    sim = cg.Simulator(cg.load_scene("wind", material="11oz-black-denim"))
    write_frames(tmp_path / "frames", positions[:3], sim.model.mesh)
    result = run_fidelity("wind", tmp_path / "frames", dialect="arcsim", progress=False,
                          scene_options={"material": "11oz-black-denim"})
    assert result["first_frame"]["mean_distance"] > 1e-5


def test_observed_frames_round_trip_and_errors(tmp_path):
    """The reader returns the written frames; a gap, a wrong vertex count, a NaN or a missing
    folder is an error naming the file."""
    positions, _ = observed("navy-sparkle-sweat")
    sim = cg.Simulator(cg.load_scene("wind"))
    mesh = sim.model.mesh
    write_frames(tmp_path / "ok", positions[:3], mesh)
    trajectory = read_observed_frames(tmp_path / "ok", vertex_count=289)
    torch.testing.assert_close(trajectory.positions, positions[:3], rtol=0, atol=1e-15)
    assert trajectory.velocities.abs().max() == 0 and trajectory.frame_count == 3

    write_frames(tmp_path / "gap", positions[:3], mesh)
    (tmp_path / "gap" / "0001_00.obj").unlink()
    with pytest.raises(ValueError, match="missing frame .*0001_00.obj"):
        read_observed_frames(tmp_path / "gap", vertex_count=289)
    with pytest.raises(ValueError, match="0000_00.obj: 289 vertices, the scene's cloth has 100"):
        read_observed_frames(tmp_path / "ok", vertex_count=100)
    with pytest.raises(ValueError, match="missing frame .*0003_00.obj"):
        read_observed_frames(tmp_path / "ok", vertex_count=289, frames=4)
    bad = tmp_path / "ok" / "0002_00.obj"
    bad.write_text(bad.read_text().replace("\nv ", "\nv nan ", 1))
    with pytest.raises(ValueError, match="0002_00.obj:"):
        read_observed_frames(tmp_path / "ok", vertex_count=289)
    with pytest.raises(ValueError, match="is not a folder"):
        read_observed_frames(tmp_path / "nowhere", vertex_count=289)


def test_simulation_error_is_the_mean_distance_over_the_cloth_size():
    """E per frame = mean_j ‖X_j − Y_j‖ / L, by hand."""
    simulated = torch.zeros(2, 2, 3, dtype=torch.float64)
    observed_x = torch.tensor([[[0, 0, 0], [0, 0, 0]], [[3, 4, 0], [0, 0, 1]]], dtype=torch.float64)
    torch.testing.assert_close(simulation_error(simulated, observed_x, 2.0), torch.tensor([0.0, 1.5], dtype=torch.float64))
