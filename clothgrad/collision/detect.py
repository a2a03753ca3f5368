"""Impacts between the start and the candidate end positions of a step (docs/method.md §3).

Broad phase (BVH over swept boxes, each pair found tested with the CCD's conservative
prefilter in the same traversal) → narrow phase (continuous collision detection for each
vertex–face and edge–edge pair that may hit) → ``Impacts``: for each hit the four vertices (combined
cloth + obstacle numbering), the barycentric weights ``w`` with ``Σ w_k x_k`` the separation
vector, the unit normal ``n`` at the time of impact, oriented toward the side the pair started on,
and the time ``t`` in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from clothgrad.collision.broadphase import BroadPhase, PrimitiveSet
from clothgrad.collision.ccd import ccd_edge_edge_detailed, ccd_vertex_face_detailed
from clothgrad.collision.proximity import edge_edge, point_triangle


@dataclass
class Impacts:
    """A set of impacts.

    Attributes:
        vertices: Combined-numbering vertex indices, int64 [K, 4] (vertex–face: point, a, b, c;
            edge–edge: a0, a1, b0, b1).
        weights: Weights w [K, 4]: ``Σ_k w_k x_k`` is the separation vector [m].
        normal: Unit normals [K, 3], with ``n · Σ w_k x_k(0) >= 0`` (the starting side).
        time: Time of impact in [0, 1] (fraction of the step), [K].
        edge_edge: True for edge–edge impacts, bool [K].
        pair: The two primitives, int64 [K, 2]: (vertex, face) or (edge, edge) in the
            combined numbering; with ``edge_edge`` it identifies the impact across passes.
    """

    vertices: torch.Tensor
    weights: torch.Tensor
    normal: torch.Tensor
    time: torch.Tensor
    edge_edge: torch.Tensor
    pair: torch.Tensor

    def keys(self) -> list[tuple[bool, int, int]]:
        """One hashable identity per impact: (edge_edge, first primitive, second primitive)."""
        return list(zip(self.edge_edge.tolist(), self.pair[:, 0].tolist(), self.pair[:, 1].tolist()))

    def select(self, rows: torch.Tensor) -> "Impacts":
        """The impacts at ``rows`` (indices or a mask)."""
        return Impacts(*(getattr(self, name)[rows] for name in _FIELDS))

    @property
    def count(self) -> int:
        return int(self.vertices.shape[0])

    @staticmethod
    def concatenate(parts: list["Impacts"]) -> "Impacts":
        return Impacts(*(torch.cat([getattr(p, name) for p in parts]) for name in _FIELDS))


_FIELDS = ("vertices", "weights", "normal", "time", "edge_edge", "pair")


class ImpactDetector:
    """Finds impacts of one primitive set (broad phase trees kept between calls).

    Args:
        primitives: Cloth and obstacle faces and edges in the combined numbering.
        proximity_thickness: The thickness of the ``close_pairs`` calls that follow impact
            searches (a simulator's repulsion thickness) [m]: a full ``find`` (``moved=None``)
            then also collects, in the same broad-phase traversal, the close candidates at its
            end positions, and a ``close_pairs`` call at this thickness starts from them
            instead of a broad phase of its own, searching again only around the vertices that
            moved since (the collision response's; ``BroadPhase.close_candidates``): on the
            289-vertex wind mesh ~1 ms a step, on the crumpled 64 × 64 pyramid 2.4 s → 1.0 s in
            25 steps. The pairs are the same, in the same order. ``None``: every
            ``close_pairs`` has its own.
    """

    def __init__(self, primitives: PrimitiveSet, *, proximity_thickness: float | None = None):
        self.primitives = primitives
        self.broad_phase = BroadPhase(primitives)
        self.proximity_thickness = proximity_thickness
        self._close_at_end: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def find(self, x0: torch.Tensor, x1: torch.Tensor, thickness: float, *, moved: torch.Tensor | None = None) -> Impacts:
        """Impacts of the straight-line motion from ``x0`` to ``x1`` ([N, 3] m, combined numbering).

        Args:
            x0, x1: Start and end positions of all vertices [m], [N, 3].
            thickness: Contact distance δ [m]: a pair closer than δ at some t is an impact.
            moved: Optional mask [N] of the vertices whose motion changed since a previous call
                with the same ``x0``: only pairs touching one of them are tested (the others'
                motion, hence their result, is unchanged).
        """
        p = self.primitives
        # only pairs that pass the conservative CCD prefilter reach the full CCD
        if moved is None and self.proximity_thickness is not None:
            vertex_face, edge_edge, *close = self.broad_phase.impact_candidates(
                x0, x1, thickness, close_thickness=self.proximity_thickness,
            )
            self._close_at_end = (x1.detach().clone(), *close)
        else:
            vertex_face, edge_edge = self.broad_phase.impact_candidates(x0, x1, thickness, moved=moved)
        faces, edges = p.faces.long(), p.edges.long()
        vf_vertices = torch.cat([vertex_face[:, :1], faces[vertex_face[:, 1]]], dim=1)
        ee_vertices = torch.cat([edges[edge_edge[:, 0]], edges[edge_edge[:, 1]]], dim=1)
        parts = [
            self._narrow(vf_vertices, vertex_face, x0, x1, thickness, edge=False),
            self._narrow(ee_vertices, edge_edge, x0, x1, thickness, edge=True),
        ]
        return Impacts.concatenate(parts)

    def retest(self, impacts: Impacts, x0: torch.Tensor, x1: torch.Tensor, thickness: float) -> Impacts:
        """The narrow phase again for the pairs of ``impacts`` only (e.g. at another thickness):
        the ones that come within ``thickness`` during the motion from ``x0`` to ``x1``."""
        ee = impacts.edge_edge
        return Impacts.concatenate([
            self._narrow(impacts.vertices[~ee], impacts.pair[~ee], x0, x1, thickness, edge=False),
            self._narrow(impacts.vertices[ee], impacts.pair[ee], x0, x1, thickness, edge=True),
        ])

    def close_pairs(self, x: torch.Tensor, thickness: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Vertex–face and edge–edge pairs closer than ``thickness`` at positions ``x``.

        Args:
            x: Positions of all (cloth then obstacle) vertices [m], [N, 3].
            thickness: Distance bound [m].

        Returns:
            ``(vertices [P, 4], edge_edge bool [P], pair [P, 2])`` as in ``Impacts``.
        """
        p = self.primitives
        # the prefilter only drops pairs provably farther apart; the distances below decide
        stored = self._close_at_end if thickness == self.proximity_thickness else None
        vertex_face, edge_pairs = self.broad_phase.close_candidates(x, thickness, known=stored)
        faces, edges = p.faces.long(), p.edges.long()
        vf = torch.cat([vertex_face[:, :1], faces[vertex_face[:, 1]]], dim=1)
        ee = torch.cat([edges[edge_pairs[:, 0]], edges[edge_pairs[:, 1]]], dim=1)
        with torch.no_grad():
            near_vf = point_triangle(x[vf]).distance < thickness if vf.shape[0] else torch.zeros(0, dtype=torch.bool, device=x.device)
            near_ee = edge_edge(x[ee]).distance < thickness if ee.shape[0] else torch.zeros(0, dtype=torch.bool, device=x.device)
        vertices = torch.cat([vf[near_vf], ee[near_ee]])
        kind = torch.cat([torch.zeros(int(near_vf.sum()), dtype=torch.bool), torch.ones(int(near_ee.sum()), dtype=torch.bool)])
        pair = torch.cat([vertex_face[near_vf], edge_pairs[near_ee]])
        return vertices, kind.to(x.device), pair

    @staticmethod
    def _narrow(
        vertices: torch.Tensor, pair: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor, thickness: float, *, edge: bool
    ) -> Impacts:
        ccd = ccd_edge_edge_detailed if edge else ccd_vertex_face_detailed
        if vertices.shape[0]:
            # the narrow phase always runs in float64 (robustness of the cubic's roots)
            result = ccd(x0[vertices].double(), x1[vertices].double(), thickness=thickness)
            hit = result.hit
            vertices, pair = vertices[hit], pair[hit]
            weights, normal, time = (r[hit].to(x0.dtype) for r in (result.weights, result.normal, result.t))
        else:
            weights = x0.new_zeros(0, 4)
            normal = x0.new_zeros(0, 3)
            time = x0.new_zeros(0)
        # orient every normal toward the side the pair started on
        start_gap = (weights[:, :, None] * x0[vertices]).sum(1)
        flip = (start_gap * normal).sum(1) < 0
        normal = torch.where(flip[:, None], -normal, normal)
        kind = torch.full((vertices.shape[0],), edge, dtype=torch.bool, device=x0.device)
        return Impacts(vertices=vertices, weights=weights, normal=normal, time=time, edge_edge=kind, pair=pair)
