"""Observed cloth trajectories: one OBJ file per frame, ``0000_00.obj, 0001_00.obj, …``.

This is how ARCSim and the original differentiable simulator write their output (``NNNN_MM.obj``,
frame ``NNNN`` of cloth ``MM``) and the form real captures can be given in; the frames of
``clothgrad simulate --format obj`` (``frame_0000.obj, frame_0001.obj, …``, one per step) are read
back too: positions in the scene's vertex order, optionally with
velocities (``nv`` lines; a frame without them has velocity zero, as the original writes a cloth
at rest).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from clothgrad.mesh import read_obj

_FRAME_NAMES = {
    "NNNN_00.obj": (re.compile(r"^(\d{4})_00\.obj$"), "{:04d}_00.obj"),
    "frame_NNNN.obj": (re.compile(r"^frame_(\d{4,})\.obj$"), "frame_{:0%dd}.obj"),
}


@dataclass
class ObservedTrajectory:
    """Frames of one observed cloth.

    Attributes:
        positions: Vertex positions [m], [F, V, 3] (frame 0 first).
        velocities: Vertex velocities [m/s], [F, V, 3] (zero for frames without ``nv`` lines).
        files: The frame files, in order.
    """

    positions: torch.Tensor
    velocities: torch.Tensor
    files: list[Path]

    @property
    def frame_count(self) -> int:
        return int(self.positions.shape[0])


def read_observed_frames(
    directory: str | os.PathLike,
    *,
    vertex_count: int,
    frames: int | None = None,
    dtype: torch.dtype = torch.float64,
) -> ObservedTrajectory:
    """Read frames ``0000_00.obj, 0001_00.obj, …`` (or ``frame_0000.obj, …``) from ``directory``.

    Args:
        directory: The folder of frame files.
        vertex_count: Vertices V every frame must have (the scene's cloth).
        frames: Frames to read (0 … frames − 1); default: every frame present, which must be
            numbered from 0 without gaps.
        dtype: Tensor dtype.

    Returns:
        The trajectory.

    Raises:
        ValueError: Naming the file: a missing folder or frame, a wrong vertex count, a
            malformed or non-finite number (``path:line``, from ``read_obj``), or no frames.
    """
    folder = Path(directory)
    if not folder.is_dir():
        raise ValueError(f"observed frames: {folder} is not a folder")
    names = os.listdir(folder)
    found = {kind: [m for name in names if (m := pattern.match(name))] for kind, (pattern, _) in _FRAME_NAMES.items()}
    kinds = [kind for kind, matches in found.items() if matches]
    if len(kinds) > 1:
        raise ValueError(f"observed frames: {folder} mixes frame files named {' and '.join(kinds)}")
    kind = kinds[0] if kinds else "NNNN_00.obj"
    numbers = sorted(int(m.group(1)) for m in found[kind])
    count = frames if frames is not None else len(numbers)
    if count < 1:
        raise ValueError(f"observed frames: no frame files NNNN_00.obj or frame_NNNN.obj in {folder}")
    present = set(numbers)
    template = _FRAME_NAMES[kind][1]
    if kind == "frame_NNNN.obj":  # as many digits as the writer used (at least 4)
        template = template % min(len(m.group(1)) for m in found[kind])
    files = [folder / template.format(k) for k in range(count)]
    for k, path in enumerate(files):
        if k not in present:
            raise ValueError(f"observed frames: missing frame {path} (frames must be numbered 0000, 0001, … without gaps)")
    positions, velocities = [], []
    for path in files:
        mesh = read_obj(path)
        if mesh.vertex_count != vertex_count:
            raise ValueError(f"observed frame {path}: {mesh.vertex_count} vertices, the scene's cloth has {vertex_count}")
        positions.append(mesh.vertices)
        velocities.append(mesh.velocities if mesh.velocities is not None else np.zeros_like(mesh.vertices))
    return ObservedTrajectory(
        positions=torch.as_tensor(np.stack(positions), dtype=dtype),
        velocities=torch.as_tensor(np.stack(velocities), dtype=dtype),
        files=files,
    )


def simulation_error(simulated: torch.Tensor, observed: torch.Tensor, cloth_size: float = 1.0) -> torch.Tensor:
    """Paper eq. 23 per frame: mean vertex distance over the cloth size, ``[F]`` from ``[F, V, 3]``.

    The paper's ``E(X) = 1/(n T L) Σ_t Σ_j ‖X_tj − Y_tj‖`` is the mean of these over frames.
    """
    return (simulated - observed).norm(dim=-1).mean(dim=-1) / cloth_size
