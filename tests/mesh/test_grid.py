"""Tests of the rectangular sheet generator (clothgrad.mesh.grid)."""

import numpy as np
import pytest

from clothgrad.mesh import build_topology, grid_mesh, validate_mesh

DIAGONALS = ["alternate", "right", "left"]


def signed_areas(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed areas of triangles in the x–y plane (positive when counter-clockwise)."""
    e1 = points[faces[:, 1], :2] - points[faces[:, 0], :2]
    e2 = points[faces[:, 2], :2] - points[faces[:, 0], :2]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


@pytest.mark.parametrize("diagonal", DIAGONALS)
@pytest.mark.parametrize(("nx", "ny"), [(1, 1), (3, 2), (16, 16)])
def test_counts_area_and_orientation(nx, ny, diagonal):
    """(nx+1)(ny+1) vertices, 2 nx ny faces, total area width·height, all counter-clockwise."""
    width, height = 0.7, 1.3
    mesh = grid_mesh(nx, ny, width=width, height=height, diagonal=diagonal)
    assert mesh.vertex_count == (nx + 1) * (ny + 1)
    assert mesh.face_count == 2 * nx * ny
    areas = signed_areas(mesh.uv, mesh.face_uv)
    assert np.all(areas > 0)
    np.testing.assert_allclose(areas.sum(), width * height, rtol=1e-13)
    np.testing.assert_allclose(areas, width * height / (2 * nx * ny), rtol=1e-12)
    validate_mesh(mesh)


def test_row_major_vertices_and_uv():
    """Vertex j*(nx+1)+i is at (i w/nx, j h/ny, 0); uv = (x, y); face_uv = faces."""
    nx, ny, width, height = 4, 3, 2.0, 0.9
    mesh = grid_mesh(nx, ny, width=width, height=height)
    for j in range(ny + 1):
        for i in range(nx + 1):
            np.testing.assert_allclose(
                mesh.vertices[j * (nx + 1) + i], [i * width / nx, j * height / ny, 0.0],
                rtol=1e-15, atol=1e-15,
            )
    np.testing.assert_array_equal(mesh.uv, mesh.vertices[:, :2])
    np.testing.assert_array_equal(mesh.face_uv, mesh.faces)
    assert mesh.velocities is None
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64


def test_diagonal_patterns():
    """'right' splits along (i,j)-(i+1,j+1), 'left' along (i+1,j)-(i,j+1), 'alternate' checkers."""
    right, left, alternate = (grid_mesh(2, 1, diagonal=d).faces for d in ("right", "left",
                                                                          "alternate"))
    # Vertices: bottom row 0 1 2, top row 3 4 5.
    np.testing.assert_array_equal(right, [[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]])
    np.testing.assert_array_equal(left, [[0, 1, 3], [1, 4, 3], [1, 2, 4], [2, 5, 4]])
    np.testing.assert_array_equal(alternate, [[0, 1, 4], [0, 4, 3], [1, 2, 4], [2, 5, 4]])


@pytest.mark.parametrize("diagonal", DIAGONALS)
def test_grid_is_a_disk(diagonal):
    """A grid is a topological disk: E = V + F - 1 and 2 (nx + ny) boundary edges."""
    nx, ny = 5, 3
    mesh = grid_mesh(nx, ny, diagonal=diagonal)
    topology = build_topology(mesh.faces, mesh.vertex_count)
    assert topology.edge_count == mesh.vertex_count + mesh.face_count - 1
    assert int(topology.boundary_edges.sum()) == 2 * (nx + ny)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(nx=0, ny=1), "nx and ny must be >= 1"),
        (dict(nx=1, ny=1, width=0.0), "width and height must be positive"),
        (dict(nx=1, ny=1, height=float("inf")), "width and height must be positive"),
        (dict(nx=1, ny=1, diagonal="up"), "diagonal must be one of"),
    ],
)
def test_invalid_arguments(kwargs, message):
    """Bad cell counts, sizes or diagonal names raise ValueError saying what is allowed."""
    with pytest.raises(ValueError, match=message):
        grid_mesh(**kwargs)


def test_non_integer_cell_count_rejected():
    """A float cell count is a TypeError, not silently truncated."""
    with pytest.raises(TypeError):
        grid_mesh(2.5, 2)
