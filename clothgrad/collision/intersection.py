"""Static intersection test: does any edge cross a triangle? (Used to reject start states.)

Edge (p, q) crosses triangle (a, b, c) when p and q lie strictly on opposite sides of the
triangle's plane and the line pq passes strictly inside the triangle (the three orientations of
(p, q) with the triangle's edges agree in sign). Candidates come from the BVH broad phase.
"""

from __future__ import annotations

import torch

from clothgrad.collision.broadphase import BroadPhase


def _orient(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    return (torch.linalg.cross(b - a, c - a) * (d - a)).sum(-1)


def edge_face_crossings(broad_phase: BroadPhase, x: torch.Tensor) -> torch.Tensor:
    """All (edge, face) pairs that cross at positions ``x`` [N, 3] (combined numbering), int64 [K, 2]."""
    pairs = broad_phase.edge_face_pairs(x)
    if pairs.shape[0] == 0:
        return pairs
    edges = broad_phase.primitives.edges.long()[pairs[:, 0]]
    faces = broad_phase.primitives.faces.long()[pairs[:, 1]]
    p, q = x[edges[:, 0]], x[edges[:, 1]]
    a, b, c = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
    opposite = _orient(a, b, c, p) * _orient(a, b, c, q) < 0
    o1, o2, o3 = _orient(p, q, a, b), _orient(p, q, b, c), _orient(p, q, c, a)
    inside = ((o1 > 0) & (o2 > 0) & (o3 > 0)) | ((o1 < 0) & (o2 < 0) & (o3 < 0))
    return pairs[opposite & inside]
