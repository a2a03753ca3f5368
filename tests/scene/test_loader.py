"""The ARCSim/DiffSim JSON scene loader: the shipped scenes, dialect scaling, strict errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from clothgrad.materials import load_material
from clothgrad.mesh import read_mesh
from clothgrad.scene import load_scene, load_scene_file
from clothgrad.scene.loader import DATA_DIR

SHARED_SCENES = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "scenes"
needs_shared = pytest.mark.skipif(
    not SHARED_SCENES.is_dir(), reason=f"original scenes not found at {SHARED_SCENES}"
)
SCENE_FILES = sorted(
    str(p.relative_to(SHARED_SCENES)) for p in SHARED_SCENES.glob("**/*.json")
) if SHARED_SCENES.is_dir() else []
# Scene files whose material file is not part of the data (README §3).
MISSING_MATERIAL = {
    "demo_collision_test_run.json": "test/mat.json",
    **{
        f"wind_render/render_ours_{name}.json": f"learned/{name}/mat.json"
        for name in ("11oz", "camel", "gray", "tango")
    },
}


def _scene(**changes) -> dict:
    """A small valid scene (the 8×8 pyramid cloth, package data) with ``changes``."""
    data = {
        "frame_time": 0.04,
        "frame_steps": 2,
        "end_time": 1,
        "cloths": [{
            "mesh": "meshes/demo_collision8x8.obj",
            "materials": [{"data": "materials/gray-interlock.json", "thicken": 2}],
        }],
        "obstacles": [{"mesh": "meshes/contain.obj",
                       "transform": {"translate": [-0.5, -1, -0.55]}}],
        "gravity": [0, 0, -9.8],
        "magic": {"repulsion_thickness": 5e-3, "collision_stiffness": 1e6},
    }
    data.update(changes)
    return data


def _write(tmp_path: Path, data: dict, name: str = "scene.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def _cloth(**changes) -> dict:
    cloth = _scene()["cloths"][0]
    cloth.update(changes)
    return cloth


@needs_shared
@pytest.mark.parametrize("dialect", ["arcsim", "diffsim"])
@pytest.mark.parametrize("name", SCENE_FILES)
def test_every_shipped_scene_loads(name, dialect):
    """Each shipped scene loads in both dialects, or names its missing material file."""
    path = SHARED_SCENES / name
    if name in MISSING_MATERIAL:
        with pytest.raises(FileNotFoundError) as info:
            load_scene_file(path, dialect=dialect)
        assert MISSING_MATERIAL[name] in str(info.value) and str(path) in str(info.value)
        scene = load_scene_file(path, dialect=dialect, material="gray-interlock")
    else:
        scene = load_scene_file(path, dialect=dialect)
    assert scene.dialect == dialect and scene.dt > 0 and len(scene.cloths) == 1
    assert scene.cloths[0].mesh.vertex_count in (81, 289, 1089, 4225)


@needs_shared
def test_gray_wind_target_diffsim_is_twice_the_si_fabric():
    """wind_targets/gray.json in diffsim gives exactly 2 × gray-interlock's SI tables."""
    gray = load_material("gray-interlock")
    material = load_scene_file(
        SHARED_SCENES / "wind_targets" / "gray.json", dialect="diffsim"
    ).cloths[0].material
    assert material.density == 2 * gray.density
    np.testing.assert_array_equal(material.stretching, 2 * gray.stretching)
    np.testing.assert_array_equal(material.bending, 2 * gray.bending)


@needs_shared
def test_gray_wind_target_arcsim_keeps_the_multipliers_literal():
    """In arcsim the target's stretching_mult 1e-3 and bending_mult 1e4 apply to SI values."""
    gray = load_material("gray-interlock")
    material = load_scene_file(SHARED_SCENES / "wind_targets" / "gray.json").cloths[0].material
    np.testing.assert_allclose(material.stretching, 2e-3 * gray.stretching, rtol=1e-15)
    np.testing.assert_allclose(material.bending, 2e4 * gray.bending, rtol=1e-15)


@needs_shared
def test_demo_collision_diffsim_keeps_the_load_scaling():
    """demo_collision.json (no multipliers) in diffsim: stretching 2e3 ×, bending 2e-4 × file."""
    gray = load_material("gray-interlock")
    diffsim = load_scene_file(SHARED_SCENES / "demo_collision.json", dialect="diffsim")
    np.testing.assert_allclose(diffsim.cloths[0].material.stretching, 2e3 * gray.stretching,
                               rtol=1e-15)
    np.testing.assert_allclose(diffsim.cloths[0].material.bending, 2e-4 * gray.bending,
                               rtol=1e-15)
    arcsim = load_scene_file(SHARED_SCENES / "demo_collision.json", dialect="arcsim")
    np.testing.assert_array_equal(arcsim.cloths[0].material.stretching, 2 * gray.stretching)


@needs_shared
@pytest.mark.parametrize("dialect", ["arcsim", "diffsim"])
def test_demo_wind_init_mat_is_the_same_physics_in_both_dialects(dialect):
    """demo_wind.json's init_mat (scaled units) gives SI mean × 2 in either dialect."""
    init = load_material("init_mat")
    material = load_scene_file(SHARED_SCENES / "demo_wind.json", dialect=dialect).cloths[0].material
    np.testing.assert_allclose(material.stretching, 2e3 * init.stretching, rtol=1e-15)
    np.testing.assert_allclose(material.bending, 2e-4 * init.bending, rtol=1e-15)
    assert material.density == pytest.approx(0.46, rel=1e-15)


def test_dialect_sets_lookups_and_wind_jacobian(tmp_path):
    """diffsim selects DiffSim's conventions (tabulated stretching, signed bending lookup, no wind
    Jacobian, cached geometry, closest pair per side, project_outside); arcsim ARCSim's."""
    path = _write(tmp_path, _scene())
    fields = ("stretching_lookup", "bending_lookup", "wind_jacobian", "cached_geometry", "proximity_selection",
              "project_outside")
    diffsim = load_scene_file(path, dialect="diffsim")
    assert tuple(getattr(diffsim, f) for f in fields) == (
        "tabulated", "signed", False, True, "closest_per_side", True)
    arcsim = load_scene_file(path)
    assert tuple(getattr(arcsim, f) for f in fields) == ("direct", "folded", True, False, "all", False)
    with pytest.raises(ValueError, match="dialect must be one of"):
        load_scene_file(path, dialect="ARCSim")


def test_values_and_defaults(tmp_path):
    """Timing, magic (projection = 0.1 × repulsion), wind and friction defaults as ARCSim."""
    data = _scene()
    del data["gravity"]
    scene = load_scene_file(_write(tmp_path, data))
    assert scene.dt == 0.02 and scene.frame_time == 0.04 and scene.frame_steps == 2
    assert scene.end_time == 1.0
    np.testing.assert_array_equal(scene.gravity, [0, 0, 0])  # ARCSim's default
    assert scene.magic.repulsion_thickness == 5e-3
    assert scene.magic.projection_thickness == pytest.approx(5e-4)
    assert scene.magic.collision_stiffness == 1e6 and scene.magic.handle_stiffness == 1e3
    assert scene.wind.density == 1.0 and scene.wind.drag == 0.0 and not scene.wind.velocity.any()
    assert (scene.friction, scene.obstacle_friction) == (0.6, 0.3)
    assert scene.name == str(tmp_path / "scene.json")


def test_timestep_form(tmp_path):
    """timestep / save_frames / duration give dt, frame_steps and end_time."""
    data = _scene()
    for key in ("frame_time", "frame_steps", "end_time"):
        del data[key]
    data.update(timestep=0.01, save_frames=4, duration=3)
    scene = load_scene_file(_write(tmp_path, data))
    assert (scene.dt, scene.frame_steps, scene.frame_time, scene.end_time) == (0.01, 4, 0.04, 3)
    data["frame_time"] = 0.04
    with pytest.raises(ValueError, match="'timestep' cannot be combined with 'frame_time'"):
        load_scene_file(_write(tmp_path, data))


def test_cloth_transform_moves_nodes_scales_uv_and_rotates_velocities(tmp_path):
    """The cloth transform maps positions, scales uv by scale, rotates (only) velocities."""
    transform = {"scale": 2, "rotate": [90, 0, 0, 1], "translate": [1, 0, 0]}
    scene = load_scene_file(_write(tmp_path, _scene(cloths=[_cloth(transform=transform)])))
    original = read_mesh(DATA_DIR / "meshes" / "demo_collision8x8.obj")
    mesh = scene.cloths[0].mesh
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(mesh.vertices, [1, 0, 0] + 2 * original.vertices @ rz.T,
                               atol=1e-14)
    np.testing.assert_array_equal(mesh.uv, 2 * original.uv)
    np.testing.assert_allclose(mesh.velocities, original.velocities @ rz.T, atol=1e-15)
    np.testing.assert_array_equal(mesh.faces, original.faces)


def test_obstacle_transform_and_motion(tmp_path):
    """Obstacles get their transform and the motion their index names."""
    data = _scene(motions=[[{"time": 0, "transform": {}},
                            {"time": 1, "transform": {"translate": [0, 0, 1]}}]])
    data["obstacles"][0]["motion"] = 0
    scene = load_scene_file(_write(tmp_path, data))
    obstacle = scene.obstacles[0]
    assert obstacle.mesh.vertices[:, 2].min() == pytest.approx(-1.2165, abs=1e-4)  # the apex
    np.testing.assert_allclose(obstacle.motion.transform_at(0.5).translate, [0, 0, 0.5])


def test_handles_index_into_all_cloths(tmp_path):
    """Handle nodes of the second cloth become indices into the concatenated nodes."""
    data = _scene(
        cloths=[_cloth(), _cloth(transform={"translate": [0, 0, 1]})],
        handles=[{"nodes": [2, 3]}, {"cloth": 1, "nodes": [0], "end_time": 2, "fade_time": 1}],
    )
    scene = load_scene_file(_write(tmp_path, data))
    np.testing.assert_array_equal(scene.handles[0].nodes, [2, 3])
    np.testing.assert_array_equal(scene.handles[1].nodes, [81])
    assert scene.handles[1].end_time == 2 and scene.handles[1].fade_time == 1
    assert scene.handles[0].end_time == math.inf and scene.handles[0].motion is None


@pytest.mark.parametrize(
    "changes, fragment",
    [
        ({"foo": 1}, "unknown key 'foo'"),
        ({"cloths": [_cloth(velocity={})]}, "unknown key 'cloths[0].velocity'"),
        ({"cloths": [_cloth(materials=[{"data": "materials/gray-interlock.json", "foo": 1}])]},
         "unknown key 'cloths[0].materials[0].foo'"),
        ({"magic": {"thickness": 1}}, "unknown key 'magic.thickness'"),
        ({"wind": {"speed": [1, 0, 0]}}, "unknown key 'wind.speed'"),
        ({"handles": [{"nodes": [0], "circle": 1}]}, "unknown key 'handles[0].circle'"),
    ],
)
def test_unknown_keys_name_the_key_path_file_and_allowed_keys(tmp_path, changes, fragment):
    """An unknown key at any level raises naming its key path, the file and allowed keys."""
    path = _write(tmp_path, _scene(**changes))
    with pytest.raises(ValueError) as info:
        load_scene_file(path)
    message = str(info.value)
    assert fragment in message and str(path) in message and "allowed keys:" in message


@pytest.mark.parametrize(
    "changes, fragment",
    [
        ({"frame_time": -0.04}, "frame_time: must be > 0"),
        ({"frame_time": 0}, "frame_time: must be > 0"),
        ({"frame_steps": 0}, "frame_steps: must be >= 1"),
        ({"frame_steps": 2.5}, "frame_steps: must be an integer"),
        ({"frame_time": "0.04"}, "frame_time: must be a number"),
        ({"gravity": [0, 0]}, "gravity: must be a list of 3 numbers"),
        ({"friction": -1}, "friction: must be >= 0"),
        ({"magic": {"repulsion_thickness": 0}}, "magic.repulsion_thickness: must be > 0"),
        ({"disable": ["remesh"]}, "disable[0]: unknown module 'remesh'"),
        ({"cloths": []}, "cloths: a scene needs at least one cloth"),
        ({"cloths": [_cloth(materials=[{"data": "materials/gray-interlock.json",
                                        "density_mult": -1}])]},
         "cloths[0].materials[0]: density must be > 0 after multipliers"),
        ({"cloths": [_cloth(materials=[{"data": "materials/gray-interlock.json",
                                        "thicken": 0}])]},
         "cloths[0].materials[0]: thicken must be > 0"),
        ({"cloths": [_cloth(materials=[{"data": "materials/gray-interlock.json"}] * 2)]},
         "exactly one material per cloth is supported"),
        ({"handles": [{"label": 1}]}, "handles[0].label: labels not supported"),
        ({"handles": [{"nodes": [81]}]}, "handles[0].nodes[0]: node 81 out of range"),
        ({"handles": [{"nodes": [0], "motion": 0}]}, "handles[0].motion: index 0"),
        ({"handles": [{"nodes": [0], "cloth": 1}]}, "handles[0].cloth: index 1"),
        ({"handles": [{"nodes": [0], "start_time": 2, "end_time": 1}]},
         "handles[0].end_time: must be >= 2"),
    ],
)
def test_bad_values_name_the_key_and_file(tmp_path, changes, fragment):
    """Negative or zero times, bad types, NaN/inf and bad references raise naming key and file."""
    path = _write(tmp_path, _scene(**changes))
    with pytest.raises(ValueError) as info:
        load_scene_file(path)
    assert fragment in str(info.value) and str(path) in str(info.value)


def test_non_finite_numbers_are_rejected(tmp_path):
    """A number that overflows to inf, and a NaN literal, raise naming the key or the file."""
    text = json.dumps(_scene())
    overflow = tmp_path / "overflow.json"
    overflow.write_text(text.replace('"frame_time": 0.04', '"frame_time": 1e400'))
    with pytest.raises(ValueError, match="overflow.json: frame_time: must be finite"):
        load_scene_file(overflow)
    nan = tmp_path / "nan.json"
    nan.write_text(text.replace('"end_time": 1', '"end_time": NaN'))
    with pytest.raises(ValueError, match="nan.json: non-finite literal NaN"):
        load_scene_file(nan)


def test_missing_mesh_names_key_candidates_and_scene(tmp_path):
    """A missing mesh raises FileNotFoundError naming the key, every path tried and the scene."""
    path = _write(tmp_path, _scene(cloths=[_cloth(mesh="meshes/absent.obj")]))
    with pytest.raises(FileNotFoundError) as info:
        load_scene_file(path)
    message = str(info.value)
    assert "cloths[0].mesh" in message and str(path) in message
    for candidate in (tmp_path / "meshes/absent.obj", DATA_DIR / "meshes/absent.obj"):
        assert str(candidate) in message


def test_invalid_mesh_error_names_the_key(tmp_path):
    """A mesh that fails validation raises naming the key path and the mesh file."""
    bad = tmp_path / "flat.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # zero-area face
    path = _write(tmp_path, _scene(cloths=[_cloth(mesh="flat.obj")]))
    with pytest.raises(ValueError) as info:
        load_scene_file(path)
    assert "cloths[0].mesh" in str(info.value) and str(bad) in str(info.value)


def test_files_next_to_the_scene_win_over_package_data(tmp_path):
    """A relative name resolves next to the scene file before the package data."""
    (tmp_path / "materials").mkdir()
    local = {"density": 0.5, "stretching": [[1.0] * 4] * 6, "bending": [[1e-6] * 5] * 3}
    (tmp_path / "materials" / "gray-interlock.json").write_text(json.dumps(local))
    scene = load_scene_file(_write(tmp_path, _scene()))
    assert scene.cloths[0].material.density == 1.0  # 0.5 × thicken 2


def test_comments_are_stripped(tmp_path):
    """// comments outside strings are ignored in scene files."""
    path = tmp_path / "commented.json"
    path.write_text("// a scene\n" + json.dumps(_scene()).replace(
        '"end_time": 1,', '"end_time": 1, // seconds\n'))
    assert load_scene_file(path).end_time == 1.0


def test_overrides_replace_values(tmp_path):
    """dt, frame_steps, gravity and wind_velocity overrides replace the file's values."""
    path = _write(tmp_path, _scene())
    scene = load_scene_file(path, dt=0.005, gravity=[0, 0, -1], wind_velocity=[1, 2, 3])
    assert scene.dt == 0.005 and scene.frame_steps == 2 and scene.frame_time == 0.01
    np.testing.assert_array_equal(scene.gravity, [0, 0, -1])
    np.testing.assert_array_equal(scene.wind.velocity, [1, 2, 3])
    assert load_scene_file(path, frame_steps=4).dt == 0.01


def test_material_override_keeps_the_multipliers(tmp_path):
    """material= replaces every cloth's data but the scene's thicken still applies."""
    camel = load_material("camel-ponte-roma")
    scene = load_scene_file(_write(tmp_path, _scene()), material="camel-ponte-roma")
    np.testing.assert_array_equal(scene.cloths[0].material.stretching, 2 * camel.stretching)
    assert scene.cloths[0].material.density == 2 * camel.density


def test_unknown_override_lists_the_allowed_ones(tmp_path):
    """An unknown override raises listing the allowed overrides."""
    with pytest.raises(ValueError, match="unknown override 'timestep'.*dt, frame_steps"):
        load_scene_file(_write(tmp_path, _scene()), timestep=0.01)
    with pytest.raises(ValueError, match="dt: must be > 0"):
        load_scene_file(_write(tmp_path, _scene()), dt=-0.01)


def test_unmodelled_material_keys_warn(tmp_path):
    """strain_limits / yield_curv are accepted with a warning that they have no effect."""
    materials = [{"data": "materials/gray-interlock.json", "strain_limits": [0.9, 1.1]}]
    path = _write(tmp_path, _scene(cloths=[_cloth(materials=materials)]))
    with pytest.warns(UserWarning, match="strain_limits .* not modelled"):
        load_scene_file(path)


def test_load_scene_accepts_a_path_with_dialect(tmp_path):
    """load_scene(path, dialect=...) loads a file like load_scene_file."""
    scene = load_scene(_write(tmp_path, _scene()), dialect="diffsim")
    assert scene.dialect == "diffsim"
    with pytest.raises(FileNotFoundError):
        load_scene(str(tmp_path / "absent.json"))


def test_empty_binary_and_non_json_files_say_a_scene_is_json(tmp_path):
    """An empty file, a binary file and an OBJ mesh given as a scene name the file and say that
    a scene file is JSON (not just "Expecting value: line 1 column 1")."""
    empty = tmp_path / "empty.json"
    empty.write_text("")
    obj = tmp_path / "flag.obj"
    obj.write_text((DATA_DIR / "meshes" / "big_flag.obj").read_text())
    binary = tmp_path / "noise.json"
    binary.write_bytes(bytes(range(128, 256)))
    for path, fragment in ((empty, "the file is empty"), (obj, "line 1 column 1 (char 0) (not valid JSON"),
                           (binary, "not a text file")):
        with pytest.raises(ValueError) as info:
            load_scene(str(path))
        assert str(path) in str(info.value) and fragment in str(info.value)
        assert "a scene file is a JSON object" in str(info.value)
