"""Tests of mesh connectivity and validation (clothgrad.mesh.topology)."""

from pathlib import Path

import numpy as np
import pytest

from clothgrad.mesh import TriMesh, build_topology, grid_mesh, read_obj, validate_mesh

MESHES = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "meshes"
needs_data = pytest.mark.skipif(
    not MESHES.is_dir(), reason=f"shared mesh data not found at {MESHES}"
)

# A unit square split along its diagonal 0-2: vertices 0 (0,0), 1 (1,0), 2 (1,1), 3 (0,1).
QUAD_FACES = np.array([[0, 1, 2], [0, 2, 3]])


def quad_mesh(**overrides) -> TriMesh:
    """The unit square as a TriMesh with material coordinates (fields overridable)."""
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    fields = dict(vertices=vertices, faces=QUAD_FACES.copy(), uv=vertices[:, :2].copy(),
                  face_uv=QUAD_FACES.copy(), name="quad")
    fields.update(overrides)
    return TriMesh(**fields)


def reference_edges(faces: np.ndarray) -> dict[tuple[int, int], list[tuple[int, int, int]]]:
    """Plain-Python edge table: sorted vertex pair -> [(face, start, end), ...] in file order."""
    table: dict[tuple[int, int], list[tuple[int, int, int]]] = {}
    for f, face in enumerate(faces.tolist()):
        for k in range(3):
            a, b = face[k], face[(k + 1) % 3]
            table.setdefault((min(a, b), max(a, b)), []).append((f, a, b))
    return table


def check_against_reference(faces: np.ndarray, vertex_count: int) -> None:
    """Asserts every MeshTopology array against the plain-Python reference."""
    topology = build_topology(faces, vertex_count)
    table = reference_edges(faces)
    assert topology.edge_count == len(table)
    assert sorted(map(tuple, np.sort(topology.edges, axis=1).tolist())) == sorted(table)
    for e, (a, b) in enumerate(topology.edges.tolist()):
        incidences = table[(min(a, b), max(a, b))]
        first_face, start, end = incidences[0]
        assert (a, b) == (start, end)
        second_face = incidences[1][0] if len(incidences) == 2 else -1
        assert topology.edge_faces[e].tolist() == [first_face, second_face]
        assert bool(topology.boundary_edges[e]) == (len(incidences) == 1)
    for h, e in enumerate(topology.hinge_edges.tolist()):
        x0, x1, x2, x3 = topology.hinges[h].tolist()
        f0, f1 = topology.hinge_faces[h].tolist()
        assert (x0, x1) == tuple(topology.edges[e]) and [f0, f1] == topology.edge_faces[e].tolist()
        assert set(faces[f0]) == {x0, x1, x2} and set(faces[f1]) == {x0, x1, x3}
    around: dict[int, list[int]] = {v: [] for v in range(vertex_count)}
    for f, face in enumerate(faces.tolist()):
        for v in face:
            around[v].append(f)
    for v in range(vertex_count):
        assert topology.vertex_faces(v).tolist() == around[v]


def test_single_quad_exact():
    """Two triangles: 5 edges in first-appearance order, 1 hinge (2, 0 | 1, 3), 4 boundary edges."""
    topology = build_topology(QUAD_FACES, 4)
    np.testing.assert_array_equal(topology.edges, [[0, 1], [1, 2], [2, 0], [2, 3], [3, 0]])
    np.testing.assert_array_equal(
        topology.edge_faces, [[0, -1], [0, -1], [0, 1], [1, -1], [1, -1]]
    )
    np.testing.assert_array_equal(topology.hinges, [[2, 0, 1, 3]])
    np.testing.assert_array_equal(topology.hinge_faces, [[0, 1]])
    np.testing.assert_array_equal(topology.hinge_edges, [2])
    np.testing.assert_array_equal(topology.boundary_edges, [True, True, False, True, True])
    np.testing.assert_array_equal(topology.vertex_face_offsets, [0, 2, 3, 5, 6])
    np.testing.assert_array_equal(topology.vertex_face_indices, [0, 1, 0, 0, 1, 1])
    assert (topology.edge_count, topology.hinge_count) == (5, 1)


def test_two_by_two_grid_counts():
    """2×2 grid: V=9, F=8, E=V+F-1=16, 8 boundary edges, hinges = E - boundary = 8."""
    mesh = grid_mesh(2, 2)
    topology = build_topology(mesh.faces, mesh.vertex_count)
    assert topology.edge_count == 16 == mesh.vertex_count + mesh.face_count - 1
    assert int(topology.boundary_edges.sum()) == 8
    assert topology.hinge_count == topology.edge_count - int(topology.boundary_edges.sum()) == 8
    check_against_reference(mesh.faces, mesh.vertex_count)


def test_hinge_orientation_follows_first_face():
    """Each hinge's (x0, x1) runs as in its first face, x2/x3 are the opposite vertices."""
    mesh = grid_mesh(3, 3)
    topology = build_topology(mesh.faces, mesh.vertex_count)
    for (x0, x1, x2, x3), (f0, f1) in zip(topology.hinges.tolist(), topology.hinge_faces.tolist()):
        first = mesh.faces[f0].tolist()
        k = first.index(x0)
        assert first[(k + 1) % 3] == x1 and first[(k + 2) % 3] == x2
        second = mesh.faces[f1].tolist()
        # A consistently oriented neighbour traverses the edge the other way: x1 -> x0 -> x3.
        k = second.index(x1)
        assert second[(k + 1) % 3] == x0 and second[(k + 2) % 3] == x3


def test_irregular_mesh_matches_reference():
    """A shuffled, non-grid face list gives the same tables as a plain-Python reference."""
    mesh = grid_mesh(4, 3, diagonal="left")
    faces = mesh.faces[np.random.default_rng(3).permutation(mesh.face_count)]
    faces = np.roll(faces, 1, axis=1)
    check_against_reference(faces, mesh.vertex_count + 2)  # two unreferenced vertices


@needs_data
def test_demo_wind_matches_reference():
    """demo_wind.obj's topology matches the plain-Python reference; it is a disk."""
    mesh = read_obj(MESHES / "demo_wind.obj")
    check_against_reference(mesh.faces, mesh.vertex_count)
    topology = build_topology(mesh.faces, mesh.vertex_count)
    assert topology.edge_count == mesh.vertex_count + mesh.face_count - 1


@needs_data
@pytest.mark.parametrize("file_name", sorted(p.name for p in MESHES.glob("*.obj")))
def test_shared_meshes_validate(file_name):
    """Cloth meshes (with vt) pass the full checks, obstacles the obstacle checks."""
    mesh = read_obj(MESHES / file_name)
    validate_mesh(mesh, require_manifold=mesh.uv is not None)


def test_arrays_read_only():
    """Topology arrays cannot be modified in place (they are shared static data)."""
    topology = build_topology(QUAD_FACES, 4)
    with pytest.raises(ValueError):
        topology.edges[0, 0] = 3


def test_build_topology_on_a_large_grid():
    """A 64×64 grid (8192 faces) is a disk: E = V + F − 1."""
    mesh = grid_mesh(64, 64)
    topology = build_topology(mesh.faces, mesh.vertex_count)
    assert topology.edge_count == 4225 + 8192 - 1


@pytest.mark.parametrize(
    ("faces", "vertex_count", "message"),
    [
        (np.array([[0, 1, 2], [0, 2, 4]]), 4, r"indices outside \[0, 4\) in faces \[1\]"),
        (np.array([[0, 1, 1]]), 3, r"repeated node index\): faces \[0\]"),
        (np.array([0, 1, 2]), 3, r"integer array \[F, 3\]"),
        (np.array([[0.0, 1, 2]]), 3, r"integer array \[F, 3\]"),
        (np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]), 5,
         r"non-manifold edges .*edge \(0, 1\) in faces \[0, 1, 2\]"),
    ],
)
def test_build_topology_errors(faces, vertex_count, message):
    """build_topology rejects malformed, degenerate and non-manifold face arrays, naming them."""
    with pytest.raises(ValueError, match="sheet: .*" + message):
        build_topology(faces, vertex_count, name="sheet")


def test_validate_accepts_good_meshes():
    """A grid and the single quad pass validation, with and without uv."""
    validate_mesh(grid_mesh(3, 2))
    validate_mesh(quad_mesh())
    validate_mesh(quad_mesh(uv=None, face_uv=None))


NAN_VERTICES = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, np.nan], [0, 1, 0]])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (dict(vertices=NAN_VERTICES), r"non-finite vertices in rows \[2\]"),
        (dict(velocities=np.full((4, 3), np.inf)),
         r"non-finite velocities in rows \[0, 1, 2, 3\]"),
        (dict(uv=np.array([[0.0, 0], [1, 0], [1, np.nan], [0, 1]])),
         r"non-finite uv in rows \[2\]"),
        (dict(faces=np.array([[0, 1, 2], [0, 2, 4]])),
         r"vertex indices outside \[0, 4\) in faces \[1\]"),
        (dict(faces=np.array([[0, 1, -1], [0, 2, 3]])), r"outside \[0, 4\) in faces \[0\]"),
        (dict(face_uv=np.array([[0, 1, 2], [0, 2, 9]])),
         r"uv indices outside \[0, 4\) in faces \[1\]"),
        (dict(faces=np.array([[0, 1, 2], [0, 3, 3]])), r"repeated node index\): faces \[1\]"),
        (dict(vertices=np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0.5, 0.5, 0]])),
         r"zero world-space area\): faces \[1\]"),
        (dict(uv=np.array([[0.0, 0], [1, 0], [1, 1], [2, 2]])),
         r"zero material-space area\): faces \[1\]"),
        (dict(faces=np.array([[0, 1, 2], [0, 3, 2]])),
         r"inconsistently oriented .*faces 0 and 1 on edge \(2, 0\)"),
        (dict(vertices=np.zeros((4, 3), dtype=np.float32)),
         r"vertices must be a NumPy float64 array"),
        (dict(faces=QUAD_FACES.astype(np.int32)),
         r"faces must be a NumPy int64 array of shape \[N, 3\]"),
        (dict(velocities=np.zeros((3, 3))),
         r"velocities must be a NumPy float64 array of shape \[4, 3\]"),
        (dict(face_uv=np.array([[0, 1, 2]])),
         r"face_uv must be a NumPy int64 array of shape \[2, 3\]"),
        (dict(uv=None), r"uv and face_uv must be given together"),
        (dict(faces=[[0, 1, 2], [0, 2, 3]]),
         r"faces must be a NumPy int64 array .*got <class 'list'>"),
    ],
)
def test_validate_defects(overrides, message):
    """Each defect raises ValueError naming the mesh and the offending indices."""
    with pytest.raises(ValueError, match="quad: .*" + message):
        validate_mesh(quad_mesh(**overrides))


def fan_of_three() -> TriMesh:
    """Three triangles sharing the edge (0, 1): a non-manifold 'book' of three pages."""
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1]])
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    return TriMesh(vertices=vertices, faces=faces, name="book")


def test_validate_non_manifold():
    """Three triangles on one edge are rejected for cloth, naming the edge and its faces."""
    message = r"book: non-manifold edges .*edge \(0, 1\) in faces \[0, 1, 2\]"
    with pytest.raises(ValueError, match=message):
        validate_mesh(fan_of_three())


def test_validate_unreferenced_vertex():
    """A node no face uses is rejected for cloth (it would have no mass)."""
    mesh = quad_mesh(vertices=np.concatenate([quad_mesh().vertices, [[5.0, 5, 5]]]))
    with pytest.raises(ValueError, match=r"quad: unreferenced vertices .*\[4\]"):
        validate_mesh(mesh)


def test_obstacle_checks_are_lighter():
    """require_manifold=False accepts non-manifold, unreferenced and flipped obstacle meshes."""
    validate_mesh(fan_of_three(), require_manifold=False)
    extra = np.concatenate([quad_mesh().vertices, [[5.0, 5, 5]]])
    validate_mesh(quad_mesh(vertices=extra, faces=np.array([[0, 1, 2], [0, 3, 2]])),
                  require_manifold=False)
    with pytest.raises(ValueError, match="repeated node index"):
        validate_mesh(quad_mesh(faces=np.array([[0, 1, 1], [0, 2, 3]])), require_manifold=False)
    with pytest.raises(ValueError, match="zero world-space area"):
        flat = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]])
        validate_mesh(quad_mesh(vertices=flat), require_manifold=False)


def test_error_lists_only_first_few():
    """Messages list the first five offending indices and count the rest."""
    mesh = grid_mesh(4, 4)
    mesh.vertices[:, 2] = np.nan
    with pytest.raises(ValueError, match=r"rows \[0, 1, 2, 3, 4\] \(and 20 more\)"):
        validate_mesh(mesh)
