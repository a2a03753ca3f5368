"""Transforms and motion splines (ARCSim ``transform`` and ``motions``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clothgrad.scene.motion import evaluate_motion, motion_from_keys, parse_transform


def _key(time: float, **transform) -> dict:
    return {"time": time, "transform": transform}


def test_rotate_180_about_y_maps_x_to_minus_x():
    """rotate [180, 0, 1, 0] maps (1, 0, 0) to (−1, 0, 0) and keeps y."""
    transform = parse_transform({"rotate": [180, 0, 1, 0]}, where="t")
    np.testing.assert_allclose(
        transform.apply(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])),
        [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        atol=1e-15,
    )


def test_transform_order_is_translate_plus_scale_times_rotation():
    """x' = translate + scale R x: (1, 0, 0) rotated 90° about z, scaled 2, then moved."""
    transform = parse_transform(
        {"scale": 2, "rotate": [90, 0, 0, 1], "translate": [1, 2, 3]}, where="t"
    )
    np.testing.assert_allclose(transform.apply(np.array([[1.0, 0.0, 0.0]])), [[1, 4, 3]],
                               atol=1e-15)


def test_rotation_axis_is_normalised():
    """The rotation axis length does not matter."""
    a = parse_transform({"rotate": [30, 0, 0, 5]}, where="t").rotation
    b = parse_transform({"rotate": [30, 0, 0, 1]}, where="t").rotation
    np.testing.assert_allclose(a, b, atol=1e-15)


def test_empty_transform_is_identity():
    """A transform object without keys is the identity."""
    transform = parse_transform({}, where="t")
    np.testing.assert_array_equal(transform.rotation, np.eye(3))
    assert transform.scale == 1.0 and not transform.translate.any()


@pytest.mark.parametrize(
    "d, fragment",
    [
        ({"rotate": [90, 0, 0, 0]}, "cloths[0].transform.rotate: the rotation axis is zero"),
        ({"rotate": [90, 0, 1]}, "cloths[0].transform.rotate: must be a list of 4 numbers"),
        ({"scale": 0}, "cloths[0].transform.scale: must be > 0"),
        ({"translate": [0, "1", 0]}, "cloths[0].transform.translate[1]: must be a number"),
        ({"shear": 1}, "unknown key 'cloths[0].transform.shear'"),
    ],
)
def test_bad_transforms_raise_naming_the_key(d, fragment):
    """A zero axis, wrong lengths, bad scale or unknown keys raise naming the key path."""
    with pytest.raises(ValueError) as info:
        parse_transform(d, where="cloths[0].transform")
    assert fragment in str(info.value)


def test_two_key_motion_eases_in_and_out_and_holds_at_the_ends():
    """Two keys give ARCSim's zero-end-tangent spline, p0 + (3s² − 2s³)(p1 − p0), between them
    and hold the end keys outside."""
    motion = motion_from_keys(
        [_key(1.0, translate=[0, 0, 0]), _key(3.0, translate=[2, -4, 6])], where="m"
    )
    for time in (1.0, 1.5, 2.0, 2.7, 3.0):
        s = (time - 1.0) / 2.0
        expected = (3 * s**2 - 2 * s**3) * np.array([2.0, -4.0, 6.0])
        np.testing.assert_allclose(evaluate_motion(motion, time).translate, expected,
                                   atol=1e-15)
    np.testing.assert_array_equal(evaluate_motion(motion, 0.0).translate, [0, 0, 0])
    np.testing.assert_array_equal(evaluate_motion(motion, 10.0).translate, [2, -4, 6])


def test_three_key_motion_passes_through_keys_with_catmull_rom_tangent():
    """A 3-key spline passes through its keys; its slope at the middle is (p2 − p0)/(t2 − t0)."""
    points = [[0, 0, 0], [1, 2, 0], [3, 0, 1]]
    times = [0.0, 1.0, 3.0]
    motion = motion_from_keys(
        [_key(t, translate=p, scale=1 + t) for t, p in zip(times, points)], where="m"
    )
    for t, p in zip(times, points):
        state = evaluate_motion(motion, t)
        np.testing.assert_allclose(state.translate, p, atol=1e-15)
        assert state.scale == pytest.approx(1 + t)
    eps = 1e-6
    slope = (
        evaluate_motion(motion, 1 + eps).translate - evaluate_motion(motion, 1 - eps).translate
    ) / (2 * eps)
    # The curvature jumps at a key, so the central difference is only O(eps) accurate.
    np.testing.assert_allclose(slope, (np.array(points[2]) - points[0]) / 3.0, atol=1e-5)


def test_rotation_keys_interpolate_the_short_way():
    """Keys at 0° and 350° about z interpolate through −5°, not 175° (hemisphere alignment)."""
    motion = motion_from_keys(
        [_key(0.0, rotate=[0, 0, 0, 1]), _key(1.0, rotate=[350, 0, 0, 1])], where="m"
    )
    rotation = evaluate_motion(motion, 0.5).rotation
    angle = math.degrees(math.atan2(rotation[1, 0], rotation[0, 0]))
    assert angle == pytest.approx(-5.0, abs=1e-9)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-15)


def test_single_key_motion_is_constant():
    """A motion with one key is that key at every time."""
    motion = motion_from_keys([_key(2.0, translate=[1, 1, 1])], where="m")
    for time in (0.0, 2.0, 5.0):
        np.testing.assert_array_equal(evaluate_motion(motion, time).translate, [1, 1, 1])


def test_transform_at_delegates_to_evaluate_motion():
    """Motion.transform_at(t) equals evaluate_motion(motion, t)."""
    motion = motion_from_keys(
        [_key(0.0, translate=[0, 0, 0]), _key(1.0, translate=[1, 0, 0])], where="m"
    )
    np.testing.assert_array_equal(motion.transform_at(0.25).translate,
                                  evaluate_motion(motion, 0.25).translate)


@pytest.mark.parametrize(
    "keys, fragment",
    [
        ([], "motions[0]: a motion must be a non-empty list"),
        ([_key(1.0), _key(1.0)], "motions[0]: key times must strictly increase"),
        ([{"time": 0}], "missing key 'motions[0][0].transform'"),
        ([{"time": 0, "transform": {}, "velocity": {}}], "unknown key 'motions[0][0].velocity'"),
        ([{"time": "0", "transform": {}}], "motions[0][0].time: must be a number"),
    ],
)
def test_bad_motions_raise_naming_the_key(keys, fragment):
    """Empty motions, non-increasing times and bad keys raise naming the key path."""
    with pytest.raises(ValueError) as info:
        motion_from_keys(keys, where="motions[0]")
    assert fragment in str(info.value)
