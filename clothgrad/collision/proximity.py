"""Closest points of vertex–face and edge–edge pairs at one instant (torch, differentiable).

Used for the repulsion (proximity) forces: for each pair, weights ``w`` such that ``Σ_k w_k x_k``
is the vector from the closest point of B (triangle, second edge) to that of A (point, first
edge), its length ``d`` and the unit normal ``n`` along it. Closest points follow Ericson,
*Real-Time Collision Detection* (2005), §5.1.5 (point–triangle, by Voronoi region) and §5.1.9
(segment–segment, clamped parameters).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class ClosestPoints:
    """Closest-point data of N pairs.

    Attributes:
        weights: [N, 4]; ``Σ_k w_k x_k`` = closest point of A − closest point of B.
        distance: Distance d [m], [N].
        normal: Unit vector from B to A [N, 3] (arbitrary unit vector where d = 0).
    """

    weights: torch.Tensor
    distance: torch.Tensor
    normal: torch.Tensor


def closest_points(x: torch.Tensor, edge_edge_rows: torch.Tensor) -> ClosestPoints:
    """Closest points of mixed pairs: ``x`` [N, 4, 3] rows are edge–edge where
    ``edge_edge_rows`` (bool [N]) is set, vertex–face elsewhere."""
    weights = x.new_zeros(x.shape[0], 4)
    distance = x.new_zeros(x.shape[0])
    normal = x.new_zeros(x.shape[0], 3)
    for edges, closest in ((False, point_triangle), (True, edge_edge)):
        rows = (edge_edge_rows == edges).nonzero()[:, 0]
        if rows.numel():
            result = closest(x[rows])
            weights = weights.index_put((rows,), result.weights)
            distance = distance.index_put((rows,), result.distance)
            normal = normal.index_put((rows,), result.normal)
    return ClosestPoints(weights=weights, distance=distance, normal=normal)


def point_triangle(x: torch.Tensor) -> ClosestPoints:
    """Closest points of point p and triangle (a, b, c); ``x`` [N, 4, 3] rows (p, a, b, c)."""
    p, a, b, c = x.unbind(1)
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp, cp = p - b, p - c
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    one, zero = torch.ones_like(d1), torch.zeros_like(d1)
    # barycentric (u, v, w) of the closest point, region by region (later regions override)
    denom = va + vb + vc
    safe = torch.where(denom != 0, denom, one)
    u, v, w = va / safe, vb / safe, vc / safe  # interior
    edge_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    t_bc = _ratio(d4 - d3, (d4 - d3) + (d5 - d6))
    u, v, w = _pick(edge_bc, (zero, 1 - t_bc, t_bc), (u, v, w))
    edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t_ac = _ratio(d2, d2 - d6)
    u, v, w = _pick(edge_ac, (1 - t_ac, zero, t_ac), (u, v, w))
    edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t_ab = _ratio(d1, d1 - d3)
    u, v, w = _pick(edge_ab, (1 - t_ab, t_ab, zero), (u, v, w))
    u, v, w = _pick((d6 >= 0) & (d5 <= d6), (zero, zero, one), (u, v, w))
    u, v, w = _pick((d3 >= 0) & (d4 <= d3), (zero, one, zero), (u, v, w))
    u, v, w = _pick((d1 <= 0) & (d2 <= 0), (one, zero, zero), (u, v, w))
    weights = torch.stack([one, -u, -v, -w], dim=1)
    return _finish(weights, x)


def edge_edge(x: torch.Tensor) -> ClosestPoints:
    """Closest points of segments (a0, a1) and (b0, b1); ``x`` [N, 4, 3] rows (a0, a1, b0, b1)."""
    p1, q1, p2, q2 = x.unbind(1)
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = _dot(d1, d1), _dot(d2, d2), _dot(d2, r)
    c, b = _dot(d1, r), _dot(d1, d2)
    denom = a * e - b * b
    s = torch.where(denom > 1e-14 * a * e, _clamp01(_ratio(b * f - c * e, denom)), torch.zeros_like(a))
    t = _ratio(b * s + f, e)
    # t outside [0, 1]: clamp it and recompute s
    s = torch.where(t < 0, _clamp01(_ratio(-c, a)), torch.where(t > 1, _clamp01(_ratio(b - c, a)), s))
    t = _clamp01(t)
    weights = torch.stack([1 - s, s, -(1 - t), -t], dim=1)
    return _finish(weights, x)


def _finish(weights: torch.Tensor, x: torch.Tensor) -> ClosestPoints:
    gap = (weights[:, :, None] * x).sum(1)
    distance = gap.norm(dim=1)
    safe = torch.where(distance > 0, distance, torch.ones_like(distance))
    normal = torch.where((distance > 0)[:, None], gap / safe[:, None], torch.tensor([0.0, 0.0, 1.0], dtype=x.dtype, device=x.device))
    return ClosestPoints(weights=weights, distance=distance, normal=normal)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def _ratio(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    return num / torch.where(den != 0, den, torch.ones_like(den))


def _clamp01(t: torch.Tensor) -> torch.Tensor:
    return t.clamp(0.0, 1.0)


def _pick(mask, new, old):
    return tuple(torch.where(mask, n, o) for n, o in zip(new, old))
