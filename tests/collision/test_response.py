"""Impact zones keep every step intersection-free (checked by the independent checker)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import clothgrad as cg

import scenes
from intersections import intersections


def assert_no_intersections(sim: cg.Simulator, xs: torch.Tensor) -> None:
    for k in range(xs.shape[0]):
        found = intersections(xs[k].numpy(), sim.faces.numpy(), sim.obstacle_vertices(k).numpy(), sim.obstacle_faces.numpy())
        bad = {name: len(v) for name, v in found.items() if len(v)}
        assert not bad, f"step {k}: intersections {bad}"


def run(scene, steps):
    sim = cg.Simulator(scene)
    xs = sim.rollout(steps)
    return sim, xs


def test_fast_throw_onto_a_plane_stays_above_it():
    """A sheet thrown at 4 m/s onto a plane stops on it: no vertex below the plane, no crossing."""
    sim, xs = run(scenes.fast_throw(), 15)
    assert_no_intersections(sim, xs)
    assert xs[:, :, 2].min() >= 0.0
    stats = sim.stats()
    assert sum(stats["impacts"]) > 0, "the throw must produce impacts"
    assert len(stats["impacts"]) == 15


def test_sheet_draped_over_a_sharp_box_edge():
    """A sheet falling across a box edge drapes over it without passing through the box: the
    overhang hangs below the top (z = 0.2), and no vertex below the top is inside (x < 0)."""
    sim, xs = run(scenes.drape_over_edge(), 30)
    assert_no_intersections(sim, xs)
    assert sum(sim.stats()["proximity_pairs"]) > 0
    final = xs[-1]
    below_top = final[:, 2] < 0.2
    assert final[:, 2].min() < 0.15, "the overhang must hang down"
    assert final[below_top, 0].min() > -1e-3, "nothing below the top may be inside the box (x < 0)"


@pytest.mark.parametrize("repulsion", [True, False])
def test_sheet_folded_onto_itself_by_moving_handles(repulsion):
    """Carrying one edge over the sheet folds it without crossings; without repulsion the
    cloth–cloth contacts are impacts that the zones resolve."""
    scene = scenes.fold()
    if not repulsion:
        scene = dataclasses.replace(scene, disable=frozenset({"proximity"}))
    sim, xs = run(scene, 50)
    assert_no_intersections(sim, xs)
    carried = sim.handle_nodes
    assert xs[-1, carried, 0].min() > 0.15, "the carried edge must end up past the middle of the sheet"
    if not repulsion:
        assert sum(sim.stats()["impacts"]) > 0


@pytest.mark.parametrize("resolution", [16, 32])
def test_pyramid_crumpling_is_intersection_free(resolution):
    """The crumpled cloth in the pyramid (paper's ablation scene) stays intersection-free."""
    sim, xs = run(cg.load_scene("pyramid", resolution=resolution), 10)
    assert_no_intersections(sim, xs)
    assert sum(sim.stats()["impacts"]) > 0


def test_a_cloth_starting_inside_an_obstacle_is_rejected():
    """A cloth that starts pierced by an obstacle raises a ValueError naming the crossings."""
    crossing = scenes.scene(scenes.sheet(4, 0.4, origin=(-0.2, -0.2, 0.0)), obstacles=[scenes.box((-0.1, -0.1, -0.1), (0.1, 0.1, 0.1))])
    with pytest.raises(ValueError, match="not intersection-free"):
        cg.Simulator(crossing)


def test_an_obstacle_with_a_degenerate_face_is_rejected():
    """An obstacle face with zero area (three collinear vertices) is named in the error."""
    bad = scenes.plane()
    bad.vertices[2] = (bad.vertices[0] + bad.vertices[1]) / 2  # face (0, 1, 2) collapses
    with pytest.raises(ValueError, match="plane"):
        cg.Simulator(scenes.scene(scenes.sheet(2, 0.2, origin=(0, 0, 0.1)), obstacles=[bad]))


def test_the_original_64x64_pyramid_state_has_one_self_intersection():
    """The shipped crumpled 64² state is not intersection-free: an error by default, a warning on request."""
    scene = cg.load_scene("pyramid", resolution=64)
    with pytest.raises(ValueError, match="1 edge–triangle crossings"):
        cg.Simulator(scene)
    with pytest.warns(UserWarning, match="not intersection-free"):
        cg.Simulator(scene, initial_intersections="warn")


def test_a_zone_above_the_dense_budget_is_solved_by_the_sparse_path(monkeypatch):
    """A zone over the dense budget is solved exactly by the sparse interior-point method, not
    moved rigidly: a sheet dropped onto another ends the step where the dense QPs put it (to the
    QPs' accuracy), with no fallback and no intersection."""
    import clothgrad.response.impact_zones as impact_zones

    dense_sim, dense_xs = run(scenes.stacked_sheets(), 1)
    assert set(dense_sim.stats()["qp_solvers"][0]) == {"dense"}
    monkeypatch.setattr(impact_zones, "DENSE_QP_ENTRIES", 20)
    sim, xs = run(scenes.stacked_sheets(), 1)
    assert_no_intersections(sim, xs)
    stats = sim.stats()
    assert set(stats["qp_solvers"][0]) == {"sparse"} and stats["fallbacks"] == [[]] and stats["rigid_zones"] == [0]
    assert stats["qp_sizes"] == dense_sim.stats()["qp_sizes"]
    torch.testing.assert_close(xs, dense_xs, rtol=0, atol=1e-10)


def test_an_infeasible_zone_moves_rigidly_and_is_reported(monkeypatch):
    """The rigid fallback (a zone whose constraints are infeasible; here the QP is told so) moves
    the zone as one rigid body, shape kept, no intersection; it is never silent: the rollout
    warns once (``CollisionFallbackWarning``) and ``stats()["fallbacks"]`` lists the use."""
    import clothgrad.response.impact_zones as impact_zones

    moves = []
    rigid_motion = impact_zones._rigid_motion

    def recording(start, target, mass):
        moved = rigid_motion(start, target, mass)
        moves.append((start, moved))
        return moved

    def infeasible(target, constraints, w, settings):
        m, n = constraints.shape
        raise impact_zones.QPError("infeasible (test)", n=n, m=m, iterations=0, residual=float("inf"), infeasible=True)

    monkeypatch.setattr(impact_zones, "_rigid_motion", recording)
    monkeypatch.setattr(impact_zones, "_solve_zone", infeasible)
    sim = cg.Simulator(scenes.stacked_sheets())
    with pytest.warns(cg.CollisionFallbackWarning, match="moved rigidly a zone of") as warned:
        xs = sim.rollout(2)
    assert len([w for w in warned if issubclass(w.category, cg.CollisionFallbackWarning)]) == 1
    assert_no_intersections(sim, xs)
    stats = sim.stats()
    assert any("infeasible" in use for use in stats["fallbacks"][0])
    start, moved = moves[0]
    assert start.shape[0] <= stats["rigid_zones"][0] and start.shape[0] > 30
    assert float((moved - start).norm(dim=1).min()) > 1e-4, "the zone moved, it was not frozen"
    torch.testing.assert_close(torch.cdist(moved, moved), torch.cdist(start, start))
    assert stats["qp_sizes"][0] == []


def test_a_qp_at_its_iteration_cap_raises_naming_the_step_and_zone():
    """No solver loop runs unbounded: a zone QP that reaches its iteration cap (here 1, dense and
    sparse path) raises ``CollisionResolutionError`` naming the step and the zone, instead of a
    fallback or an endless solve."""
    import clothgrad.response.impact_zones as impact_zones

    sim = cg.Simulator(scenes.stacked_sheets())
    for dense_entries in (impact_zones.DENSE_QP_ENTRIES, 0):
        settings = dataclasses.replace(sim._response, qp_max_iterations=1)
        x0 = sim.initial_state().x
        x_tilde = x0 + sim.dt * sim.initial_state().v
        obstacles = sim.obstacle_vertices(0)
        mass = sim.params.density * sim.model.vertex_area
        original = impact_zones.DENSE_QP_ENTRIES
        impact_zones.DENSE_QP_ENTRIES = dense_entries
        try:
            with pytest.raises(cg.CollisionResolutionError, match=r"at step 7: .*the QP of zone 0 \(\d+ vertices, \d+ impacts\)") as failure:
                impact_zones.resolve_impacts(sim._detector, x0, x_tilde, obstacles, obstacles, mass, settings, step=7)
        finally:
            impact_zones.DENSE_QP_ENTRIES = original
        error = failure.value
        assert error.step == 7 and error.zone[0] == 0 and error.zone[2] > 1
        assert "iteration cap 1 reached" in str(error)


def test_rigid_motion_keeps_shape_and_momentum():
    """The rigid fallback moves a zone as a rigid body: distances are kept, the linear momentum
    is the candidate motion's, and a candidate that is itself rigid is reproduced."""
    from clothgrad.response.impact_zones import _rigid_motion  # the function itself (private)

    g = torch.Generator().manual_seed(0)
    start = torch.randn(6, 3, generator=g, dtype=torch.float64)
    mass = torch.rand(6, generator=g, dtype=torch.float64) + 0.5
    target = start + 0.1 * torch.randn(6, 3, generator=g, dtype=torch.float64)
    moved = _rigid_motion(start, target, mass)
    torch.testing.assert_close(torch.cdist(moved, moved), torch.cdist(start, start))
    torch.testing.assert_close((mass[:, None] * (moved - start)).sum(0), (mass[:, None] * (target - start)).sum(0))
    angle = torch.tensor(0.05, dtype=torch.float64)
    turn = torch.tensor([[torch.cos(angle), -torch.sin(angle), 0], [torch.sin(angle), torch.cos(angle), 0], [0, 0, 1]], dtype=torch.float64)
    rigid = start @ turn.T + torch.tensor([0.01, 0.02, -0.03], dtype=torch.float64)
    # angular momentum matches a finite rotation to second order in the angle
    torch.testing.assert_close(_rigid_motion(start, rigid, mass), rigid, rtol=0, atol=1e-3)
    single = _rigid_motion(start[:1], target[:1], mass[:1])
    torch.testing.assert_close(single, target[:1])


def test_pairs_that_start_close_do_not_pass_through_each_other():
    """The original 64 × 64 pyramid state falls at 12 m/s with many pairs closer than the
    detection thickness: a pair detected at t = 0 whose t = 0 constraint is satisfied at the end
    can still cross during the step (it did, 12 times, before the thickness-0 re-test). After a
    step, the one crossing the original state has is the only one."""
    with pytest.warns(UserWarning, match="not intersection-free"):
        sim = cg.Simulator(cg.load_scene("pyramid", resolution=64), initial_intersections="warn")
    xs = sim.rollout(1)
    faces = sim.faces.numpy()
    before = intersections(xs[0].numpy(), faces)["self"]
    after = intersections(xs[1].numpy(), faces)["self"]
    assert len(before) == 1
    assert {tuple(p) for p in after.tolist()} <= {tuple(p) for p in before.tolist()}


def test_unresolvable_contact_raises_collision_resolution_error():
    """A ceiling driven through a sheet lying on a floor leaves it nowhere to go: the step raises
    ``CollisionResolutionError`` with the step, the zone sizes, the remaining contacts and a
    replayable dump, instead of returning a penetrating state."""
    sheet = scenes.sheet(2, 0.2, origin=(-0.1, -0.1, 0.01))
    sim = cg.Simulator(scenes.scene(sheet, obstacles=[scenes.plane(0.6, z=0.0), scenes.plane(0.6, z=0.02)]))
    start = sim.obstacle_vertices(0)
    end = start.clone()
    end[4:, 2] = -0.01  # the ceiling's vertices, below the floor at the end of the step
    with pytest.raises(cg.CollisionResolutionError, match="at step 0: collision response failed") as failure:
        sim.step(sim.initial_state(), obstacle_vertices=torch.stack([start, end]))
    error = failure.value
    assert error.step == 0 and error.remaining > 0 and error.zone_sizes and error.iterations >= 1
    dump = torch.load(error.dump)
    assert set(dump) == {"x0", "x_tilde", "obstacle0", "obstacle1", "mass"}
    torch.testing.assert_close(dump["obstacle1"], end)


def test_independent_impacts_keep_a_vertex_disjoint_earliest_set():
    """The original's per-pass selection: by increasing time, skipping impacts that share a cloth
    vertex with one already kept (obstacle vertices may be shared)."""
    from clothgrad.collision.detect import Impacts
    from clothgrad.response.impact_zones import _independent

    vertices = torch.tensor([[0, 1, 2, 3], [3, 4, 5, 6], [7, 8, 9, 10], [0, 11, 12, 13], [14, 15, 16, 17]])
    count = vertices.shape[0]
    impacts = Impacts(
        vertices=vertices, weights=torch.zeros(count, 4, dtype=torch.float64),
        normal=torch.zeros(count, 3, dtype=torch.float64), time=torch.tensor([0.5, 0.2, 0.9, 0.1, 0.3]),
        edge_edge=torch.zeros(count, dtype=torch.bool), pair=torch.zeros(count, 2, dtype=torch.int64),
    )
    # vertices >= 14 are obstacle vertices; impact 3 (t 0.1) shadows impact 0, impact 1 (t 0.2) is kept
    assert _independent(impacts, 14).tolist() == [1, 2, 3, 4]


def test_independent_impacts_resolve_cloth_cloth_contact_in_more_passes():
    """With ``independent_impacts`` (the original's loop) a sheet dropped onto another lands
    intersection-free, taking more impact-zone passes than with every impact at once (its
    cloth–cloth impacts share vertices)."""
    scene = dataclasses.replace(scenes.stacked_sheets(), disable=frozenset({"proximity"}))
    passes = {}
    for independent in (False, True):
        sim, xs = run(dataclasses.replace(scene, independent_impacts=independent), 3)
        assert_no_intersections(sim, xs)
        passes[independent] = sum(sim.stats()["zone_iterations"])
    assert passes[True] > passes[False] >= 1, passes
