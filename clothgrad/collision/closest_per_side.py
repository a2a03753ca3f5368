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
    """What the side tests need of the combined (cloth then obstacle) primitives (host arrays:
    the selection runs in NumPy).

    Attributes:
        faces: Vertex indices of all faces, int64 [F, 3].
        edges: Vertex indices of all edges ``(n0, n1)``, int64 [E, 2].
        edge_faces: For each edge the face where it runs ``n0 → n1`` and the face where it runs
            ``n1 → n0`` (ARCSim's ``adjf[0]``, ``adjf[1]``), ``-1`` where none, int64 [E, 2].
        vertex_count: Cloth vertices V (vertices ``>= V`` are obstacle vertices).
        face_count: Cloth faces (faces ``>=`` it are obstacle faces).
        edge_count: Cloth edges (edges ``>=`` it are obstacle edges).
        corners: Every corner of every cloth face as ``(vertex, next, previous)`` vertex indices,
            grouped by vertex and, within a vertex, in corner-major order (corner 0 of every
            face, then corner 1, then 2: the order of the sums of the vertex normals), int64 [3F', 3].
        corner_start: Where each cloth vertex's corners begin in ``corners``, int64 [V + 1].
    """

    faces: np.ndarray
    edges: np.ndarray
    edge_faces: np.ndarray
    vertex_count: int
    face_count: int
    edge_count: int
    corners: np.ndarray
    corner_start: np.ndarray

    @staticmethod
    def build(faces: np.ndarray, edges: np.ndarray, vertex_count: int, face_count: int,
              edge_count: int) -> "PrimitiveAdjacency":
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
        cloth = faces[:face_count]
        corners = np.concatenate([cloth[:, [k, (k + 1) % 3, (k + 2) % 3]] for k in range(3)])
        corners = corners[np.argsort(corners[:, 0], kind="stable")]
        corner_start = np.zeros(vertex_count + 1, dtype=np.int64)
        np.cumsum(np.bincount(corners[:, 0], minlength=vertex_count), out=corner_start[1:])
        return PrimitiveAdjacency(
            faces=faces, edges=edges, edge_faces=edge_faces,
            vertex_count=vertex_count, face_count=face_count, edge_count=edge_count,
            corners=corners, corner_start=corner_start,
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

    The geometry is differentiable torch; the choice of the kept pairs (normals, wedges, sides,
    the closest per key) runs in NumPy on the host, on the same values: a few dozen primitives
    per step, where each torch operation would cost more than its arithmetic.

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
    weights, normal, degenerate = _plane_and_line_geometry(x, edge_edge)
    host = lambda t: t.detach().cpu().numpy()  # noqa: E731
    winners, sign = _closest_pairs(
        host(x), host(weights), host(normal), host(degenerate), host(edge_edge), host(pair), host(vertices),
        host(cached_positions), adjacency,
    )
    winners = torch.as_tensor(winners, device=positions.device)
    sign = torch.as_tensor(sign, dtype=positions.dtype, device=positions.device)
    return SelectedPairs(rows=winners, weights=weights[winners], normal=sign[:, None] * normal[winners])


def _plane_and_line_geometry(x: torch.Tensor, edge_edge: torch.Tensor):
    """Weights [P, 4], unit normal [P, 3] and degeneracy [P] of each candidate: the point–plane
    geometry for vertex–face rows, the line–line one for edge–edge."""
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
    return weights, n, degenerate


def _closest_pairs(x, weights, normal, degenerate, edge_edge, pair, vertices, cached,
                   adjacency: PrimitiveAdjacency) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the kept constraints, in key order, and the signs (±1) that orient their normals
    (NumPy arrays as ``select_closest_per_side``'s inputs and its geometry's outputs)."""
    distance = _dot(np.sum(weights[:, :, None] * x, axis=1), normal)
    bounds = np.where(edge_edge[:, None], [1.0, 1.0, -1.0, -1.0], [0.0, -1.0, -1.0, -1.0])
    signed = weights * bounds
    inside = np.where(edge_edge, signed.min(1), signed[:, 1:].min(1)) >= -_INSIDE_TOLERANCE
    face_normal, vertex_normal = _cached_normals(cached, edge_edge, pair, vertices, adjacency)
    valid = inside & ~degenerate & _in_wedges(x, weights, edge_edge, pair, face_normal, adjacency)
    keys, rows = _candidate_keys(normal, edge_edge, pair, vertices, face_normal, vertex_normal, adjacency)
    keep = valid[rows]
    keys, rows = keys[keep], rows[keep]
    winners = _closest_per_key(keys, distance[rows], rows)
    return winners, np.where(distance[winners] < 0, -1.0, 1.0)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` along the last axis by torch's kernel (it fuses multiply–adds, so NumPy's own
    cross differs in the last bit: the normals must be those of the torch geometry)."""
    return torch.linalg.cross(torch.from_numpy(a), torch.from_numpy(b)).numpy()


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise ``a · b`` [K] of [K, 3] arrays, summed in order (as torch's ``(a * b).sum(1)``)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _normalize(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` [K, 3] scaled to unit length (zero rows stay zero); torch's norm, as ``_cross``."""
    length = torch.linalg.vector_norm(torch.from_numpy(v), dim=1, keepdim=True).numpy()
    return v / np.where(length == 0, 1.0, length)


def _cached_normals(cached, edge_edge, pair, vertices, adjacency: PrimitiveAdjacency):
    """Unit face normals [F, 3] and DiffSim's vertex normals [V, 3] at the cached positions
    ``cached`` [N, 3], filled in only where the candidates' tests read them (zero elsewhere): the
    cloth faces of vertex–face rows and the faces beside edge–edge rows' edges; the cloth vertices
    of vertex–face rows and the ends of edge–edge rows' cloth edges.

    A vertex normal sums its corners' ``e1 × e2 / (2 |e1|² |e2|²)`` in corner-major order
    (``PrimitiveAdjacency.corners``), as one scatter over all cloth faces would."""
    face_normal = np.zeros((adjacency.faces.shape[0], 3), dtype=cached.dtype)
    vertex_normal = np.zeros((adjacency.vertex_count, 3), dtype=cached.dtype)
    vf_point, vf_face = pair[~edge_edge].T
    ee_pair, ee_vertices = pair[edge_edge], vertices[edge_edge]
    faces = np.unique(np.concatenate([vf_face[vf_face < adjacency.face_count], adjacency.edge_faces[ee_pair].reshape(-1)]))
    faces = faces[faces >= 0]
    if faces.size:
        corners = cached[adjacency.faces[faces]]  # [K, 3, 3]
        face_normal[faces] = _normalize(_cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))
    cloth_edge_ends = ee_vertices[np.repeat(ee_pair < adjacency.edge_count, 2, axis=1)]
    points = np.unique(np.concatenate([vf_point[vf_point < adjacency.vertex_count], cloth_edge_ends]))
    if points.size:
        first = adjacency.corner_start[points]
        count = adjacency.corner_start[points + 1] - first
        owner = np.repeat(np.arange(points.size), count)
        entry = np.repeat(first - np.cumsum(count) + count, count) + np.arange(owner.size)
        corner = cached[adjacency.corners[entry]]  # [C, 3 (vertex, next, previous), 3]
        e1, e2 = corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0]
        contribution = _cross(e1, e2) / (2 * _dot(e1, e1) * _dot(e2, e2))[:, None]
        vertex_sum = torch.zeros(points.size, 3, dtype=torch.from_numpy(contribution).dtype).index_add_(
            0, torch.from_numpy(owner), torch.from_numpy(contribution)
        )
        vertex_normal[points] = _normalize(vertex_sum.numpy())
    return face_normal, vertex_normal


def _in_wedges(x, weights, edge_edge, pair, face_normal, adjacency: PrimitiveAdjacency) -> np.ndarray:
    """ARCSim's ``in_wedge`` for edge–edge rows (True for vertex–face rows): each edge's closest
    point must lie on the inner side of the other edge's adjacent faces."""
    inside = np.ones(x.shape[0], dtype=bool)
    rows = np.flatnonzero(edge_edge)
    if rows.size == 0:
        return inside
    xr, wr = x[rows], weights[rows]
    point_on_first = (1 - wr[:, 1:2]) * xr[:, 0] + wr[:, 1:2] * xr[:, 1]
    point_on_second = (1 + wr[:, 3:4]) * xr[:, 2] - wr[:, 3:4] * xr[:, 3]
    ok = _in_wedge(point_on_first, pair[rows, 1], xr[:, 2], xr[:, 3], face_normal, adjacency)
    ok &= _in_wedge(point_on_second, pair[rows, 0], xr[:, 0], xr[:, 1], face_normal, adjacency)
    inside[rows] = ok
    return inside


def _in_wedge(point, edge, n0, n1, face_normal, adjacency: PrimitiveAdjacency) -> np.ndarray:
    """``point`` [K, 3] against edge ``(n0, n1)``'s faces: ``(b − a) · (n_face × (point − a)) >= 0``
    with ``(a, b) = (n0, n1)`` for the face on side 0 and ``(n1, n0)`` on side 1."""
    ok = np.ones(point.shape[0], dtype=bool)
    for side, (a, b) in enumerate(((n0, n1), (n1, n0))):
        face = adjacency.edge_faces[edge, side]
        normal = face_normal[np.maximum(face, 0)]
        value = _dot(b - a, _cross(normal, point - a))
        ok &= (face < 0) | (value >= 0)
    return ok


def _candidate_keys(n, edge_edge, pair, vertices, face_normal, vertex_normal, adjacency: PrimitiveAdjacency):
    """One (key, row) entry per free primitive of each candidate; the key encodes the primitive
    kind, its index and the side (0 or 1) the partner lies on."""
    vf = ~edge_edge
    big = 2 * (max(adjacency.vertex_count, adjacency.face_count, adjacency.edge_count) + 1)
    keys, rows = [], []
    rows_all = np.arange(n.shape[0])

    def add(kind: int, primitive: np.ndarray, side: np.ndarray, mask: np.ndarray) -> None:
        keys.append((kind * big + 2 * primitive + side)[mask])
        rows.append(rows_all[mask])

    # vertex–face: the vertex (if cloth) by n·n_p, the face (if cloth) by −n·n_f
    point, face = pair[:, 0], pair[:, 1]
    cloth_point = vf & (point < adjacency.vertex_count)
    side = _dot(n, vertex_normal[np.where(cloth_point, point, 0)]) < 0
    add(0, point, side, cloth_point)
    cloth_face = vf & (face < adjacency.face_count)
    side = _dot(-n, face_normal[np.where(cloth_face, face, 0)]) < 0
    add(1, face, side, cloth_face)
    # edge–edge: each cloth edge by the sum of its vertices' normals
    for column, sign in ((0, 1.0), (1, -1.0)):
        edge = pair[:, column]
        cloth_edge = edge_edge & (edge < adjacency.edge_count)
        ends = np.where(cloth_edge[:, None], vertices[:, 2 * column: 2 * column + 2], 0)
        edge_normal = vertex_normal[ends[:, 0]] + vertex_normal[ends[:, 1]]
        side = _dot(sign * n, edge_normal) < 0
        add(2, edge, side, cloth_edge)
    return np.concatenate(keys), np.concatenate(rows)


def _closest_per_key(keys: np.ndarray, distance: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """For each distinct key the row of smallest |distance| (ties: the lowest row), in key order."""
    if keys.size == 0:
        return rows
    order = np.lexsort((rows, np.abs(distance), keys))
    sorted_keys = keys[order]
    first = np.ones(sorted_keys.shape[0], dtype=bool)
    first[1:] = sorted_keys[1:] != sorted_keys[:-1]
    return rows[order[first]]
