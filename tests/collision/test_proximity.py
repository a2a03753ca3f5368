"""Closest points of vertex–face and edge–edge pairs against dense brute-force sampling."""

from __future__ import annotations

import torch

from clothgrad.collision.proximity import edge_edge, point_triangle

F64 = torch.float64


def random_pairs(count: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(count, 4, 3, generator=g, dtype=F64)


def test_point_triangle_distance_is_the_minimum_over_the_triangle():
    """The closest point lies on the triangle and no sampled triangle point is closer."""
    x = random_pairs(200, 0)
    result = point_triangle(x)
    u = torch.linspace(0, 1, 121, dtype=F64)
    bu, bv = torch.meshgrid(u, u, indexing="ij")
    keep = (bu + bv) <= 1
    bu, bv = bu[keep], bv[keep]
    p, a, b, c = x.unbind(1)
    samples = a[:, None] + bu[None, :, None] * (b - a)[:, None] + bv[None, :, None] * (c - a)[:, None]
    brute = (samples - p[:, None]).norm(dim=2).min(dim=1).values
    assert (result.distance <= brute + 1e-12).all()
    assert (brute - result.distance <= 2e-2 * (b - a).norm(dim=1).max()).all()
    bary = -result.weights[:, 1:]
    assert (bary >= -1e-12).all() and torch.allclose(bary.sum(1), torch.ones(200, dtype=F64))
    gap = (result.weights[:, :, None] * x).sum(1)
    torch.testing.assert_close((gap * result.normal).sum(1), result.distance)


def test_segment_distance_is_the_minimum_over_both_segments():
    """The closest points lie on both segments and no sampled pair is closer."""
    x = random_pairs(200, 1)
    result = edge_edge(x)
    s = torch.linspace(0, 1, 201, dtype=F64)
    a0, a1, b0, b1 = x.unbind(1)
    pa = a0[:, None] + s[None, :, None] * (a1 - a0)[:, None]
    pb = b0[:, None] + s[None, :, None] * (b1 - b0)[:, None]
    brute = (pa[:, :, None] - pb[:, None, :]).norm(dim=3).flatten(1).min(dim=1).values
    assert (result.distance <= brute + 1e-12).all()
    assert (brute - result.distance <= 1e-2 * x.norm(dim=2).max()).all()
    w = result.weights
    assert ((w[:, :2] >= -1e-12) & (w[:, 2:] <= 1e-12)).all()


def test_parallel_segments_and_a_point_above_the_interior():
    """Degenerate cases: parallel segments 1 apart; a point 2 above a triangle's interior."""
    parallel = torch.tensor([[[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [2, 1, 0]]], dtype=F64)
    assert torch.allclose(edge_edge(parallel).distance, torch.tensor([1.0], dtype=F64))
    above = torch.tensor([[[0.2, 0.2, 2.0], [0, 0, 0], [1, 0, 0], [0, 1, 0]]], dtype=F64)
    r = point_triangle(above)
    assert torch.allclose(r.distance, torch.tensor([2.0], dtype=F64))
    torch.testing.assert_close(r.normal, torch.tensor([[0.0, 0.0, 1.0]], dtype=F64))
