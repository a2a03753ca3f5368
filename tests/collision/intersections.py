"""An independent intersection check for tests: does any mesh edge pierce a triangle?

Plain NumPy, no project collision code. Two closed triangle meshes intersect (away from shared
vertices) exactly when an edge of one crosses a triangle of the other or of itself; we test every
edge against every nearby triangle (a k-d tree on triangle centres prunes far pairs) with the
orientation predicates of the segment–triangle test.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _orient(a, b, c, d):
    """Signed volume of the tetrahedron (a, b, c, d), vectorized over rows."""
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)


def _edges(faces: np.ndarray) -> np.ndarray:
    pairs = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(pairs, axis=1), axis=0)


def edge_triangle_crossings(points: np.ndarray, edges: np.ndarray, faces: np.ndarray, *, skip_shared: bool) -> np.ndarray:
    """Pairs (edge, face) where the closed edge properly crosses the triangle's interior.

    Args:
        points: Positions [N, 3].
        edges: Vertex index pairs [E, 2].
        faces: Vertex index triples [F, 3] (same numbering).
        skip_shared: Ignore pairs that share a vertex (adjacent elements touch by construction).

    Returns:
        int64 [K, 2].
    """
    if len(edges) == 0 or len(faces) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    tri = points[faces]
    centres = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centres[:, None], axis=2).max()
    seg = points[edges]
    mids = seg.mean(axis=1)
    half = np.linalg.norm(seg[:, 0] - seg[:, 1], axis=1).max() / 2
    tree = cKDTree(centres)
    candidates = tree.query_ball_point(mids, r=radius + half + 1e-12)
    ei = np.repeat(np.arange(len(edges)), [len(c) for c in candidates])
    fi = np.concatenate([np.asarray(c, dtype=np.int64) for c in candidates]) if len(ei) else np.zeros(0, np.int64)
    if skip_shared and len(ei):
        shared = (edges[ei][:, :, None] == faces[fi][:, None, :]).any(axis=(1, 2))
        ei, fi = ei[~shared], fi[~shared]
    p, q = points[edges[ei, 0]], points[edges[ei, 1]]
    a, b, c = (points[faces[fi, k]] for k in range(3))
    s_p, s_q = _orient(a, b, c, p), _orient(a, b, c, q)
    crosses_plane = s_p * s_q < 0
    o1, o2, o3 = _orient(p, q, a, b), _orient(p, q, b, c), _orient(p, q, c, a)
    inside = ((o1 > 0) & (o2 > 0) & (o3 > 0)) | ((o1 < 0) & (o2 < 0) & (o3 < 0))
    hit = crosses_plane & inside
    return np.stack([ei[hit], fi[hit]], axis=1)


def intersections(cloth_x, cloth_faces, obstacle_x=None, obstacle_faces=None) -> dict[str, np.ndarray]:
    """All edge–triangle crossings: cloth–cloth, cloth edges × obstacle faces, obstacle edges × cloth faces."""
    cloth_x, cloth_faces = np.asarray(cloth_x, dtype=float), np.asarray(cloth_faces)
    out = {"self": edge_triangle_crossings(cloth_x, _edges(cloth_faces), cloth_faces, skip_shared=True)}
    if obstacle_x is not None and len(obstacle_faces):
        obstacle_x, obstacle_faces = np.asarray(obstacle_x, dtype=float), np.asarray(obstacle_faces)
        points = np.concatenate([cloth_x, obstacle_x])
        shifted = obstacle_faces + len(cloth_x)
        out["cloth_edge_obstacle"] = edge_triangle_crossings(points, _edges(cloth_faces), shifted, skip_shared=False)
        out["obstacle_edge_cloth"] = edge_triangle_crossings(points, _edges(shifted), cloth_faces, skip_shared=False)
    return out


def count_intersections(*args) -> int:
    return sum(len(v) for v in intersections(*args).values())
