"""The test-side intersection checker itself: it sees a piercing and ignores separated meshes."""

from __future__ import annotations

import numpy as np

from intersections import count_intersections


def test_checker_finds_a_piercing_edge_and_ignores_a_separated_one():
    """A triangle pierced by another's edge counts; the same triangle lifted away does not."""
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    other = np.array([[0.2, 0.2, -0.5], [0.2, 0.2, 0.5], [0.8, 0.8, 0.5]], dtype=float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    assert count_intersections(np.concatenate([tri, other]), faces) >= 1
    assert count_intersections(np.concatenate([tri, other + [0, 0, 1.0]]), faces) == 0


def test_checker_sees_cloth_through_an_obstacle():
    """A cloth triangle passing through an obstacle square counts as an intersection."""
    cloth = np.array([[0.2, 0.2, -0.1], [0.4, 0.2, 0.1], [0.2, 0.4, 0.1]], dtype=float)
    obstacle = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    assert count_intersections(cloth, np.array([[0, 1, 2]]), obstacle, np.array([[0, 1, 2], [0, 2, 3]])) >= 1
    assert count_intersections(cloth + [0, 0, 1], np.array([[0, 1, 2]]), obstacle, np.array([[0, 1, 2], [0, 2, 3]])) == 0
