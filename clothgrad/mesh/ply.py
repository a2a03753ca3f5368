"""Reading and writing triangle meshes as PLY (Stanford polygon files).

Only the geometry travels: vertex positions (``x``, ``y``, ``z``) and the face lists
(``vertex_indices``, or the alias ``vertex_index``). Other properties and elements are skipped
on reading. PLY has no material coordinates or velocities; use OBJ for those.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from clothgrad.mesh.topology import fan_triangulate
from clothgrad.mesh.trimesh import TriMesh

_SCALAR_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_BYTE_ORDERS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_FACE_LIST_NAMES = ("vertex_indices", "vertex_index")


@dataclass(frozen=True)
class _Property:
    """One property of a PLY element: a scalar, or a list (``count_type`` set)."""

    name: str
    value_type: str
    count_type: str | None = None


@dataclass(frozen=True)
class _Element:
    """One element declaration of a PLY header (``element vertex 8`` and its properties)."""

    name: str
    count: int
    properties: tuple[_Property, ...]


def write_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Writes a triangle mesh as an ASCII PLY file, losslessly.

    Positions are written as ``double`` with 17 significant digits, so :func:`read_ply`
    returns the same values bit for bit.

    Args:
        path: The file to write (overwritten).
        vertices: Vertex positions [m], float [V, 3].
        faces: Vertex indices of each triangle (0-based), int [F, 3].

    Raises:
        ValueError: If the arrays have the wrong shapes.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(
            f"{path}: expected vertices [V, 3] and faces [F, 3], got {vertices.shape} and "
            f"{faces.shape}"
        )
    header = (
        "ply\nformat ascii 1.0\ncomment written by clothgrad\n"
        f"element vertex {vertices.shape[0]}\n"
        "property double x\nproperty double y\nproperty double z\n"
        f"element face {faces.shape[0]}\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    with open(path, "w", encoding="ascii") as stream:
        stream.write(header)
        stream.write("".join(f"{x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in vertices.tolist()))
        stream.write("".join(f"3 {a} {b} {c}\n" for a, b, c in faces.tolist()))


def read_ply(path: str | os.PathLike) -> TriMesh:
    """Reads a PLY mesh (``ascii``, ``binary_little_endian`` or ``binary_big_endian``).

    Polygons are fan-triangulated: corners ``(c0, c1, ..., cm)`` give triangles
    ``(c0, ci, ci+1)``.

    Args:
        path: The PLY file.

    Returns:
        The mesh: ``vertices`` float64 [V, 3] [m], ``faces`` int64 [F, 3]; no material
        coordinates or velocities. ``name`` is ``str(path)``.

    Raises:
        ValueError: Naming the file, for a malformed header or body, a missing ``vertex``
            element or ``x``/``y``/``z`` property, a missing face list, a face with fewer than
            3 corners, or a vertex index out of range.
    """
    name = str(path)
    with open(path, "rb") as stream:
        data = stream.read()
    byte_order, elements, body_start = _parse_header(data, name)
    body = _Body(data, body_start, byte_order, name)
    columns = {element.name: body.read_element(element) for element in elements}
    body.check_consumed()
    vertices = _vertex_positions(columns, name)
    faces = _triangles(columns.get("face", {}), vertices.shape[0], name)
    return TriMesh(vertices=vertices, faces=faces, name=name)


def _parse_header(data: bytes, name: str) -> tuple[str | None, list[_Element], int]:
    """``(byte order or None for ASCII, elements, offset of the body)`` of a PLY file."""
    end = data.find(b"end_header")
    newline = data.find(b"\n", end)
    if not data.startswith(b"ply") or end < 0 or newline < 0:
        raise ValueError(f"{name}: not a PLY file (no 'ply' magic or no 'end_header' line)")
    lines = data[:end].decode("ascii", errors="replace").splitlines()[1:]
    byte_order: str | None = None
    format_seen = False
    elements: list[_Element] = []
    for line in lines:
        tokens = line.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        if tokens[0] == "format" and len(tokens) == 3 and tokens[1] in _BYTE_ORDERS:
            byte_order, format_seen = _BYTE_ORDERS[tokens[1]], True
        elif tokens[0] == "element" and len(tokens) == 3 and tokens[2].isdigit():
            elements.append(_Element(tokens[1], int(tokens[2]), ()))
        elif tokens[0] == "property" and elements:
            last = elements[-1]
            properties = (*last.properties, _parse_property(tokens, name))
            elements[-1] = _Element(last.name, last.count, properties)
        else:
            raise ValueError(f"{name}: unsupported PLY header line {line!r}")
    if not format_seen:
        raise ValueError(f"{name}: PLY header has no 'format' line")
    return byte_order, elements, newline + 1


def _parse_property(tokens: list[str], name: str) -> _Property:
    """A ``property <type> <name>`` or ``property list <count type> <type> <name>`` line."""
    if len(tokens) == 3 and tokens[1] in _SCALAR_TYPES:
        return _Property(tokens[2], _SCALAR_TYPES[tokens[1]])
    if (
        len(tokens) == 5 and tokens[1] == "list"
        and tokens[2] in _SCALAR_TYPES and tokens[3] in _SCALAR_TYPES
    ):
        return _Property(tokens[4], _SCALAR_TYPES[tokens[3]], _SCALAR_TYPES[tokens[2]])
    raise ValueError(f"{name}: unsupported PLY property {' '.join(tokens)!r}")


class _Body:
    """A cursor over the body of a PLY file, ASCII (token by token) or binary (byte by byte)."""

    def __init__(self, data: bytes, start: int, byte_order: str | None, name: str) -> None:
        self._name = name
        self._byte_order = byte_order
        self._data = data
        self._tokens = data[start:].split() if byte_order is None else []
        self._position = start if byte_order is not None else 0  # in bytes, or in tokens

    def read_element(self, element: _Element) -> dict[str, np.ndarray | list[np.ndarray]]:
        """All instances of ``element``: an array per scalar property, a list per list one."""
        if all(prop.count_type is None for prop in element.properties):
            return self._read_scalar_table(element)
        columns: dict[str, list] = {prop.name: [] for prop in element.properties}
        for _ in range(element.count):
            for prop in element.properties:
                if prop.count_type is None:
                    columns[prop.name].append(self._read(prop.value_type, 1)[0])
                else:
                    count = int(self._read(prop.count_type, 1)[0])
                    columns[prop.name].append(self._read(prop.value_type, count))
        return columns

    def check_consumed(self) -> None:
        """Raises if an ASCII body has values after the last element (a header that undercounts).

        Binary bodies are not checked: some writers pad them.
        """
        if self._byte_order is None and self._position < len(self._tokens):
            left = len(self._tokens) - self._position
            raise ValueError(f"{self._name}: PLY body has {left} values after the last element")

    def _read_scalar_table(self, element: _Element) -> dict[str, np.ndarray]:
        """An element without list properties, read in one go."""
        width = len(element.properties)
        if self._byte_order is None:
            table = self._read("f8", element.count * width).reshape(element.count, width)
            return {prop.name: table[:, i] for i, prop in enumerate(element.properties)}
        row = np.dtype(
            [(prop.name, self._byte_order + prop.value_type) for prop in element.properties]
        )
        table = np.frombuffer(self._take(element.count * row.itemsize), dtype=row)
        return {prop.name: table[prop.name] for prop in element.properties}

    def _read(self, value_type: str, count: int) -> np.ndarray:
        """The next ``count`` values of type ``value_type`` (NumPy code such as ``"i4"``)."""
        if self._byte_order is not None:
            dtype = np.dtype(self._byte_order + value_type)
            return np.frombuffer(self._take(count * dtype.itemsize), dtype=dtype)
        tokens = self._tokens[self._position:self._position + count]
        self._position += count
        if len(tokens) < count:
            raise ValueError(f"{self._name}: PLY body ends early")
        try:
            return np.array(tokens, dtype=np.float64 if value_type[0] == "f" else np.int64)
        except ValueError:
            raise ValueError(f"{self._name}: bad number in PLY body") from None

    def _take(self, size: int) -> bytes:
        """The next ``size`` bytes of a binary body."""
        chunk = self._data[self._position:self._position + size]
        self._position += size
        if len(chunk) < size:
            raise ValueError(f"{self._name}: PLY body ends early")
        return chunk


def _vertex_positions(columns: dict, name: str) -> np.ndarray:
    """Vertex positions float64 [V, 3] from the ``vertex`` element."""
    vertex = columns.get("vertex")
    if vertex is None or not all(axis in vertex for axis in "xyz"):
        raise ValueError(f"{name}: PLY file has no 'vertex' element with x, y, z properties")
    if any(isinstance(vertex[axis], list) for axis in "xyz"):
        raise ValueError(f"{name}: PLY vertex x, y, z must be scalar properties")
    return np.stack([np.asarray(vertex[axis], dtype=np.float64) for axis in "xyz"], axis=1)


def _triangles(face_columns: dict, vertex_count: int, name: str) -> np.ndarray:
    """Fan-triangulated faces int64 [F, 3] from the face lists, range-checked."""
    polygons = next(
        (face_columns[key] for key in _FACE_LIST_NAMES if key in face_columns), None
    )
    if polygons is None:
        if face_columns:
            raise ValueError(f"{name}: PLY 'face' element has no vertex_indices list")
        return np.zeros((0, 3), dtype=np.int64)
    counts = np.array([len(corners) for corners in polygons], dtype=np.int64)
    short = np.flatnonzero(counts < 3)
    if short.size:
        raise ValueError(
            f"{name}: PLY face {int(short[0])} has {int(counts[short[0]])} corners (needs 3)"
        )
    faces = fan_triangulate(np.concatenate([np.zeros(0, np.int64), *polygons]), counts)
    bad = np.flatnonzero(((faces < 0) | (faces >= vertex_count)).any(axis=1))
    if bad.size:
        raise ValueError(
            f"{name}: PLY face indices out of range [0, {vertex_count}): triangle "
            f"{int(bad[0])} is {faces[bad[0]].tolist()}"
        )
    return faces

