"""Continuous collision detection (clothgrad.collision.ccd): hand-made impacts, the exact
benchmark queries of Wang et al. 2021, a dense-sampling reference, and impact-time gradients."""

import csv
import fractions
from pathlib import Path

import pytest
import torch

from clothgrad.collision import (
    CCDResult,
    ccd_edge_edge,
    ccd_edge_edge_detailed,
    ccd_vertex_face,
    ccd_vertex_face_detailed,
    impact_time_gradient,
)
from clothgrad.collision.ccd import ccd_may_hit

F64 = torch.float64
CCD_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ccd" / "unit-tests"
FALSE_POSITIVE_BOUND = 0.05
"""Largest accepted share of the benchmark's negatives reported as hits (near misses closer
than the rounding tolerance count as hits; none of the shipped queries is that close)."""

DETAILED = {"vf": ccd_vertex_face_detailed, "ee": ccd_edge_edge_detailed}
PLAIN = {"vf": ccd_vertex_face, "ee": ccd_edge_edge}


def queries(*pairs) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack (start rows, end rows) pairs into x0, x1 tensors [N, 4, 3]."""
    x0 = torch.tensor([p[0] for p in pairs], dtype=F64)
    x1 = torch.tensor([p[1] for p in pairs], dtype=F64)
    return x0, x1


TRIANGLE = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]


def vf_query(p0, p1, tri0=TRIANGLE, tri1=TRIANGLE):
    return [p0, *tri0], [p1, *tri1]


# ---- reference distances (plain torch, any batch shape) ----------------------------------


def _segment_point(p, a, b):
    e = b - a
    ee = (e * e).sum(-1)
    s = torch.where(ee > 0, ((p - a) * e).sum(-1) / ee.clamp_min(1e-300), torch.zeros_like(ee))
    s = s.clamp(0.0, 1.0)
    return ((a + s[..., None] * e) - p).norm(dim=-1)


def reference_distance(x: torch.Tensor, kind: str) -> torch.Tensor:
    """Distance between the closed primitives of rows x [..., 4, 3]."""
    if kind == "vf":
        p, a, b, c = x.unbind(-2)
        d = torch.stack([_segment_point(p, a, b), _segment_point(p, b, c), _segment_point(p, c, a)], -1).amin(-1)
        n = torch.linalg.cross(b - a, c - a)
        nn = (n * n).sum(-1)
        lb = (torch.linalg.cross(p - a, c - a) * n).sum(-1) / nn
        lc = (torch.linalg.cross(b - a, p - a) * n).sum(-1) / nn
        la = 1 - lb - lc
        inside = (la >= 0) & (lb >= 0) & (lc >= 0) & (nn > 0)
        plane = ((p - a) * n).sum(-1).abs() / nn.sqrt()
        return torch.where(inside, torch.minimum(plane, d), d)
    a0, a1, b0, b1 = x.unbind(-2)
    d = torch.stack(
        [_segment_point(a0, b0, b1), _segment_point(a1, b0, b1), _segment_point(b0, a0, a1), _segment_point(b1, a0, a1)], -1
    ).amin(-1)
    da, db, r = a1 - a0, b1 - b0, a0 - b0
    aa, ab, bb = (da * da).sum(-1), (da * db).sum(-1), (db * db).sum(-1)
    ra, rb = (r * da).sum(-1), (r * db).sum(-1)
    det = aa * bb - ab * ab
    s = (ab * rb - bb * ra) / det
    u = (aa * rb - ab * ra) / det
    inside = (det > 1e-12 * aa * bb) & (s >= 0) & (s <= 1) & (u >= 0) & (u <= 1)
    interior = ((a0 + s[..., None] * da) - (b0 + u[..., None] * db)).norm(dim=-1)
    return torch.where(inside, torch.minimum(interior, d), d)


def lerp(x0, x1, t):
    return (1 - t)[..., None, None] * x0 + t[..., None, None] * x1


def reference_first_time(x0, x1, kind, thickness, samples=4097):
    """First t with distance <= thickness: dense sampling, then bisection [N]; NaN if none."""
    ts = torch.linspace(0.0, 1.0, samples, dtype=F64)
    d = reference_distance(lerp(x0[:, None], x1[:, None], ts[None, :].expand(x0.shape[0], -1)), kind)
    below = d <= thickness
    first = torch.argmax(below.to(torch.int64), dim=1)
    found = below.any(dim=1)
    lo = ts[(first - 1).clamp_min(0)]
    hi = ts[first]
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        inside = reference_distance(lerp(x0, x1, mid), kind) <= thickness
        hi = torch.where(inside, mid, hi)
        lo = torch.where(inside, lo, mid)
    t = torch.where(first == 0, torch.zeros_like(hi), hi)
    return torch.where(found, t, torch.full_like(t, float("nan")))


def reference_coplanar_time(x0, x1, kind, samples=4097):
    """First root of the coplanarity determinant (sampling + bisection) at which the
    primitives touch (reference distance < 1e-9) [N]; NaN if none."""

    def det(x):
        return torch.linalg.det(x[..., 1:, :] - x[..., :1, :])

    ts = torch.linspace(0.0, 1.0, samples, dtype=F64)
    out = torch.full((x0.shape[0],), float("nan"), dtype=F64)
    f = det(lerp(x0[:, None], x1[:, None], ts[None, :].expand(x0.shape[0], -1)))
    for i in range(x0.shape[0]):
        for j in torch.nonzero(torch.sign(f[i, 1:]) != torch.sign(f[i, :-1])).flatten().tolist():
            lo, hi = ts[j].clone(), ts[j + 1].clone()
            sign_lo = torch.sign(f[i, j])
            for _ in range(80):
                mid = 0.5 * (lo + hi)
                if torch.sign(det(lerp(x0[i], x1[i], mid))) == sign_lo:
                    lo = mid
                else:
                    hi = mid
            if reference_distance(lerp(x0[i], x1[i], lo), kind) < 1e-9:
                out[i] = lo
                break
    return out


# ---- random non-degenerate hits -----------------------------------------------------------


def random_vf_hits(count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A point crossing the interior of a moving, well-shaped triangle transversally."""
    g = torch.Generator().manual_seed(seed)
    tri = torch.tensor(TRIANGLE, dtype=F64) + 0.2 * torch.randn(count, 3, 3, generator=g, dtype=F64)
    weights = 0.5 + torch.rand(count, 3, generator=g, dtype=F64)
    bary = weights / weights.sum(1, keepdim=True)  # each >= 0.2: well inside
    center = (bary[:, :, None] * tri).sum(1)
    normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal = normal / normal.norm(dim=1, keepdim=True)
    height = 0.3 + 0.5 * torch.rand(count, 2, generator=g, dtype=F64)
    slide = 0.02 * torch.randn(count, 2, 3, generator=g, dtype=F64)
    p0 = center + height[:, :1] * normal + slide[:, 0]
    p1 = center - height[:, 1:] * normal + slide[:, 1]
    tri1 = tri + 0.02 * torch.randn(count, 3, 3, generator=g, dtype=F64)
    return torch.cat([p0[:, None], tri], 1), torch.cat([p1[:, None], tri1], 1)


def random_ee_hits(count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Edge A sweeping across the interior of edge B at a clear angle."""
    g = torch.Generator().manual_seed(seed)
    b = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=F64) + 0.1 * torch.randn(count, 2, 3, generator=g, dtype=F64)
    a = torch.tensor([[0.0, -1.0, 0.6], [0.0, 1.0, 0.6]], dtype=F64) + 0.1 * torch.randn(count, 2, 3, generator=g, dtype=F64)
    drop = torch.tensor([0.0, 0.0, -1.2], dtype=F64) + 0.1 * torch.randn(count, 1, 3, generator=g, dtype=F64)
    b1 = b + 0.05 * torch.randn(count, 2, 3, generator=g, dtype=F64)
    return torch.cat([a, b], 1), torch.cat([a + drop, b1], 1)


RANDOM_HITS = {"vf": random_vf_hits, "ee": random_ee_hits}


# ---- hand-made impacts --------------------------------------------------------------------


def test_point_falls_through_triangle_interior():
    """A point falling through a fixed triangle hits at the analytic time, weights and normal."""
    x0, x1 = queries(vf_query([0.2, 0.2, 1.0], [0.2, 0.2, -1.0]))
    r = ccd_vertex_face_detailed(x0, x1)
    assert isinstance(r, CCDResult)
    assert r.hit.tolist() == [True]
    torch.testing.assert_close(r.t, torch.tensor([0.5], dtype=F64), rtol=0, atol=1e-15)
    torch.testing.assert_close(r.weights, torch.tensor([[1.0, -0.6, -0.2, -0.2]], dtype=F64), rtol=0, atol=1e-14)
    torch.testing.assert_close(r.normal, torch.tensor([[0.0, 0.0, 1.0]], dtype=F64))


def test_point_passing_beside_triangle_misses():
    """A point crossing the triangle's plane outside the triangle misses (t is NaN)."""
    x0, x1 = queries(vf_query([0.8, 0.8, 1.0], [0.8, 0.8, -1.0]), vf_query([-0.1, 0.5, 1.0], [-0.1, 0.5, -1.0]))
    hit, t = ccd_vertex_face(x0, x1)
    assert hit.tolist() == [False, False]
    assert torch.isnan(t).all()
    r = ccd_vertex_face_detailed(x0, x1)
    assert torch.isnan(r.weights).all() and torch.isnan(r.normal).all()


def test_edge_crosses_edge_at_known_time():
    """Edge A dropping across a fixed edge B touches at t = 0.5, at both midpoints."""
    x0, x1 = queries(
        ([[0.0, -1.0, 1.0], [0.0, 1.0, 1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
         [[0.0, -1.0, -1.0], [0.0, 1.0, -1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    )
    r = ccd_edge_edge_detailed(x0, x1)
    assert r.hit.tolist() == [True]
    torch.testing.assert_close(r.t, torch.tensor([0.5], dtype=F64), rtol=0, atol=1e-15)
    torch.testing.assert_close(r.weights, torch.tensor([[0.5, 0.5, -0.5, -0.5]], dtype=F64))
    torch.testing.assert_close(r.normal, torch.tensor([[0.0, 0.0, 1.0]], dtype=F64))


def test_edges_pass_each_other_without_touching():
    """Edge A dropping past the end of edge B misses."""
    x0, x1 = queries(
        ([[2.0, -1.0, 1.0], [2.0, 1.0, 1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
         [[2.0, -1.0, -1.0], [2.0, 1.0, -1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    )
    hit, t = ccd_edge_edge(x0, x1)
    assert hit.tolist() == [False]


def test_parallel_edges_slide_into_contact():
    """Parallel edges meet: one dropping onto the other (t = 0.5), one sliding along its line
    onto the other's end (collinear motion, t = 0.4), one staying parallel and apart (miss)."""
    b = [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    x0, x1 = queries(
        ([[-0.5, 0.0, 1.0], [0.5, 0.0, 1.0], *b], [[-0.5, 0.0, -1.0], [0.5, 0.0, -1.0], *b]),
        ([[2.0, 0.0, 0.0], [3.0, 0.0, 0.0], *b], [[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], *b]),
        ([[-0.5, 0.0, 1.0], [0.5, 0.0, 1.0], *b], [[-0.5, 0.0, 0.5], [0.5, 0.0, 0.5], *b]),
    )
    r = ccd_edge_edge_detailed(x0, x1)
    assert r.hit.tolist() == [True, True, False]
    torch.testing.assert_close(r.t[:2], torch.tensor([0.5, 0.4], dtype=F64), rtol=0, atol=1e-12)
    # the collinear contact is end a0 of A on end b1 of B
    torch.testing.assert_close(r.weights[1], torch.tensor([1.0, 0.0, 0.0, -1.0], dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(r.normal[0], torch.tensor([0.0, 0.0, 1.0], dtype=F64))


def test_contact_at_start_and_at_end_of_step():
    """Touching at t = 0 (moving away) gives t = 0; reaching the face exactly at t = 1 gives
    t = 1; stopping 2⁻³⁰ short of it (far above the 1e-12 rounding tolerance) misses."""
    x0, x1 = queries(
        vf_query([0.25, 0.25, 0.0], [0.25, 0.25, 1.0]),
        vf_query([0.25, 0.25, 1.0], [0.25, 0.25, 0.0]),
        vf_query([0.25, 0.25, 1.0], [0.25, 0.25, 2.0 ** -30]),
    )
    hit, t = ccd_vertex_face(x0, x1)
    assert hit.tolist() == [True, True, False]
    assert t[:2].tolist() == [0.0, 1.0]
    e0, e1 = queries(
        ([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
         [[0.0, -1.0, 1.0], [0.0, 1.0, 1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    )
    hit, t = ccd_edge_edge(e0, e1)
    assert hit.tolist() == [True] and t.tolist() == [0.0]
    hit, t = ccd_edge_edge(e1, e0)
    assert hit.tolist() == [True] and t.tolist() == [1.0]


def test_point_touching_triangle_edge_and_vertex():
    """A point landing exactly on an edge's midpoint or on a vertex hits, with boundary weights."""
    x0, x1 = queries(
        vf_query([0.5, 0.0, 1.0], [0.5, 0.0, -1.0]),
        vf_query([1.0, 0.0, 2.0], [1.0, 0.0, -2.0]),
        vf_query([0.5, -1e-3, 1.0], [0.5, -1e-3, -1.0]),
    )
    r = ccd_vertex_face_detailed(x0, x1)
    assert r.hit.tolist() == [True, True, False]
    torch.testing.assert_close(r.t[:2], torch.tensor([0.5, 0.5], dtype=F64), rtol=0, atol=1e-15)
    torch.testing.assert_close(r.weights[:2], torch.tensor([[1.0, -0.5, -0.5, 0.0], [1.0, 0.0, -1.0, 0.0]], dtype=F64))


def test_coplanar_motion_hits_and_misses():
    """In-plane motion: entering the triangle through an edge hits when it crosses it (t = 0.8),
    moving past the triangle in its plane misses, a sliding contact from the start hits at 0."""
    x0, x1 = queries(
        vf_query([-1.0, 0.25, 0.0], [0.25, 0.25, 0.0]),
        vf_query([-1.0, 2.0, 0.0], [2.0, 2.0, 0.0]),
        vf_query([0.1, 0.1, 0.0], [0.3, 0.1, 0.0]),
    )
    hit, t = ccd_vertex_face(x0, x1)
    assert hit.tolist() == [True, False, True]
    torch.testing.assert_close(t[[0, 2]], torch.tensor([0.8, 0.0], dtype=F64), rtol=0, atol=1e-12)
    # edges in a common plane, A sweeping in that plane into B
    e0, e1 = queries(
        ([[0.0, 1.0, 0.0], [0.0, 2.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
         [[0.0, -1.0, 0.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
        ([[2.0, 1.0, 0.0], [2.0, 2.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
         [[2.0, -1.0, 0.0], [2.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
    )
    hit, t = ccd_edge_edge(e0, e1)
    assert hit.tolist() == [True, False]
    torch.testing.assert_close(t[:1], torch.tensor([0.5], dtype=F64), rtol=0, atol=1e-12)


def test_degenerate_triangle_is_a_segment():
    """A triangle collapsed onto a segment is hit where the point crosses that segment only."""
    sliver = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.0, 0.0]]
    x0, x1 = queries(
        vf_query([0.25, 1.0, 0.0], [0.25, -1.0, 0.0], sliver, sliver),
        vf_query([0.25, 1.0, 0.5], [0.25, -1.0, 0.5], sliver, sliver),
    )
    hit, t = ccd_vertex_face(x0, x1)
    assert hit.tolist() == [True, False]
    torch.testing.assert_close(t[:1], torch.tensor([0.5], dtype=F64), rtol=0, atol=1e-12)


def test_thickness_hits_earlier():
    """With thickness δ the point falling through the face hits when it is δ above it, earlier
    than the touch; the normal points from the triangle to the point, at distance δ."""
    beside = 0.5 + 0.025 * 2.0 ** 0.5  # 0.05 outside edge bc (x + y = 1)
    x0, x1 = queries(
        vf_query([0.2, 0.2, 1.0], [0.2, 0.2, -1.0]), vf_query([beside, beside, 1.0], [beside, beside, -1.0])
    )
    _, t_touch = ccd_vertex_face(x0, x1)
    r = ccd_vertex_face_detailed(x0, x1, thickness=0.1)
    assert r.hit.tolist() == [True, True] and bool(torch.isnan(t_touch[1]))
    torch.testing.assert_close(r.t[0], torch.tensor(0.45, dtype=F64), rtol=0, atol=1e-14)
    assert r.t[0] < t_touch[0]
    torch.testing.assert_close(r.normal[0], torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    x = lerp(x0, x1, r.t)
    separation = (r.weights[:, :, None] * x).sum(1)
    torch.testing.assert_close((separation * r.normal).sum(1), torch.full((2,), 0.1, dtype=F64))
    # the second point comes within δ of edge bc at height √(δ² − 0.05²)
    torch.testing.assert_close(r.t[1], torch.tensor((1 - 0.0075**0.5) / 2, dtype=F64), rtol=0, atol=1e-14)
    torch.testing.assert_close(reference_distance(x, "vf"), torch.full((2,), 0.1, dtype=F64))


@pytest.mark.parametrize("kind", ["vf", "ee"])
def test_normal_points_from_b_to_a_and_against_approach(kind):
    """Normals are unit, Σ w x(t) · n >= 0, and oppose the relative approach velocity."""
    x0, x1 = RANDOM_HITS[kind](64, seed=5)
    for thickness in (0.0, 0.02):
        r = DETAILED[kind](x0, x1, thickness=thickness)
        assert bool(r.hit.all())
        torch.testing.assert_close(r.normal.norm(dim=1), torch.ones(64, dtype=F64))
        x = lerp(x0, x1, r.t)
        assert bool(((r.weights[:, :, None] * x).sum(1) * r.normal).sum(1).ge(-1e-12).all())
        approach = (r.weights[:, :, None] * (x1 - x0)).sum(1)
        assert bool((approach * r.normal).sum(1).le(0).all())


# ---- exact benchmark queries --------------------------------------------------------------


def load_queries(path: Path) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """x0, x1 [N, 4, 3] and the exact truth [N] of one benchmark file."""
    with path.open() as f:
        rows = [list(map(int, row)) for row in csv.reader(f)]
    coordinates = torch.tensor(
        [[float(fractions.Fraction(r[2 * k], r[2 * k + 1])) for k in range(3)] for r in rows], dtype=F64
    ).view(-1, 8, 3)
    truth = torch.tensor([rows[8 * i][6] == 1 for i in range(len(rows) // 8)])
    return coordinates[:, :4].contiguous(), coordinates[:, 4:].contiguous(), truth


BENCHMARK_FILES = sorted(CCD_DATA.glob("*/*.csv")) if CCD_DATA.is_dir() else []


@pytest.mark.skipif(not BENCHMARK_FILES, reason=f"CCD benchmark queries not found under {CCD_DATA}")
@pytest.mark.parametrize("path", BENCHMARK_FILES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_benchmark_queries_have_no_false_negatives(path):
    """Every exactly-touching benchmark query is reported; false positives stay rare."""
    x0, x1, truth = load_queries(path)
    kind = "vf" if path.parent.name == "vertex-face" else "ee"
    hit, t = PLAIN[kind](x0, x1)
    false_negatives = torch.nonzero(truth & ~hit).flatten().tolist()
    false_positives = int((hit & ~truth).sum())
    negatives = int((~truth).sum())
    print(f"{path.parent.name}/{path.name}: {len(truth)} queries, {int(truth.sum())} touching, "
          f"false negatives {len(false_negatives)}, false positives {false_positives}/{negatives}")
    assert false_negatives == []
    assert false_positives <= FALSE_POSITIVE_BOUND * negatives
    assert bool(((t[hit] >= 0) & (t[hit] <= 1)).all())


# ---- agreement with references ------------------------------------------------------------


@pytest.mark.parametrize("kind", ["vf", "ee"])
@pytest.mark.parametrize("thickness", [0.01, 0.1])
def test_time_matches_sampling_reference_with_thickness(kind, thickness):
    """With δ > 0, t equals the first time the sampled distance reaches δ (bisection) to 1e-8."""
    x0, x1 = RANDOM_HITS[kind](200, seed=1)
    hit, t = PLAIN[kind](x0, x1, thickness=thickness)
    t_ref = reference_first_time(x0, x1, kind, thickness)
    assert bool(hit.all()) and not bool(torch.isnan(t_ref).any())
    assert float((t - t_ref).abs().max()) < 1e-8


@pytest.mark.parametrize("kind", ["vf", "ee"])
def test_touch_time_matches_coplanarity_reference(kind):
    """With δ = 0, t equals the sampled-and-bisected root of the coplanarity determinant to 1e-8."""
    x0, x1 = RANDOM_HITS[kind](40, seed=2)
    hit, t = PLAIN[kind](x0, x1)
    t_ref = reference_coplanar_time(x0, x1, kind)
    assert bool(hit.all()) and not bool(torch.isnan(t_ref).any())
    assert float((t - t_ref).abs().max()) < 1e-8


@pytest.mark.parametrize("kind", ["vf", "ee"])
def test_random_misses_agree_with_reference(kind):
    """On random nearby motions, hits and misses agree with dense sampling (δ > 0)."""
    g = torch.Generator().manual_seed(3)
    x0 = torch.rand(300, 4, 3, generator=g, dtype=F64)
    x1 = x0 + 0.3 * torch.randn(300, 4, 3, generator=g, dtype=F64)
    thickness = 0.05
    hit, t = PLAIN[kind](x0, x1, thickness=thickness)
    t_ref = reference_first_time(x0, x1, kind, thickness)
    # sampling can only miss a dip shorter than its step; the CCD must find all it finds
    assert bool(hit[~torch.isnan(t_ref)].all())
    assert 0 < int(hit.sum()) < 300
    both = hit & ~torch.isnan(t_ref)
    assert float((t[both] - t_ref[both]).abs().max()) < 1e-8


@pytest.mark.parametrize("kind", ["vf", "ee"])
def test_first_contact_through_a_vertex_or_edge_feature_matches_reference(kind):
    """Where the first contact is of a point, edge or endpoint feature (searched after the face /
    lines feature, on [0, its contact] only), t still matches dense sampling to 1e-8."""
    g = torch.Generator().manual_seed(4)
    x0 = torch.rand(300, 4, 3, generator=g, dtype=F64)
    x1 = x0 + 0.3 * torch.randn(300, 4, 3, generator=g, dtype=F64)
    thickness = 0.05
    result = DETAILED[kind](x0, x1, thickness=thickness)
    t_ref = reference_first_time(x0, x1, kind, thickness)
    # a closest point on the boundary of the triangle or of a segment: a later feature's contact
    bounds = result.weights[:, 1:] if kind == "vf" else torch.stack([result.weights[:, 1], -result.weights[:, 3]], 1)
    boundary = result.hit & ((bounds == 0) | (bounds.abs() == 1)).any(1) & (result.t > 0)
    both = boundary & ~torch.isnan(t_ref)
    assert int(both.sum()) >= 5
    assert float((result.t[both] - t_ref[both]).abs().max()) < 1e-8


# ---- conservative prefilter ---------------------------------------------------------------


def degenerate_queries(count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearby random motions made degenerate: coincident rows, a row on the segment of two others
    (collinear triangle, point on an edge's line), no motion, a rigid translation, parallel edges,
    in-plane motion, and exactly touching at the start."""
    g = torch.Generator().manual_seed(seed)
    x0 = torch.rand(count, 4, 3, generator=g, dtype=F64)
    x1 = x0 + 0.3 * torch.randn(count, 4, 3, generator=g, dtype=F64)
    s = torch.rand(count, 1, generator=g, dtype=F64)
    case = torch.arange(count) % 8
    for x in (x0, x1):
        x[case == 0, 2] = x[case == 0, 1]
        line = case == 1
        x[line, 3] = (1 - s[line]) * x[line, 1] + s[line] * x[line, 2]
        parallel = case == 4
        x[parallel, 3] = x[parallel, 2] + s[parallel] * (x[parallel, 1] - x[parallel, 0])
        flat = case == 5
        x[flat, :, 2] = 0.5
    x1[case == 2] = x0[case == 2]
    x1[case == 3] = x0[case == 3] + 0.3 * torch.randn(int((case == 3).sum()), 1, 3, generator=g, dtype=F64)
    touch = case == 6
    x0[touch, 0] = (x0[touch, 1] + x0[touch, 2] + x0[touch, 3]) / 3
    return x0, x1


@pytest.mark.parametrize("kind", ["vf", "ee"])
@pytest.mark.parametrize("thickness", [0.0, 1e-3, 0.05])
def test_prefilter_keeps_every_hit_of_random_and_degenerate_queries(kind, thickness):
    """The prefilter never rejects a query the full CCD reports as a hit (random, degenerate and
    hand-made queries), and it does reject most far misses."""
    x0, x1 = degenerate_queries(4000, seed=8)
    hits0, hits1 = RANDOM_HITS[kind](200, seed=9)
    x0, x1 = torch.cat([x0, hits0]), torch.cat([x1, hits1])
    keep = ccd_may_hit(x0, x1, kind, thickness=thickness)
    hit, _ = PLAIN[kind](x0, x1, thickness=thickness)
    assert int(hit.sum()) > 300
    assert torch.nonzero(hit & ~keep).flatten().tolist() == []
    far = ~hit & (reference_first_time(x0, x1, kind, thickness + 0.02, samples=257).isnan())
    assert int(far.sum()) > 100 and float(keep[far].float().mean()) < 0.1


@pytest.mark.skipif(not BENCHMARK_FILES, reason=f"CCD benchmark queries not found under {CCD_DATA}")
@pytest.mark.parametrize("path", BENCHMARK_FILES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_prefilter_keeps_every_benchmark_hit(path):
    """On the exact benchmark queries the prefilter keeps every touching query and every CCD
    hit, at thickness 0 and 1e-6."""
    x0, x1, truth = load_queries(path)
    kind = "vf" if path.parent.name == "vertex-face" else "ee"
    for thickness in (0.0, 1e-6):
        keep = ccd_may_hit(x0, x1, kind, thickness=thickness)
        hit, _ = PLAIN[kind](x0, x1, thickness=thickness)
        assert torch.nonzero((hit | truth) & ~keep).flatten().tolist() == []


def test_prefilter_rejects_separated_motions():
    """Primitives that stay apart are rejected: a point gliding above a triangle, both translating
    together far apart, an edge passing over another; touching ones are kept."""
    x0, x1 = queries(
        vf_query([0.2, 0.2, 1.0], [0.8, 0.8, 0.5]),
        vf_query([0.2, 0.2, 0.1], [5.2, 0.2, 0.1], TRIANGLE, [[5.0, 0.0, 0.0], [6.0, 0.0, 0.0], [5.0, 1.0, 0.0]]),
        vf_query([0.2, 0.2, 1.0], [0.2, 0.2, -1.0]),
    )
    assert ccd_may_hit(x0, x1, "vf", thickness=0.01).tolist() == [False, False, True]
    e0, e1 = queries(
        ([[0.0, -1.0, 1.0], [0.0, 1.0, 1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
         [[3.0, -1.0, 1.0], [3.0, 1.0, 1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
        ([[0.0, -1.0, 1.0], [0.0, 1.0, 1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
         [[0.0, -1.0, -1.0], [0.0, 1.0, -1.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
    )
    assert ccd_may_hit(e0, e1, "ee", thickness=0.01).tolist() == [False, True]


# ---- impact-time gradient -----------------------------------------------------------------


def finite_difference_gradient(x0, x1, kind, thickness, h=1e-7):
    """Central differences of the CCD time in every coordinate of x0 and x1 [N, 2, 4, 3]."""
    n = x0.shape[0]
    x = torch.stack([x0, x1], 1).reshape(n, 24)
    eye = torch.eye(24, dtype=F64)
    plus = (x[:, None, :] + h * eye).reshape(n * 24, 2, 4, 3)
    minus = (x[:, None, :] - h * eye).reshape(n * 24, 2, 4, 3)
    _, t_plus = PLAIN[kind](plus[:, 0], plus[:, 1], thickness=thickness)
    _, t_minus = PLAIN[kind](minus[:, 0], minus[:, 1], thickness=thickness)
    return ((t_plus - t_minus) / (2 * h)).reshape(n, 2, 4, 3)


@pytest.mark.parametrize("kind", ["vf", "ee"])
@pytest.mark.parametrize("thickness", [0.0, 0.02])
def test_impact_time_gradient_matches_finite_differences(kind, thickness):
    """∂t/∂(x0, x1) (eqs. 6–7 for δ = 0, the distance equation for δ > 0) matches central
    differences of the CCD time to relative error 1e-5."""
    x0, x1 = RANDOM_HITS[kind](8, seed=4)
    hit, t = PLAIN[kind](x0, x1, thickness=thickness)
    assert bool(hit.all())
    grad = impact_time_gradient(x0, x1, t, kind, thickness=thickness)
    assert grad.shape == (8, 2, 4, 3)
    fd = finite_difference_gradient(x0, x1, kind, thickness)
    error = (grad - fd).flatten(1).norm(dim=1) / fd.flatten(1).norm(dim=1)
    assert float(error.max()) <= 1e-5


def test_impact_time_gradient_is_differentiable_and_nan_for_misses():
    """The δ = 0 gradient is a torch expression (autograd flows through it); misses give NaN."""
    x0, x1 = random_vf_hits(2, seed=6)
    x0[1, 0, :2] += 5.0
    x1[1, 0, :2] += 5.0
    hit, t = ccd_vertex_face(x0, x1)
    assert hit.tolist() == [True, False]
    x0 = x0.requires_grad_(True)
    grad = impact_time_gradient(x0, x1, t, "vf")
    assert bool(torch.isnan(grad[1]).all())
    grad[0].sum().backward()
    assert bool(torch.isfinite(x0.grad[0]).all())


# ---- bad input ----------------------------------------------------------------------------


def test_bad_input_raises_clear_errors():
    """Wrong types, dtypes, shapes, devices, non-finite values, thickness or kind raise."""
    x0, x1 = queries(vf_query([0.2, 0.2, 1.0], [0.2, 0.2, -1.0]))
    with pytest.raises(TypeError, match="float64"):
        ccd_vertex_face(x0.float(), x1.float())
    with pytest.raises(TypeError, match="torch.Tensor"):
        ccd_edge_edge(x0.numpy(), x1)
    with pytest.raises(ValueError, match=r"\[N, 4, 3\]"):
        ccd_vertex_face(x0[:, :3], x1[:, :3])
    with pytest.raises(ValueError, match="same shape"):
        ccd_vertex_face(x0, torch.cat([x1, x1]))
    bad = x1.clone()
    bad[0, 2, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        ccd_edge_edge_detailed(x0, bad)
    with pytest.raises(ValueError, match="thickness"):
        ccd_vertex_face(x0, x1, thickness=-1e-3)
    with pytest.raises(ValueError, match="thickness"):
        ccd_vertex_face(x0, x1, thickness=float("inf"))
    with pytest.raises(TypeError, match="thickness"):
        ccd_vertex_face(x0, x1, thickness="0.1")
    with pytest.raises(ValueError, match="kind"):
        ccd_may_hit(x0, x1, "fv")
    with pytest.raises(TypeError, match="float64"):
        ccd_may_hit(x0.float(), x1.float(), "vf")
    _, t = ccd_vertex_face(x0, x1)
    with pytest.raises(ValueError, match="kind"):
        impact_time_gradient(x0, x1, t, "fv")
    with pytest.raises(ValueError, match="shape"):
        impact_time_gradient(x0, x1, t[:0], "vf")


def test_empty_batch():
    """An empty batch gives empty results without launching a kernel."""
    empty = torch.zeros(0, 4, 3, dtype=F64)
    hit, t = ccd_edge_edge(empty, empty)
    assert hit.shape == (0,) and t.shape == (0,) and hit.dtype == torch.bool


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("kind", ["vf", "ee"])
def test_cuda_matches_cpu(kind):
    """The same kernel source gives the same impacts on CUDA as on the CPU."""
    g = torch.Generator().manual_seed(7)
    x0 = torch.rand(500, 4, 3, generator=g, dtype=F64)
    x1 = x0 + 0.3 * torch.randn(500, 4, 3, generator=g, dtype=F64)
    for thickness in (0.0, 0.05):
        cpu = DETAILED[kind](x0, x1, thickness=thickness)
        gpu = DETAILED[kind](x0.cuda(), x1.cuda(), thickness=thickness)
        assert torch.equal(cpu.hit, gpu.hit.cpu())
        torch.testing.assert_close(gpu.t.cpu(), cpu.t, rtol=0, atol=1e-12, equal_nan=True)
        keep = ccd_may_hit(x0.cuda(), x1.cuda(), kind, thickness=thickness).cpu()
        assert torch.equal(keep, ccd_may_hit(x0, x1, kind, thickness=thickness))
