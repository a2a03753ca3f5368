"""Reading and writing meshes in the ARCSim OBJ dialect (and plain Wavefront OBJ).

The ARCSim dialect (docs/scenes.md, cloth ``mesh``) separates *nodes* (``v`` lines, world
positions, the simulation vertices) from *vertices* (``vt`` lines, 2-D material coordinates) and
adds per-node records after each ``v`` line (``nv`` velocity, ``ny`` plastic embedding) as well
as label, edge and plasticity records. Faces are ``f n/t n/t n/t``. A plain OBJ file (obstacles
exported from Blender) is the special case without ``vt`` and ``nv`` lines.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from clothgrad.mesh.topology import fan_triangulate
from clothgrad.mesh.trimesh import TriMesh

# Keywords that carry nothing the simulator uses: ARCSim's plastic embedding (ny), labels
# (nl, vl, tl), edge records (e, ea, ed, el), plastic strain and damage (ts, td), square4.obj's
# vv lines, and plain OBJ's normals, object/group/smoothing and material statements.
_IGNORED_KEYWORDS = frozenset(
    {"ny", "nl", "vl", "tl", "e", "ea", "ed", "el", "ts", "td", "vv", "vn", "o", "g", "s",
     "mtllib", "usemtl"}
)


@dataclass
class _ObjRecords:
    """What the parser collects, line by line, before it becomes a :class:`TriMesh`."""

    path: str
    nodes: list[tuple[float, float, float]] = field(default_factory=list)
    velocities: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    uv: list[tuple[float, float]] = field(default_factory=list)
    # Polygon corners back to back (0-based), with each polygon's corner count and line.
    corner_nodes: list[int] = field(default_factory=list)
    corner_uv: list[int] = field(default_factory=list)
    polygon_sizes: list[int] = field(default_factory=list)
    polygon_lines: list[int] = field(default_factory=list)
    first_face_without_uv: int | None = None


def read_obj(path: str | os.PathLike) -> TriMesh:
    """Reads a mesh in the ARCSim OBJ dialect or plain OBJ.

    Nodes (``v``) keep their file order; they are the simulation vertices. ``vt`` lines give the
    material coordinates (a third component, as in ``square4.obj``, is ignored). ``nv`` gives
    the velocity of the preceding node. Face corners may be written ``n``, ``n/t``, ``n/t/k`` or
    ``n//k`` (1-based; negative indices count back from the last node or vertex read so far;
    normal indices ``k`` are ignored). Polygons are fan-triangulated: corners
    ``(c0, c1, ..., cm)`` give triangles ``(c0, ci, ci+1)``.

    Args:
        path: The OBJ file.

    Returns:
        The mesh. ``uv``/``face_uv`` are ``None`` without ``vt`` lines; ``velocities`` is
        ``None`` without ``nv`` lines, and zero for nodes that have none when others do.
        ``name`` is ``str(path)``.

    Raises:
        ValueError: With ``path:line`` for an unknown keyword, a malformed or non-finite number,
            an index that is zero or out of range, a face with fewer than 3 corners, mixed
            ``n`` and ``n/t`` corners, a face without ``/t`` in a file with ``vt`` lines, or an
            ``nv`` line that does not follow a node or repeats one.
    """
    records = _ObjRecords(path=str(path))
    with open(path, encoding="utf-8") as stream:
        for line_number, line in enumerate(stream, start=1):
            try:
                _parse_line(records, line, line_number)
            except _LineError as error:
                raise ValueError(f"{records.path}:{line_number}: {error}") from None
    return _build_mesh(records)


def write_obj(
    path: str | os.PathLike, mesh: TriMesh, *, positions: np.ndarray | None = None
) -> None:
    """Writes a mesh in the ARCSim OBJ dialect, losslessly.

    Each node is written as a ``v`` line, followed by its ``nv`` line when the mesh has
    velocities; then the ``vt`` lines and ``f n/t n/t n/t`` faces (``f n n n`` without material
    coordinates). Floats are written with 17 significant digits, so :func:`read_obj` returns
    the same arrays bit for bit.

    Args:
        path: The file to write (overwritten).
        mesh: The mesh (faces, material coordinates and velocities are taken from it).
        positions: Node positions [m], float [V, 3], written instead of ``mesh.vertices``
            (animation frames of a simulated mesh).

    Raises:
        ValueError: If ``positions`` has the wrong shape or any written value is not finite.
    """
    nodes = mesh.vertices if positions is None else np.asarray(positions, dtype=np.float64)
    if nodes.shape != mesh.vertices.shape:
        raise ValueError(
            f"{path}: positions have shape {nodes.shape}, the mesh {mesh.name!r} has "
            f"{mesh.vertices.shape}"
        )
    for label, values in (("positions", nodes), ("uv", mesh.uv), ("velocities", mesh.velocities)):
        if values is not None and not np.all(np.isfinite(values)):
            raise ValueError(f"{path}: mesh {mesh.name!r} has non-finite {label}")
    with open(path, "w", encoding="utf-8") as stream:
        stream.write(_node_lines(nodes, mesh.velocities))
        if mesh.uv is not None:
            stream.write("".join(f"vt {u:.17g} {v:.17g}\n" for u, v in mesh.uv.tolist()))
        stream.write(_face_lines(mesh.faces, mesh.face_uv))


def _node_lines(nodes: np.ndarray, velocities: np.ndarray | None) -> str:
    """``v`` lines (each followed by its ``nv`` line when there are velocities)."""
    v_lines = [f"v {x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in nodes.tolist()]
    if velocities is None:
        return "".join(v_lines)
    nv_lines = [f"nv {x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in velocities.tolist()]
    return "".join(v + nv for v, nv in zip(v_lines, nv_lines))


def _face_lines(faces: np.ndarray, face_uv: np.ndarray | None) -> str:
    """``f`` lines with 1-based indices."""
    if face_uv is None:
        return "".join(f"f {a} {b} {c}\n" for a, b, c in (faces + 1).tolist())
    return "".join(
        f"f {a}/{ta} {b}/{tb} {c}/{tc}\n"
        for (a, b, c), (ta, tb, tc) in zip((faces + 1).tolist(), (face_uv + 1).tolist())
    )


class _LineError(ValueError):
    """A defect of the line being parsed; :func:`read_obj` prefixes the file and line."""


def _parse_line(records: _ObjRecords, line: str, line_number: int) -> None:
    """Adds what one line of the file says to ``records``."""
    tokens = line.split("#", 1)[0].split()
    if not tokens:
        return
    keyword, arguments = tokens[0], tokens[1:]
    if keyword == "v":
        records.nodes.append(_parse_floats(arguments, (3,), keyword))
    elif keyword == "vt":
        records.uv.append(_parse_floats(arguments, (2, 3), keyword)[:2])
    elif keyword == "nv":
        _add_velocity(records, _parse_floats(arguments, (3,), keyword))
    elif keyword == "f":
        _add_face(records, arguments, line_number)
    elif keyword not in _IGNORED_KEYWORDS:
        raise _LineError(f"unknown keyword {keyword!r}")


def _parse_floats(arguments: list[str], counts: tuple[int, ...], keyword: str) -> tuple[float, ...]:
    """The finite numbers of a ``v``/``vt``/``nv`` line; ``counts`` lists the allowed counts."""
    if len(arguments) not in counts:
        expected = " or ".join(map(str, counts))
        raise _LineError(f"{keyword!r} needs {expected} numbers, got {len(arguments)}")
    try:
        values = tuple(map(float, arguments))
    except ValueError:
        raise _LineError(f"bad number in {keyword!r} line: {' '.join(arguments)}") from None
    if not all(map(math.isfinite, values)):
        raise _LineError(f"non-finite number in {keyword!r} line: {' '.join(arguments)}")
    return values


def _add_velocity(records: _ObjRecords, velocity: tuple[float, ...]) -> None:
    """Records an ``nv`` line as the velocity of the last node read."""
    node = len(records.nodes) - 1
    if node < 0:
        raise _LineError("'nv' line before any 'v' line")
    if node in records.velocities:
        raise _LineError(f"second 'nv' line for node {node + 1}")
    records.velocities[node] = velocity


def _add_face(records: _ObjRecords, arguments: list[str], line_number: int) -> None:
    """Records the corners of an ``f`` line (corners ``n``, ``n/t``, ``n/t/k`` or ``n//k``)."""
    if len(arguments) < 3:
        raise _LineError(f"a face needs at least 3 corners, got {len(arguments)}")
    parts = [token.split("/") for token in arguments]
    if any(len(part) > 3 for part in parts):
        raise _LineError(f"bad face corner in 'f {' '.join(arguments)}'")
    uv_texts = [part[1] for part in parts if len(part) > 1 and part[1]]
    if uv_texts and len(uv_texts) != len(parts):
        raise _LineError("face mixes corners with and without '/t' indices")
    if uv_texts:
        records.corner_uv.extend(_parse_indices(uv_texts, len(records.uv)))
    elif records.first_face_without_uv is None:
        records.first_face_without_uv = line_number
    records.corner_nodes.extend(_parse_indices([part[0] for part in parts], len(records.nodes)))
    records.polygon_sizes.append(len(parts))
    records.polygon_lines.append(line_number)


def _parse_indices(texts: list[str], count_so_far: int) -> list[int]:
    """0-based indices from 1-based OBJ indices (negative ones count back from the last entry)."""
    try:
        indices = list(map(int, texts))
    except ValueError:
        raise _LineError(f"bad index in face corners {texts}") from None
    if 0 in indices:
        raise _LineError(f"index 0 in face corners {texts} (OBJ indices start at 1)")
    if min(indices) < 0:
        indices = [index + count_so_far + 1 if index < 0 else index for index in indices]
        if min(indices) < 1:
            raise _LineError(f"relative index in {texts} points before the first entry")
    return [index - 1 for index in indices]


def _build_mesh(records: _ObjRecords) -> TriMesh:
    """Checks the collected records as a whole and assembles the mesh."""
    if records.uv and records.first_face_without_uv is not None:
        raise ValueError(
            f"{records.path}:{records.first_face_without_uv}: face without '/t' indices in a "
            "file with 'vt' lines"
        )
    sizes = np.array(records.polygon_sizes, dtype=np.int64)
    triangle_lines = np.repeat(np.array(records.polygon_lines, dtype=np.int64), sizes - 2)
    vertices = np.array(records.nodes, dtype=np.float64).reshape(-1, 3)
    faces = fan_triangulate(np.array(records.corner_nodes, dtype=np.int64), sizes)
    _check_index_range(records.path, faces, triangle_lines, vertices.shape[0], "node")
    uv = face_uv = None
    if records.uv or records.corner_uv:
        uv = np.array(records.uv, dtype=np.float64).reshape(-1, 2)
        face_uv = fan_triangulate(np.array(records.corner_uv, dtype=np.int64), sizes)
        _check_index_range(records.path, face_uv, triangle_lines, uv.shape[0], "vt")
    velocities = None
    if records.velocities:
        velocities = np.zeros_like(vertices)
        nodes = np.fromiter(records.velocities.keys(), dtype=np.int64)
        velocities[nodes] = np.array(list(records.velocities.values()), dtype=np.float64)
    return TriMesh(
        vertices=vertices, faces=faces, uv=uv, face_uv=face_uv, velocities=velocities,
        name=records.path,
    )


def _check_index_range(
    path: str, indices: np.ndarray, lines: np.ndarray, count: int, what: str
) -> None:
    """Raises naming the first face line with a ``what`` index past the last entry."""
    bad_faces = np.flatnonzero((indices >= count).any(axis=1))
    if bad_faces.size:
        face = int(bad_faces[0])
        index = int(indices[face].max()) + 1
        raise ValueError(
            f"{path}:{int(lines[face])}: {what} index {index} out of range (the file has "
            f"{count} {what} entries)"
        )
