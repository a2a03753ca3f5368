"""Transforms and scripted motions (ARCSim ``transform`` objects and ``motions`` splines).

Also the small checks of JSON values that the scene loader shares with the transform parser.
Every check takes ``where``, the key path of the value (``"cloths[0].transform.rotate"``), and
raises ``ValueError`` naming it; the loader adds the file.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from clothgrad.scene.spec import Motion, Transform

_TRANSFORM_KEYS = ("scale", "rotate", "translate")
_MOTION_KEY_KEYS = ("time", "transform")


def parse_transform(d: Any, *, where: str) -> Transform:
    """Parses an ARCSim transform ``{"scale", "rotate", "translate"}`` (all optional).

    ``rotate`` is ``[degrees, ax, ay, az]`` (the axis is normalised); the result maps
    ``x' = translate + scale * R x``.

    Args:
        d: The parsed JSON object.
        where: Key path of the object, for messages.

    Raises:
        ValueError: For an unknown key, a non-positive scale, a zero rotation axis or a value of
            the wrong type.
    """
    translate, quaternion, scale = _transform_parts(d, where=where)
    return Transform(translate=translate, rotation=quaternion_to_matrix(quaternion), scale=scale)


def motion_from_keys(keys: Any, *, where: str) -> Motion:
    """Parses an ARCSim motion: a list of spline keys ``{"time": t, "transform": {...}}``.

    Consecutive key quaternions are put in the same hemisphere (``q`` and ``−q`` are the same
    rotation), so that interpolation takes the short way.

    Args:
        keys: The parsed JSON list.
        where: Key path of the list, for messages.

    Raises:
        ValueError: For an empty list, a missing or unknown key, or times that do not strictly
            increase.
    """
    if not isinstance(keys, list) or not keys:
        raise ValueError(f"{where}: a motion must be a non-empty list of keys")
    times, translations, rotations, scales = [], [], [], []
    for i, key in enumerate(keys):
        key_where = f"{where}[{i}]"
        check_keys(key, _MOTION_KEY_KEYS, where=key_where, required=_MOTION_KEY_KEYS)
        times.append(as_number(key["time"], where=f"{key_where}.time"))
        translate, quaternion, scale = _transform_parts(
            key["transform"], where=f"{key_where}.transform"
        )
        if rotations and np.dot(rotations[-1], quaternion) < 0:
            quaternion = -quaternion
        translations.append(translate)
        rotations.append(quaternion)
        scales.append(scale)
    if np.any(np.diff(times) <= 0):
        raise ValueError(f"{where}: key times must strictly increase, got {times}")
    return Motion(
        times=np.array(times),
        translations=np.array(translations),
        rotations=np.array(rotations),
        scales=np.array(scales),
    )


def evaluate_motion(motion: Motion, time: float) -> Transform:
    """The transform of a motion at ``time`` [s].

    Each component (translation, quaternion, scale) is a cubic Hermite spline through the keys
    with Catmull-Rom tangents ``m_i = (p_{i+1} − p_{i−1}) / (t_{i+1} − t_{i−1})`` inside and zero
    tangents at the first and last key, as ARCSim fills in key velocities (so a two-key motion
    eases in and out: ``p0 + (3 s² − 2 s³)(p1 − p0)``); the quaternion is normalised afterwards.
    Before the first key and after the last the end keys hold.
    """
    values = np.concatenate(
        [motion.translations, motion.rotations, motion.scales[:, None]], axis=1
    )  # [K, 8]
    times = motion.times
    if time <= times[0] or len(times) == 1:
        point = values[0]
    elif time >= times[-1]:
        point = values[-1]
    else:
        point = _hermite(times, values, time)
    quaternion = point[3:7] / np.linalg.norm(point[3:7])
    return Transform(
        translate=point[:3], rotation=quaternion_to_matrix(quaternion), scale=float(point[7])
    )


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = quaternion
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def check_keys(
    d: Any, allowed: Sequence[str], *, where: str, required: Sequence[str] = ()
) -> dict[str, Any]:
    """Checks that ``d`` is a JSON object with only ``allowed`` keys and all ``required`` ones.

    Args:
        d: The parsed JSON value.
        allowed: The keys it may have.
        where: Key path of the object (``""`` at the top level).
        required: The keys it must have.

    Returns:
        ``d``.

    Raises:
        ValueError: Naming the full key path of an unknown or missing key and the allowed keys.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where or 'the file'}: must be a JSON object, got {_describe(d)}")
    for key in d:
        if key not in allowed:
            raise ValueError(
                f"unknown key {key_path(where, key)!r}; allowed keys: {', '.join(allowed)}"
            )
    for key in required:
        if key not in d:
            raise ValueError(f"missing key {key_path(where, key)!r}")
    return d


def key_path(where: str, key: str) -> str:
    """``where.key`` (or ``key`` at the top level)."""
    return f"{where}.{key}" if where else key


def as_number(
    value: Any, *, where: str, minimum: float | None = None, positive: bool = False
) -> float:
    """A finite JSON number as float, optionally ``>= minimum`` or ``> 0``.

    Raises:
        ValueError: Naming ``where`` for a non-number (``true``/``false`` included), a non-finite
            value or one out of range.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}: must be a number, got {_describe(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{where}: must be finite, got {number}")
    if positive and number <= 0:
        raise ValueError(f"{where}: must be > 0, got {number}")
    if minimum is not None and number < minimum:
        raise ValueError(f"{where}: must be >= {minimum}, got {number}")
    return number


def as_vector(value: Any, *, where: str, size: int = 3) -> np.ndarray:
    """A JSON list of ``size`` finite numbers as a float64 array [size].

    Raises:
        ValueError: Naming ``where`` for a wrong length or a bad entry.
    """
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) != size:
        raise ValueError(f"{where}: must be a list of {size} numbers, got {_describe(value)}")
    return np.array([as_number(x, where=f"{where}[{i}]") for i, x in enumerate(value)])


def _transform_parts(d: Any, *, where: str) -> tuple[np.ndarray, np.ndarray, float]:
    """``(translate [3] m, unit quaternion (w, x, y, z) [4], scale)`` of a transform object."""
    check_keys(d, _TRANSFORM_KEYS, where=where)
    scale = as_number(d.get("scale", 1.0), where=f"{where}.scale", positive=True)
    translate = as_vector(d.get("translate", [0.0, 0.0, 0.0]), where=f"{where}.translate")
    quaternion = np.array([1.0, 0.0, 0.0, 0.0])
    if "rotate" in d:
        degrees, *axis = as_vector(d["rotate"], where=f"{where}.rotate", size=4)
        norm = float(np.linalg.norm(axis))
        if norm == 0:
            raise ValueError(f"{where}.rotate: the rotation axis is zero")
        half = math.radians(degrees) / 2
        quaternion = np.array([math.cos(half), *(math.sin(half) * np.array(axis) / norm)])
    return translate, quaternion, scale


def _hermite(times: np.ndarray, values: np.ndarray, time: float) -> np.ndarray:
    """Hermite interpolation of ``values`` [K, C] at ``times[0] < time < times[-1]``:
    Catmull-Rom tangents at inner keys, zero at the end keys."""
    tangents = np.zeros_like(values)
    tangents[1:-1] = (values[2:] - values[:-2]) / (times[2:] - times[:-2])[:, None]
    i = int(np.searchsorted(times, time, side="right")) - 1
    h = times[i + 1] - times[i]
    s = (time - times[i]) / h
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return (
        h00 * values[i]
        + h10 * h * tangents[i]
        + h01 * values[i + 1]
        + h11 * h * tangents[i + 1]
    )


def _describe(value: Any) -> str:
    """A short description of a JSON value for messages."""
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type(value).__name__} {text}"
