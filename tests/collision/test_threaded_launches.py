"""CPU launches split over threads (``run_in_chunks``) give exactly the single-thread result:
the chunks of the broad phase's queries and of the CCD are the rows of one launch, in order."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clothgrad._warp_runtime import _MIN_CHUNK, run_in_chunks
from clothgrad.collision.broadphase import BroadPhase, PrimitiveSet
from clothgrad.collision.ccd import ccd_edge_edge_detailed, ccd_vertex_face_detailed
from clothgrad.mesh import build_topology, grid_mesh


@pytest.fixture
def restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_chunks_cover_the_range_in_order_and_a_kernels_first_launch_runs_alone(restore_threads):
    torch.set_num_threads(2)
    calls = []
    kernel = object()

    def run(start, stop):
        calls.append((start, stop))
        return stop - start

    count = 2 * _MIN_CHUNK + 7
    assert run_in_chunks(count, run, kernel=kernel, device=torch.device("cpu")) == [count]  # first launch
    calls.clear()
    assert run_in_chunks(count, run, kernel=kernel, device=torch.device("cpu")) == [count // 2, count - count // 2]
    assert sorted(calls) == [(0, count // 2), (count // 2, count)]
    calls.clear()
    assert run_in_chunks(2 * _MIN_CHUNK - 1, run, kernel=kernel, device=torch.device("cpu")) == [2 * _MIN_CHUNK - 1]
    torch.set_num_threads(1)
    assert run_in_chunks(count, run, kernel=kernel, device=torch.device("cpu")) == [count]


def crumpled_grid(cells: int = 64, seed: int = 0):
    """A crumpled cells × cells cloth, start and end positions [V, 3] of a random motion."""
    cloth = grid_mesh(cells, cells, width=1.0, height=1.0)
    g = np.random.default_rng(seed)
    x0 = cloth.vertices + g.normal(scale=0.02, size=cloth.vertices.shape)
    x1 = x0 + g.normal(scale=0.01, size=x0.shape)
    edges = build_topology(cloth.faces, cloth.vertex_count).edges
    primitives = PrimitiveSet(
        faces=torch.as_tensor(cloth.faces, dtype=torch.int32), edges=torch.as_tensor(edges, dtype=torch.int32),
        cloth_vertex_count=cloth.vertex_count, cloth_edge_count=edges.shape[0],
    )
    return primitives, torch.as_tensor(x0), torch.as_tensor(x1)


def test_two_threads_find_the_same_pairs_and_impacts_as_one(restore_threads):
    primitives, x0, x1 = crumpled_grid()
    assert primitives.edges.shape[0] >= 2 * _MIN_CHUNK and x0.shape[0] >= 2 * _MIN_CHUNK  # the queries split
    broad_phase = BroadPhase(primitives)
    results = {}
    for threads in (1, 2):  # the one-thread call is each kernel's first launch
        torch.set_num_threads(threads)
        impact = broad_phase.impact_candidates(x0, x1, 1e-3)
        close = broad_phase.close_candidates(x0, 5e-3)
        faces = primitives.faces.long()[impact[0][:, 1]]
        rows = torch.cat([impact[0][:, :1], faces], 1)
        ccd_vf = ccd_vertex_face_detailed(x0[rows], x1[rows], thickness=1e-3)
        edges = primitives.edges.long()
        pairs = torch.cat([edges[impact[1][:, 0]], edges[impact[1][:, 1]]], 1)
        ccd_ee = ccd_edge_edge_detailed(x0[pairs], x1[pairs], thickness=1e-3)
        results[threads] = (*impact, *close, *(getattr(r, f) for r in (ccd_vf, ccd_ee) for f in ("hit", "t", "weights")))
    assert min(rows.shape[0], pairs.shape[0]) >= 2 * _MIN_CHUNK, (rows.shape, pairs.shape)  # the CCD launches split
    for one, two in zip(results[1], results[2]):
        assert torch.equal(torch.nan_to_num(one), torch.nan_to_num(two))
