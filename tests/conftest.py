"""Shared fixtures: small programmatic scenes (no file I/O) for physics and gradient tests."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clothgrad.materials import load_material
from clothgrad.mesh import grid_mesh
from clothgrad.scene.spec import ClothSpec, HandleSpec, MaterialSpec, Scene, WindSpec

# The test meshes are small: torch's intra-op threads only add overhead, and on a 2-core machine
# they slow everything down by 5× or more as soon as another process is busy.
torch.set_num_threads(1)


def gray_interlock(thicken: float = 2.0) -> MaterialSpec:
    """The gray-interlock fabric in SI units, thickened as in the paper's scenes."""
    raw = load_material("gray-interlock")
    return MaterialSpec(
        density=thicken * raw.density,
        stretching=thicken * np.asarray(raw.stretching),
        bending=thicken * np.asarray(raw.bending),
        name="gray-interlock",
    )


def hanging_sheet(
    cells: int = 3,
    *,
    size: float = 0.3,
    wind=(1.0, 3.0, 0.0),
    handles: bool = True,
    dt: float = 0.01,
    gravity=(0.0, 0.0, -9.8),
    material: MaterialSpec | None = None,
    tilt: float = 0.3,
) -> Scene:
    """A small undeformed square sheet, rotated by ``tilt`` [rad] out of the vertical x–z plane,
    held at its two top corners."""
    mesh = grid_mesh(cells, cells, width=size, height=size)
    u, w = mesh.vertices[:, 0], mesh.vertices[:, 1]
    mesh.vertices = np.stack([u, np.sin(tilt) * (w - size), np.cos(tilt) * w], axis=1)
    top = np.flatnonzero(np.isclose(w, size))
    handle_specs = (HandleSpec(nodes=np.array([top[0], top[-1]])),) if handles else ()
    return Scene(
        dt=dt,
        cloths=(ClothSpec(mesh=mesh, material=material or gray_interlock()),),
        handles=handle_specs,
        gravity=np.array(gravity, dtype=float),
        wind=WindSpec(velocity=np.array(wind, dtype=float)),
        name="hanging-sheet",
    )


@pytest.fixture
def rng() -> torch.Generator:
    """A seeded torch generator (tests are deterministic)."""
    return torch.Generator().manual_seed(1234)
