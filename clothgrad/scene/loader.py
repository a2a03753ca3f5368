"""The ARCSim/DiffSim JSON scene loader (docs/scenes.md), strict.

Every key at every level is checked against the keys ARCSim/DiffSim read; an unknown key, a
value of the wrong type or out of range raises ``ValueError`` naming the key path
(``cloths[0].materials[0].foo``), the file and, for unknown keys, the allowed ones. ``//``
comments outside strings are stripped first (jsoncpp accepts them).

Relative file names (``"mesh"``, ``"data"``) are looked up, in order, in the scene file's
folder, in the package data folder ``clothgrad/data/`` (so ``"meshes/demo_wind.obj"`` and
``"materials/gray-interlock.json"`` find the built-in data), and last in the scene folder's
parent (ARCSim's layout keeps ``conf/`` beside ``meshes/`` and ``materials/``), for files the
package does not ship. The package data comes before the parent because its ``init_mat`` files
are marked ``scaled_units``; the original files' numbers are the same but carry no such mark.

Dialects (docs/dialects.md): material tables are ``file × scale × multiplier ×
thicken``, where ``scale`` is the dialect's load-time scaling: DiffSim multiplies every file's
stretching by 1e3 and bending by 1e-4; ``arcsim`` takes the file as SI, except for files in
DiffSim's scaled units (``scaled_units``), which it converts to SI with the same factors. So a
scaled-units file such as ``init_mat`` gives the same physics in both dialects, and a measured
fabric with ``stretching_mult 1e-3, bending_mult 1e4`` (the wind and basket scenes) gives its SI
values in ``diffsim`` but 1e-3× / 1e4× them in ``arcsim``.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, get_args

import numpy as np

from clothgrad.materials.library import (
    DIFFSIM_BENDING_SCALE,
    DIFFSIM_STRETCHING_SCALE,
    RawMaterial,
    load_material,
    read_jsonc,
)
from clothgrad.mesh import read_mesh, validate_mesh
from clothgrad.mesh.trimesh import TriMesh
from clothgrad.scene.motion import (
    as_number,
    as_vector,
    check_keys,
    key_path,
    motion_from_keys,
    parse_transform,
)
from clothgrad.scene.spec import (
    ClothSpec,
    Dialect,
    HandleSpec,
    MagicSpec,
    MaterialSpec,
    Motion,
    ObstacleSpec,
    Scene,
    Transform,
    WindSpec,
)

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
"""The package data folder, searched after the scene file's folder (module docstring)."""

DISABLE_MODULES = (
    "proximity", "physics", "strainlimiting", "collision", "remeshing", "separation",
    "popfilter", "plasticity",
)
"""Module names a scene's ``disable`` list may hold (ARCSim's)."""

OVERRIDES = ("dt", "frame_steps", "gravity", "material", "wind_velocity")
"""Keyword overrides :func:`load_scene_file` accepts."""

_TOP_KEYS = (
    "frame_time", "frame_steps", "end_time", "timestep", "save_frames", "duration", "cloths",
    "obstacles", "motions", "handles", "gravity", "wind", "friction", "obs_friction", "disable",
    "magic",
)
_CLOTH_KEYS = ("mesh", "transform", "materials", "remeshing")
_MATERIAL_KEYS = (
    "data", "thicken", "density_mult", "stretching_mult", "bending_mult", "damping",
    "strain_limits", "yield_curv", "weakening", "reuse",
)
_OBSTACLE_KEYS = ("mesh", "transform", "motion", "start_time", "end_time")
_HANDLE_KEYS = (
    "type", "cloth", "nodes", "label", "motion", "start_time", "end_time", "fade_time"
)
_WIND_KEYS = ("velocity", "density", "drag")
_MAGIC_KEYS = ("repulsion_thickness", "projection_thickness", "collision_stiffness",
               "handle_stiffness")
_IGNORED_MAGIC_KEYS = (
    "edge_flip_threshold", "rib_stiffening", "combine_tensors", "preserve_creases",
    "fixed_high_res_mesh",
)


def load_scene_file(
    path: str | os.PathLike, *, dialect: Dialect = "arcsim", **overrides: Any
) -> Scene:
    """Loads an ARCSim/DiffSim JSON scene file.

    Args:
        path: The scene file.
        dialect: ``"arcsim"`` (material files as SI, exact lookups, wind Jacobian in the
            implicit matrix) or ``"diffsim"`` (the original differentiable simulator: files
            scaled on load and its model conventions: ``clothgrad.scene.loader.dialect_options``).
        **overrides: Replace values of the file: ``dt`` [s] (keeps ``frame_steps``; the frame
            time becomes ``dt × frame_steps``), ``frame_steps`` (keeps the frame time unless
            ``dt`` is given too), ``gravity`` [m/s², 3], ``wind_velocity`` [m/s, 3], ``material``
            (a built-in name or a material file replacing every cloth's ``data``; the scene's
            multipliers and ``thicken`` still apply).

    Missing keys take ARCSim's defaults: ``frame_steps`` 1, ``end_time`` ∞, gravity 0 (not
    −9.8), wind velocity 0 with density 1 and drag 0, friction 0.6 / 0.3, ``magic``
    repulsion 1e-3 m, projection 0.1 × repulsion, collision stiffness 1e9, handle stiffness
    1e3 N/m. Mesh velocities (``nv`` lines) are kept, as DiffSim does.

    Returns:
        The scene, all values SI, multipliers applied (``Scene.name`` is the path).

    Raises:
        ValueError: For an unknown key or override, a bad value, or an invalid mesh or
            material; the message names the file and the key path.
        FileNotFoundError: For a missing scene, mesh or material file; the message names the
            key, every path tried and the scene file.
    """
    path = Path(path)
    _check_dialect(dialect)
    _check_override_names(overrides, OVERRIDES)
    material = overrides.pop("material", None)
    material_override = None if material is None else load_material(material)
    data = _read_scene_json(path)
    try:
        scene = _parse_scene(data, path.parent, dialect, material_override, name=str(path))
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{path}: {error}") from error
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error
    return apply_overrides(scene, overrides)


def _read_scene_json(path: Path) -> Any:
    """The parsed scene file; an empty, binary or non-JSON file (an OBJ mesh, say) is named as such."""
    expected = "a scene file is a JSON object with 'frame_time' and 'cloths' (docs/scenes.md)"
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file; {expected}") from None
    if not text.strip():
        raise ValueError(f"{path}: the file is empty; {expected}")
    try:
        return read_jsonc(path)
    except ValueError as error:
        raise ValueError(f"{path}: {error.__cause__ or error} (not valid JSON; {expected})") from error


def build_material(
    raw: RawMaterial,
    *,
    dialect: Dialect,
    thicken: float = 1.0,
    density_mult: float = 1.0,
    stretching_mult: float = 1.0,
    bending_mult: float = 1.0,
    damping: float = 0.0,
) -> MaterialSpec:
    """The physical material of a scene's material entry (docs/dialects.md).

    ``density = file × density_mult × thicken``; ``stretching = file × (s × stretching_mult ×
    thicken)`` and ``bending = file × (b × bending_mult × thicken)`` with the dialect's load
    scaling ``(s, b)`` = (1e3, 1e-4) for ``diffsim`` and for scaled-units files, else (1, 1).
    The scalar factors are multiplied first, then the table once.

    Args:
        raw: The material as its file states it.
        dialect: ``"arcsim"`` or ``"diffsim"``.
        thicken: Multiplies density, stretching and bending (> 0).
        density_mult: Multiplies the density (the result must be > 0).
        stretching_mult: Multiplies the stretching table (>= 0).
        bending_mult: Multiplies the bending table (>= 0).
        damping: Stiffness-proportional damping coefficient [s] (>= 0).

    Returns:
        Density [kg/m^2], stretching [N/m] [6, 4], bending [N·m] [3, 5] (read-only arrays).

    Raises:
        ValueError: For a factor out of range.
    """
    _check_dialect(dialect)
    if not thicken > 0:
        raise ValueError(f"thicken must be > 0, got {thicken}")
    for label, value in (
        ("stretching_mult", stretching_mult), ("bending_mult", bending_mult), ("damping", damping)
    ):
        if not value >= 0:
            raise ValueError(f"{label} must be >= 0, got {value}")
    density = raw.density * density_mult * thicken
    if not density > 0:
        raise ValueError(
            f"density must be > 0 after multipliers, got {raw.density} × density_mult "
            f"{density_mult} × thicken {thicken} = {density}"
        )
    scaled = dialect == "diffsim" or raw.scaled_units
    stretching_scale = DIFFSIM_STRETCHING_SCALE if scaled else 1.0
    bending_scale = DIFFSIM_BENDING_SCALE if scaled else 1.0
    stretching = raw.stretching * (stretching_scale * (stretching_mult * thicken))
    bending = raw.bending * (bending_scale * (bending_mult * thicken))
    stretching.setflags(write=False)
    bending.setflags(write=False)
    return MaterialSpec(
        density=float(density), stretching=stretching, bending=bending,
        damping=float(damping), name=raw.name,
    )


def dialect_options(dialect: Dialect) -> dict[str, Any]:
    """The ``Scene`` fields a dialect fixes.

    ``"arcsim"`` is ARCSim's model in SI units: exact stretching lookup, bending stiffness at
    |θ|, the wind's velocity Jacobian in the implicit matrix, every close pair repelled.

    ``"diffsim"`` is the original differentiable simulator (DiffSim, Liang et al. 2019) as its
    code ran; with these conventions the wind scene reproduces that code's own trajectories to
    their print precision (4e-7 m) until the first impact (``clothgrad experiment fidelity``):

    - material files are scaled on load, stretching ×1e3 and bending ×1e-4, before the scene's
      multipliers and ``thicken`` (``build_material``);
    - stretching coefficients come from a 30³ table over Green strain, read trilinearly;
    - the bending stiffness is read at the signed dihedral angle measured about ``x0 − x1``
      (folds one way read column 0), in the table row of the edge's material direction folded
      into [0°, 90°] (DiffSim's lookup pads by reflection, which folds as ARCSim does);
    - the wind has no velocity Jacobian in the implicit matrix;
    - the wind's face normals, the bending lookup's angles and the proximity sides come from
      cached world-space data that the original refreshes after each implicit solve (from the
      step's start positions after ``project_outside``) and after a collision response that
      found impacts, i.e. they
      lag the positions by a step (``State.geometry_x``);
    - proximity: per cloth vertex, edge and face and per side only the closest pair whose
      closest points are interior is kept (``clothgrad.collision.closest_per_side``; pairs whose
      unnormalized normal has ``|n|² < 1e-6`` m⁴ are skipped, which removes every vertex–face
      pair of cloth with triangles under 5e-4 m²), a pair kept by both its primitives counts
      twice, and obstacle primitives enter the stiffness with their world areas;
    - friction is bounded by μ × the repulsion force at the start of the step
      (``friction_bound="start"``; ``arcsim`` bounds it by the normal force the step applies);
    - after the implicit solve, ``project_outside`` moves vertices closer than the projection
      thickness out along the pair normals (detached) before ``x += h v``.

    Not reproduced: the same degeneracy test in DiffSim's impact detection (it would switch off
    collisions of triangles under 5e-4 m², every triangle of the 32² and 64² pyramids, while the
    paper's Table 1 reports impact zones there); the impact zones themselves (the original adds
    only non-conflicting impacts per pass, detects exact crossings and solves each zone by an
    augmented Lagrangian to ~1e-6; ours detects at a tenth of the thickness and solves exactly),
    so after an impact the trajectories agree to ~1e-4 of the cloth size, not to print precision.
    The same list, with the measurements and the differences of both dialects from the original
    code (handle anchors, polygon triangulation, several cloths), is in docs/dialects.md.
    """
    _check_dialect(dialect)
    if dialect == "diffsim":
        return {"dialect": dialect, "stretching_lookup": "tabulated", "bending_lookup": "signed",
                "wind_jacobian": False, "cached_geometry": True,
                "proximity_selection": "closest_per_side", "project_outside": True,
                "friction_bound": "start", "independent_impacts": False}
    return {"dialect": dialect, "stretching_lookup": "direct", "bending_lookup": "folded",
            "wind_jacobian": True, "cached_geometry": False, "proximity_selection": "all",
            "project_outside": False, "friction_bound": "step", "independent_impacts": False}


def transform_mesh(mesh: TriMesh, transform: Transform) -> TriMesh:
    """A mesh moved by a scene transform, as ARCSim does it.

    Node positions map to ``translate + scale R x``; material coordinates ``uv`` are multiplied
    by ``scale`` (so the rest shape scales with the mesh); velocities are rotated, not scaled.
    """
    return replace(
        mesh,
        vertices=transform.apply(mesh.vertices),
        uv=None if mesh.uv is None else mesh.uv * transform.scale,
        velocities=None if mesh.velocities is None else mesh.velocities @ transform.rotation.T,
    )


def apply_overrides(
    scene: Scene, overrides: Mapping[str, Any], *, also_allowed: tuple[str, ...] = ()
) -> Scene:
    """A scene with ``dt``, ``frame_steps``, ``gravity`` and ``wind_velocity`` replaced.

    ``dt`` keeps ``frame_steps`` (the frame time becomes ``dt × frame_steps``); ``frame_steps``
    alone keeps the frame time (``dt`` becomes ``frame_time / frame_steps``).

    Args:
        scene: The scene.
        overrides: Override names and values.
        also_allowed: Further names the caller accepted, listed in the error message.

    Raises:
        ValueError: For an unknown name (listing the allowed ones) or a bad value.
    """
    _check_override_names(overrides, ("dt", "frame_steps", "gravity", "wind_velocity")
                          + also_allowed)
    changes: dict[str, Any] = {}
    frame_steps = scene.frame_steps
    if "frame_steps" in overrides:
        frame_steps = _as_int(overrides["frame_steps"], where="frame_steps", minimum=1)
        changes.update(frame_steps=frame_steps, dt=scene.frame_time / frame_steps)
    if "dt" in overrides:
        dt = as_number(overrides["dt"], where="dt", positive=True)
        changes.update(dt=dt, frame_time=dt * frame_steps)
    if "gravity" in overrides:
        changes["gravity"] = as_vector(overrides["gravity"], where="gravity")
    if "wind_velocity" in overrides:
        velocity = as_vector(overrides["wind_velocity"], where="wind_velocity")
        changes["wind"] = replace(scene.wind, velocity=velocity)
    return replace(scene, **changes)


def _check_dialect(dialect: Any) -> None:
    if dialect not in get_args(Dialect):
        raise ValueError(f"dialect must be one of {get_args(Dialect)}, got {dialect!r}")


def _check_override_names(overrides: Mapping[str, Any], allowed: tuple[str, ...]) -> None:
    for name in overrides:
        if name not in allowed:
            raise ValueError(
                f"unknown override {name!r}; allowed overrides: {', '.join(sorted(allowed))}"
            )


def _parse_scene(
    data: Any,
    scene_dir: Path,
    dialect: Dialect,
    material_override: RawMaterial | None,
    *,
    name: str,
) -> Scene:
    """The whole scene from the parsed JSON (errors name key paths, not the file)."""
    check_keys(data, _TOP_KEYS, where="", required=("cloths",))
    dt, frame_time, frame_steps, end_time = _parse_timing(data)
    motions = [
        motion_from_keys(keys, where=f"motions[{i}]")
        for i, keys in enumerate(_as_list(data.get("motions", []), where="motions"))
    ]
    cloth_entries = _as_list(data["cloths"], where="cloths")
    if not cloth_entries:
        raise ValueError("cloths: a scene needs at least one cloth")
    cloths = tuple(
        _parse_cloth(entry, f"cloths[{i}]", scene_dir, dialect, material_override)
        for i, entry in enumerate(cloth_entries)
    )
    handles = tuple(
        _parse_handle(entry, f"handles[{i}]", cloths, motions)
        for i, entry in enumerate(_as_list(data.get("handles", []), where="handles"))
    )
    obstacles = tuple(
        _parse_obstacle(entry, f"obstacles[{i}]", scene_dir, motions)
        for i, entry in enumerate(_as_list(data.get("obstacles", []), where="obstacles"))
    )
    return Scene(
        dt=dt,
        cloths=cloths,
        frame_time=frame_time,
        frame_steps=frame_steps,
        end_time=end_time,
        handles=handles,
        obstacles=obstacles,
        gravity=as_vector(data.get("gravity", [0.0, 0.0, 0.0]), where="gravity"),
        wind=_parse_wind(data.get("wind", {})),
        friction=as_number(data.get("friction", 0.6), where="friction", minimum=0.0),
        obstacle_friction=as_number(
            data.get("obs_friction", 0.3), where="obs_friction", minimum=0.0
        ),
        magic=_parse_magic(data.get("magic", {})),
        disable=_parse_disable(data.get("disable", [])),
        name=name,
        **dialect_options(dialect),
    )


def _parse_timing(data: dict[str, Any]) -> tuple[float, float, int, float]:
    """``(dt, frame_time, frame_steps, end_time)`` from either form of the timing keys.

    ``frame_time`` [s] with ``frame_steps`` (default 1) and ``end_time`` (default ∞), or
    ``timestep`` [s] with ``save_frames`` (steps per frame, default 1) and ``duration``.
    """
    frame_form = ("frame_time", "frame_steps", "end_time")
    step_form = ("timestep", "save_frames", "duration")
    if "frame_time" in data:
        used, other = frame_form, step_form
    elif "timestep" in data:
        used, other = step_form, frame_form
    else:
        raise ValueError("missing key 'frame_time' (or 'timestep')")
    for key in other:
        if key in data:
            raise ValueError(f"{key!r} cannot be combined with {used[0]!r}")
    steps = _as_int(data.get(used[1], 1), where=used[1], minimum=1)
    first = as_number(data[used[0]], where=used[0], positive=True)
    end_time = math.inf
    if used[2] in data:
        end_time = as_number(data[used[2]], where=used[2], minimum=0.0)
    if used is frame_form:
        return first / steps, first, steps, end_time
    return first, first * steps, steps, end_time


def _parse_cloth(
    entry: Any,
    where: str,
    scene_dir: Path,
    dialect: Dialect,
    material_override: RawMaterial | None,
) -> ClothSpec:
    """One ``cloths[]`` entry: mesh (transformed, validated) and its single material."""
    check_keys(entry, _CLOTH_KEYS, where=where, required=("mesh", "materials"))
    if "remeshing" in entry and not isinstance(entry["remeshing"], dict):
        raise ValueError(f"{where}.remeshing: must be a JSON object")
    mesh = _read_mesh(entry["mesh"], f"{where}.mesh", scene_dir, require_manifold=True)
    transform = parse_transform(entry.get("transform", {}), where=f"{where}.transform")
    materials = _as_list(entry["materials"], where=f"{where}.materials")
    if len(materials) != 1:
        raise ValueError(
            f"{where}.materials: exactly one material per cloth is supported, got "
            f"{len(materials)}"
        )
    material = _parse_material(
        materials[0], f"{where}.materials[0]", scene_dir, dialect, material_override
    )
    return ClothSpec(mesh=transform_mesh(mesh, transform), material=material)


def _parse_material(
    entry: Any,
    where: str,
    scene_dir: Path,
    dialect: Dialect,
    material_override: RawMaterial | None,
) -> MaterialSpec:
    """One ``materials[]`` entry: the file (or the override) with the multipliers applied.

    ``strain_limits``, ``yield_curv`` and ``weakening`` (strain limiting and plasticity) are
    checked but not modelled: a warning says so. ``reuse`` (a DiffSim optimisation flag) is
    checked and has no effect here.
    """
    check_keys(entry, _MATERIAL_KEYS, where=where, required=("data",))
    factors = {
        key: as_number(entry.get(key, 1.0), where=f"{where}.{key}")
        for key in ("thicken", "density_mult", "stretching_mult", "bending_mult")
    }
    factors["damping"] = as_number(entry.get("damping", 0.0), where=f"{where}.damping")
    _check_unmodelled_material_keys(entry, where)
    if material_override is not None:
        raw = material_override
    else:
        file = _resolve(entry["data"], f"{where}.data", scene_dir)
        try:
            raw = load_material(file)
        except ValueError as error:
            raise ValueError(f"{where}.data: {error}") from error
    try:
        return build_material(raw, dialect=dialect, **factors)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from error


def _check_unmodelled_material_keys(entry: dict[str, Any], where: str) -> None:
    """Type checks for the accepted-but-unused material keys, and a warning when set."""
    if "strain_limits" in entry:
        as_vector(entry["strain_limits"], where=f"{where}.strain_limits", size=2)
    for key in ("yield_curv", "weakening"):
        if key in entry:
            as_number(entry[key], where=f"{where}.{key}")
    if "reuse" in entry and not isinstance(entry["reuse"], bool):
        raise ValueError(f"{where}.reuse: must be true or false")
    unmodelled = [k for k in ("strain_limits", "yield_curv", "weakening") if k in entry]
    if unmodelled:
        warnings.warn(
            f"{where}: {', '.join(unmodelled)} (strain limiting / plasticity) are not modelled "
            "and have no effect",
        )


def _parse_handle(
    entry: Any, where: str, cloths: tuple[ClothSpec, ...], motions: list[Motion]
) -> HandleSpec:
    """One ``handles[]`` entry (node handles only); node indices become global."""
    check_keys(entry, _HANDLE_KEYS, where=where)
    if entry.get("type", "node") != "node":
        raise ValueError(f"{where}.type: only node handles are supported, got {entry['type']!r}")
    if "label" in entry:
        raise ValueError(f"{where}.label: labels not supported; list the nodes in 'nodes'")
    if "nodes" not in entry:
        raise ValueError(f"missing key {key_path(where, 'nodes')!r}")
    cloth = _as_int(entry.get("cloth", 0), where=f"{where}.cloth", minimum=0)
    if cloth >= len(cloths):
        raise ValueError(f"{where}.cloth: index {cloth} but the scene has {len(cloths)} cloths")
    count = cloths[cloth].mesh.vertex_count
    nodes = _as_list(entry["nodes"], where=f"{where}.nodes")
    if not nodes:
        raise ValueError(f"{where}.nodes: must list at least one node")
    indices = [_as_int(n, where=f"{where}.nodes[{i}]", minimum=0) for i, n in enumerate(nodes)]
    for i, index in enumerate(indices):
        if index >= count:
            raise ValueError(
                f"{where}.nodes[{i}]: node {index} out of range (cloth {cloth} has {count} nodes)"
            )
    offset = sum(c.mesh.vertex_count for c in cloths[:cloth])
    start, end = _time_window(entry, where)
    return HandleSpec(
        nodes=np.array(indices, dtype=np.int64) + offset,
        motion=_motion_ref(entry, where, motions),
        start_time=start,
        end_time=end,
        fade_time=as_number(entry.get("fade_time", 0.0), where=f"{where}.fade_time", minimum=0.0),
    )


def _parse_obstacle(
    entry: Any, where: str, scene_dir: Path, motions: list[Motion]
) -> ObstacleSpec:
    """One ``obstacles[]`` entry: mesh (transformed, validated without manifold check)."""
    check_keys(entry, _OBSTACLE_KEYS, where=where, required=("mesh",))
    mesh = _read_mesh(entry["mesh"], f"{where}.mesh", scene_dir, require_manifold=False)
    transform = parse_transform(entry.get("transform", {}), where=f"{where}.transform")
    start, end = _time_window(entry, where)
    return ObstacleSpec(
        mesh=transform_mesh(mesh, transform),
        motion=_motion_ref(entry, where, motions),
        start_time=start,
        end_time=end,
    )


def _parse_wind(entry: Any) -> WindSpec:
    check_keys(entry, _WIND_KEYS, where="wind")
    return WindSpec(
        velocity=as_vector(entry.get("velocity", [0.0, 0.0, 0.0]), where="wind.velocity"),
        density=as_number(entry.get("density", 1.0), where="wind.density", minimum=0.0),
        drag=as_number(entry.get("drag", 0.0), where="wind.drag", minimum=0.0),
    )


def _parse_magic(entry: Any) -> MagicSpec:
    """``magic``: the four modelled constants; the other ARCSim magic keys are ignored."""
    check_keys(entry, _MAGIC_KEYS + _IGNORED_MAGIC_KEYS, where="magic")
    values = {
        key: as_number(entry.get(key, default), where=f"magic.{key}", positive=True)
        for key, default in (
            ("repulsion_thickness", 1e-3), ("collision_stiffness", 1e9), ("handle_stiffness", 1e3)
        )
    }
    values["projection_thickness"] = as_number(
        entry.get("projection_thickness", 0.1 * values["repulsion_thickness"]),
        where="magic.projection_thickness",
        positive=True,
    )
    return MagicSpec(**values)


def _parse_disable(entry: Any) -> frozenset[str]:
    names = _as_list(entry, where="disable")
    for i, name in enumerate(names):
        if name not in DISABLE_MODULES:
            raise ValueError(
                f"disable[{i}]: unknown module {name!r}; modules: {', '.join(DISABLE_MODULES)}"
            )
    return frozenset(names)


def _time_window(entry: dict[str, Any], where: str) -> tuple[float, float]:
    """``(start_time, end_time)`` [s] of a handle or obstacle (defaults 0 and ∞)."""
    start = as_number(entry.get("start_time", 0.0), where=f"{where}.start_time")
    end = math.inf
    if "end_time" in entry:
        end = as_number(entry["end_time"], where=f"{where}.end_time", minimum=start)
    return start, end


def _motion_ref(entry: dict[str, Any], where: str, motions: list[Motion]) -> Motion | None:
    """The motion an entry's ``motion`` index names, or ``None``."""
    if "motion" not in entry:
        return None
    index = _as_int(entry["motion"], where=f"{where}.motion", minimum=0)
    if index >= len(motions):
        raise ValueError(
            f"{where}.motion: index {index} but the scene has {len(motions)} motions"
        )
    return motions[index]


def _read_mesh(ref: Any, where: str, scene_dir: Path, *, require_manifold: bool) -> TriMesh:
    """Resolves, reads and validates a mesh file; errors name the key."""
    file = _resolve(ref, where, scene_dir)
    try:
        mesh = read_mesh(file)
        validate_mesh(mesh, require_manifold=require_manifold)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from error
    return mesh


def _resolve(ref: Any, where: str, scene_dir: Path) -> Path:
    """The first existing file among the candidates for a relative name (module docstring)."""
    if not isinstance(ref, str) or not ref:
        raise ValueError(f"{where}: must be a file name, got {ref!r}")
    name = Path(ref)
    candidates = [name] if name.is_absolute() else [
        scene_dir / name, DATA_DIR / name, scene_dir.parent / name
    ]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    tried = ", ".join(str(c) for c in dict.fromkeys(candidates))
    raise FileNotFoundError(f"{where}: file {ref!r} not found; tried {tried}")


def _as_list(value: Any, *, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise ValueError(f"{where}: must be a list, got {type(value).__name__}")
    return value


def _as_int(value: Any, *, where: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{where}: must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{where}: must be >= {minimum}, got {value}")
    return int(value)
