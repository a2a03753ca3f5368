"""Mesh connectivity (edges, hinges, vertex–face adjacency) and mesh validation.

Everything here is vectorized NumPy on the host; it runs once when a simulator is built.

Half-edges are numbered face by face: half-edge ``h = 3 f + k`` runs from ``faces[f, k]`` to
``faces[f, (k + 1) % 3]``, and ``faces[f, (k + 2) % 3]`` is the vertex opposite it. Edges are
numbered in the order of their first half-edge, i.e. in file order of the faces.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from clothgrad.mesh.trimesh import TriMesh

# How many offending indices an error message lists.
_SHOWN = 5
# Relative tolerance on |det| (twice a triangle's area) below which a face is degenerate.
_AREA_TOLERANCE = 1e-14


# eq=False: the generated __eq__/__hash__ would compare (or hash) arrays, which NumPy refuses.
@dataclass(frozen=True, eq=False)
class MeshTopology:
    """Connectivity of a triangle mesh; all arrays are read-only int64 (or bool) NumPy arrays.

    Attributes:
        edges: Vertex pairs [E, 2], each undirected edge once, in order of first appearance;
            oriented as in the first face containing it: ``(faces[f, k], faces[f, (k+1) % 3])``.
        edge_faces: Faces on each edge [E, 2]: the first face (in file order), then the second
            face or ``-1`` on the boundary.
        hinges: Interior-edge stencils [H, 4] ``(x0, x1, x2, x3)``: ``(x0, x1) = edges[e]``, ``x2``
            the vertex opposite the edge in its first face, ``x3`` the one in its second face.
        hinge_faces: ``(first face, second face)`` of each hinge [H, 2].
        hinge_edges: Edge index of each hinge [H].
        boundary_edges: Whether each edge has a single face, bool [E].
        vertex_face_offsets: CSR offsets [V + 1]; the faces around vertex ``i`` are
            ``vertex_face_indices[vertex_face_offsets[i]:vertex_face_offsets[i + 1]]``.
        vertex_face_indices: CSR face indices [3 F], increasing for each vertex.
    """

    edges: np.ndarray
    edge_faces: np.ndarray
    hinges: np.ndarray
    hinge_faces: np.ndarray
    hinge_edges: np.ndarray
    boundary_edges: np.ndarray
    vertex_face_offsets: np.ndarray
    vertex_face_indices: np.ndarray

    @property
    def edge_count(self) -> int:
        return int(self.edges.shape[0])

    @property
    def hinge_count(self) -> int:
        return int(self.hinges.shape[0])

    def vertex_faces(self, vertex: int) -> np.ndarray:
        """Indices of the faces around ``vertex``, increasing, int64 [k]."""
        start, stop = self.vertex_face_offsets[vertex], self.vertex_face_offsets[vertex + 1]
        return self.vertex_face_indices[start:stop]


class _EdgeTable(NamedTuple):
    """Undirected edges of a face array, as seen from its half-edges."""

    half_edge_edge: np.ndarray  # [3F] edge of each half-edge
    first_half_edge: np.ndarray  # [E] first half-edge of each edge
    edge_face_count: np.ndarray  # [E] number of faces on each edge


def fan_triangulate(corners: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Splits polygons into triangle fans ``(c0, ci, ci+1)``, ``i = 1 .. m - 2``.

    Args:
        corners: The polygons' corner indices back to back, int [sum(counts)].
        counts: Corner count of each polygon (>= 3), int [P].

    Returns:
        Triangles int64 [sum(counts - 2), 3], polygon by polygon.
    """
    counts = np.asarray(counts, dtype=np.int64)
    corners = np.asarray(corners)
    triangle_counts = counts - 2
    polygon = np.repeat(np.arange(counts.size), triangle_counts)
    first_triangle = np.cumsum(triangle_counts) - triangle_counts
    fan = np.arange(polygon.size) - first_triangle[polygon] + 1  # 1 .. count - 2
    start = (np.cumsum(counts) - counts)[polygon]
    return corners[np.stack([start, start + fan, start + fan + 1], axis=1)].astype(np.int64)


def build_topology(
    faces: np.ndarray, vertex_count: int, *, name: str = "<mesh>"
) -> MeshTopology:
    """Computes edges, hinges and vertex–face adjacency of a triangle mesh.

    Args:
        faces: Vertex indices of each triangle, int [F, 3].
        vertex_count: Number of vertices V (unreferenced vertices get empty adjacency).
        name: The mesh's name, for error messages.

    Returns:
        The topology (see :class:`MeshTopology` for the conventions).

    Raises:
        ValueError: Naming the mesh, if ``faces`` is not an integer [F, 3] array, has indices
            outside ``[0, vertex_count)`` or repeated within a face, or an edge has more than
            two faces (hinges need a manifold mesh; see :func:`validate_mesh`).
    """
    faces = _checked_faces(faces, vertex_count, name)
    table = _edge_table(faces)
    _check_manifold(faces, table, name)
    first = table.first_half_edge
    second = _second_half_edges(table)
    edges = np.stack([_half_edge_start(faces, first), _half_edge_end(faces, first)], axis=1)
    edge_faces = np.stack([first // 3, np.where(second >= 0, second // 3, -1)], axis=1)
    hinge_edges = np.flatnonzero(second >= 0)
    hinges = np.concatenate(
        [
            edges[hinge_edges],
            _half_edge_opposite(faces, first[hinge_edges])[:, None],
            _half_edge_opposite(faces, second[hinge_edges])[:, None],
        ],
        axis=1,
    )
    offsets, indices = _vertex_face_csr(faces, vertex_count)
    return MeshTopology(
        edges=_read_only(edges),
        edge_faces=_read_only(edge_faces),
        hinges=_read_only(hinges),
        hinge_faces=_read_only(edge_faces[hinge_edges]),
        hinge_edges=_read_only(hinge_edges.astype(np.int64)),
        boundary_edges=_read_only(second < 0),
        vertex_face_offsets=_read_only(offsets),
        vertex_face_indices=_read_only(indices),
    )


def validate_mesh(mesh: TriMesh, *, require_manifold: bool = True) -> None:
    """Checks that a mesh can be simulated (cloth) or collided with (obstacle).

    Always checked: array types and shapes (``vertices``/``uv``/``velocities`` float64,
    ``faces``/``face_uv`` int64; ``uv`` and ``face_uv`` both given or both ``None``), finite
    positions, material coordinates and velocities, indices in range, faces with a repeated
    node, and faces of zero world-space area (``|cross| <= 1e-14 scale²``, ``scale`` the extent
    of the vertices' bounding box). With ``require_manifold`` (cloth) also: faces of zero
    material-space area (``|det Dm| <= 1e-14 scale²``, ``scale`` the extent of ``uv``), edges
    with more than two faces, neighbours that traverse their shared edge in the same direction
    (inconsistent orientation), and nodes that no face uses.

    Args:
        mesh: The mesh to check.
        require_manifold: ``False`` for obstacles (rigid, only rendered and collided with).

    Raises:
        ValueError: Naming ``mesh.name``, the defect and the first few offending face, vertex or
            edge indices.
    """
    _check_arrays(mesh)
    _check_finite(mesh)
    _check_range(mesh.name, mesh.faces, mesh.vertex_count, "faces", "vertex")
    if mesh.face_uv is not None:
        _check_range(mesh.name, mesh.face_uv, mesh.uv.shape[0], "face_uv", "uv")
    _check_repeated_indices(mesh.name, mesh.faces)
    _check_area(mesh.name, mesh.vertices, mesh.faces, "world-space")
    if not require_manifold:
        return
    if mesh.uv is not None:
        _check_area(mesh.name, mesh.uv, mesh.face_uv, "material-space")
    table = _edge_table(mesh.faces)
    _check_manifold(mesh.faces, table, mesh.name)
    _check_orientation(mesh.faces, table, mesh.name)
    _check_referenced(mesh)


def _checked_faces(faces: np.ndarray, vertex_count: int, name: str) -> np.ndarray:
    """``faces`` as int64 [F, 3] after the checks :func:`build_topology` documents."""
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(
            f"{name}: faces must be an integer array [F, 3], got {faces.dtype} {faces.shape}"
        )
    faces = faces.astype(np.int64, copy=False)
    _check_range(name, faces, vertex_count, "faces", "vertex")
    _check_repeated_indices(name, faces)
    return faces


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Each undirected edge of a triangle array once, oriented as in its first face, in order of
    first appearance; works on non-manifold meshes too (obstacles).

    Args:
        faces: Vertex indices, int [F, 3].

    Returns:
        Edges int64 [E, 2].
    """
    faces = np.asarray(faces, dtype=np.int64)
    table = _edge_table(faces)
    first = table.first_half_edge
    return np.stack([faces.reshape(-1)[first], np.roll(faces, -1, axis=1).reshape(-1)[first]], axis=1)


def _edge_table(faces: np.ndarray) -> _EdgeTable:
    """Groups the half-edges of ``faces`` (int64 [F, 3], in range) into undirected edges."""
    start = faces.reshape(-1)
    end = np.roll(faces, -1, axis=1).reshape(-1)
    key = np.minimum(start, end) * (int(faces.max(initial=0)) + 1) + np.maximum(start, end)
    _, first_in_sorted, inverse = np.unique(key, return_index=True, return_inverse=True)
    # np.unique numbers edges by key; renumber them by first appearance (file order).
    order = np.argsort(first_in_sorted, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    half_edge_edge = rank[inverse.reshape(-1)]
    return _EdgeTable(
        half_edge_edge=half_edge_edge,
        first_half_edge=first_in_sorted[order],
        edge_face_count=np.bincount(half_edge_edge, minlength=order.size),
    )


def _second_half_edges(table: _EdgeTable) -> np.ndarray:
    """The second half-edge of each edge [E], ``-1`` on the boundary (manifold tables only)."""
    second = np.full(table.first_half_edge.shape, -1, dtype=np.int64)
    later = np.ones(table.half_edge_edge.shape, dtype=bool)
    later[table.first_half_edge] = False
    second[table.half_edge_edge[later]] = np.flatnonzero(later)
    return second


def _half_edge_start(faces: np.ndarray, half_edges: np.ndarray) -> np.ndarray:
    return faces.reshape(-1)[half_edges]


def _half_edge_end(faces: np.ndarray, half_edges: np.ndarray) -> np.ndarray:
    return faces[half_edges // 3, (half_edges % 3 + 1) % 3]


def _half_edge_opposite(faces: np.ndarray, half_edges: np.ndarray) -> np.ndarray:
    return faces[half_edges // 3, (half_edges % 3 + 2) % 3]


def _vertex_face_csr(faces: np.ndarray, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR ``(offsets [V + 1], face indices [3 F])`` of the faces around each vertex."""
    corner_vertex = faces.reshape(-1)
    order = np.argsort(corner_vertex, kind="stable")  # stable: faces increase per vertex
    offsets = np.zeros(vertex_count + 1, dtype=np.int64)
    np.cumsum(np.bincount(corner_vertex, minlength=vertex_count), out=offsets[1:])
    return offsets, (order // 3).astype(np.int64)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _listing(indices: np.ndarray) -> str:
    """The first few of ``indices``, e.g. ``[3, 7, 9] (and 12 more)``."""
    return f"{[int(i) for i in indices[:_SHOWN]]}{_more(len(indices))}"


def _more(count: int) -> str:
    """`` (and N more)`` when ``count`` items exceed what a message lists."""
    return f" (and {count - _SHOWN} more)" if count > _SHOWN else ""


def _check_arrays(mesh: TriMesh) -> None:
    """Types, dtypes and shapes of the mesh's arrays."""
    _check_array(mesh.name, "vertices", mesh.vertices, np.float64, 3)
    _check_array(mesh.name, "faces", mesh.faces, np.int64, 3)
    if (mesh.uv is None) != (mesh.face_uv is None):
        raise ValueError(f"{mesh.name}: uv and face_uv must be given together")
    if mesh.uv is not None:
        _check_array(mesh.name, "uv", mesh.uv, np.float64, 2)
        _check_array(mesh.name, "face_uv", mesh.face_uv, np.int64, 3, rows=mesh.face_count)
    if mesh.velocities is not None:
        _check_array(mesh.name, "velocities", mesh.velocities, np.float64, 3,
                     rows=mesh.vertex_count)


def _check_array(
    name: str, label: str, array: object, dtype: type, columns: int, *, rows: int | None = None
) -> None:
    """``array`` is a NumPy ``dtype`` array of shape [rows, columns] (any rows if ``None``)."""
    ok = (
        isinstance(array, np.ndarray) and array.dtype == dtype and array.ndim == 2
        and array.shape[1] == columns and rows in (None, array.shape[0])
    )
    if not ok:
        got = f"{array.dtype} {list(array.shape)}" if isinstance(array, np.ndarray) else type(array)
        row_text = "N" if rows is None else str(rows)
        raise ValueError(
            f"{name}: {label} must be a NumPy {np.dtype(dtype)} array of shape "
            f"[{row_text}, {columns}], got {got}"
        )


def _check_finite(mesh: TriMesh) -> None:
    """No NaN or infinity in positions, material coordinates or velocities."""
    for label, values in (("vertices", mesh.vertices), ("uv", mesh.uv),
                          ("velocities", mesh.velocities)):
        if values is None:
            continue
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        if bad.size:
            raise ValueError(f"{mesh.name}: non-finite {label} in rows {_listing(bad)}")


def _check_range(name: str, indices: np.ndarray, count: int, label: str, what: str) -> None:
    """All of ``indices`` (int [F, 3]) in ``[0, count)``."""
    bad = np.flatnonzero(((indices < 0) | (indices >= count)).any(axis=1))
    if bad.size:
        raise ValueError(
            f"{name}: {label} has {what} indices outside [0, {count}) in faces {_listing(bad)}"
        )


def _check_repeated_indices(name: str, faces: np.ndarray) -> None:
    """No face uses a node twice."""
    a, b, c = faces.T
    bad = np.flatnonzero((a == b) | (b == c) | (c == a))
    if bad.size:
        raise ValueError(f"{name}: degenerate faces (repeated node index): faces {_listing(bad)}")


def _check_area(name: str, points: np.ndarray, faces: np.ndarray, space: str) -> None:
    """No face of zero area in ``points`` (world [V, 3] or material [T, 2] coordinates)."""
    if faces.shape[0] == 0:
        return
    scale = float(np.max(points.max(axis=0) - points.min(axis=0)))
    e1 = points[faces[:, 1]] - points[faces[:, 0]]
    e2 = points[faces[:, 2]] - points[faces[:, 0]]
    if points.shape[1] == 2:
        twice_area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    else:
        twice_area = np.linalg.norm(np.cross(e1, e2), axis=1)
    bad = np.flatnonzero(twice_area <= _AREA_TOLERANCE * scale**2)
    if bad.size:
        raise ValueError(f"{name}: degenerate faces (zero {space} area): faces {_listing(bad)}")


def _check_manifold(faces: np.ndarray, table: _EdgeTable, name: str) -> None:
    """No edge with more than two faces."""
    crowded = np.flatnonzero(table.edge_face_count > 2)
    if not crowded.size:
        return
    first = table.first_half_edge[crowded[:_SHOWN]]
    starts, ends = _half_edge_start(faces, first).tolist(), _half_edge_end(faces, first).tolist()
    descriptions = [
        f"edge ({start}, {end}) in faces {_faces_on_edge(table, edge)}"
        for edge, start, end in zip(crowded, starts, ends)
    ]
    raise ValueError(
        f"{name}: non-manifold edges (more than two faces): {'; '.join(descriptions)}"
        f"{_more(crowded.size)}"
    )


def _faces_on_edge(table: _EdgeTable, edge: int) -> list[int]:
    """The faces containing ``edge``, in file order."""
    return (np.flatnonzero(table.half_edge_edge == edge) // 3).tolist()


def _check_orientation(faces: np.ndarray, table: _EdgeTable, name: str) -> None:
    """Neighbours traverse their shared edge in opposite directions (manifold tables only)."""
    second = _second_half_edges(table)
    interior = second >= 0
    first, second = table.first_half_edge[interior], second[interior]
    same = _half_edge_start(faces, first) == _half_edge_start(faces, second)
    if not same.any():
        return
    first, second = first[same], second[same]
    shown = slice(0, _SHOWN)
    pairs = [
        f"faces {f} and {s} on edge ({start}, {end})"
        for f, s, start, end in zip(
            (first[shown] // 3).tolist(), (second[shown] // 3).tolist(),
            _half_edge_start(faces, first[shown]).tolist(),
            _half_edge_end(faces, first[shown]).tolist(),
        )
    ]
    raise ValueError(
        f"{name}: inconsistently oriented neighbours (shared edge traversed in the same "
        f"direction): {'; '.join(pairs)}{_more(first.size)}"
    )


def _check_referenced(mesh: TriMesh) -> None:
    """Every node belongs to some face (an unused node would have no mass)."""
    used = np.zeros(mesh.vertex_count, dtype=bool)
    used[mesh.faces.reshape(-1)] = True
    unused = np.flatnonzero(~used)
    if unused.size:
        raise ValueError(
            f"{mesh.name}: unreferenced vertices (no face uses them): {_listing(unused)}"
        )
