"""DiffSim's proximity selection (closest pair per primitive and side) and ``project_outside``."""

from __future__ import annotations

import numpy as np
import torch

from clothgrad.collision.closest_per_side import PrimitiveAdjacency, select_closest_per_side
from clothgrad.collision.proximity import edge_edge as closest_edge_edge
from clothgrad.forces.repulsion import ContactPairs
from clothgrad.mesh import mesh_edges
from clothgrad.solver.project_outside import project_outside

F64 = torch.float64

# vertex 0 carries its own small face (0, 7, 8) with normal +z; faces 1 and 2 are big triangles
# (normal +z) 3 mm and 1 mm below it
POSITIONS = torch.tensor([
    [0.2, 0.2, 0.003],
    [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
    [0.0, 0.0, 0.002], [1.0, 0.0, 0.002], [0.0, 1.0, 0.002],
    [1.2, 0.2, 0.003], [0.2, 1.2, 0.003],
], dtype=F64)
FACES = np.array([[0, 7, 8], [1, 2, 3], [4, 5, 6]])


def adjacency() -> PrimitiveAdjacency:
    edges = mesh_edges(FACES)
    return PrimitiveAdjacency.build(FACES, edges, 9, 3, edges.shape[0])


def vertex_face_candidates(pairs: list[tuple[int, int]]):
    vertices = torch.tensor([[p, *FACES[f]] for p, f in pairs])
    return vertices, torch.zeros(len(pairs), dtype=torch.bool), torch.tensor(pairs)


def test_a_vertex_keeps_its_closest_face_and_each_face_its_closest_vertex():
    """Vertex 0 keeps face 2 (1 mm) on its side; faces 1 and 2 each keep vertex 0 — so the pair
    (0, face 2) is a constraint twice and (0, face 1) once."""
    vertices, ee, pair = vertex_face_candidates([(0, 1), (0, 2)])
    selected = select_closest_per_side(POSITIONS, POSITIONS, vertices, ee, pair, adjacency())
    assert sorted(pair[selected.rows, 1].tolist()) == [1, 2, 2]
    distance = ((selected.weights[:, :, None] * POSITIONS[vertices[selected.rows]]).sum(1) * selected.normal).sum(1)
    torch.testing.assert_close(distance.sort().values, torch.tensor([0.001, 0.001, 0.003], dtype=F64))
    torch.testing.assert_close(selected.normal, torch.tensor([[0.0, 0.0, 1.0]] * 3, dtype=F64))


def test_a_vertex_keeps_one_face_per_side():
    """With face 1 wound the other way (normal −z) the two faces lie on different sides of vertex
    0's normal: the vertex keeps both, and each face keeps the vertex (four constraints)."""
    faces = np.array([[0, 7, 8], [1, 3, 2], [4, 5, 6]])
    edges = mesh_edges(faces)
    adj = PrimitiveAdjacency.build(faces, edges, 9, 3, edges.shape[0])
    vertices = torch.tensor([[0, *faces[1]], [0, *faces[2]]])
    selected = select_closest_per_side(POSITIONS, POSITIONS, vertices, torch.zeros(2, dtype=torch.bool),
                                       torch.tensor([[0, 1], [0, 2]]), adj)
    assert sorted(selected.rows.tolist()) == [0, 0, 1, 1]


def test_projections_outside_the_face_and_degenerate_faces_are_skipped():
    """A vertex whose projection misses the triangle, or a face with |n|² < 1e-6 m⁴ (DiffSim's
    unnormalized degeneracy test: here a 1 mm triangle), forms no constraint."""
    positions = POSITIONS.clone()
    positions[0] = torch.tensor([0.9, 0.9, 0.003], dtype=F64)  # outside both triangles
    vertices, ee, pair = vertex_face_candidates([(0, 1), (0, 2)])
    assert select_closest_per_side(positions, positions, vertices, ee, pair, adjacency()).rows.numel() == 0
    small = POSITIONS.clone()
    small[[5, 6]] = torch.tensor([[0.001, 0.0, 0.002], [0.0, 0.001, 0.002]], dtype=F64)
    small[0, :2] = 0.0002
    selected = select_closest_per_side(small, small, *vertex_face_candidates([(0, 2)]), adjacency())
    assert selected.rows.numel() == 0


def test_edge_edge_weights_are_the_closest_points_of_interior_crossings():
    """Two skew edges crossing 2 mm apart: the kept constraint's weights and normal are the
    closest points' (and both edges keep it: it appears twice)."""
    x = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.5, -0.5],
                      [0.3, -0.5, 0.002], [0.3, 0.5, 0.002], [0.8, 0.0, 0.5]], dtype=F64)
    faces = np.array([[0, 1, 2], [3, 5, 4]])
    edges = mesh_edges(faces)
    adj = PrimitiveAdjacency.build(faces, edges, 6, 2, edges.shape[0])
    e0 = int(np.flatnonzero((edges == [0, 1]).all(1))[0])
    e1 = int(np.flatnonzero(np.isin(edges, [3, 4]).all(1))[0])
    vertices = torch.tensor([[*edges[e0], *edges[e1]]])
    selected = select_closest_per_side(x, x, vertices, torch.tensor([True]), torch.tensor([[e0, e1]]), adj)
    assert selected.rows.tolist() == [0, 0]
    reference = closest_edge_edge(x[vertices])
    torch.testing.assert_close(selected.weights[0].abs(), reference.weights[0].abs())
    separation = (selected.weights[0][:, None] * x[vertices[0]]).sum(0)
    torch.testing.assert_close((separation * selected.normal[0]).sum(), torch.tensor(0.002, dtype=F64))


def contacts(rows, weights, normal) -> ContactPairs:
    count = len(rows)
    return ContactPairs(
        vertices=torch.tensor(rows), edge_edge=torch.zeros(count, dtype=torch.bool),
        stiffness=torch.ones(count, dtype=F64), weights=torch.tensor(weights, dtype=F64),
        normal=torch.tensor(normal, dtype=F64),
    )


def test_project_outside_moves_a_close_vertex_to_the_projection_thickness():
    """A cloth vertex 0.2 mm above an obstacle triangle moves 0.3 mm up (to δ_p = 0.5 mm); a
    pair farther than δ_p does not move."""
    positions = torch.tensor([[0.2, 0.2, 0.0002], [0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=F64)
    inverse_mass = torch.tensor([2.0, 0.0, 0.0, 0.0], dtype=F64)
    near = contacts([[0, 1, 2, 3]], [[1.0, -0.6, -0.2, -0.2]], [[0.0, 0.0, 1.0]])
    shift = project_outside(positions, near, inverse_mass, 5e-4, 1)
    torch.testing.assert_close(shift, torch.tensor([[0.0, 0.0, 3e-4]], dtype=F64))
    positions[0, 2] = 6e-4
    assert project_outside(positions, near, inverse_mass, 5e-4, 1).abs().max() == 0


def test_project_outside_averages_proposals_by_their_squared_length():
    """Two proposals of 0.3 mm and 0.1 mm for one vertex give (0.3² · 0.3 + 0.1² · 0.1) / (0.3² + 0.1²)
    = 0.28 mm; between two free vertices the move splits by inverse mass."""
    positions = torch.tensor([[0.2, 0.2, 0.0002], [0, 0, 0], [1, 0, 0], [0, 1, 0],
                              [0, 0, -0.0002], [1, 0, -0.0002], [0, 1, -0.0002]], dtype=F64)
    inverse_mass = torch.tensor([1.0, 0, 0, 0, 0, 0, 0], dtype=F64)
    pairs = contacts([[0, 1, 2, 3], [0, 4, 5, 6]], [[1.0, -0.6, -0.2, -0.2]] * 2, [[0.0, 0.0, 1.0]] * 2)
    shift = project_outside(positions, pairs, inverse_mass, 5e-4, 1)
    torch.testing.assert_close(shift[0, 2], torch.tensor(2.8e-4, dtype=F64))

    two = torch.tensor([[0.0, 0.0, 0.0002], [0.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0]], dtype=F64)
    inverse_mass = torch.tensor([1.0, 3.0, 0.0, 0.0], dtype=F64)
    pair = contacts([[0, 1, 2, 3]], [[1.0, -1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    shift = project_outside(two, pair, inverse_mass, 5e-4, 2)
    torch.testing.assert_close(shift[:, 2], torch.tensor([0.75e-4, -2.25e-4], dtype=F64))


def test_the_normals_the_tests_read_are_those_of_all_faces_to_the_last_bit():
    """The selection computes face and vertex normals only where the candidates read them; there
    they equal, bit for bit, the normals of one pass over every face (unit face normals, and
    DiffSim's vertex normals summed corner-major over the incident faces)."""
    from clothgrad.collision.closest_per_side import _cached_normals
    from clothgrad.mesh.grid import grid_mesh

    mesh = grid_mesh(6, 5, width=1.0, height=0.8)
    faces = np.asarray(mesh.faces)
    edges = mesh_edges(faces)
    count = mesh.vertices.shape[0]
    cached = np.asarray(mesh.vertices, dtype=np.float64) + np.random.default_rng(3).normal(0, 0.05, (count, 3))
    adj = PrimitiveAdjacency.build(faces, edges, count, faces.shape[0], edges.shape[0])
    # reference: every face, every corner, one scatter in corner-major order
    x = torch.from_numpy(cached)
    corners = x[torch.from_numpy(faces)]
    unit = lambda v: v / v.norm(dim=1, keepdim=True)  # noqa: E731
    all_faces = unit(torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))
    node = x[torch.from_numpy(faces).T]
    e1, e2 = node[[1, 2, 0]] - node, node[[2, 0, 1]] - node
    term = torch.linalg.cross(e1, e2) / (2 * (e1 * e1).sum(2) * (e2 * e2).sum(2))[:, :, None]
    all_vertices = unit(x.new_zeros(count, 3).index_add_(0, torch.from_numpy(faces).T.reshape(-1), term.reshape(-1, 3)))
    # candidates: three vertex–face and two edge–edge pairs
    vf = [(0, 7), (13, 2), (29, 40)]
    ee = [(3, 17), (25, 60)]
    vertices = np.array([[p, *faces[f]] for p, f in vf] + [[*edges[a], *edges[b]] for a, b in ee])
    pair = np.array(vf + ee)
    edge_edge = np.array([False] * 3 + [True] * 2)
    face_normal, vertex_normal = _cached_normals(cached, edge_edge, pair, vertices, adj)
    read_faces = {7, 2, 40} | {int(f) for f in adj.edge_faces[pair[3:]].reshape(-1) if f >= 0}
    read_vertices = {0, 13, 29} | {int(v) for v in vertices[3:].reshape(-1)}
    assert np.array_equal(face_normal[sorted(read_faces)], all_faces[sorted(read_faces)].numpy())
    assert np.array_equal(vertex_normal[sorted(read_vertices)], all_vertices[sorted(read_vertices)].numpy())
    others = sorted(set(range(count)) - read_vertices)
    assert not vertex_normal[others].any() and not face_normal[sorted(set(range(faces.shape[0])) - read_faces)].any()
