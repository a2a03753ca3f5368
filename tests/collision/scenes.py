"""Small contact scenes for the collision tests (built in code, no files)."""

from __future__ import annotations

import dataclasses

import numpy as np

from clothgrad.mesh import TriMesh, grid_mesh
from clothgrad.scene.motion import motion_from_keys
from clothgrad.scene.spec import ClothSpec, HandleSpec, MagicSpec, ObstacleSpec, Scene, WindSpec

from conftest import gray_interlock

MAGIC = MagicSpec(repulsion_thickness=5e-3, projection_thickness=5e-4, collision_stiffness=1e6)


def plane(size: float = 2.0, z: float = 0.0) -> TriMesh:
    s = size / 2
    vertices = np.array([[-s, -s, z], [s, -s, z], [s, s, z], [-s, s, z]])
    return TriMesh(vertices=vertices, faces=np.array([[0, 1, 2], [0, 2, 3]]), name="plane")


def box(lower, upper) -> TriMesh:
    (x0, y0, z0), (x1, y1, z1) = lower, upper
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=float)
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    faces = np.array([[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads])
    return TriMesh(vertices=v, faces=faces, name="box")


def sheet(cells: int, size: float, *, origin=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0)) -> TriMesh:
    mesh = grid_mesh(cells, cells, width=size, height=size)
    mesh.vertices = mesh.vertices + np.asarray(origin)
    mesh.velocities = np.tile(np.asarray(velocity, dtype=float), (mesh.vertex_count, 1))
    return mesh


def scene(cloth: TriMesh | tuple[TriMesh, ...], obstacles=(), handles=(), dt=0.01, gravity=(0, 0, -9.8)) -> Scene:
    cloths = cloth if isinstance(cloth, tuple) else (cloth,)
    return Scene(
        dt=dt,
        cloths=tuple(ClothSpec(mesh=c, material=gray_interlock()) for c in cloths),
        obstacles=tuple(ObstacleSpec(mesh=o) for o in obstacles),
        handles=tuple(handles),
        gravity=np.array(gravity, dtype=float),
        wind=WindSpec(density=0.0),
        magic=MAGIC,
        name="contact-test",
    )


def fast_throw() -> Scene:
    """An 8×8 sheet thrown at 4 m/s onto a plane from 2 cm above it."""
    return scene(sheet(8, 0.4, origin=(-0.2, -0.2, 0.02), velocity=(0.5, 0.0, -4.0)), obstacles=[plane()])


def touchdown() -> Scene:
    """A 4×4 sheet thrown sideways at 2 m/s onto a plane from 9 mm above it: it enters the
    repulsion layer in the second step and slides (no impacts). It stays on one side of the
    plane's diagonal, where a vertex near the shared edge would also pair with the other
    triangle (a tilted normal)."""
    return scene(sheet(4, 0.2, origin=(0.3, -0.5, 0.009), velocity=(2.0, 0.3, -0.6)), obstacles=[plane()])


def drape_over_edge() -> Scene:
    """A sheet falling across the sharp edge of a box."""
    return scene(sheet(8, 0.4, origin=(-0.3, -0.2, 0.21)), obstacles=[box((-0.5, -0.5, -0.2), (0.0, 0.5, 0.2))])


def fold() -> Scene:
    """A sheet lying on a plane, its left column of vertices lifted and carried over the rest."""
    cells, size = 6, 0.3
    cloth = sheet(cells, size, origin=(0.0, 0.0, 0.002))
    left = np.flatnonzero(np.isclose(cloth.vertices[:, 0], 0.0))
    motion = motion_from_keys(
        [
            {"time": 0.0, "transform": {"translate": [0, 0, 0]}},
            {"time": 0.3, "transform": {"translate": [0.1, 0, 0.06]}},
            {"time": 0.6, "transform": {"translate": [0.24, 0, 0.02]}},
        ],
        where="fold",
    )
    return scene(cloth, obstacles=[plane(z=0.0)], handles=[HandleSpec(nodes=left, motion=motion)])


def stacked_sheets() -> Scene:
    """A 5×5 sheet dropped at 2 m/s onto another, resting one (cloth–cloth impacts in the first
    step, no obstacles); the upper sheet is turned by 0.3 rad so that no edges are parallel."""
    lower = sheet(5, 0.3, origin=(-0.15, -0.15, 0.003))
    upper = sheet(5, 0.24, origin=(-0.12, -0.12, 0.0))
    angle = 0.3
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    upper.vertices = upper.vertices @ rotation.T + np.array([0.0, 0.0, 0.015])
    upper.velocities = np.tile([0.0, 0.0, -2.0], (upper.vertex_count, 1))
    return scene((lower, upper))


def with_dt(s: Scene, dt: float) -> Scene:
    return dataclasses.replace(s, dt=dt)
