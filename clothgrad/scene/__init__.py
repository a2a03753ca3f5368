"""Scenes: typed specifications, the ARCSim/DiffSim JSON loader and the built-in scenes."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from clothgrad.scene.builtin import BUILTIN_SCENES
from clothgrad.scene.loader import load_scene_file
from clothgrad.scene.spec import (
    ClothSpec,
    HandleSpec,
    MagicSpec,
    MaterialSpec,
    Motion,
    ObstacleSpec,
    Scene,
    Transform,
    WindSpec,
)

__all__ = [
    "ClothSpec",
    "HandleSpec",
    "MagicSpec",
    "MaterialSpec",
    "Motion",
    "ObstacleSpec",
    "Scene",
    "Transform",
    "WindSpec",
    "load_scene",
    "load_scene_file",
    "scene_names",
]


def scene_names() -> list[str]:
    """The names of the built-in scenes."""
    return list(BUILTIN_SCENES)


def load_scene(name_or_path: str | os.PathLike, **overrides: Any) -> Scene:
    """A built-in scene by name, or a scene file.

    Args:
        name_or_path: A built-in name (:func:`scene_names`: ``"wind"``, ``"pyramid"``,
            ``"basket"``, ``"drop"``) or the path of an ARCSim/DiffSim JSON scene.
        **overrides: For a built-in, its options (``material``, ``resolution``, ``dialect``)
            and ``dt``, ``frame_steps``, ``gravity``, ``wind_velocity``; for a file, ``dialect``
            (default ``"arcsim"``) and the overrides of :func:`load_scene_file`.

    Raises:
        ValueError: For an unknown name (listing the built-in names), option or override, or
            an invalid scene.
        FileNotFoundError: For a missing scene file (or a file it references).
    """
    if isinstance(name_or_path, str) and name_or_path in BUILTIN_SCENES:
        return BUILTIN_SCENES[name_or_path](**overrides)
    if isinstance(name_or_path, str) and not (
        name_or_path.endswith(".json") or os.sep in name_or_path or "/" in name_or_path
        or Path(name_or_path).is_file()
    ):
        raise ValueError(
            f"unknown scene {name_or_path!r}; built-in scenes: {', '.join(BUILTIN_SCENES)} "
            "(or give the path of a JSON scene file)"
        )
    return load_scene_file(name_or_path, **overrides)
