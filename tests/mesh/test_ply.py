"""Tests of the PLY reader and writer (clothgrad.mesh.ply) and the .ply dispatch of mesh.io."""

from pathlib import Path

import numpy as np
import pytest

from clothgrad.mesh import grid_mesh, read_mesh, read_ply, write_mesh, write_ply


def random_mesh() -> tuple[np.ndarray, np.ndarray]:
    """Random positions (full float64 precision) on a 3 × 2 grid's faces."""
    faces = grid_mesh(3, 2).faces
    return np.random.default_rng(1).normal(size=(12, 3)) / 7.0, faces


def binary_ply(tmp_path: Path, byte_order: str) -> Path:
    """A binary PLY with extra vertex properties, a quad, a triangle and an extra element."""
    vertices = np.array(
        [(0.0, 0.0, 0.0, 1.0, 255), (1.0, 0.0, 0.0, 1.0, 0), (1.0, 1.0, 0.5, 1.0, 0),
         (0.0, 1.0, 0.5, 1.0, 9)],
        dtype=[("x", byte_order + "f4"), ("y", byte_order + "f4"), ("z", byte_order + "f8"),
               ("nz", byte_order + "f4"), ("red", "u1")],
    )
    name = {"<": "binary_little_endian", ">": "binary_big_endian"}[byte_order]
    header = (
        f"ply\nformat {name} 1.0\ncomment test\nelement vertex 4\n"
        "property float x\nproperty float y\nproperty double z\nproperty float nz\n"
        "property uchar red\nelement face 2\nproperty list uchar int vertex_indices\n"
        "property uchar flags\nelement edge 1\nproperty int vertex1\nproperty int vertex2\n"
        "end_header\n"
    )
    index = np.dtype(byte_order + "i4")
    body = (
        vertices.tobytes()
        + bytes([4]) + np.array([0, 1, 2, 3], dtype=index).tobytes() + bytes([7])
        + bytes([3]) + np.array([0, 2, 1], dtype=index).tobytes() + bytes([0])
        + np.array([0, 1], dtype=index).tobytes()
    )
    path = tmp_path / "binary.ply"
    path.write_bytes(header.encode("ascii") + body)
    return path


def test_ascii_round_trip_is_exact(tmp_path):
    """read_ply(write_ply(v, f)) returns bit-identical positions and the same faces."""
    vertices, faces = random_mesh()
    write_ply(tmp_path / "m.ply", vertices, faces)
    mesh = read_ply(tmp_path / "m.ply")
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)
    assert mesh.uv is None and mesh.velocities is None


@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_binary_with_extra_properties_and_quads(tmp_path, byte_order):
    """Binary PLY: x, y, z picked among other properties, quads fanned, extra elements skipped."""
    mesh = read_ply(binary_ply(tmp_path, byte_order))
    np.testing.assert_array_equal(
        mesh.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0.5], [0, 1, 0.5]]
    )
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [0, 2, 1]])


def test_ascii_polygons_and_vertex_index_alias(tmp_path):
    """ASCII faces listed as `vertex_index` with mixed sizes are fan-triangulated."""
    text = (
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar uint vertex_index\nend_header\n"
        "0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 0\n5 0 1 4 2 3\n3 0 2 1\n"
    )
    path = tmp_path / "poly.ply"
    path.write_text(text)
    mesh = read_ply(path)
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 4], [0, 4, 2], [0, 2, 3], [0, 2, 1]])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("solid x\n", "not a PLY file"),
        ("ply\nelement vertex 0\nend_header\n", "no 'format' line"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n",
         "no 'vertex' element with x, y, z"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
         "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
         "0 0 0\n3 0 1 2\n", r"out of range \[0, 1\)"),
        ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
         "property float z\nend_header\n0 0 0\n", "ends early"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
         "property float z\nend_header\n0 0 0 0\n", "values after the last element"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty quaternion q\nend_header\n",
         "unsupported PLY property"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
         "property float z\nend_header\n0 0 zero\n", "bad number"),
        ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
         "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
         "0 0 0\n1 0 0\n0 1 0\n2 0 1\n", "face 0 has 2 corners"),
    ],
)
def test_errors_name_the_file(tmp_path, text, message):
    """Malformed PLY files raise ValueError naming the file and the problem."""
    path = tmp_path / "bad.ply"
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"bad\.ply: .*{message}"):
        read_ply(path)


def test_read_write_mesh_dispatch_ply(tmp_path):
    """write_mesh/read_mesh use PLY for .ply, with `positions` overriding the vertices."""
    mesh = grid_mesh(2, 1)
    frame = mesh.vertices + 0.25
    write_mesh(tmp_path / "frame.PLY", mesh, positions=frame)
    back = read_mesh(tmp_path / "frame.PLY")
    np.testing.assert_array_equal(back.vertices, frame)
    np.testing.assert_array_equal(back.faces, mesh.faces)
