"""Collision response by non-rigid impact zones (Harmon et al. 2008; paper §3.4; docs/method.md §4).

Loop: detect impacts between the start positions and the current end positions → merge all
impacts found so far into zones of cloth vertices that touch → for each zone solve
``min ½ (z − x̃)ᵀ W (z − x̃)  s.t.  G z + h <= 0`` (one row per impact:
``Σ_k w_k n·z_k >= δ``, obstacle vertices folded into ``h``) → detect again, until no new impact.
Small zones' QPs are solved by the dense exact methods (``response.qp``), large ones (over
``DENSE_QP_ENTRIES`` entries of ``G``) by the sparse interior-point method (``response.sparse_qp``),
both to a relative KKT residual of 1e-10 or better; every solver loop is capped, and a QP that
fails for any other reason than infeasibility raises ``CollisionResolutionError`` naming the step
and the zone. Fallbacks, the last resorts, each recorded in the statistics (``fallbacks``): a zone
whose constraints are infeasible moves rigidly (Bridson et al. 2002's rigid impact zones: the
start positions translated and turned so that the zone's linear and angular momentum are those of
the candidate motion); a zone that needs this again on a later pass, and zones that do not settle
within the iteration budget, are frozen (they keep their start-of-step positions, which were
collision-free); if impacts remain after that, ``CollisionResolutionError`` is raised with a dump
of the state. Never a silently penetrating state.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
import torch

from clothgrad.collision.detect import ImpactDetector, Impacts
from clothgrad.collision.proximity import closest_points
from clothgrad.errors import SimulationError
from clothgrad.response.constraints import ImpactGeometry, impact_geometry, zone_constraints
from clothgrad.response.qp import DENSE_ENTRY_LIMIT, QPError, zone_qp
from clothgrad.response.sparse_qp import SPARSE_MAX_ITERATIONS, sparse_zone_qp

DENSE_QP_ENTRIES = 1_000_000
"""Largest ``m · n`` (entries of a zone's dense ``G``) solved by the dense methods; larger zones
go to the sparse interior-point method."""


class CollisionResolutionError(SimulationError):
    """Impact zones failed to make a step collision-free (a ``SimulationError``).

    Attributes:
        step: The step index.
        iterations: Iterations of the impact-zone loop that ran.
        zone_sizes: Vertex count of each zone at the end.
        remaining: Impacts still present (0 when a zone's QP failed: see ``zone``).
        dump: Path of a ``torch.save`` file with the start/candidate positions for replay.
        zone: For a zone QP that failed (iteration cap, accuracy), ``(index, vertices, impacts)``
            of that zone in the pass; else ``None``.
    """

    def __init__(
        self, step: int, iterations: int, zone_sizes: list[int], remaining: int, dump: str,
        *, zone: tuple[int, int, int] | None = None, reason: str | None = None,
    ):
        if zone is None:
            what = (
                f"{remaining} impacts remain after {iterations} impact-zone iterations "
                f"(zone sizes {zone_sizes[:10]}{'...' if len(zone_sizes) > 10 else ''})"
            )
        else:
            what = (
                f"the QP of zone {zone[0]} ({zone[1]} vertices, {zone[2]} impacts) in impact-zone "
                f"iteration {iterations} failed: {reason}"
            )
        super().__init__(step, f"collision response failed: {what}; state dumped to {dump}")
        self.step, self.iterations, self.zone_sizes, self.remaining, self.dump = step, iterations, zone_sizes, remaining, dump
        self.zone = zone


class CollisionFallbackWarning(UserWarning):
    """A step's collision response used a fallback (rigid or frozen zone): those vertices do not
    move as the zone QP would move them. Given once per rollout; ``Simulator.stats()["fallbacks"]``
    lists every use."""


@dataclass
class ResponseStats:
    """What one step's collision response did (for ``Simulator.stats()``)."""

    impacts: int = 0
    zones: int = 0
    zone_iterations: int = 0
    qp_sizes: list[tuple[int, int]] = field(default_factory=list)
    qp_solvers: list[str] = field(default_factory=list)  # "dense" or "sparse", one per qp_sizes entry
    rigid_zones: int = 0  # distinct cloth vertices moved rigidly or frozen by the fallbacks
    fallbacks: list[str] = field(default_factory=list)  # each use of a fallback, in words
    detection_seconds: float = 0.0
    qp_seconds: float = 0.0


class _ZoneQPFailure(Exception):
    """A zone QP failed for another reason than infeasibility (``resolve_impacts`` reports it)."""

    def __init__(self, zone: tuple[int, int, int], error: QPError):
        super().__init__(str(error))
        self.zone, self.error = zone, error


@dataclass(frozen=True)
class ResponseSettings:
    """Settings of the impact-zone loop.

    Attributes:
        thickness: Impact thickness δ [m] (ARCSim's projection thickness): a resolved pair ends
            the step at least δ apart.
        max_iterations: Impact-zone iterations before the freeze fallback.
        backward: QP backward mode, ``"qr"`` or ``"kkt"``.
        time_gradient: Differentiate the impact times (``False``: the original code's cut).
        qp_max_iterations: Cap on each zone QP solver's iterations (``None``: the dense methods'
            ``10 m + 100`` and the sparse method's ``SPARSE_MAX_ITERATIONS``).
        independent_impacts: Constrain per pass only impacts that share no cloth vertex, the
            earliest first (the original's ``independent_impacts``); the others are found again
            on the next pass if the solves have not already separated them.
    """

    thickness: float
    max_iterations: int = 30
    backward: str = "qr"
    time_gradient: bool = True
    qp_max_iterations: int | None = None
    independent_impacts: bool = False

    @property
    def detection_thickness(self) -> float:
        """Distance [m] at which a moving pair counts as an impact: δ/10.

        Below δ on purpose (ARCSim detects at ~0 and projects to δ): a pair just resolved to
        exactly δ is not detected again on the next pass, so the loop terminates.
        """
        return 0.1 * self.thickness


def resolve_impacts(
    detector: ImpactDetector,
    x0: torch.Tensor,
    x_tilde: torch.Tensor,
    obstacle0: torch.Tensor,
    obstacle1: torch.Tensor,
    mass: torch.Tensor,
    settings: ResponseSettings,
    *,
    step: int = 0,
) -> tuple[torch.Tensor, ResponseStats]:
    """Map candidate end positions to collision-free ones.

    Args:
        detector: Impact detector of the scene's primitives.
        x0: Cloth positions at the start of the step [m], [V, 3] (collision-free).
        x_tilde: Candidate cloth positions at the end of the step [m], [V, 3].
        obstacle0, obstacle1: Obstacle positions at the start and end of the step [m], [Vo, 3].
        mass: Cloth vertex masses [kg], [V].
        settings: Loop settings.
        step: Step index (for error messages).

    Returns:
        Collision-free end positions [V, 3] and statistics. The positions are differentiable in
        every input: through each zone's QP (target, masses) and through its constraints, whose
        geometry depends on ``x0``, the obstacle positions and the iterate each impact was
        detected with (``response.constraints``).
    """
    stats = ResponseStats()
    vertex_count = x0.shape[0]
    start = torch.cat([x0, obstacle0])
    z = x_tilde
    found: list[Impacts] = []
    geometry: list[ImpactGeometry] = []
    seen: set[tuple[bool, int, int]] = set()
    solved: dict[bytes, torch.Tensor] = {}
    rigid = torch.zeros(vertex_count, dtype=torch.bool, device=x0.device)
    previous_end: torch.Tensor | None = None
    pending_vertices = torch.zeros(0, dtype=torch.int64, device=x0.device)
    for iteration in range(settings.max_iterations + 1):
        clock = time.perf_counter()
        end = torch.cat([z, obstacle1])
        # after the first pass only pairs with a vertex moved by the last zone solves can change,
        # and the pairs the last pass constrained must be tested again
        changed = None if previous_end is None else (end.detach() != previous_end).any(1)
        moved = None if changed is None else changed.index_fill(0, pending_vertices, True)
        detected = detector.find(start.detach(), end.detach(), settings.detection_thickness, moved=moved)
        new, crossing = _needing_constraints(detector, detected, seen, start.detach(), z, obstacle1, settings)
        pending = Impacts.concatenate([new, crossing])
        pending_vertices = pending.vertices.reshape(-1)
        previous_end = end.detach()
        stats.detection_seconds += time.perf_counter() - clock
        stats.zone_iterations = iteration
        if pending.count == 0:
            stats.rigid_zones = int(rigid.sum())
            return z, stats
        # out of iterations, or the last solves moved nothing (rigid zones): the fallback
        if iteration == settings.max_iterations or (changed is not None and not bool(changed.any())):
            break
        for part, part_thickness in ((new, settings.detection_thickness), (crossing, 0.0)):
            found.append(part)
            geometry.append(impact_geometry(part, start, end, part_thickness, time_gradient=settings.time_gradient))
        impacts = Impacts.concatenate(found)
        stats.impacts = impacts.count
        zones = _zones(impacts, vertex_count)
        stats.zones = len(zones)
        clock = time.perf_counter()
        try:
            z = _solve_zones(
                x0, x_tilde, z.detach(), zones, impacts, ImpactGeometry.concatenate(geometry), obstacle1, mass,
                settings, stats, solved, rigid,
            )
        except _ZoneQPFailure as failure:
            dump = _dump(step, x0, x_tilde, obstacle0, obstacle1, mass)
            raise CollisionResolutionError(
                step, iteration, [len(v) for v, _ in zones], 0, dump, zone=failure.zone, reason=str(failure.error)
            ) from failure.error
        stats.qp_seconds += time.perf_counter() - clock
    # last resort: freeze (at their collision-free start positions) the zones still in contact
    zones = _zones(Impacts.concatenate(found + [pending]), vertex_count)
    frozen = torch.as_tensor(_zone_vertices_touched(pending, zones, vertex_count), device=z.device)
    z = torch.where(frozen[:, None], x0, z)
    stats.rigid_zones = int((rigid | frozen).sum())
    stats.fallbacks.append(
        f"froze {int(frozen.sum())} vertices at their start positions: impacts remained after "
        f"{stats.zone_iterations} impact-zone iterations"
    )
    end = torch.cat([z, obstacle1]).detach()
    remaining = detector.find(start.detach(), end, settings.detection_thickness)
    remaining = remaining.select(~_touching_at_start(remaining, start.detach()))
    # after the fallback only a contact (thickness 0) is a failure; pairs left closer than δ are not
    unresolved = detector.retest(remaining, start.detach(), end, 0.0).count
    if unresolved:
        zone_sizes = [len(v) for v, _ in zones]
        dump = _dump(step, x0, x_tilde, obstacle0, obstacle1, mass)
        raise CollisionResolutionError(step, stats.zone_iterations, zone_sizes, unresolved, dump)
    return z, stats


def _needing_constraints(
    detector: ImpactDetector, detected: Impacts, seen: set[tuple[bool, int, int]], start: torch.Tensor,
    z: torch.Tensor, obstacle1: torch.Tensor, settings: ResponseSettings,
) -> tuple[Impacts, Impacts]:
    """The detected impacts that need a (further) constraint; records their pairs as seen.

    Returns ``(new, crossing)``:

    - ``new``: pairs not seen before, and seen pairs whose end positions are not separated along
      the newly detected normal (e.g. after the geometry rotated away from the old one);
    - ``crossing``: seen pairs that are separated at the end but still touch during the step
      (thickness-0 CCD), with the geometry at that contact. A pair that came within the detection
      thickness at t = 0 (it started that close) is detected with the same time, weights and
      normal on every pass, so its constraint, a linearization at t = 0, cannot stop it from
      passing through its partner when the primitives rotate; the contact geometry can.

    Pairs that already touch or intersect at the start of the step are left out: no constraint
    can separate them consistently (an intersection-free start has none; a start accepted with
    ``initial_intersections="warn"`` keeps its crossings). With ``independent_impacts`` only a
    vertex-disjoint subset of the two is returned (and recorded as seen).
    """
    if detected.count == 0:  # most passes of most steps: nothing to sort out
        return detected, detected
    detected = detected.select(~_touching_at_start(detected, start))
    keys = detected.keys()
    fresh = torch.tensor([key not in seen for key in keys], dtype=torch.bool, device=detected.vertices.device)
    satisfied = _satisfied(detected, z, obstacle1, settings.thickness)
    new = detected.select(fresh | ~satisfied)
    end = torch.cat([z, obstacle1]).detach()
    crossing = detector.retest(detected.select(~fresh & satisfied), start, end, 0.0)
    if settings.independent_impacts:
        both = Impacts.concatenate([new, crossing])
        keep = torch.zeros(both.count, dtype=torch.bool, device=both.vertices.device)
        keep[_independent(both, z.shape[0])] = True
        new, crossing = new.select(keep[: new.count]), crossing.select(keep[new.count:])
    seen.update(new.keys() + crossing.keys())
    return new, crossing


def _independent(impacts: Impacts, vertex_count: int) -> torch.Tensor:
    """Indices of a set of impacts sharing no cloth vertex, chosen greedily by increasing
    impact time (ties by order)."""
    order = torch.argsort(impacts.time, stable=True).tolist()
    vertices = impacts.vertices.tolist()
    used: set[int] = set()
    keep = []
    for k in order:
        free = [v for v in vertices[k] if v < vertex_count]
        if used.isdisjoint(free):
            keep.append(k)
            used.update(free)
    return torch.tensor(sorted(keep), dtype=torch.int64, device=impacts.vertices.device)


def _touching_at_start(impacts: Impacts, start: torch.Tensor) -> torch.Tensor:
    """Impacts [K] whose primitives touch or cross at the start (distance <= 1e-9 of the largest
    coordinate, the CCD's touching threshold); only impacts at t = 0 can."""
    touching = torch.zeros(impacts.count, dtype=torch.bool, device=impacts.vertices.device)
    rows = (impacts.time == 0).nonzero()[:, 0]
    if rows.numel():
        x = start[impacts.vertices[rows]]
        distance = closest_points(x, impacts.edge_edge[rows]).distance
        touching[rows] = distance <= 1e-9 * x.abs().amax((1, 2))
    return touching


def _satisfied(impacts: Impacts, z: torch.Tensor, obstacle1: torch.Tensor, thickness: float) -> torch.Tensor:
    """Whether each impact's pair ends the step separated along its normal (≥ δ/2)."""
    positions = torch.cat([z, obstacle1]).detach()[impacts.vertices]
    gap = ((impacts.weights[:, :, None] * positions).sum(1) * impacts.normal).sum(1)
    return gap >= 0.5 * thickness


def _zones(impacts: Impacts, vertex_count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Group impacts into zones: connected components of cloth vertices sharing impacts.

    Returns:
        For each zone, (sorted cloth vertex indices, indices of its impacts).
    """
    verts = impacts.vertices.cpu().numpy()
    free = verts < vertex_count
    impact_ids = np.repeat(np.arange(len(verts)), 4)[free.reshape(-1)]
    members = verts.reshape(-1)[free.reshape(-1)]
    # bipartite graph: cloth vertices [0, V) and impacts [V, V + K)
    n = vertex_count + len(verts)
    graph = sp.coo_matrix((np.ones(len(members)), (members, vertex_count + impact_ids)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    impact_label = label[vertex_count:]
    zones = []
    for zone_label in np.unique(impact_label):
        zone_impacts = np.flatnonzero(impact_label == zone_label)
        zone_vertices = np.unique(members[np.isin(impact_ids, zone_impacts)])
        zones.append((zone_vertices, zone_impacts))
    return zones


def _zone_vertices_touched(impacts: Impacts, zones, vertex_count: int) -> np.ndarray:
    touched = np.zeros(vertex_count, dtype=bool)
    vertices = impacts.vertices.cpu().numpy()
    hit = set(np.unique(vertices[vertices < vertex_count]).tolist())
    for vertices, _ in zones:
        if hit.intersection(vertices.tolist()):
            touched[vertices] = True
    return touched


def _solve_zones(
    x0: torch.Tensor, x_tilde: torch.Tensor, iterate: torch.Tensor, zones, impacts: Impacts, geometry: ImpactGeometry,
    obstacle1: torch.Tensor, mass: torch.Tensor, settings: ResponseSettings, stats: ResponseStats,
    solved: dict[bytes, torch.Tensor], rigid: torch.Tensor,
) -> torch.Tensor:
    """Each zone's QP from the target ``x_tilde`` with all of the zone's impacts so far.

    ``iterate`` [V, 3] holds the positions of the last pass (a constant), from which the sparse
    method picks its first working set of constraints. ``solved`` maps a zone's impact indices to
    its solution [n, 3] from an earlier pass: a zone whose impacts did not change has the same QP,
    so it is not solved again. A zone whose constraints are infeasible moves rigidly
    (``_rigid_motion``), or is frozen at ``x0`` when it holds vertices that moved rigidly on an
    earlier pass; ``rigid`` [V] marks those vertices (updated). A QP that fails otherwise raises
    ``_ZoneQPFailure``.
    """
    vertex_count = x_tilde.shape[0]
    updated = x_tilde
    for zone_index, (zone_vertices, zone_impacts) in enumerate(zones):
        index = torch.as_tensor(zone_vertices, device=x_tilde.device)
        key = zone_impacts.tobytes()
        if key in solved:
            updated = updated.index_copy(0, index, solved[key])
            continue
        rows = torch.as_tensor(zone_impacts, device=x_tilde.device)
        local = torch.full((vertex_count,), -1, dtype=torch.int64, device=x_tilde.device)
        local[index] = torch.arange(index.shape[0], device=x_tilde.device)
        constraints = zone_constraints(
            impacts.select(rows), geometry.select(rows), local, obstacle1, settings.thickness, len(zone_vertices)
        )
        zone_mass = mass[index]
        w = (zone_mass * (1.0 / zone_mass).mean()).repeat_interleave(3).to(torch.float64)
        target = x_tilde[index].reshape(-1).to(torch.float64)
        m, n = constraints.shape
        try:
            solution, solver = _solve_zone(target, constraints, w, settings, guess=iterate[index].reshape(-1))
        except QPError as error:
            if not error.infeasible:
                raise _ZoneQPFailure((zone_index, len(zone_vertices), m), error) from error
            again = bool(rigid[index].any())
            solved[key] = x0[index] if again else _rigid_motion(x0[index], x_tilde[index], mass[index])
            rigid[index] = True
            stats.fallbacks.append(
                f"{'froze' if again else 'moved rigidly'} a zone of {len(zone_vertices)} vertices "
                f"({m} impacts): its constraints are infeasible"
            )
        else:
            stats.qp_sizes.append((n, m))
            stats.qp_solvers.append(solver)
            solved[key] = solution.to(x_tilde.dtype).reshape(-1, 3)
        updated = updated.index_copy(0, index, solved[key])
    return updated


def _solve_zone(
    target: torch.Tensor, constraints, w: torch.Tensor, settings: ResponseSettings, *, guess: torch.Tensor
) -> tuple[torch.Tensor, str]:
    """One zone's QP, dense where it is small (and the kkt backward's (n + m)² matrix fits),
    sparse otherwise or where the dense methods fail (starting from the constraints the positions
    ``guess`` [3 n] violate or nearly meet); returns the solution and ``"dense"`` or ``"sparse"``.
    Raises ``QPError`` (infeasible, or the sparse method failed)."""
    constraints = dataclasses.replace(
        constraints, values=constraints.values.to(torch.float64), h=constraints.h.to(torch.float64)
    )
    m, n = constraints.shape
    dense_fits = m * n <= DENSE_QP_ENTRIES and (settings.backward != "kkt" or (n + m) ** 2 <= DENSE_ENTRY_LIMIT)
    if dense_fits:
        try:
            solution = zone_qp(
                target, constraints.dense(), constraints.h, w, mode=settings.backward,
                max_iterations=settings.qp_max_iterations,
            )
            return solution, "dense"
        except QPError as error:
            if error.infeasible:
                raise
    cap = SPARSE_MAX_ITERATIONS if settings.qp_max_iterations is None else settings.qp_max_iterations
    solution = sparse_zone_qp(
        target, constraints, w, mode=settings.backward, max_iterations=cap, guess=guess.to(torch.float64)
    )
    return solution, "sparse"


def _rigid_motion(start: torch.Tensor, target: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """The rigid motion of a zone with the linear and angular momentum of its target motion.

    Args:
        start: Start positions [m], [n, 3] (collision-free among themselves).
        target: Candidate end positions [m], [n, 3].
        mass: Vertex masses [kg], [n].

    Returns:
        ``c + t + R (x0 − c)`` [n, 3]: ``c`` the start centre of mass, ``t`` the mass-weighted mean
        displacement, ``R = exp([ω]×)`` with ``I ω = Σ m (x0 − c) × (x̃ − x0 − t)`` (``I`` the
        inertia tensor about ``c``; its pseudo-inverse where the zone is a point or a line).
    """
    weight = mass[:, None]
    total = mass.sum()
    centre = (weight * start).sum(0) / total
    displacement = target - start
    translation = (weight * displacement).sum(0) / total
    arm = start - centre
    momentum = (weight * torch.linalg.cross(arm, displacement - translation)).sum(0)
    eye = torch.eye(3, dtype=start.dtype, device=start.device)
    inertia = (mass[:, None, None] * ((arm * arm).sum(1)[:, None, None] * eye - arm[:, :, None] * arm[:, None, :])).sum(0)
    wx, wy, wz = torch.linalg.pinv(inertia) @ momentum
    zero = torch.zeros_like(wx)
    skew = torch.stack([torch.stack([zero, -wz, wy]), torch.stack([wz, zero, -wx]), torch.stack([-wy, wx, zero])])
    return centre + translation + arm @ torch.linalg.matrix_exp(skew).T


def _dump(step, x0, x_tilde, obstacle0, obstacle1, mass) -> str:
    path = Path(tempfile.mkdtemp(prefix="clothgrad-collision-")) / f"step{step}.pt"
    torch.save({k: v.detach().cpu() for k, v in dict(x0=x0, x_tilde=x_tilde, obstacle0=obstacle0, obstacle1=obstacle1, mass=mass).items()}, path)
    return str(path)
