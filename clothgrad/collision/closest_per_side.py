"""DiffSim's choice of proximity pairs: the closest pair per primitive and side (``diffsim`` dialect).

The original differentiable simulator (ARCSim's proximity code, as DiffSim ships it) does not
repel every close pair. It keeps, for each cloth vertex, edge and face and for each of its two
sides, only the closest partner whose closest points are interior, and turns each kept entry into
one constraint — so a vertex–face pair that is the closest for both its vertex and its face
counts twice. In detail, for a candidate pair at the start positions:

- vertex–face ``(p; y0, y1, y2)``: the face normal ``n = (y1 − y0) × (y2 − y0)`` (skipped when
  ``|n|² < 1e-6`` m⁴, DiffSim's unnormalized version of ARCSim's degeneracy test), the plane
  distance ``|n̂·(p − y0)|`` and barycentric weights; the projection must lie in the triangle
  (weights ≥ −1e-6). The vertex's side is the sign of ``n̂·n_p`` (its cached vertex normal), the
  face's the sign of ``−n̂·n_f`` (its cached face normal);
- edge–edge ``(x0, x1; y0, y1)``: ``n = (x1 − x0) × (y1 − y0)`` (same degeneracy test), the line
  distance and the closest points of the two lines, which must be interior to both edges
  (weights ≥ −1e-6) and lie in each other edge's wedge (``in_wedge`` below). The first edge's
  side is the sign of ``n̂·(n_x0 + n_x1)``, the second's of ``−n̂·(n_y0 + n_y1)``.

The cached normals are those of ``State.geometry_x`` (the original reads them from its last
world-space refresh); vertex normals are ``normalize(Σ_faces e1 × e2 / (2 |e1|² |e2|²))`` over the
incident faces, with ``e1, e2`` the face's edges from the vertex. Obstacle primitives are not free:
they keep no partner of their own. Only pairs within the repulsion thickness matter (the original
collects pairs within twice that, but a pair farther than the thickness exerts nothing, so the
closest pair within the thickness is the one that acts).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

_DEGENERATE_CROSS = 1e-6
"""DiffSim's degeneracy bound on ``|n|²`` of the unnormalized pair normal [m⁴]."""
_INSIDE_TOLERANCE = 1e-6
"""Tolerance of the interior tests on the closest-point weights."""


@dataclass(frozen=True)
class PrimitiveAdjacency:
    """What the side tests need of the combined (cloth then obstacle) primitives.

    Attributes:
        faces: Vertex indices of all faces, int64 [F, 3].
        edges: Vertex indices of all edges ``(n0, n1)``, int64 [E, 2].
        edge_faces: For each edge the face where it runs ``n0 → n1`` and the face where it runs
            ``n1 → n0`` (ARCSim's ``adjf[0]``, ``adjf[1]``), ``-1`` where none, int64 [E, 2].
        vertex_count: Cloth vertices V (vertices ``>= V`` are obstacle vertices).
        face_count: Cloth faces (faces ``>=`` it are obstacle faces).
        edge_count: Cloth edges (edges ``>=`` it are obstacle edges).
    """

    faces: torch.Tensor
    edges: torch.Tensor
    edge_faces: torch.Tensor
    vertex_count: int
    face_count: int
    edge_count: int

    @staticmethod
    def build(faces: np.ndarray, edges: np.ndarray, vertex_count: int, face_count: int, edge_count: int,
              device: torch.device) -> "PrimitiveAdjacency":
        """From the combined faces [F, 3] and edges [E, 2] (int arrays)."""
        faces = np.asarray(faces, dtype=np.int64)
        edges = np.asarray(edges, dtype=np.int64)
        edge_faces = np.full((edges.shape[0], 2), -1, dtype=np.int64)
        if edges.shape[0]:
            index = {(int(a), int(b)): e for e, (a, b) in enumerate(edges)}
            # later faces overwrite earlier ones, as ARCSim's adjacency does on non-manifold edges
            for f, face in enumerate(faces):
                for k in range(3):
                    a, b = int(face[k]), int(face[(k + 1) % 3])
                    if (a, b) in index:
                        edge_faces[index[(a, b)], 0] = f
                    elif (b, a) in index:
                        edge_faces[index[(b, a)], 1] = f
        as_index = lambda a: torch.as_tensor(a, dtype=torch.int64, device=device)  # noqa: E731
        return PrimitiveAdjacency(
            faces=as_index(faces), edges=as_index(edges), edge_faces=as_index(edge_faces),
            vertex_count=vertex_count, face_count=face_count, edge_count=edge_count,
        )


@dataclass
class SelectedPairs:
    """The constraints DiffSim builds from the close pairs.

    Attributes:
        rows: Index of each constraint's pair in the candidate arrays, int64 [K] (a pair kept by
            both of its primitives appears twice).
        weights: Weights [K, 4] with ``Σ_k w_k x_k`` the separation along ``normal`` [m].
        normal: Unit normals [K, 3], oriented so that ``normal · Σ_k w_k x_k >= 0``.
    """

    rows: torch.Tensor
    weights: torch.Tensor
    normal: torch.Tensor


def select_closest_per_side(
    positions: torch.Tensor,
    cached_positions: torch.Tensor,
    vertices: torch.Tensor,
    edge_edge: torch.Tensor,
    pair: torch.Tensor,
    adjacency: PrimitiveAdjacency,
) -> SelectedPairs:
    """DiffSim's proximity constraints among candidate pairs (module docstring).

    Args:
        positions: Start positions of all (cloth then obstacle) vertices [m], [N, 3].
        cached_positions: Positions of the cached normals, same layout [m], [N, 3].
        vertices: Candidate pairs' vertices, int64 [P, 4] (as ``ImpactDetector.close_pairs``).
        edge_edge: Which candidates are edge–edge pairs, bool [P].
        pair: The candidates' primitives (vertex, face) or (edge, edge), int64 [P, 2].
        adjacency: Primitive adjacency of the scene.

    Returns:
        The constraints, their weights and normals (differentiable in ``positions``).
    """
    x = positions[vertices]  # [P, 4, 3]
    weights, normal, distance, valid = _plane_and_line_geometry(x, edge_edge)
    with torch.no_grad():
        face_normal, vertex_normal = _cached_normals(cached_positions.detach(), adjacency)
        n = normal.detach()
        valid = valid & _in_wedges(x.detach(), weights.detach(), edge_edge, pair, face_normal, adjacency)
        keys, rows = _candidate_keys(n, edge_edge, pair, vertices, face_normal, vertex_normal, adjacency)
        keep = valid[rows]
        keys, rows = keys[keep], rows[keep]
        winners = _closest_per_key(keys, distance.detach()[rows], rows)
    sign = torch.where(distance[winners] < 0, -1.0, 1.0).to(positions.dtype)
    return SelectedPairs(rows=winners, weights=weights[winners], normal=sign[:, None] * normal[winners])


def _plane_and_line_geometry(x: torch.Tensor, edge_edge: torch.Tensor):
    """Weights, unit normal, signed distance and validity (non-degenerate, interior) of each
    candidate: the point–plane geometry for vertex–face rows, the line–line one for edge–edge."""
    p, y0, y1, y2 = x.unbind(1)
    # vertex–face: normal of (y0, y1, y2), barycentric weights of the projection of p
    cross_vf = torch.linalg.cross(y1 - y0, y2 - y0)
    # edge–edge (x0, x1; y0, y1) = (p, y0; y1, y2) in the row layout
    a0, a1, b0, b1 = p, y0, y1, y2
    cross_ee = torch.linalg.cross(a1 - a0, b1 - b0)
    cross = torch.where(edge_edge[:, None], cross_ee, cross_vf)
    length_sq = (cross * cross).sum(1)
    degenerate = length_sq < _DEGENERATE_CROSS
    n = cross / torch.where(degenerate, 1.0, length_sq).sqrt()[:, None]

    def stp(u, v, w):
        return (u * torch.linalg.cross(v, w)).sum(1)

    # vertex–face
    c0, c1, c2 = stp(y1 - p, y2 - p, n), stp(y2 - p, y0 - p, n), stp(y0 - p, y1 - p, n)
    total = c0 + c1 + c2
    total = torch.where(total == 0, 1.0, total)
    w_vf = torch.stack([torch.ones_like(c0), -c0 / total, -c1 / total, -c2 / total], dim=1)
    # edge–edge
    e0 = stp(b1 - a1, b0 - a1, n)
    e1 = stp(b0 - a0, b1 - a0, n)
    f0 = stp(b1 - a1, b1 - a0, n)
    f1 = stp(b0 - a0, b0 - a1, n)
    sum_e = torch.where(e0 + e1 == 0, 1.0, e0 + e1)
    sum_f = torch.where(f0 + f1 == 0, 1.0, f0 + f1)
    w_ee = torch.stack([e0 / sum_e, e1 / sum_e, -f0 / sum_f, -f1 / sum_f], dim=1)
    weights = torch.where(edge_edge[:, None], w_ee, w_vf)
    distance = (weights[:, :, None] * x).sum(1).mul(n).sum(1)
    with torch.no_grad():
        bounds = torch.where(edge_edge[:, None], torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=x.dtype, device=x.device),
                             torch.tensor([0.0, -1.0, -1.0, -1.0], dtype=x.dtype, device=x.device))
        signed = weights.detach() * bounds
        inside = torch.where(edge_edge, signed.min(1).values, signed[:, 1:].min(1).values) >= -_INSIDE_TOLERANCE
    return weights, n, distance, inside & ~degenerate


def _cached_normals(cached: torch.Tensor, adjacency: PrimitiveAdjacency) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit face normals [F, 3] of all faces and DiffSim's vertex normals [V, 3] of the cloth."""
    faces = adjacency.faces
    corners = cached[faces]  # [F, 3, 3]
    face_normal = _normalize(torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))
    # all three corners of every cloth face at once, corner-major (corner 0 of every face, then
    # corner 1, then 2: the order of the sums into each vertex)
    cloth = faces[: adjacency.face_count].T
    node = cached[cloth]  # [3, F, 3]
    e1, e2 = node[[1, 2, 0]] - node, node[[2, 0, 1]] - node
    scale = 2 * (e1 * e1).sum(2) * (e2 * e2).sum(2)
    contribution = torch.linalg.cross(e1, e2) / scale[:, :, None]
    vertex_sum = cached.new_zeros(adjacency.vertex_count, 3).index_add_(0, cloth.reshape(-1), contribution.reshape(-1, 3))
    return face_normal, _normalize(vertex_sum)


def _normalize(v: torch.Tensor) -> torch.Tensor:
    length = v.norm(dim=1, keepdim=True)
    return v / torch.where(length == 0, 1.0, length)


def _in_wedges(x, weights, edge_edge, pair, face_normal, adjacency: PrimitiveAdjacency) -> torch.Tensor:
    """ARCSim's ``in_wedge`` for edge–edge rows (True for vertex–face rows): each edge's closest
    point must lie on the inner side of the other edge's adjacent faces."""
    inside = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
    rows = edge_edge.nonzero()[:, 0]
    if rows.numel() == 0:
        return inside
    xr, wr = x[rows], weights[rows]
    point_on_first = (1 - wr[:, 1:2]) * xr[:, 0] + wr[:, 1:2] * xr[:, 1]
    point_on_second = (1 + wr[:, 3:4]) * xr[:, 2] - wr[:, 3:4] * xr[:, 3]
    ok = _in_wedge(point_on_first, pair[rows, 1], xr[:, 2], xr[:, 3], face_normal, adjacency)
    ok &= _in_wedge(point_on_second, pair[rows, 0], xr[:, 0], xr[:, 1], face_normal, adjacency)
    inside[rows] = ok
    return inside


def _in_wedge(point, edge, n0, n1, face_normal, adjacency: PrimitiveAdjacency) -> torch.Tensor:
    """``point`` [K, 3] against edge ``(n0, n1)``'s faces: ``(b − a) · (n_face × (point − a)) >= 0``
    with ``(a, b) = (n0, n1)`` for the face on side 0 and ``(n1, n0)`` on side 1."""
    ok = torch.ones(point.shape[0], dtype=torch.bool, device=point.device)
    for side, (a, b) in enumerate(((n0, n1), (n1, n0))):
        face = adjacency.edge_faces[edge, side]
        has = face >= 0
        normal = face_normal[face.clamp(min=0)]
        value = ((b - a) * torch.linalg.cross(normal, point - a)).sum(1)
        ok &= ~has | (value >= 0)
    return ok


def _candidate_keys(n, edge_edge, pair, vertices, face_normal, vertex_normal, adjacency: PrimitiveAdjacency):
    """One (key, row) entry per free primitive of each candidate; the key encodes the primitive
    kind, its index and the side (0 or 1) the partner lies on."""
    vf = ~edge_edge
    big = 2 * (max(adjacency.vertex_count, adjacency.face_count, adjacency.edge_count) + 1)
    keys, rows = [], []
    rows_all = torch.arange(n.shape[0], device=n.device)

    def add(kind: int, primitive: torch.Tensor, side: torch.Tensor, mask: torch.Tensor) -> None:
        keys.append((kind * big + 2 * primitive + side.long())[mask])
        rows.append(rows_all[mask])

    # vertex–face: the vertex (if cloth) by n·n_p, the face (if cloth) by −n·n_f
    point, face = pair[:, 0], pair[:, 1]
    cloth_point = vf & (point < adjacency.vertex_count)
    side = (n * vertex_normal[torch.where(cloth_point, point, 0)]).sum(1) < 0
    add(0, point, side, cloth_point)
    cloth_face = vf & (face < adjacency.face_count)
    side = (-n * face_normal[torch.where(cloth_face, face, 0)]).sum(1) < 0
    add(1, face, side, cloth_face)
    # edge–edge: each cloth edge by the sum of its vertices' normals
    for column, sign in ((0, 1.0), (1, -1.0)):
        edge = pair[:, column]
        cloth_edge = edge_edge & (edge < adjacency.edge_count)
        ends = torch.where(cloth_edge[:, None], vertices[:, 2 * column: 2 * column + 2], 0)
        edge_normal = vertex_normal[ends[:, 0]] + vertex_normal[ends[:, 1]]
        side = (sign * n * edge_normal).sum(1) < 0
        add(2, edge, side, cloth_edge)
    return torch.cat(keys), torch.cat(rows)


def _closest_per_key(keys: torch.Tensor, distance: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """For each distinct key the row of smallest |distance| (ties: the lowest row), in key order."""
    if keys.numel() == 0:
        return rows
    order = torch.argsort(rows, stable=True)
    order = order[torch.argsort(distance.abs()[order], stable=True)]
    order = order[torch.argsort(keys[order], stable=True)]
    sorted_keys = keys[order]
    first = torch.ones_like(sorted_keys, dtype=torch.bool)
    first[1:] = sorted_keys[1:] != sorted_keys[:-1]
    return rows[order[first]]
