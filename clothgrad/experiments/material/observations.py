"""The observed trajectory of one fabric: simulated with the true material, or read from OBJ frames."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from clothgrad import Simulator, State, load_scene
from clothgrad.experiments.observed import read_observed_frames
from clothgrad.experiments.material.parametrization import material_of


@dataclass
class Observation:
    """What the estimation sees of one fabric, and the truth it is judged against.

    Attributes:
        fabric: The fabric's name (``clothgrad.materials.FABRICS``).
        dialect: ``"arcsim"`` or ``"diffsim"``: the simulator conventions of the estimation.
        positions: Observed positions [m], [F + 1, V, 3], frame 0 (the start) first; one frame
            every ``frame_steps`` steps of the scene.
        start: The state the estimation simulates from (frame 0; at rest unless the frames
            carry velocities).
        truth: ``{"density" [] kg/m², "stretching" [6, 4] N/m, "bending" [3, 5] N·m}``, the
            fabric as the scene's simulator uses it (``thicken`` 2 included).
        source: ``"simulated"`` or the folder the frames were read from.
    """

    fabric: str
    dialect: str
    positions: torch.Tensor
    start: State
    truth: dict[str, torch.Tensor]
    source: str

    @property
    def frame_count(self) -> int:
        """Observed frames after frame 0."""
        return int(self.positions.shape[0]) - 1


def simulate_observation(fabric: str, dialect: str, frames: int) -> Observation:
    """The ``wind`` scene with the true fabric, ``frames`` frames after the start state (no autograd)."""
    sim = Simulator(load_scene("wind", material=fabric, dialect=dialect))
    start = sim.initial_state()
    with torch.no_grad():
        positions = sim.rollout(frames * sim.scene.frame_steps, state=start)[:: sim.scene.frame_steps]
    return Observation(fabric, dialect, positions, start, material_of(sim.params), "simulated")


def read_observation(fabric: str, dialect: str, frames: int, directory: str | os.PathLike) -> Observation:
    """Frames 0 … ``frames`` from OBJ files (``read_observed_frames``; velocities of frame 0 start it).

    Args:
        fabric: The true fabric (for the metrics).
        dialect: The estimation's dialect.
        frames: Frames after frame 0.
        directory: The folder of frame files, one per frame (``0000_00.obj …`` as the original
            writes them, or ``frame_0000.obj …`` as ``clothgrad simulate`` does).

    Raises:
        ValueError: Naming the file (missing frame, wrong vertex count, NaN, ...).
    """
    sim = Simulator(load_scene("wind", material=fabric, dialect=dialect))
    observed = read_observed_frames(directory, vertex_count=sim.num_vertices, frames=frames + 1, dtype=sim.dtype)
    start = State(x=observed.positions[0].clone(), v=observed.velocities[0].clone(), step=0)
    return Observation(fabric, dialect, observed.positions, start, material_of(sim.params), str(Path(directory)))
