"""Typed scene specifications: what a scene file says, after parsing and validation.

The core (``Model``, ``Simulator``) consumes only these dataclasses; it never reads files. All
values are SI (m, kg, s). Material tables hold the *physical* values the simulation uses: the
scene's multipliers, ``thicken`` and the dialect's internal scaling are already applied.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from clothgrad.mesh.trimesh import TriMesh

Dialect = Literal["arcsim", "diffsim"]
StretchingLookup = Literal["direct", "tabulated"]
BendingLookup = Literal["folded", "signed"]
ProximitySelection = Literal["all", "closest_per_side"]
FrictionBound = Literal["step", "start"]


@dataclass(frozen=True)
class Transform:
    """A similarity transform ``x' = translate + scale * R x`` (ARCSim's order).

    Attributes:
        translate: Translation [m], shape [3].
        rotation: Rotation matrix R, shape [3, 3].
        scale: Uniform scale factor (dimensionless).
    """

    translate: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    scale: float = 1.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points [m], shape [N, 3] -> [N, 3]."""
        return self.translate + self.scale * points @ self.rotation.T


@dataclass(frozen=True)
class Motion:
    """A scripted rigid motion: a spline of transforms over time (ARCSim ``motions``).

    Interpolation is cubic Hermite per component with Catmull-Rom tangents at inner keys and
    zero tangents at the first and last (ARCSim: two keys ease in and out); outside the key
    range the end keys hold.

    Attributes:
        times: Key times [s], strictly increasing, shape [K].
        translations: Key translations [m], shape [K, 3].
        rotations: Key rotations as unit quaternions (w, x, y, z), shape [K, 4].
        scales: Key scale factors, shape [K].
    """

    times: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray

    def transform_at(self, time: float) -> Transform:
        """The interpolated transform at ``time`` [s]."""
        from clothgrad.scene.motion import evaluate_motion

        return evaluate_motion(self, time)


@dataclass(frozen=True)
class MaterialSpec:
    """One cloth material, physical values (multipliers already applied).

    Attributes:
        density: Area density [kg/m^2].
        stretching: Stretching table [N/m], shape [6, 4] (docs/method.md §1.2).
        bending: Bending table [N·m], shape [3, 5].
        damping: Stiffness-proportional damping coefficient [s].
        name: Material name or file, for messages.
    """

    density: float
    stretching: np.ndarray
    bending: np.ndarray
    damping: float = 0.0
    name: str = "<material>"


@dataclass(frozen=True)
class ClothSpec:
    """A cloth: its mesh (transform applied, ``uv`` scaled with it) and material."""

    mesh: TriMesh
    material: MaterialSpec


@dataclass(frozen=True)
class HandleSpec:
    """Soft position springs on cloth nodes (ARCSim node handles).

    Attributes:
        nodes: Node indices into the *concatenation* of all cloths' nodes, int64 [N].
        motion: Optional motion applied to the anchors (their initial positions).
        start_time: Activation time [s].
        end_time: Deactivation time [s] (``inf`` for never).
        fade_time: Linear fade-out of the stiffness after ``end_time`` [s].
    """

    nodes: np.ndarray
    motion: Motion | None = None
    start_time: float = 0.0
    end_time: float = float("inf")
    fade_time: float = 0.0


@dataclass(frozen=True)
class ObstacleSpec:
    """A rigid obstacle: its mesh at rest (scene transform applied) and optional motion.

    Attributes:
        mesh: Triangulated obstacle mesh, positions [m].
        motion: Optional motion; the obstacle's position at time t is ``motion(t).apply(mesh)``.
        start_time: Time the obstacle appears [s].
        end_time: Time it disappears [s].
    """

    mesh: TriMesh
    motion: Motion | None = None
    start_time: float = 0.0
    end_time: float = float("inf")


@dataclass(frozen=True)
class WindSpec:
    """Uniform wind (docs/method.md §1.4).

    Attributes:
        velocity: Wind velocity [m/s], shape [3].
        density: Air density factor [kg/m^3] (ARCSim default 1).
        drag: Tangential drag coefficient [kg/(m^2 s)] (default 0).
    """

    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    density: float = 1.0
    drag: float = 0.0


@dataclass(frozen=True)
class MagicSpec:
    """ARCSim's ``magic`` numbers (collision and handle constants).

    Attributes:
        repulsion_thickness: Proximity thickness δ_r [m].
        projection_thickness: Impact-zone thickness δ [m].
        collision_stiffness: Repulsion stiffness scale [N/m^3 per m^2 area, as ARCSim].
        handle_stiffness: Handle spring stiffness [N/m].
    """

    repulsion_thickness: float = 1e-3
    projection_thickness: float = 1e-4
    collision_stiffness: float = 1e9
    handle_stiffness: float = 1e3


@dataclass(frozen=True)
class Scene:
    """A whole scene, ready to build a ``Simulator`` from.

    Attributes:
        dt: Time step [s] (``frame_time / frame_steps``).
        frame_time: Time between saved frames [s].
        frame_steps: Steps per frame.
        end_time: Nominal scene duration [s] (informative; rollouts choose their length).
        cloths: The cloths (at least one).
        handles: Handles on cloth nodes.
        obstacles: Rigid obstacles.
        gravity: Gravitational acceleration [m/s^2], shape [3].
        wind: Wind.
        friction: Cloth–cloth friction coefficient μ.
        obstacle_friction: Cloth–obstacle friction coefficient μ.
        magic: Collision and handle constants.
        disable: Disabled modules (``"proximity"``, ``"collision"``, ...).
        dialect: ``"arcsim"`` (multipliers literal) or ``"diffsim"`` (the original
            differentiable simulator's conventions, docs/dialects.md).
        stretching_lookup: ``"direct"`` (exact evaluation) or ``"tabulated"`` (30³ grid).
        bending_lookup: Curvature at which the bending stiffness is read: ``"folded"``
            (ARCSim: |θ| of the current positions) or ``"signed"`` (DiffSim: the signed angle in
            the original's orientation, so folds one way read column 0).
        wind_jacobian: Whether the wind's velocity Jacobian enters the implicit matrix.
        cached_geometry: DiffSim: the wind's face normals, the bending lookup's angles and the
            proximity sides are those of ``State.geometry_x`` (where the original last refreshed
            its world-space data), not of the current positions.
        proximity_selection: ``"all"`` (every pair within the repulsion thickness) or
            ``"closest_per_side"`` (DiffSim: per vertex, edge and face and side only the closest
            pair whose closest points are interior).
        project_outside: DiffSim: after the implicit solve, vertices closer than the projection
            thickness are moved out along the pair normals (detached) before ``x += h v``.
        independent_impacts: ARCSim/DiffSim's impact-zone passes: each pass constrains only
            impacts that share no cloth vertex, the earliest first.
        friction_bound: The normal force that bounds friction (μ times it): ``"step"`` the
            normal force the implicit step applies (``arcsim``), ``"start"`` the repulsion
            force at the start of the step (ARCSim's and DiffSim's code; ``diffsim``).
        name: Scene name or file, for messages.
    """

    dt: float
    cloths: tuple[ClothSpec, ...]
    frame_time: float = 0.04
    frame_steps: int = 2
    end_time: float = float("inf")
    handles: tuple[HandleSpec, ...] = ()
    obstacles: tuple[ObstacleSpec, ...] = ()
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.8]))
    wind: WindSpec = field(default_factory=WindSpec)
    friction: float = 0.6
    obstacle_friction: float = 0.3
    magic: MagicSpec = field(default_factory=MagicSpec)
    disable: frozenset[str] = frozenset()
    dialect: Dialect = "arcsim"
    stretching_lookup: StretchingLookup = "direct"
    bending_lookup: BendingLookup = "folded"
    wind_jacobian: bool = True
    cached_geometry: bool = False
    proximity_selection: ProximitySelection = "all"
    project_outside: bool = False
    independent_impacts: bool = False
    friction_bound: FrictionBound = "step"
    name: str = "<scene>"
