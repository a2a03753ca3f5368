"""The material library: measured fabrics and other sheets as package data, and their loader.

A material file gives an area density and two tables (docs/scenes.md): the
stretching table [6, 4] in N/m and the bending table [3, 5] in N·m. Two file formats are read:

- the project's own (``clothgrad/data/materials/*.json``): ``{"format": "clothgrad-material/1",
  "name", "description", "units", "density", "stretching", "bending", "scaled_units"}``;
- the original ARCSim/DiffSim format: ``{"density", "stretching", "bending"}``, possibly with
  ``//`` comments (as ``aluminium.json`` has).

Files with ``scaled_units`` hold DiffSim's scaled numbers (stretching in kN/m, bending in
1e-4 N·m; docs/dialects.md): :meth:`RawMaterial.to_si` converts them.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "clothgrad-material/1"
"""The ``format`` tag of the project's material files."""

DIFFSIM_STRETCHING_SCALE = 1e3
"""DiffSim multiplies every loaded stretching table by this (docs/dialects.md)."""

DIFFSIM_BENDING_SCALE = 1e-4
"""DiffSim multiplies every loaded bending table by this (docs/dialects.md)."""

FABRICS: tuple[str, ...] = (
    "11oz-black-denim",
    "camel-ponte-roma",
    "gray-interlock",
    "ivory-rib-knit",
    "navy-sparkle-sweat",
    "pink-ribbon-brown",
    "royal-target",
    "tango-red-jet-set",
    "white-dots-on-blk",
    "white-swim-solid",
)
"""The ten measured fabrics of Wang et al. 2011, in the paper's order."""

BUILTIN_MATERIALS: tuple[str, ...] = FABRICS + ("paper", "aluminium", "init_mat", "init_mat1")
"""Every material shipped with the package (file stems in ``clothgrad/data/materials``)."""

MATERIAL_DIR = Path(__file__).resolve().parent.parent / "data" / "materials"
"""The folder of the built-in material files."""

_SI_UNITS = {"density": "kg/m^2", "stretching": "N/m", "bending": "N m"}
_SCALED_UNITS = {"density": "kg/m^2", "stretching": "kN/m", "bending": "1e-4 N m"}
_ORIGINAL_KEYS = ("density", "stretching", "bending")
_PROJECT_KEYS = (
    "format", "name", "description", "units", "density", "stretching", "bending", "scaled_units"
)


@dataclass(frozen=True, eq=False)
class RawMaterial:
    """A material exactly as its file states it (no scene multipliers applied).

    The arrays are read-only float64 copies; equality is identity (compare the arrays).
    Negative table entries are legitimate: the measured fabrics have some, and the lookup clamps
    the interpolated value at 0.

    Attributes:
        density: Area density [kg/m^2], > 0.
        stretching: Stretching table, shape [6, 4]; N/m, or kN/m when ``scaled_units``.
        bending: Bending table, shape [3, 5]; N·m, or 1e-4 N·m when ``scaled_units``.
        scaled_units: Whether the tables are in DiffSim's scaled units.
        name: Built-in name or file, for messages.
    """

    density: float
    stretching: np.ndarray
    bending: np.ndarray
    scaled_units: bool = False
    name: str = "<material>"

    def __post_init__(self) -> None:
        density = _finite_number(self.density, "density", self.name)
        if density <= 0:
            raise ValueError(f"{self.name}: density must be > 0 kg/m^2, got {density}")
        object.__setattr__(self, "density", density)
        for key, shape in (("stretching", (6, 4)), ("bending", (3, 5))):
            object.__setattr__(self, key, _table(getattr(self, key), shape, key, self.name))

    def to_si(self) -> RawMaterial:
        """The same material in SI units (N/m, N·m); ``self`` when already SI."""
        if not self.scaled_units:
            return self
        return RawMaterial(
            density=self.density,
            stretching=self.stretching * DIFFSIM_STRETCHING_SCALE,
            bending=self.bending * DIFFSIM_BENDING_SCALE,
            scaled_units=False,
            name=self.name,
        )


def material_names() -> list[str]:
    """The ten measured fabrics, in the paper's order (its Table 2)."""
    return list(FABRICS)


def load_material(name_or_path: str | os.PathLike) -> RawMaterial:
    """Loads a built-in material by name, or a material file.

    Args:
        name_or_path: A built-in name (``"gray-interlock"``, ..., ``"paper"``, ``"aluminium"``,
            ``"init_mat"``, ``"init_mat1"``), or the path of a file in the project's format or
            the original ARCSim/DiffSim format.

    Returns:
        The material as the file states it.

    Raises:
        ValueError: For an unknown name (the message lists the built-in names), an unknown or
            missing key, a wrong table shape, a non-finite number or a density <= 0.
        FileNotFoundError: For a path that does not exist.
    """
    if isinstance(name_or_path, str) and name_or_path in BUILTIN_MATERIALS:
        path = MATERIAL_DIR / f"{name_or_path}.json"
        return _material_from_json(read_jsonc(path), source=str(path), name=name_or_path)
    path = Path(name_or_path)
    if not _looks_like_path(name_or_path) and not path.is_file():
        raise ValueError(
            f"unknown material {name_or_path!r}; built-in materials: "
            f"{', '.join(BUILTIN_MATERIALS)} (or give a path to a material file)"
        )
    if not path.is_file():
        raise FileNotFoundError(f"material file not found: {path}")
    return _material_from_json(read_jsonc(path), source=str(path), name=str(path))


def read_jsonc(path: str | os.PathLike) -> Any:
    """Reads a JSON file that may contain ``//`` comments (as jsoncpp accepts).

    Comments run to the end of the line and are recognised only outside strings. ``NaN`` and
    ``Infinity`` literals and repeated keys in an object are errors.

    Raises:
        ValueError: Naming the file and the position of a syntax error.
    """
    text = Path(path).read_text(encoding="utf-8")
    try:
        return json.loads(
            strip_json_comments(text),
            parse_constant=_reject_constant,
            object_pairs_hook=_unique_keys,
        )
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error


def strip_json_comments(text: str) -> str:
    """Removes ``//`` comments (to the end of the line) outside JSON strings."""
    out: list[str] = []
    i, in_string = 0, False
    while i < len(text):
        char = text[i]
        if in_string:
            if char == "\\":
                out.append(text[i : i + 2])
                i += 2
                continue
            in_string = char != '"'
        elif char == '"':
            in_string = True
        elif text.startswith("//", i):
            end = text.find("\n", i)
            i = len(text) if end < 0 else end
            continue
        out.append(char)
        i += 1
    return "".join(out)


def _reject_constant(name: str) -> None:
    raise ValueError(f"non-finite literal {name} is not allowed")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    result: dict[str, Any] = {}
    for key, value in pairs:
        if key in result:
            raise ValueError(f"key {key!r} appears twice in one object")
        result[key] = value
    return result


def _looks_like_path(name_or_path: str | os.PathLike) -> bool:
    """Whether the argument is meant as a file rather than a built-in name."""
    if not isinstance(name_or_path, str):
        return True
    return name_or_path.endswith(".json") or "/" in name_or_path or os.sep in name_or_path


def _material_from_json(data: Any, *, source: str, name: str) -> RawMaterial:
    """Validates a parsed material file (either format) and builds the material.

    Args:
        data: The parsed JSON.
        source: The file, for messages.
        name: The material's name (built-in name, or the file).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{source}: a material file must hold a JSON object")
    allowed = _PROJECT_KEYS if "format" in data else _ORIGINAL_KEYS
    for key in data:
        if key not in allowed:
            raise ValueError(
                f"{source}: unknown key {key!r}; allowed keys: {', '.join(allowed)}"
            )
    for key in _ORIGINAL_KEYS:
        if key not in data:
            raise ValueError(f"{source}: missing key {key!r}")
    scaled = _project_header(data, source) if "format" in data else False
    return RawMaterial(
        density=data["density"],
        stretching=data["stretching"],
        bending=data["bending"],
        scaled_units=scaled,
        name=name,
    )


def _project_header(data: dict[str, Any], source: str) -> bool:
    """Checks the project format's header fields; returns ``scaled_units``."""
    if data["format"] != FORMAT:
        raise ValueError(f"{source}: format must be {FORMAT!r}, got {data['format']!r}")
    scaled = data.get("scaled_units", False)
    if not isinstance(scaled, bool):
        raise ValueError(f"{source}: scaled_units must be true or false, got {scaled!r}")
    expected_units = _SCALED_UNITS if scaled else _SI_UNITS
    if "units" in data and data["units"] != expected_units:
        raise ValueError(
            f"{source}: units must be {expected_units} when scaled_units is "
            f"{str(scaled).lower()}, got {data['units']}"
        )
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise ValueError(f"{source}: {key} must be a string")
    return scaled


def _finite_number(value: Any, key: str, source: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{source}: {key} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{source}: {key} must be finite, got {value}")
    return float(value)


def _table(value: Any, shape: tuple[int, int], key: str, source: str) -> np.ndarray:
    """A read-only float64 copy of a table, checked for shape, number type and finiteness."""
    if isinstance(value, np.ndarray):
        numeric = value.dtype.kind in "fiu"
    else:
        rows = value if isinstance(value, (list, tuple)) else [value]
        numeric = all(
            isinstance(row, (list, tuple))
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in row)
            for row in rows
        )
    if not numeric:
        raise ValueError(f"{source}: {key} must be a {shape[0]} x {shape[1]} table of numbers")
    try:
        table = np.array(value, dtype=np.float64)
    except ValueError:  # ragged rows
        table = np.empty((len(value), 0))
    if table.shape != shape:
        raise ValueError(f"{source}: {key} must have shape {list(shape)}, got {list(table.shape)}")
    if not np.all(np.isfinite(table)):
        raise ValueError(f"{source}: {key} has non-finite entries")
    table.setflags(write=False)
    return table
