"""The BVH broad phase finds every pair whose swept boxes overlap (checked by brute force)."""

from __future__ import annotations

import itertools

import numpy as np
import torch

from clothgrad.collision.broadphase import BroadPhase, PrimitiveSet, swept_boxes
from clothgrad.mesh import build_topology, grid_mesh

F64 = torch.float64


def scene(seed: int = 0):
    """A crumpled 4×4 cloth (vertices 0..24) above a 2-triangle obstacle (vertices 25..28)."""
    cloth = grid_mesh(4, 4, width=0.4, height=0.4)
    g = np.random.default_rng(seed)
    x0 = cloth.vertices + g.normal(scale=0.05, size=cloth.vertices.shape)
    x1 = x0 + g.normal(scale=0.05, size=x0.shape)
    obstacle = np.array([[-0.2, -0.2, -0.02], [0.6, -0.2, -0.02], [0.6, 0.6, -0.02], [-0.2, 0.6, -0.02]])
    v = cloth.vertex_count
    faces = np.concatenate([cloth.faces, np.array([[0, 1, 2], [0, 2, 3]]) + v])
    cloth_edges = build_topology(cloth.faces, v).edges
    obstacle_edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]]) + v
    primitives = PrimitiveSet(
        faces=torch.as_tensor(faces, dtype=torch.int32),
        edges=torch.as_tensor(np.concatenate([cloth_edges, obstacle_edges]), dtype=torch.int32),
        cloth_vertex_count=v,
        cloth_edge_count=cloth_edges.shape[0],
    )
    x0 = torch.as_tensor(np.concatenate([x0, obstacle]), dtype=F64)
    x1 = torch.as_tensor(np.concatenate([x1, obstacle]), dtype=F64)
    return primitives, x0, x1


def overlapping(low_a, high_a, low_b, high_b):
    return bool(((low_a <= high_b) & (low_b <= high_a)).all())


def test_vertex_face_candidates_contain_every_overlapping_pair():
    """No vertex–face pair with overlapping inflated swept boxes is missed; exclusions hold."""
    primitives, x0, x1 = scene()
    thickness = 0.01
    vertex_face, _ = BroadPhase(primitives).candidate_pairs(x0, x1, thickness)
    found = {tuple(p) for p in vertex_face.tolist()}
    faces = primitives.faces.long()
    vlow, vhigh = swept_boxes(x0, x1, torch.arange(x0.shape[0])[:, None], thickness)
    flow, fhigh = swept_boxes(x0, x1, faces, thickness)
    v = primitives.cloth_vertex_count
    expected = {
        (i, f)
        for i, f in itertools.product(range(x0.shape[0]), range(faces.shape[0]))
        if i not in faces[f].tolist()
        and not (i >= v and faces[f, 0] >= v)
        and overlapping(vlow[i], vhigh[i], flow[f], fhigh[f])
    }
    assert expected, "the test scene must have candidates"
    assert expected <= found
    for i, f in found:
        assert i not in faces[f].tolist()
        assert not (i >= v and faces[f, 0] >= v)


def test_edge_edge_candidates_contain_every_overlapping_pair_once():
    """Every overlapping edge pair (sharing no vertex, not both obstacle) is found exactly once."""
    primitives, x0, x1 = scene(1)
    thickness = 0.01
    _, edge_edge = BroadPhase(primitives).candidate_pairs(x0, x1, thickness)
    found = [tuple(p) for p in edge_edge.tolist()]
    assert len(found) == len(set(found))
    edges = primitives.edges.long()
    low, high = swept_boxes(x0, x1, edges, thickness)
    ce = primitives.cloth_edge_count
    expected = {
        (a, b)
        for a in range(ce)
        for b in range(a + 1, edges.shape[0])
        if not set(edges[a].tolist()) & set(edges[b].tolist()) and overlapping(low[a], high[a], low[b], high[b])
    }
    assert expected and expected <= set(found)


def test_refit_tracks_moving_primitives():
    """A second call with moved positions refits the trees and finds the new pairs."""
    primitives, x0, x1 = scene(2)
    broad = BroadPhase(primitives)
    first, _ = broad.candidate_pairs(x0, x1, 0.01)
    far = x0.clone()
    far[: primitives.cloth_vertex_count] += torch.tensor([0.0, 0.0, 5.0], dtype=F64)
    moved, _ = broad.candidate_pairs(far, far, 0.01)
    v = primitives.cloth_vertex_count
    faces = primitives.faces.long()
    # lifted 5 m above the obstacle: no cloth–obstacle pair remains
    assert not any((i >= v) != bool(faces[f, 0] >= v) for i, f in moved.tolist())
    assert len(first) > 0
