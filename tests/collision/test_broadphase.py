"""The BVH broad phase finds every pair whose swept boxes overlap, and its impact candidates
(moving-frame boxes plus the CCD prefilter) every pair the full CCD hits (checked by brute force)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import warp as wp

from clothgrad.collision.broadphase import _TIME_SLABS, BroadPhase, ElementBoxes, PrimitiveSet, swept_boxes
from clothgrad.collision.ccd import ccd_edge_edge_detailed, ccd_may_hit, ccd_vertex_face_detailed
from clothgrad.collision.detect import ImpactDetector
from clothgrad.collision.proximity import edge_edge as edge_edge_distance
from clothgrad.collision.proximity import point_triangle
from clothgrad.mesh import build_topology, grid_mesh

F64 = torch.float64
DETAILED = {"vf": ccd_vertex_face_detailed, "ee": ccd_edge_edge_detailed}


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


def admissible_pairs(primitives: PrimitiveSet) -> tuple[torch.Tensor, torch.Tensor]:
    """Every vertex–face and edge–edge pair the broad phase may report (brute force), int64."""
    faces, edges = primitives.faces.long(), primitives.edges.long()
    v, ce = primitives.cloth_vertex_count, primitives.cloth_edge_count
    vertex_count = int(faces.max()) + 1
    vertex_face = [
        (i, f) for i in range(vertex_count) for f in range(faces.shape[0])
        if i not in faces[f].tolist() and not (i >= v and faces[f, 0] >= v)
    ]
    edge_edge = [
        (a, b) for a in range(ce) for b in range(a + 1, edges.shape[0])
        if not set(edges[a].tolist()) & set(edges[b].tolist())
    ]
    return torch.tensor(vertex_face), torch.tensor(edge_edge)


def brute_force_hits(primitives: PrimitiveSet, x0, x1, thickness: float) -> tuple[set, set]:
    """The (vertex, face) and (edge, edge) pairs whose full CCD reports a hit."""
    vertex_face, edge_edge = admissible_pairs(primitives)
    faces, edges = primitives.faces.long(), primitives.edges.long()
    vf = torch.cat([vertex_face[:, :1], faces[vertex_face[:, 1]]], 1)
    ee = torch.cat([edges[edge_edge[:, 0]], edges[edge_edge[:, 1]]], 1)
    vf_hit = ccd_vertex_face_detailed(x0[vf], x1[vf], thickness=thickness).hit
    ee_hit = ccd_edge_edge_detailed(x0[ee], x1[ee], thickness=thickness).hit
    return {tuple(p) for p in vertex_face[vf_hit].tolist()}, {tuple(p) for p in edge_edge[ee_hit].tolist()}


def sorted_unique(pairs: torch.Tensor) -> bool:
    keys = (pairs[:, 0] * 100000 + pairs[:, 1]).tolist()
    return keys == sorted(set(keys))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_impact_candidates_contain_every_ccd_hit(seed):
    """The moving-frame boxes plus the prefilter keep every pair the full CCD hits (brute force
    over all pairs), report each pair once, sorted, and drop most of the box candidates."""
    primitives, x0, x1 = scene(seed)
    x1 = x1 + torch.tensor([0.3, -0.2, -0.5], dtype=F64)  # a common drop: large boxes, same hits
    x1[primitives.cloth_vertex_count:] = x0[primitives.cloth_vertex_count:]
    thickness = 0.01
    vertex_face, edge_edge = BroadPhase(primitives).impact_candidates(x0, x1, thickness)
    vf_hits, ee_hits = brute_force_hits(primitives, x0, x1, thickness)
    assert vf_hits and ee_hits
    assert vf_hits <= {tuple(p) for p in vertex_face.tolist()}
    assert ee_hits <= {tuple(p) for p in edge_edge.tolist()}
    assert sorted_unique(vertex_face) and sorted_unique(edge_edge)
    all_vf, all_ee = BroadPhase(primitives).candidate_pairs(x0, x1, thickness)
    assert vertex_face.shape[0] + edge_edge.shape[0] < 0.5 * (all_vf.shape[0] + all_ee.shape[0])
    admissible_vf, admissible_ee = (set(map(tuple, p.tolist())) for p in admissible_pairs(primitives))
    assert {tuple(p) for p in vertex_face.tolist()} <= admissible_vf
    assert {tuple(p) for p in edge_edge.tolist()} <= admissible_ee


def test_element_boxes_are_the_boxes_of_the_interpolated_positions():
    """ElementBoxes.fit gives each face's box at the slab ends (exactly the positions at t = 0 and
    1) and its largest absolute coordinate over both ends, and its tree box: the swept box to
    the other end positions, inflated, rounded to float32."""
    primitives, x0, x1 = scene(6)
    faces = primitives.faces.long()
    x1_boxes = x1 - 0.01
    boxes = ElementBoxes(primitives.faces.to(torch.int32).contiguous())
    boxes.fit(*(wp.from_torch(x, dtype=wp.vec3d) for x in (x0, x1, x1_boxes)), 1e-3)
    tree_lower, tree_upper = boxes.tree.lower, boxes.tree.upper
    swept_lower, swept_upper = swept_boxes(x0, x1_boxes, faces, 1e-3)
    assert torch.equal(tree_lower, swept_lower.to(torch.float32)) and torch.equal(tree_upper, swept_upper.to(torch.float32))
    lower, upper, scale = boxes.slab_lower, boxes.slab_upper, boxes.scale
    for slab_end in range(_TIME_SLABS + 1):
        t = slab_end / _TIME_SLABS
        corners = ((1 - t) * x0 + t * x1)[faces]
        torch.testing.assert_close(lower[:, slab_end], corners.amin(1), rtol=0, atol=1e-15)
        torch.testing.assert_close(upper[:, slab_end], corners.amax(1), rtol=0, atol=1e-15)
    assert torch.equal(lower[:, 0], x0[faces].amin(1)) and torch.equal(upper[:, -1], x1[faces].amax(1))
    assert torch.equal(scale, torch.maximum(x0[faces].abs().amax((1, 2)), x1[faces].abs().amax((1, 2))))


def pyramid_motion(resolution: int = 16):
    """The pyramid scene's primitives and its crumpled cloth falling 5 cm with 1 cm of random
    relative motion onto the (static) pyramid: start and end positions [N, 3]."""
    import warnings

    from clothgrad import Simulator, load_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = Simulator(load_scene("pyramid", resolution=resolution), initial_intersections="warn")
    cloth = sim.initial_state().x.detach().double()
    g = torch.Generator().manual_seed(0)
    end = cloth + torch.tensor([0.0, 0.0, -0.05], dtype=F64) + 0.01 * torch.randn(cloth.shape, generator=g, dtype=F64)
    obstacle = sim.obstacle_vertices(0).detach().double()
    return sim.model.primitives, torch.cat([cloth, obstacle]), torch.cat([end, obstacle])


@pytest.mark.parametrize("case", ["random", "pyramid"])
def test_slab_separation_drops_only_pairs_the_ccd_misses(case):
    """The end-box separation test in the traversal keeps a subset of the pairs the CCD
    prefilter keeps among all box candidates, and every pair of those the full CCD hits: on
    random crumpled cloths and on the falling crumpled pyramid cloth."""
    motions = [scene(seed) for seed in (0, 1, 2)] if case == "random" else [pyramid_motion()]
    for primitives, x0, x1 in motions:
        thickness = 0.01 if case == "random" else 5e-4
        faces, edges = primitives.faces.long(), primitives.edges.long()
        kept = BroadPhase(primitives).impact_candidates(x0, x1, thickness)
        every = BroadPhase(primitives).candidate_pairs(x0, x1, thickness)
        for kind, found, pairs in zip(("vf", "ee"), kept, every):
            vertices = (
                torch.cat([pairs[:, :1], faces[pairs[:, 1]]], 1) if kind == "vf"
                else torch.cat([edges[pairs[:, 0]], edges[pairs[:, 1]]], 1)
            )
            prefiltered = ccd_may_hit(x0[vertices], x1[vertices], kind, thickness=thickness)
            hit = DETAILED[kind](x0[vertices], x1[vertices], thickness=thickness).hit
            found_set = {tuple(p) for p in found.tolist()}
            assert found_set <= {tuple(p) for p in pairs[prefiltered].tolist()}
            assert {tuple(p) for p in pairs[hit].tolist()} <= found_set
            assert hit.any()


def test_impact_candidates_with_moved_mask_are_the_pairs_touching_it():
    """With a moved mask (vertices, faces and edges queried from both sides) the result is
    exactly the unmasked result restricted to pairs with a moved vertex, each pair once."""
    primitives, x0, x1 = scene(3)
    thickness = 0.02
    broad = BroadPhase(primitives)
    full_vf, full_ee = broad.impact_candidates(x0, x1, thickness)
    faces, edges = primitives.faces.long(), primitives.edges.long()
    moved = torch.zeros(x0.shape[0], dtype=torch.bool)
    moved[torch.randperm(x0.shape[0], generator=torch.Generator().manual_seed(0))[:6]] = True
    vertex_face, edge_edge = broad.impact_candidates(x0, x1, thickness, moved=moved)
    touches_vf = moved[full_vf[:, 0]] | moved[faces[full_vf[:, 1]]].any(1)
    touches_ee = moved[edges[full_ee[:, 0]]].any(1) | moved[edges[full_ee[:, 1]]].any(1)
    assert touches_vf.any() and (~touches_vf).any() and touches_ee.any()
    assert torch.equal(vertex_face, full_vf[touches_vf])
    assert torch.equal(edge_edge, full_ee[touches_ee])


@pytest.mark.parametrize("case", ["random", "pyramid"])
def test_close_candidates_collected_by_an_impact_pass_are_those_of_a_close_query(case):
    """An impact pass that also collects the close candidates at its end positions returns
    the impact candidates of a pass without them, and a superset of ``close_candidates`` at
    the end positions with those in the same order, so the pairs closer than the thickness
    (what ``ImpactDetector.close_pairs`` keeps) are the same list."""
    motions = [scene(seed) for seed in (0, 1, 2)] if case == "random" else [pyramid_motion()]
    for primitives, x0, x1 in motions:
        thickness, close_thickness = (0.002, 0.03) if case == "random" else (5e-5, 5e-3)
        broad = BroadPhase(primitives)
        broad.close_candidates(x0, close_thickness)  # builds the trees, as a simulator's first step
        impacts = broad.impact_candidates(x0, x1, thickness)
        vertex_face, edge_edge, close_vf, close_ee = broad.impact_candidates(
            x0, x1, thickness, close_thickness=close_thickness,
        )
        assert torch.equal(vertex_face, impacts[0]) and torch.equal(edge_edge, impacts[1])
        faces, edges = primitives.faces.long(), primitives.edges.long()
        for collected, queried, vertices_of, distance in (
            (close_vf, broad.close_candidates(x1, close_thickness)[0],
             lambda p: torch.cat([p[:, :1], faces[p[:, 1]]], 1), lambda x: point_triangle(x).distance),
            (close_ee, broad.close_candidates(x1, close_thickness)[1],
             lambda p: torch.cat([edges[p[:, 0]], edges[p[:, 1]]], 1), lambda x: edge_edge_distance(x).distance),
        ):
            rows = {tuple(p): k for k, p in enumerate(collected.tolist())}
            positions = [rows[tuple(p)] for p in queried.tolist()]
            assert positions == sorted(positions)
            near = lambda pairs: pairs[distance(x1[vertices_of(pairs)]) < close_thickness]  # noqa: E731
            assert near(queried).shape[0] > 0 and torch.equal(near(collected), near(queried))
        with pytest.raises(ValueError, match="full pass"):
            broad.impact_candidates(x0, x1, thickness, moved=torch.ones(x0.shape[0], dtype=torch.bool),
                                    close_thickness=close_thickness)


@pytest.mark.parametrize("case", ["random", "pyramid"])
def test_close_candidates_reused_after_some_vertices_moved_keep_the_close_pairs_and_their_order(case):
    """``close_candidates`` with the known candidates of an impact pass, after some vertices
    moved (a collision response): a superset of the fresh search's candidates with those in the
    same order, so the pairs closer than the thickness are the same list; with nothing moved,
    the known lists themselves; with most vertices moved, the fresh search."""
    primitives, x0, x1 = scene(0) if case == "random" else pyramid_motion()
    thickness, close_thickness = (0.002, 0.03) if case == "random" else (5e-5, 5e-3)
    broad = BroadPhase(primitives)
    broad.close_candidates(x0, close_thickness)  # builds the trees, as a simulator's first step
    *_, close_vf, close_ee = broad.impact_candidates(x0, x1, thickness, close_thickness=close_thickness)
    known = (x1.clone(), close_vf, close_ee)
    unmoved = broad.close_candidates(x1, close_thickness, known=known)
    assert torch.equal(unmoved[0], close_vf) and torch.equal(unmoved[1], close_ee)
    faces, edges = primitives.faces.long(), primitives.edges.long()
    generator = torch.Generator().manual_seed(1)
    moved_near_pairs = 0
    for share in (0.05, 0.15, 0.9):
        moved = torch.rand(x1.shape[0], generator=generator) < share
        x = x1 + moved[:, None] * 0.3 * close_thickness * torch.randn(x1.shape, generator=generator, dtype=x1.dtype)
        reused = broad.close_candidates(x, close_thickness, known=known)
        fresh = broad.close_candidates(x, close_thickness)
        for candidates, every, vertices_of, distance in (
            (reused[0], fresh[0], lambda p: torch.cat([p[:, :1], faces[p[:, 1]]], 1),
             lambda y: point_triangle(y).distance),
            (reused[1], fresh[1], lambda p: torch.cat([edges[p[:, 0]], edges[p[:, 1]]], 1),
             lambda y: edge_edge_distance(y).distance),
        ):
            rows = {tuple(p): k for k, p in enumerate(candidates.tolist())}
            positions = [rows[tuple(p)] for p in every.tolist()]
            assert positions == sorted(positions)
            near = lambda pairs: pairs[distance(x[vertices_of(pairs)]) < close_thickness]  # noqa: E731
            moved_near_pairs += int(moved[vertices_of(near(every))].any(1).sum())
            assert torch.equal(near(candidates), near(every))
    assert moved_near_pairs > 0


def test_detector_finds_exactly_the_brute_force_impacts():
    """ImpactDetector.find (broad phase, prefilter, CCD) reports exactly the pairs, times and
    weights of the full CCD run on every admissible pair."""
    primitives, x0, x1 = scene(4)
    thickness = 0.01
    impacts = ImpactDetector(primitives).find(x0, x1, thickness)
    vertex_face, edge_edge = admissible_pairs(primitives)
    faces, edges = primitives.faces.long(), primitives.edges.long()
    expected = {}
    for is_edge, pairs, vertices, ccd in (
        (False, vertex_face, torch.cat([vertex_face[:, :1], faces[vertex_face[:, 1]]], 1), ccd_vertex_face_detailed),
        (True, edge_edge, torch.cat([edges[edge_edge[:, 0]], edges[edge_edge[:, 1]]], 1), ccd_edge_edge_detailed),
    ):
        r = ccd(x0[vertices], x1[vertices], thickness=thickness)
        for pair, t, w in zip(pairs[r.hit].tolist(), r.t[r.hit].tolist(), r.weights[r.hit].tolist()):
            expected[(is_edge, *pair)] = (t, w)
    found = {key: (t, w) for key, t, w in zip(impacts.keys(), impacts.time.tolist(), impacts.weights.tolist())}
    assert expected and found == expected


def test_close_candidates_keep_every_close_pair_in_candidate_order():
    """close_candidates is the box candidates' subsequence (same order) that keeps every pair
    closer than the thickness, so close_pairs is unchanged by the prefilter."""
    primitives, x, _ = scene(5)
    thickness = 0.03
    broad = BroadPhase(primitives)
    for close, every in zip(broad.close_candidates(x, thickness), broad.candidate_pairs(x, x, thickness)):
        rows = {tuple(p): i for i, p in enumerate(every.tolist())}
        positions = [rows[tuple(p)] for p in close.tolist()]
        assert positions == sorted(positions) and len(close) < len(every)
    faces, edges = primitives.faces.long(), primitives.edges.long()
    vertex_face, edge_edge = broad.candidate_pairs(x, x, thickness)
    near_vf = point_triangle(x[torch.cat([vertex_face[:, :1], faces[vertex_face[:, 1]]], 1)]).distance < thickness
    near_ee = edge_edge_distance(x[torch.cat([edges[edge_edge[:, 0]], edges[edge_edge[:, 1]]], 1)]).distance < thickness
    close_vf, close_ee = broad.close_candidates(x, thickness)
    assert near_vf.any() and near_ee.any()
    assert {tuple(p) for p in vertex_face[near_vf].tolist()} <= {tuple(p) for p in close_vf.tolist()}
    assert {tuple(p) for p in edge_edge[near_ee].tolist()} <= {tuple(p) for p in close_ee.tolist()}
