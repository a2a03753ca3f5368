"""The material library: built-in data, the two file formats, strict errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from clothgrad.materials import FABRICS, RawMaterial, load_material, material_names
from clothgrad.materials.library import (
    BUILTIN_MATERIALS,
    MATERIAL_DIR,
    read_jsonc,
    strip_json_comments,
)

SHARED_MATERIALS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "materials"
needs_shared = pytest.mark.skipif(
    not SHARED_MATERIALS.is_dir(), reason=f"original data not found at {SHARED_MATERIALS}"
)

# README §1.4: init_mat is the mean of these eight (all but royal-target and white-dots-on-blk).
INIT_MAT_FABRICS = [f for f in FABRICS if f not in ("royal-target", "white-dots-on-blk")]


def _write(tmp_path: Path, data: dict, name: str = "mat.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def _original(**changes) -> dict:
    """A valid original-format material (gray-interlock's numbers) with ``changes``."""
    gray = load_material("gray-interlock")
    data = {
        "density": gray.density,
        "stretching": gray.stretching.tolist(),
        "bending": gray.bending.tolist(),
    }
    data.update(changes)
    return data


def test_material_names_are_the_ten_fabrics_in_paper_order():
    """material_names() lists the ten measured fabrics in the README §1 table's order."""
    assert material_names() == [
        "11oz-black-denim", "camel-ponte-roma", "gray-interlock", "ivory-rib-knit",
        "navy-sparkle-sweat", "pink-ribbon-brown", "royal-target", "tango-red-jet-set",
        "white-dots-on-blk", "white-swim-solid",
    ]
    assert tuple(material_names()) == FABRICS


@pytest.mark.parametrize("name", BUILTIN_MATERIALS)
def test_every_builtin_material_loads_by_name(name):
    """Each of the 14 built-in materials loads by name with the right shapes and flags."""
    material = load_material(name)
    assert isinstance(material, RawMaterial)
    assert material.name == name
    assert material.stretching.shape == (6, 4) and material.bending.shape == (3, 5)
    assert material.density > 0
    assert material.scaled_units == name.startswith("init_mat")


@needs_shared
@pytest.mark.parametrize("name", BUILTIN_MATERIALS)
def test_builtin_material_equals_original_file(name):
    """The converted package file holds exactly the numbers of the original file."""
    original = load_material(SHARED_MATERIALS / f"{name}.json")
    builtin = load_material(name)
    assert original.scaled_units is False  # the original format carries no unit mark
    assert original.density == builtin.density
    np.testing.assert_array_equal(original.stretching, builtin.stretching)
    np.testing.assert_array_equal(original.bending, builtin.bending)


def test_gray_interlock_values():
    """gray-interlock has density 0.187 kg/m² and the negative entry stretching[4][3]."""
    gray = load_material("gray-interlock")
    assert gray.density == 0.187
    assert gray.stretching[4, 3] == -174.43853


def test_init_mat_is_the_scaled_mean_of_eight_fabrics():
    """init_mat = mean of the 8 fabrics, stretching / 1e3 and bending / 1e-4 (README §1.4)."""
    fabrics = [load_material(name) for name in INIT_MAT_FABRICS]
    init = load_material("init_mat")
    assert init.density == pytest.approx(np.mean([m.density for m in fabrics]), rel=1e-15)
    np.testing.assert_allclose(
        init.stretching, np.mean([m.stretching for m in fabrics], axis=0) / 1e3,
        rtol=1e-12, atol=1e-15,
    )
    np.testing.assert_allclose(
        init.bending, np.mean([m.bending for m in fabrics], axis=0) / 1e-4, rtol=1e-12
    )


def test_to_si_converts_scaled_units():
    """to_si() multiplies a scaled file's stretching by 1e3 and bending by 1e-4, else no-op."""
    init = load_material("init_mat")
    si = init.to_si()
    assert not si.scaled_units and si.density == init.density
    np.testing.assert_array_equal(si.stretching, init.stretching * 1e3)
    np.testing.assert_array_equal(si.bending, init.bending * 1e-4)
    gray = load_material("gray-interlock")
    assert gray.to_si() is gray


def test_package_files_use_the_project_format():
    """Every package material file has the format tag, a description and consistent units."""
    for name in BUILTIN_MATERIALS:
        data = json.loads((MATERIAL_DIR / f"{name}.json").read_text())
        assert data["format"] == "clothgrad-material/1"
        assert data["name"] == name and data["description"]
        assert data["units"]["density"] == "kg/m^2"
        assert data["units"]["stretching"] == ("kN/m" if data["scaled_units"] else "N/m")


def test_arrays_are_read_only():
    """The tables of a loaded material cannot be modified in place."""
    gray = load_material("gray-interlock")
    with pytest.raises(ValueError):
        gray.stretching[0, 0] = 1.0


def test_negative_entries_are_accepted(tmp_path):
    """Negative stretching entries (measured data) load without error."""
    data = _original()
    data["stretching"][0][1] = -50.0
    assert load_material(_write(tmp_path, data)).stretching[0, 1] == -50.0


def test_original_format_with_comments_loads(tmp_path):
    """An original-format file with // comments (as aluminium.json has) loads."""
    path = tmp_path / "commented.json"
    path.write_text("// header\n" + json.dumps(_original()) + " // trailing\n")
    assert load_material(path).density == 0.187


def test_comment_stripping_keeps_strings():
    """// inside a JSON string survives comment stripping; escaped quotes do not end it."""
    text = '{"a": "x//y", "b": "q\\"//z"} // gone\n'
    assert json.loads(strip_json_comments(text)) == {"a": "x//y", "b": 'q"//z'}


@pytest.mark.parametrize(
    "data, fragment",
    [
        (_original(foo=1), "unknown key 'foo'"),
        (_original(stretching=[[1.0] * 4] * 5), "shape [6, 4]"),
        (_original(bending=[[1.0] * 5, [1.0] * 5, [1.0] * 4]), "shape [3, 5]"),
        (_original(density=0.0), "density must be > 0"),
        (_original(density=-0.1), "density must be > 0"),
        (_original(density="0.2"), "density must be a number"),
        (_original(stretching=[["1"] * 4] * 6), "table of numbers"),
        (_original(stretching=[[1e400] * 4] * 6), "non-finite"),
        ({"density": 0.1, "stretching": [[1.0] * 4] * 6}, "missing key 'bending'"),
    ],
)
def test_bad_material_files_raise(tmp_path, data, fragment):
    """Unknown keys, wrong shapes, bad numbers and missing keys raise naming the file."""
    path = _write(tmp_path, data)
    with pytest.raises(ValueError) as info:
        load_material(path)
    assert fragment in str(info.value)
    assert str(path) in str(info.value)


def test_raw_material_rejects_nan_tables():
    """A RawMaterial built in code with a NaN table entry raises naming the table."""
    gray = load_material("gray-interlock")
    bending = gray.bending.copy()
    bending[1, 2] = np.nan
    with pytest.raises(ValueError, match="bending has non-finite entries"):
        RawMaterial(density=0.2, stretching=gray.stretching, bending=bending, name="code")


def test_unknown_key_lists_allowed_keys(tmp_path):
    """The unknown-key error lists the allowed keys of the file's format."""
    project = json.loads((MATERIAL_DIR / "gray-interlock.json").read_text())
    project["colour"] = "gray"
    with pytest.raises(ValueError) as info:
        load_material(_write(tmp_path, project))
    assert "'colour'" in str(info.value) and "scaled_units" in str(info.value)


def test_project_units_must_match_scaled_flag(tmp_path):
    """A project file whose units contradict scaled_units is rejected."""
    project = json.loads((MATERIAL_DIR / "gray-interlock.json").read_text())
    project["scaled_units"] = True
    with pytest.raises(ValueError, match="units must be"):
        load_material(_write(tmp_path, project))


def test_nan_literal_and_duplicate_keys_are_rejected(tmp_path):
    """NaN literals and repeated keys are JSON errors naming the file."""
    nan_file = tmp_path / "nan.json"
    nan_file.write_text('{"density": NaN}')
    with pytest.raises(ValueError, match="nan.json.*NaN"):
        read_jsonc(nan_file)
    twice = tmp_path / "twice.json"
    twice.write_text('{"density": 0.1, "density": 0.2}')
    with pytest.raises(ValueError, match="'density' appears twice"):
        read_jsonc(twice)


def test_unknown_name_lists_builtin_names():
    """An unknown material name raises listing the built-in names."""
    with pytest.raises(ValueError) as info:
        load_material("grey-interlock")
    assert "gray-interlock" in str(info.value) and "aluminium" in str(info.value)


def test_missing_path_raises_file_not_found(tmp_path):
    """A path to a material file that does not exist raises FileNotFoundError."""
    with pytest.raises(FileNotFoundError, match="absent.json"):
        load_material(tmp_path / "absent.json")
