"""Impact constraints as differentiable functions of the positions (paper §3.3–3.4; docs/method.md §4, §5.5).

An impact found by the CCD between start positions ``s`` and end positions ``e`` (the iterate of
the impact-zone pass that found it) has a time ``t``, weights ``w`` and a unit normal ``n`` at the
positions ``y = (1 − t) s + t e``. Its constraint on the zone's new positions ``z`` is
``n · Σ_k w_k z_k >= δ``, i.e. one row of ``G z + h <= 0`` with ``G_k = −w_k nᵀ`` for cloth
vertices and the obstacle vertices' terms moved into ``h``.

The forward values are exactly the detector's. The derivatives are those of the geometry:

- ``t`` through the implicit-function derivative of ``D(y(t)) = δ_detect`` (``D`` the distance of
  the two primitives; ``impact_time_gradient``); ``t = 0`` (a pair already that close at the
  start) stays 0 under small perturbations and has no derivative;
- ``w`` and ``n`` through the closest-point formulas evaluated at ``y``.

With ``time_gradient=False`` the impact time is a constant (the original code's cut; the
ablation experiment measures the difference).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from clothgrad.collision.ccd import impact_time_gradient
from clothgrad.collision.detect import Impacts
from clothgrad.collision.proximity import closest_points


@dataclass
class ImpactGeometry:
    """Differentiable weights [K, 4] and unit normals [K, 3] of K impacts (values as detected)."""

    weights: torch.Tensor
    normal: torch.Tensor

    @staticmethod
    def concatenate(parts: list["ImpactGeometry"]) -> "ImpactGeometry":
        return ImpactGeometry(torch.cat([p.weights for p in parts]), torch.cat([p.normal for p in parts]))

    def select(self, rows: torch.Tensor) -> "ImpactGeometry":
        return ImpactGeometry(self.weights[rows], self.normal[rows])


def impact_geometry(
    impacts: Impacts,
    start: torch.Tensor,
    end: torch.Tensor,
    detection_thickness: float,
    *,
    time_gradient: bool = True,
) -> ImpactGeometry:
    """Weights and normals of impacts as functions of the positions they were detected with.

    Args:
        impacts: Impacts detected between ``start`` and ``end``.
        start: Positions of all (cloth then obstacle) vertices at the start of the step [m], [N, 3].
        end: End positions of the detection pass [m], [N, 3].
        detection_thickness: The thickness the CCD ran with [m].
        time_gradient: Differentiate the impact time (``False``: held constant).

    Returns:
        The geometry, equal in value to ``impacts.weights`` and ``impacts.normal``.
    """
    vertices = impacts.vertices
    s, e = start[vertices], end[vertices]
    t = impacts.time.to(s.dtype)
    if time_gradient:
        t = t + _time_variation(impacts, s, e, detection_thickness)
    y = (1.0 - t)[:, None, None] * s + t[:, None, None] * e
    closest = closest_points(y, impacts.edge_edge)
    weights = closest.weights
    # touching primitives (as the CCD decides: separation <= 1e-9 of the largest coordinate) have
    # the triangle's normal or e_A × e_B, not the (vanishing) separation direction
    touching = closest.distance.detach() <= 1e-9 * y.detach().abs().amax((1, 2))
    normal = torch.where(touching[:, None], _contact_normal(y, impacts.edge_edge), closest.normal)
    # the detector's values, the closest-point formulas' derivatives (the detector oriented its
    # normals toward the starting side; the formulas' normal points from B to A)
    orientation = torch.sign((impacts.normal * normal.detach()).sum(1, keepdim=True))
    return ImpactGeometry(
        weights=impacts.weights + (weights - weights.detach()),
        normal=impacts.normal + orientation * (normal - normal.detach()),
    )


def _contact_normal(y: torch.Tensor, edge_edge_rows: torch.Tensor) -> torch.Tensor:
    """Unit normal of touching primitives [N, 3]: e_A × e_B for edge–edge rows (a0, a1, b0, b1),
    the triangle's normal for vertex–face rows (p, a, b, c)."""
    edges = torch.linalg.cross(y[:, 1] - y[:, 0], y[:, 3] - y[:, 2])
    face = torch.linalg.cross(y[:, 2] - y[:, 1], y[:, 3] - y[:, 1])
    return _unit(torch.where(edge_edge_rows[:, None], edges, face))


def _unit(v: torch.Tensor) -> torch.Tensor:
    """Rows of ``v`` [N, 3] scaled to unit length (zero rows stay zero, with zero derivative)."""
    length = v.norm(dim=1, keepdim=True)
    return torch.where(length > 0, v / torch.where(length > 0, length, torch.ones_like(length)), torch.zeros_like(v))


def _time_variation(impacts: Impacts, s: torch.Tensor, e: torch.Tensor, thickness: float) -> torch.Tensor:
    """A zero-valued [K] tensor whose derivative is ``∂t/∂(s, e)`` (0 where ``t = 0``).

    A tangential contact (the distance touching the thickness with zero slope) has no finite
    derivative of ``t``; such rows (non-finite ``∂t``) keep their time constant.
    """
    variation = s.new_zeros(impacts.count)
    moving = impacts.time > 0
    for kind, mask in (("vf", ~impacts.edge_edge & moving), ("ee", impacts.edge_edge & moving)):
        rows = mask.nonzero()[:, 0]
        if not rows.numel():
            continue
        s_rows, e_rows = s[rows], e[rows]
        grad = impact_time_gradient(
            s_rows.detach().double(), e_rows.detach().double(), impacts.time[rows].double(), kind, thickness=thickness
        ).to(s.dtype)
        grad = torch.where(torch.isfinite(grad).flatten(1).all(1)[:, None, None, None], grad, 0.0)
        change = (grad[:, 0] * (s_rows - s_rows.detach())).sum((1, 2)) + (grad[:, 1] * (e_rows - e_rows.detach())).sum((1, 2))
        variation = variation.index_put((rows,), change)
    return variation


@dataclass
class ZoneConstraints:
    """``G z + h <= 0`` of one zone by its nonzeros: row j of ``G`` [m, 3 n] has ``values[j, k, :]``
    in the columns ``3 · local[verts[j, k]] + (0, 1, 2)`` of its cloth vertices k.

    Attributes:
        rows, columns: Row and column of each nonzero of ``G``, int64 [N] (sorted by row, then
            column: CSR order; no duplicates, the four vertices of an impact being distinct).
        values: The nonzeros [N] (differentiable).
        h: Offsets [m] (differentiable).
        shape: ``(m, 3 n)``.
    """

    rows: torch.Tensor
    columns: torch.Tensor
    values: torch.Tensor
    h: torch.Tensor
    shape: tuple[int, int]

    def dense(self) -> torch.Tensor:
        """``G`` as a dense [m, 3 n] tensor (differentiable)."""
        return self.values.new_zeros(self.shape).index_put((self.rows, self.columns), self.values)


def zone_constraints(
    impacts: Impacts,
    geometry: ImpactGeometry,
    local: torch.Tensor,
    obstacle_end: torch.Tensor,
    thickness: float,
    zone_size: int,
) -> ZoneConstraints:
    """``G`` [m, 3 n] and ``h`` [m] of one zone: ``G z + h <= 0`` ⇔ ``n · Σ_k w_k z_k >= δ``.

    Args:
        impacts: The zone's m impacts.
        geometry: Their differentiable weights and normals.
        local: Zone-local index of every cloth vertex (−1 outside the zone), int64 [V].
        obstacle_end: Obstacle positions at the end of the step [m], [Vo, 3] (fixed in the QP).
        thickness: Impact thickness δ [m].
        zone_size: n, the zone's cloth vertex count.
    """
    vertex_count = local.shape[0]
    verts = impacts.vertices
    weights, normal = geometry.weights, geometry.normal
    m = verts.shape[0]
    free = verts < vertex_count
    contribution = -(weights[:, :, None] * normal[:, None, :])  # [m, 4, 3]
    row = torch.arange(m, device=verts.device)[:, None, None].expand(-1, 4, 3)
    column = 3 * local[verts.clamp(max=vertex_count - 1)][:, :, None] + torch.arange(3, device=verts.device)
    keep = free[:, :, None].expand(-1, 4, 3)
    rows, columns, values = row[keep], column[keep], contribution[keep]
    order = torch.argsort(rows * (3 * zone_size) + columns)
    padded = torch.cat([obstacle_end.new_zeros(vertex_count, 3), obstacle_end])
    fixed_term = (weights * (normal[:, None, :] * padded[verts]).sum(-1) * (~free)).sum(1)
    return ZoneConstraints(
        rows=rows[order], columns=columns[order], values=values[order], h=thickness - fixed_term,
        shape=(m, 3 * zone_size),
    )
