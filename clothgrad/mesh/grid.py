"""Flat rectangular sheets (regular triangle grids)."""

from __future__ import annotations

import math
import operator
from typing import Literal, get_args

import numpy as np

from clothgrad.mesh.trimesh import TriMesh

Diagonal = Literal["alternate", "right", "left"]


def grid_mesh(
    nx: int,
    ny: int,
    *,
    width: float = 1.0,
    height: float = 1.0,
    diagonal: Diagonal = "alternate",
) -> TriMesh:
    """A flat ``width`` × ``height`` sheet of ``nx`` × ``ny`` cells, two triangles per cell.

    The sheet lies in the x–y plane at z = 0 with one corner at the origin:
    x ∈ [0, width], y ∈ [0, height]. Vertices are row-major: vertex ``j * (nx + 1) + i`` sits
    at ``(i * width / nx, j * height / ny, 0)``. Cell ``(i, j)`` (corners a = (i, j),
    b = (i + 1, j), c = (i + 1, j + 1), d = (i, j + 1)) is split along its diagonal a–c
    (``"right"``: triangles abc, acd), b–d (``"left"``: abd, bcd), or alternately in a
    checkerboard, a–c where ``i + j`` is even (``"alternate"``, the least biased pattern).
    Faces are listed cell by cell, row-major, and are counter-clockwise seen from +z.

    Args:
        nx: Number of cells along x (>= 1).
        ny: Number of cells along y (>= 1).
        width: Extent along x [m] (> 0).
        height: Extent along y [m] (> 0).
        diagonal: How cells are split.

    Returns:
        The mesh: ``(nx + 1)(ny + 1)`` vertices, ``2 nx ny`` faces; material coordinates
        ``uv`` = (x, y) [m] and ``face_uv`` = ``faces``; no velocities.

    Raises:
        TypeError: For a cell count that is not an integer.
        ValueError: For a cell count below 1, a non-positive or non-finite size, or an unknown
            ``diagonal``.
    """
    nx, ny = operator.index(nx), operator.index(ny)
    if nx < 1 or ny < 1:
        raise ValueError(f"grid_mesh: nx and ny must be >= 1, got {nx} and {ny}")
    if not (math.isfinite(width) and math.isfinite(height) and width > 0 and height > 0):
        raise ValueError(f"grid_mesh: width and height must be positive, got {width}, {height}")
    if diagonal not in get_args(Diagonal):
        raise ValueError(
            f"grid_mesh: diagonal must be one of {get_args(Diagonal)}, got {diagonal!r}"
        )
    x, y = np.meshgrid(np.linspace(0.0, width, nx + 1), np.linspace(0.0, height, ny + 1))
    uv = np.stack([x.reshape(-1), y.reshape(-1)], axis=1)
    faces = _grid_faces(nx, ny, diagonal)
    return TriMesh(
        vertices=np.concatenate([uv, np.zeros((uv.shape[0], 1))], axis=1),
        faces=faces,
        uv=uv,
        face_uv=faces.copy(),
        name=f"grid_mesh({nx}x{ny}, {diagonal})",
    )


def _grid_faces(nx: int, ny: int, diagonal: Diagonal) -> np.ndarray:
    """Triangles int64 [2 nx ny, 3] of the grid, two per cell, cells row-major."""
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    a = (j * (nx + 1) + i).reshape(-1)
    b, c, d = a + 1, a + nx + 2, a + nx + 1
    if diagonal == "alternate":
        along_ac = ((i + j) % 2 == 0).reshape(-1)
    else:
        along_ac = np.full(a.shape, diagonal == "right")
    first = np.where(along_ac[:, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    second = np.where(along_ac[:, None], np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    return np.stack([first, second], axis=1).reshape(-1, 3).astype(np.int64)
