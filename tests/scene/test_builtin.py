"""The built-in scenes: wind, pyramid, basket, drop, and load_scene's dispatch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from clothgrad import Simulator
from clothgrad.materials import FABRICS, load_material
from clothgrad.scene import load_scene, load_scene_file, scene_names

SHARED_SCENES = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "scenes"
needs_shared = pytest.mark.skipif(
    not SHARED_SCENES.is_dir(), reason=f"original scenes not found at {SHARED_SCENES}"
)


def test_scene_names():
    """The four built-in scenes are listed."""
    assert scene_names() == ["wind", "pyramid", "basket", "drop"]


@pytest.mark.parametrize("fabric", FABRICS)
def test_wind_for_each_fabric(fabric):
    """wind: 289 nodes at rest, corners 2 and 3 held, wind (5, 0, 0), true SI fabric × 2."""
    scene = load_scene("wind", material=fabric)
    raw = load_material(fabric)
    (cloth,) = scene.cloths
    assert cloth.mesh.vertex_count == 289 and cloth.mesh.face_count == 512
    assert not cloth.mesh.velocities.any()
    np.testing.assert_array_equal(scene.handles[0].nodes, [2, 3])
    np.testing.assert_array_equal(scene.wind.velocity, [5, 0, 0])
    assert (scene.wind.density, scene.wind.drag) == (1.0, 0.0)
    np.testing.assert_array_equal(scene.gravity, [0, 0, -9.8])
    assert (scene.dt, scene.frame_time, scene.frame_steps, scene.end_time) == (0.02, 0.04, 2, 2)
    assert scene.magic.repulsion_thickness == 5e-3 and scene.magic.collision_stiffness == 1e6
    assert cloth.material.density == 2 * raw.density
    np.testing.assert_array_equal(cloth.material.stretching, 2 * raw.stretching)
    np.testing.assert_array_equal(cloth.material.bending, 2 * raw.bending)
    assert (scene.dialect, scene.stretching_lookup, scene.wind_jacobian) == (
        "arcsim", "direct", True)


@needs_shared
@pytest.mark.parametrize(
    "target", sorted(p.name for p in (SHARED_SCENES / "wind_targets").glob("*.json"))
)
def test_wind_diffsim_equals_the_original_target_file(target):
    """wind(dialect="diffsim") has the target file's material, mesh positions and constants."""
    original = load_scene_file(SHARED_SCENES / "wind_targets" / target, dialect="diffsim")
    fabric = Path(original.cloths[0].material.name).stem
    scene = load_scene("wind", material=fabric, dialect="diffsim")
    ours, theirs = scene.cloths[0].material, original.cloths[0].material
    assert ours.density == theirs.density
    np.testing.assert_array_equal(ours.stretching, theirs.stretching)
    np.testing.assert_array_equal(ours.bending, theirs.bending)
    np.testing.assert_array_equal(scene.cloths[0].mesh.vertices, original.cloths[0].mesh.vertices)
    np.testing.assert_array_equal(scene.handles[0].nodes, original.handles[0].nodes)
    assert scene.magic == original.magic and scene.dt == original.dt
    assert (scene.stretching_lookup, scene.bending_lookup, scene.wind_jacobian) == (
        "tabulated", "signed", False)


@pytest.mark.parametrize("resolution, nodes", [(8, 81), (16, 289), (32, 1089), (64, 4225)])
def test_pyramid_resolutions(resolution, nodes):
    """pyramid: the crumpled cloth at each resolution (with velocities) in the pyramid."""
    scene = load_scene("pyramid", resolution=resolution)
    assert scene.cloths[0].mesh.vertex_count == nodes
    assert scene.cloths[0].mesh.velocities is not None
    (obstacle,) = scene.obstacles
    apex = obstacle.mesh.vertices[np.argmin(obstacle.mesh.vertices[:, 2])]
    np.testing.assert_allclose(apex, [0, -0.5, -1.2165], atol=1e-4)
    assert scene.dt == 0.02 and scene.magic.repulsion_thickness == 5e-3


def test_pyramid_bad_resolution():
    """Another pyramid resolution raises listing the valid ones."""
    with pytest.raises(ValueError, match=r"resolution must be one of \(8, 16, 32, 64\)"):
        load_scene("pyramid", resolution=12)


def test_pyramid_material_by_dialect():
    """pyramid: SI × 2 in arcsim; the original's 2e3 × stretching, 2e-4 × bending in diffsim."""
    gray = load_material("gray-interlock")
    arcsim = load_scene("pyramid").cloths[0].material
    np.testing.assert_array_equal(arcsim.stretching, 2 * gray.stretching)
    diffsim = load_scene("pyramid", dialect="diffsim").cloths[0].material
    np.testing.assert_allclose(diffsim.stretching, 2e3 * gray.stretching, rtol=1e-15)
    np.testing.assert_allclose(diffsim.bending, 2e-4 * gray.bending, rtol=1e-15)


@needs_shared
def test_pyramid_32_equals_demo_collision_json():
    """pyramid(32) matches demo_collision.json loaded in the same dialect."""
    for dialect in ("arcsim", "diffsim"):
        ours = load_scene("pyramid", resolution=32, dialect=dialect)
        theirs = load_scene_file(SHARED_SCENES / "demo_collision.json", dialect=dialect)
        np.testing.assert_array_equal(ours.cloths[0].material.stretching,
                                      theirs.cloths[0].material.stretching)
        np.testing.assert_array_equal(ours.cloths[0].mesh.vertices,
                                      theirs.cloths[0].mesh.vertices)
        np.testing.assert_array_equal(ours.obstacles[0].mesh.vertices,
                                      theirs.obstacles[0].mesh.vertices)


def test_basket():
    """basket: 0.7 m cloth just above the table, 3 obstacles, dt 0.01, 7 s, no wind."""
    scene = load_scene("basket")
    assert scene.dt == 0.01 and scene.frame_steps == 4 and scene.end_time == 7.0
    assert len(scene.obstacles) == 3 and scene.wind.density == 0.0
    mesh = scene.cloths[0].mesh
    assert mesh.vertex_count == 81
    np.testing.assert_allclose(mesh.uv.max(axis=0) - mesh.uv.min(axis=0), [0.7, 0.7])
    np.testing.assert_allclose(mesh.vertices.min(axis=0), [-3.7, 0, 2], atol=1e-12)
    np.testing.assert_allclose(mesh.vertices.max(axis=0), [-3.0, 0.7, 2], atol=1e-12)
    table_top = scene.obstacles[2].mesh.vertices[:, 2].max()
    assert 0 < 2.0 - table_top < 0.02
    gray = load_material("gray-interlock")
    np.testing.assert_array_equal(scene.cloths[0].material.stretching, 2 * gray.stretching)


@needs_shared
def test_basket_cloth_equals_demo_throw_json():
    """basket's cloth and first two obstacles equal demo_throw.json's."""
    ours = load_scene("basket", dialect="diffsim")
    theirs = load_scene_file(SHARED_SCENES / "demo_throw.json", dialect="diffsim")
    np.testing.assert_array_equal(ours.cloths[0].mesh.vertices, theirs.cloths[0].mesh.vertices)
    np.testing.assert_array_equal(ours.cloths[0].material.bending,
                                  theirs.cloths[0].material.bending)
    for a, b in zip(ours.obstacles[:2], theirs.obstacles):
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)


def test_drop():
    """drop: a 16 × 16-cell sheet at rest 5 cm above a box, no handles, gravity only."""
    scene = load_scene("drop")
    mesh = scene.cloths[0].mesh
    assert mesh.vertex_count == 289 and not scene.handles and len(scene.obstacles) == 1
    np.testing.assert_allclose(mesh.vertices[:, 2], 0.05)
    box = scene.obstacles[0].mesh.vertices
    np.testing.assert_array_equal(box.min(axis=0), [-0.25, -0.25, -0.5])
    np.testing.assert_array_equal(box.max(axis=0), [0.25, 0.25, 0.0])
    assert not mesh.velocities.any() and not scene.wind.velocity.any()


def test_drop_lands_on_the_box():
    """The drop sheet reaches the box in its 6th step: repulsion pairs appear, and the part over
    the box top rests within the repulsion thickness above it (it had no contact before)."""
    sim = Simulator(load_scene("drop"))
    with torch.no_grad():
        xs = sim.rollout(8)
    pairs = sim.stats()["proximity_pairs"]
    assert pairs[0] == 0 and pairs[-1] > 100
    over = (xs[-1, :, 0].abs() < 0.2) & (xs[-1, :, 1].abs() < 0.2)
    assert 0.0 < float(xs[-1, over, 2].min()) and float(xs[-1, over, 2].max()) < 5e-3


def test_basket_starts_at_rest_or_thrown():
    """basket's cloth starts at rest (the control problem's start); ``velocity`` throws it."""
    assert not load_scene("basket").cloths[0].mesh.velocities.any()
    thrown = load_scene("basket", velocity=(2.0, 0.0, -0.1)).cloths[0].mesh.velocities
    np.testing.assert_array_equal(thrown, np.tile([2.0, 0.0, -0.1], (81, 1)))
    with pytest.raises(ValueError, match="velocity"):
        load_scene("basket", velocity=(2.0, 0.0))


def test_builtin_overrides_and_unknown_options():
    """Built-ins accept dt/gravity overrides and reject unknown options, listing the allowed."""
    scene = load_scene("drop", dt=0.01, gravity=[0, 0, -1])
    assert scene.dt == 0.01 and scene.frame_time == 0.02
    np.testing.assert_array_equal(scene.gravity, [0, 0, -1])
    with pytest.raises(ValueError, match="unknown override 'resolution'.*material"):
        load_scene("wind", resolution=16)


def test_unknown_scene_name_lists_builtins():
    """An unknown scene name raises listing the built-in scenes."""
    with pytest.raises(ValueError, match="unknown scene 'flag'.*wind, pyramid, basket, drop"):
        load_scene("flag")
