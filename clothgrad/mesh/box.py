"""Axis-aligned boxes: closed triangle meshes for obstacles."""

from __future__ import annotations

import numpy as np

from clothgrad.mesh.trimesh import TriMesh


def box_mesh(lower: tuple[float, float, float], upper: tuple[float, float, float]) -> TriMesh:
    """The surface of the box ``lower ≤ x ≤ upper`` [m]: 8 vertices, 12 triangles, each
    counter-clockwise seen from outside (normals point out).

    Raises:
        ValueError: Unless ``lower < upper`` in every coordinate.
    """
    low, high = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    if low.shape != (3,) or high.shape != (3,) or not np.all(low < high):
        raise ValueError(f"box_mesh: need lower < upper in x, y and z, got {lower} and {upper}")
    corners = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)])  # bit order x, y, z
    vertices = np.where(corners == 1, high, low)
    quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [1, 3, 7, 5], [3, 2, 6, 7], [2, 0, 4, 6]]
    faces = np.array([[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads], dtype=np.int64)
    return TriMesh(vertices=vertices, faces=faces, name=f"box_mesh({lower}, {upper})")
