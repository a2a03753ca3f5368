"""The built-in scenes: the paper's three experiments and a small demo, from the package data.

Each scene is a function with keyword options that returns a :class:`Scene`; every one also
takes ``dialect`` (``"arcsim"``, default, or ``"diffsim"``: docs/dialects.md) and the overrides of
:func:`clothgrad.scene.loader.apply_overrides` (``dt``, ``frame_steps``, ``gravity``,
``wind_velocity``). ``material`` is a built-in material name or a material file.

All of them use the paper scenes' constants: ``thicken`` 2, repulsion thickness 5 mm,
impact thickness 0.5 mm, collision stiffness 1e6, handle stiffness 1e3 N/m, friction 0.6 / 0.3,
gravity (0, 0, −9.8) m/s².
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from clothgrad.materials.library import load_material
from clothgrad.mesh import box_mesh, grid_mesh, read_mesh, validate_mesh
from clothgrad.mesh.trimesh import TriMesh
from clothgrad.scene.loader import (
    DATA_DIR,
    apply_overrides,
    build_material,
    dialect_options,
    transform_mesh,
)
from clothgrad.scene.motion import as_vector, parse_transform
from clothgrad.scene.spec import (
    ClothSpec,
    Dialect,
    HandleSpec,
    MagicSpec,
    MaterialSpec,
    ObstacleSpec,
    Scene,
    Transform,
    WindSpec,
)

PYRAMID_RESOLUTIONS = (8, 16, 32, 64)
"""Cloth resolutions of the ablation's crumpled states (``demo_collision{r}x{r}.obj``)."""

_PAPER_MAGIC = MagicSpec(
    repulsion_thickness=5e-3,
    projection_thickness=5e-4,
    collision_stiffness=1e6,
    handle_stiffness=1e3,
)
_GRAVITY = (0.0, 0.0, -9.8)


def wind(
    *, material: str = "gray-interlock", dialect: Dialect = "arcsim", **overrides: Any
) -> Scene:
    """Material estimation (paper §4.2): the ground-truth scene ``wind_targets/<fabric>.json``.

    ``demo_wind.obj`` (16 × 16 cells, 289 nodes, 1 m × 1 m, hanging in the x–z plane) with its
    top corners (nodes 2, 3) held by handles, wind (5, 0, 0) m/s (density 1, drag 0), dt 0.02 s
    (frame time 0.04 s, 2 steps), 2 s. The mesh's small ``nv`` velocities (~1e-3 m/s) are
    replaced by zero: the original targets start at rest. The material is the
    fabric's true SI values × thicken 2 in both dialects (the target files cancel DiffSim's
    load scaling with ``stretching_mult`` 1e-3 and ``bending_mult`` 1e4).

    Args:
        material: The fabric (any of ``clothgrad.materials.FABRICS``, or another material).
        dialect: ``"arcsim"`` or ``"diffsim"`` (lookups and wind Jacobian only).
        **overrides: ``dt``, ``frame_steps``, ``gravity``, ``wind_velocity``.
    """
    mesh = _data_mesh("demo_wind.obj")
    mesh = replace(mesh, velocities=np.zeros_like(mesh.vertices))
    scene = Scene(
        dt=0.04 / 2,
        cloths=(ClothSpec(mesh=mesh, material=_true_material(material)),),
        frame_time=0.04,
        frame_steps=2,
        end_time=2.0,
        handles=(HandleSpec(nodes=np.array([2, 3], dtype=np.int64)),),
        gravity=np.array(_GRAVITY),
        wind=WindSpec(velocity=np.array([5.0, 0.0, 0.0]), density=1.0, drag=0.0),
        magic=_PAPER_MAGIC,
        disable=frozenset({"remeshing"}),
        name="wind",
        **dialect_options(dialect),
    )
    return apply_overrides(scene, overrides, also_allowed=("material", "dialect"))


def pyramid(
    *,
    resolution: int = 16,
    material: str = "gray-interlock",
    dialect: Dialect = "arcsim",
    **overrides: Any,
) -> Scene:
    """The ablation (paper §4.1, ``demo_collision.json``): crumpled cloth in a pyramid.

    ``demo_collision{r}x{r}.obj`` (with its velocities) inside the upside-down square pyramid
    ``contain.obj`` translated by (−0.5, −1, −0.55) m; dt 0.02 s; no wind. The material is the
    fabric × thicken 2 with no multipliers: SI in ``arcsim``; in ``diffsim`` the original's load
    scaling stays in (stretching ×1e3, bending ×1e-4; docs/dialects.md), as the ablation ran.

    Args:
        resolution: Cells per side, one of 8, 16, 32, 64 (81 / 289 / 1089 / 4225 nodes).
        material: The material (default gray-interlock, the paper's).
        dialect: ``"arcsim"`` or ``"diffsim"``.
        **overrides: ``dt``, ``frame_steps``, ``gravity``, ``wind_velocity``.

    Raises:
        ValueError: For another resolution.
    """
    if resolution not in PYRAMID_RESOLUTIONS:
        raise ValueError(
            f"pyramid: resolution must be one of {PYRAMID_RESOLUTIONS}, got {resolution!r}"
        )
    cloth = _data_mesh(f"demo_collision{resolution}x{resolution}.obj")
    container = transform_mesh(
        _data_mesh("contain.obj", require_manifold=False),
        Transform(translate=np.array([-0.5, -1.0, -0.55])),
    )
    scene = Scene(
        dt=0.04 / 2,
        cloths=(ClothSpec(
            mesh=cloth,
            material=build_material(load_material(material), dialect=dialect, thicken=2.0),
        ),),
        frame_time=0.04,
        frame_steps=2,
        end_time=1.0,
        obstacles=(ObstacleSpec(mesh=container),),
        gravity=np.array(_GRAVITY),
        magic=_PAPER_MAGIC,
        disable=frozenset({"remeshing"}),
        name=f"pyramid{resolution}",
        **dialect_options(dialect),
    )
    return apply_overrides(scene, overrides, also_allowed=("resolution", "material", "dialect"))


def basket(
    *,
    material: str = "gray-interlock",
    dialect: Dialect = "arcsim",
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    **overrides: Any,
) -> Scene:
    """Motion control (paper §4.3, ``demo_throw.json``): throw a cloth into a basket.

    ``big_flag.obj`` (8 × 8 cells, 81 nodes) scaled to 0.7 m × 0.7 m, rotated 180° about y and
    translated to (−3, 0, 2) m; obstacles ``bucket.obj`` (the basket, bottom centre
    (0, 0, −0.7) m), ``bucketobs.obj`` (the vertical plane between) and ``table.obj``; dt
    0.01 s (0.04 / 4), 7 s, no wind (density 0). The material is the fabric's true SI values ×
    thicken 2 in both dialects.

    The cloth starts at rest 1.7 cm above the table, settles onto it and lies still: the scene
    is the start of the control problem (forces on the cloth's corners throw it), not a motion
    by itself. ``velocity`` gives the whole cloth an initial velocity instead (e.g. (2, 0, 0)
    m/s: it lands on the table sliding and slows at μ g, μ = 0.3).

    The shipped ``demo_throw.json`` lacks the table (and ends at 5 s): the paper says the cloth
    starts on a table, and ``table.obj``'s top lies 1.7 cm below the cloth, so it is added here.

    Args:
        material: The material (default gray-interlock, the paper's).
        dialect: ``"arcsim"`` or ``"diffsim"``.
        velocity: Initial velocity of every cloth node [m/s] (default at rest, the paper's).
        **overrides: ``dt``, ``frame_steps``, ``gravity``, ``wind_velocity``.
    """
    placement = parse_transform(
        {"scale": 0.7, "rotate": [180, 0, 1, 0], "translate": [-3, 0, 2]}, where="basket"
    )
    cloth = transform_mesh(_data_mesh("big_flag.obj"), placement)
    start = as_vector(velocity, where="basket: velocity")
    cloth = replace(cloth, velocities=np.tile(start, (cloth.vertex_count, 1)))
    scene = Scene(
        dt=0.04 / 4,
        cloths=(ClothSpec(mesh=cloth, material=_true_material(material)),),
        frame_time=0.04,
        frame_steps=4,
        end_time=7.0,
        obstacles=tuple(
            ObstacleSpec(mesh=_data_mesh(name, require_manifold=False))
            for name in ("bucket.obj", "bucketobs.obj", "table.obj")
        ),
        gravity=np.array(_GRAVITY),
        wind=WindSpec(density=0.0),
        magic=_PAPER_MAGIC,
        disable=frozenset({"remeshing"}),
        name="basket",
        **dialect_options(dialect),
    )
    return apply_overrides(scene, overrides, also_allowed=("material", "dialect"))


def drop(
    *, material: str = "gray-interlock", dialect: Dialect = "arcsim", **overrides: Any
) -> Scene:
    """A small contact demo: a 1 m × 1 m sheet dropped onto a box drapes over its edges.

    A flat 16 × 16-cell :func:`~clothgrad.mesh.grid_mesh` (289 nodes), x, y ∈ [−0.5, 0.5] m,
    at rest 5 cm above the top (z = 0) of the box x, y ∈ [−0.25, 0.25] m, z ∈ [−0.5, 0] m;
    gravity only. It lands after about 0.1 s (repulsion, friction, impacts with the box) and
    its overhang falls and folds at the box's corners (cloth–cloth contact). dt 0.02 s, 2 s.
    Material: true SI × thicken 2.

    Args:
        material: The material (default gray-interlock).
        dialect: ``"arcsim"`` or ``"diffsim"``.
        **overrides: ``dt``, ``frame_steps``, ``gravity``, ``wind_velocity``.
    """
    cells = 16
    sheet = transform_mesh(
        grid_mesh(cells, cells, width=1.0, height=1.0),
        Transform(translate=np.array([-0.5, -0.5, _DROP_HEIGHT])),
    )
    sheet = replace(sheet, velocities=np.zeros_like(sheet.vertices))
    validate_mesh(sheet)
    scene = Scene(
        dt=0.04 / 2,
        cloths=(ClothSpec(mesh=sheet, material=_true_material(material)),),
        frame_time=0.04,
        frame_steps=2,
        end_time=2.0,
        obstacles=(ObstacleSpec(mesh=box_mesh((-0.25, -0.25, -0.5), (0.25, 0.25, 0.0))),),
        gravity=np.array(_GRAVITY),
        wind=WindSpec(density=0.0),
        magic=_PAPER_MAGIC,
        disable=frozenset({"remeshing"}),
        name="drop",
        **dialect_options(dialect),
    )
    return apply_overrides(scene, overrides, also_allowed=("material", "dialect"))


_DROP_HEIGHT = 0.05
"""Height [m] of the ``drop`` sheet above the box top."""


BUILTIN_SCENES: dict[str, Callable[..., Scene]] = {
    "wind": wind,
    "pyramid": pyramid,
    "basket": basket,
    "drop": drop,
}
"""The built-in scenes by name."""


def _true_material(material: str) -> MaterialSpec:
    """A material's SI values × thicken 2 (the ``arcsim`` rule gives SI for any file)."""
    return build_material(load_material(material), dialect="arcsim", thicken=2.0)


def _data_mesh(name: str, *, require_manifold: bool = True) -> TriMesh:
    """A validated mesh from ``clothgrad/data/meshes``."""
    mesh = read_mesh(DATA_DIR / "meshes" / name)
    validate_mesh(mesh, require_manifold=require_manifold)
    return mesh
