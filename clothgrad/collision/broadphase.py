"""Broad phase: candidate vertex–face and edge–edge pairs from swept, inflated bounding boxes.

Primitives live in one combined vertex numbering: cloth vertices ``[0, V)`` then obstacle
vertices ``[V, V + Vo)``. Bounding volume hierarchies (``warp.Bvh``) over the swept boxes of all
faces, edges and vertices answer box queries: one per vertex against the faces, one per cloth
edge against the edges; pairs that share a vertex or lie entirely on obstacles are skipped.
Memory and work are proportional to the number of primitives plus the number of candidates,
never to their product.

Warp's BVH stores float32 boxes; the float64 boxes are widened outward by a relative margin
before rounding, so the float32 test never rejects a pair whose float64 boxes overlap. The trees
are built once and refitted on later calls (the topology is fixed).

For impacts (``impact_candidates``) three things keep the work small:

- the boxes are swept in a frame moving with the mean cloth displacement: a common translation
  ``t c`` of all vertices changes no distance at any time, so a pair that comes within the
  thickness still has overlapping boxes there, while a cloth falling as a whole no longer sweeps
  huge boxes;
- each pair found is tested, inside the same traversal, with the CCD's conservative prefilter
  (``_ccd_kernels.may_hit``) on the float64 positions, so only the few pairs that may hit leave
  the kernel;
- with a ``moved`` mask only the moved vertices, and the faces and edges touching them, are
  queried (the faces against the vertex tree), so later passes of the impact-zone loop cost in
  proportion to what moved.
"""

from dataclasses import dataclass
from functools import lru_cache

import torch
import warp as wp

import clothgrad.forces._warp  # noqa: F401  (initializes Warp once, quietly)
from clothgrad.collision._ccd_kernels import EDGE_EDGE, VERTEX_FACE, ccd_kernels

_ROUNDING_MARGIN = 1e-6
"""Relative widening of the float32 boxes [fraction of the scene's extent]."""


@dataclass(frozen=True)
class PrimitiveSet:
    """The primitives of a scene in the combined vertex numbering (fixed topology).

    Attributes:
        faces: Vertex indices of every face (cloth first, then obstacles), int32 [F, 3].
        edges: Vertex indices of every edge (cloth first, then obstacles), int32 [E, 2].
        cloth_vertex_count: V (vertices ``>= V`` are obstacle vertices, which do not move freely).
        cloth_edge_count: Number of cloth edges (edges ``>=`` it belong to obstacles).
    """

    faces: torch.Tensor
    edges: torch.Tensor
    cloth_vertex_count: int
    cloth_edge_count: int


@lru_cache(maxsize=None)
def _kernels():
    may_hit = ccd_kernels(torch.float64).may_hit

    # The pair kernels run one thread per query element ``queries[tid]``, walk the tree of the
    # other elements and, when ``prefilter`` is 1, keep only the pairs that pass the CCD's
    # conservative prefilter on the float64 positions ``x0``, ``x1``.

    @wp.func
    def keep_vertex_face(
        vertex: int, face: int, faces: wp.array2d(dtype=wp.int32), x0: wp.array(dtype=wp.vec3d),
        x1: wp.array(dtype=wp.vec3d), thickness: wp.float64, prefilter: int, cloth_vertex_count: int,
        capacity: int, count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32),
    ):
        # records (vertex, face) unless they share a vertex, both are on obstacles, or the
        # prefilter proves they never come within the thickness
        a = faces[face, 0]
        b = faces[face, 1]
        c = faces[face, 2]
        if vertex == a or vertex == b or vertex == c:
            return
        if vertex >= cloth_vertex_count and a >= cloth_vertex_count:
            return
        if prefilter == 1:
            start = wp.matrix_from_rows(x0[vertex], x0[a], x0[b], x0[c])
            end = wp.matrix_from_rows(x1[vertex], x1[a], x1[b], x1[c])
            if not may_hit(VERTEX_FACE, start, end, thickness):
                return
        slot = wp.atomic_add(count, 0, 1)
        if slot < capacity:
            pairs[slot, 0] = vertex
            pairs[slot, 1] = face

    @wp.kernel(module="unique", enable_backward=False)
    def vertex_face_by_vertex(
        bvh: wp.uint64, queries: wp.array(dtype=wp.int32), lowers: wp.array(dtype=wp.vec3),
        uppers: wp.array(dtype=wp.vec3), faces: wp.array2d(dtype=wp.int32), x0: wp.array(dtype=wp.vec3d),
        x1: wp.array(dtype=wp.vec3d), thickness: wp.float64, prefilter: int, cloth_vertex_count: int,
        capacity: int, count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32),
    ):
        vertex = queries[wp.tid()]
        query = wp.bvh_query_aabb(bvh, lowers[vertex], uppers[vertex])
        face = int(0)
        while wp.bvh_query_next(query, face):
            keep_vertex_face(vertex, face, faces, x0, x1, thickness, prefilter, cloth_vertex_count, capacity, count, pairs)

    @wp.kernel(module="unique", enable_backward=False)
    def vertex_face_by_face(
        bvh: wp.uint64, queries: wp.array(dtype=wp.int32), lowers: wp.array(dtype=wp.vec3),
        uppers: wp.array(dtype=wp.vec3), faces: wp.array2d(dtype=wp.int32), skip_vertex: wp.array(dtype=wp.int32),
        x0: wp.array(dtype=wp.vec3d), x1: wp.array(dtype=wp.vec3d), thickness: wp.float64, prefilter: int,
        cloth_vertex_count: int, capacity: int, count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32),
    ):
        # the vertices flagged in skip_vertex are queried by vertex_face_by_vertex instead
        face = queries[wp.tid()]
        query = wp.bvh_query_aabb(bvh, lowers[face], uppers[face])
        vertex = int(0)
        while wp.bvh_query_next(query, vertex):
            if skip_vertex[vertex] == 0:
                keep_vertex_face(vertex, face, faces, x0, x1, thickness, prefilter, cloth_vertex_count, capacity, count, pairs)

    @wp.kernel(module="unique", enable_backward=False)
    def edge_edge_by_edge(
        bvh: wp.uint64, queries: wp.array(dtype=wp.int32), lowers: wp.array(dtype=wp.vec3),
        uppers: wp.array(dtype=wp.vec3), edges: wp.array2d(dtype=wp.int32), queried: wp.array(dtype=wp.int32),
        x0: wp.array(dtype=wp.vec3d), x1: wp.array(dtype=wp.vec3d), thickness: wp.float64, prefilter: int,
        cloth_edge_count: int, capacity: int, count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32),
    ):
        # a pair of two queried edges is kept by the query of its lower index only
        edge = queries[wp.tid()]
        query = wp.bvh_query_aabb(bvh, lowers[edge], uppers[edge])
        other = int(0)
        a0 = edges[edge, 0]
        a1 = edges[edge, 1]
        while wp.bvh_query_next(query, other):
            if queried[other] == 1 and other <= edge:
                continue
            if edge >= cloth_edge_count and other >= cloth_edge_count:
                continue
            b0 = edges[other, 0]
            b1 = edges[other, 1]
            if a0 == b0 or a0 == b1 or a1 == b0 or a1 == b1:
                continue
            if prefilter == 1:
                start = wp.matrix_from_rows(x0[a0], x0[a1], x0[b0], x0[b1])
                end = wp.matrix_from_rows(x1[a0], x1[a1], x1[b0], x1[b1])
                if not may_hit(EDGE_EDGE, start, end, thickness):
                    continue
            slot = wp.atomic_add(count, 0, 1)
            if slot < capacity:
                pairs[slot, 0] = wp.min(edge, other)
                pairs[slot, 1] = wp.max(edge, other)

    @wp.kernel(module="unique")
    def edge_face_candidates(
        bvh: wp.uint64, lowers: wp.array(dtype=wp.vec3), uppers: wp.array(dtype=wp.vec3),
        pairs_in: wp.array2d(dtype=wp.int32), faces: wp.array2d(dtype=wp.int32), cloth_vertex_count: int,
        capacity: int, count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32),
    ):
        # pairs_in holds the edges (two vertices each); an edge and a face sharing a vertex, or
        # both on obstacles, are skipped
        edge = wp.tid()
        a0 = pairs_in[edge, 0]
        a1 = pairs_in[edge, 1]
        query = wp.bvh_query_aabb(bvh, lowers[edge], uppers[edge])
        face = int(0)
        while wp.bvh_query_next(query, face):
            f0 = faces[face, 0]
            f1 = faces[face, 1]
            f2 = faces[face, 2]
            if a0 == f0 or a0 == f1 or a0 == f2 or a1 == f0 or a1 == f1 or a1 == f2:
                continue
            if a0 >= cloth_vertex_count and f0 >= cloth_vertex_count:
                continue
            slot = wp.atomic_add(count, 0, 1)
            if slot < capacity:
                pairs[slot, 0] = edge
                pairs[slot, 1] = face

    return vertex_face_by_vertex, vertex_face_by_face, edge_edge_by_edge, edge_face_candidates


def swept_boxes(x0: torch.Tensor, x1: torch.Tensor, elements: torch.Tensor, thickness: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis-aligned boxes [m] around each element's straight-line motion, inflated by ``thickness``.

    Args:
        x0, x1: Start and end positions [m], [N, 3].
        elements: Vertex indices, int [M, k] (k = 1 for vertices).
        thickness: Inflation [m].

    Returns:
        ``(lower, upper)``, float64 [M, 3] each.
    """
    corners = torch.cat([x0[elements.long()], x1[elements.long()]], dim=1)  # [M, 2k, 3]
    return corners.amin(dim=1) - thickness, corners.amax(dim=1) + thickness


class _BoxTree:
    """A float32 BVH over boxes that keeps its buffers, so later calls refit instead of rebuild."""

    def __init__(self, lower: torch.Tensor, upper: torch.Tensor):
        self.lower = lower.to(torch.float32).contiguous()
        self.upper = upper.to(torch.float32).contiguous()
        self.lower_array = wp.from_torch(self.lower, dtype=wp.vec3)
        self.upper_array = wp.from_torch(self.upper, dtype=wp.vec3)
        self.bvh = wp.Bvh(self.lower_array, self.upper_array)

    def refit(self, lower: torch.Tensor, upper: torch.Tensor) -> None:
        self.lower.copy_(lower)
        self.upper.copy_(upper)
        self.bvh.refit()



class BroadPhase:
    """Candidate pairs of one primitive set, with BVHs refitted from call to call.

    Args:
        primitives: Faces and edges in the combined numbering.
    """

    def __init__(self, primitives: PrimitiveSet):
        self.primitives = primitives
        self._trees: dict[str, _BoxTree] = {}
        self._faces = wp.from_torch(primitives.faces.contiguous(), dtype=wp.int32)
        self._edges = wp.from_torch(primitives.edges.contiguous(), dtype=wp.int32)

    def candidate_pairs(self, x0: torch.Tensor, x1: torch.Tensor, thickness: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Candidate pairs whose swept, inflated boxes overlap.

        Args:
            x0, x1: Start and end positions of all (cloth then obstacle) vertices [m], [N, 3].
            thickness: Inflation of every box [m] (the contact distance).

        Returns:
            ``(vertex_face [P, 2], edge_edge [Q, 2])`` int64: (vertex, face) and (edge, edge)
            pairs. Each cloth–cloth edge pair appears once.
        """
        x0, x1 = x0.detach().double().contiguous(), x1.detach().double().contiguous()
        return self._pairs(x0, x1, x1, thickness, moved=None, prefilter=False)

    def impact_candidates(
        self, x0: torch.Tensor, x1: torch.Tensor, thickness: float, *, moved: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pairs that may come within ``thickness`` during the straight-line motion ``x0 → x1``.

        A superset of the pairs for which the CCD reports an impact: the boxes are swept in the
        frame moving with the mean cloth displacement, and every pair found passes the CCD
        prefilter (``ccd_may_hit``) in float64.

        Args:
            x0, x1: Start and end positions of all (cloth then obstacle) vertices [m], [N, 3].
            thickness: Impact distance δ [m].
            moved: Optional bool mask [N]: only pairs with a vertex in it are returned.

        Returns:
            ``(vertex_face [P, 2], edge_edge [Q, 2])`` int64, as in ``candidate_pairs``, each
            sorted by (first, second) primitive (the same order on every device).
        """
        x0, x1 = x0.detach().double().contiguous(), x1.detach().double().contiguous()
        cloth = self.primitives.cloth_vertex_count
        shift = (x1[:cloth] - x0[:cloth]).mean(0) if cloth else x0.new_zeros(3)
        vertex_face, edge_edge = self._pairs(x0, x1, x1 - shift, thickness, moved=moved, prefilter=True)
        return _sorted_pairs(vertex_face), _sorted_pairs(edge_edge)

    def close_candidates(self, x: torch.Tensor, thickness: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The pairs of ``candidate_pairs(x, x, thickness)`` that may be closer than
        ``thickness`` (the CCD prefilter of a motionless step), in the same order.

        Args:
            x: Positions of all (cloth then obstacle) vertices [m], [N, 3].
            thickness: Distance bound [m].

        Returns:
            ``(vertex_face [P, 2], edge_edge [Q, 2])`` int64: a superset of the pairs closer than
            ``thickness``, without the pairs provably farther than ``thickness + 1e-9 · A``.
        """
        x = x.detach().double().contiguous()
        return self._pairs(x, x, x, thickness, moved=None, prefilter=True)

    def edge_face_pairs(self, x: torch.Tensor) -> torch.Tensor:
        """(edge, face) pairs of all edges and faces whose boxes at positions ``x`` overlap
        (sharing no vertex, not both on obstacles), int64 [P, 2]; for intersection checks."""
        p = self.primitives
        margin = _ROUNDING_MARGIN * max(float(x.abs().max()) if x.numel() else 1.0, 1.0)
        face_tree = _BoxTree(*swept_boxes(x, x, p.faces, margin))
        low, high = (b.to(torch.float32).contiguous() for b in swept_boxes(x, x, p.edges, margin))
        pairs = _run_query(
            _kernels()[3], face_tree.bvh, None, wp.from_torch(low, dtype=wp.vec3), wp.from_torch(high, dtype=wp.vec3),
            self._edges, [self._faces], p.cloth_vertex_count, 4 * p.edges.shape[0], x.device,
        )
        return pairs

    def _pairs(
        self, x0: torch.Tensor, x1: torch.Tensor, x1_boxes: torch.Tensor, thickness: float, *,
        moved: torch.Tensor | None, prefilter: bool,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertex–face and edge–edge pairs of boxes swept from ``x0`` to ``x1_boxes`` (float64
        [N, 3] [m]); the prefilter, if on, tests the motion ``x0 → x1``."""
        by_vertex, by_face, by_edge, _ = _kernels()
        p = self.primitives
        device = x0.device
        extent = float(torch.cat([x0, x1_boxes]).abs().max()) if x0.numel() else 1.0
        margin = _ROUNDING_MARGIN * max(extent, 1.0) + thickness
        vertex_index = torch.arange(x0.shape[0], device=device)[:, None]
        faces = self._fit("faces", swept_boxes(x0, x1_boxes, p.faces, margin))
        edges = self._fit("edges", swept_boxes(x0, x1_boxes, p.edges, margin))
        vertices = self._fit("vertices", swept_boxes(x0, x1_boxes, vertex_index, margin))
        filter_args = [wp.from_torch(x0, dtype=wp.vec3d), wp.from_torch(x1, dtype=wp.vec3d), float(thickness), int(prefilter)]
        edge_count = p.edges.shape[0]
        if moved is None:
            vertex_queries = torch.arange(x0.shape[0], dtype=torch.int32, device=device)
            edge_queried = torch.arange(edge_count, device=device) < p.cloth_edge_count
        else:
            moved = moved.to(device=device, dtype=torch.bool)
            vertex_queries = _indices(moved)
            edge_queried = moved[p.edges.long()].any(1)
        per_query = 1 if prefilter else 4  # expected pairs per query, for the first output size
        vertex_face = _run_query(
            by_vertex, faces.bvh, vertex_queries, vertices.lower_array, vertices.upper_array, self._faces,
            filter_args, p.cloth_vertex_count, per_query * vertex_queries.shape[0], device,
        )
        if moved is not None:
            face_queries = _indices(moved[p.faces.long()].any(1))
            from_faces = _run_query(
                by_face, vertices.bvh, face_queries, faces.lower_array, faces.upper_array, self._faces,
                [wp.from_torch(moved.to(torch.int32)), *filter_args], p.cloth_vertex_count,
                per_query * face_queries.shape[0], device,
            )
            vertex_face = torch.cat([vertex_face, from_faces])
        edge_queries = _indices(edge_queried)
        edge_edge = _run_query(
            by_edge, edges.bvh, edge_queries, edges.lower_array, edges.upper_array, self._edges,
            [wp.from_torch(edge_queried.to(torch.int32)), *filter_args], p.cloth_edge_count,
            per_query * edge_queries.shape[0], device,
        )
        return vertex_face, edge_edge

    def _fit(self, name: str, box: tuple[torch.Tensor, torch.Tensor]) -> _BoxTree:
        tree = self._trees.get(name)
        if tree is None:
            tree = self._trees[name] = _BoxTree(*box)
        else:
            tree.refit(*box)
        return tree


def _indices(mask: torch.Tensor) -> torch.Tensor:
    """Indices of the True entries of a bool mask, int32 [K]."""
    return torch.nonzero(mask).flatten().to(torch.int32)


def _sorted_pairs(pairs: torch.Tensor) -> torch.Tensor:
    """Pairs int64 [P, 2] sorted by (first, second)."""
    if pairs.shape[0] == 0:
        return pairs
    key = pairs[:, 0] * (int(pairs[:, 1].max()) + 1) + pairs[:, 1]
    return pairs[torch.argsort(key)]


def _run_query(
    kernel, bvh: wp.Bvh, queries: torch.Tensor | None, query_lower: wp.array, query_upper: wp.array,
    elements: wp.array, extra: list, limit: int, count_hint: int, device: torch.device,
) -> torch.Tensor:
    """Launch a pair kernel (one thread per query), growing its output until the pairs fit.

    The kernel's inputs are ``bvh, [queries,] query_lower, query_upper, elements, *extra, limit,
    capacity`` (``queries`` int32 [K] element indices, or ``None`` for one query per box).

    Returns:
        The pairs found, int64 [P, 2].
    """
    if queries is not None and queries.shape[0] == 0:
        return torch.zeros(0, 2, dtype=torch.int64, device=device)
    index = [] if queries is None else [wp.from_torch(queries.contiguous())]
    dim = query_lower.shape[0] if queries is None else queries.shape[0]
    capacity = max(64, count_hint)
    while True:
        count = torch.zeros(1, dtype=torch.int32, device=device)
        pairs = torch.empty(capacity, 2, dtype=torch.int32, device=device)
        wp.launch(
            kernel, dim=dim,
            inputs=[bvh.id, *index, query_lower, query_upper, elements, *extra, limit, capacity],
            outputs=[wp.from_torch(count), wp.from_torch(pairs, dtype=wp.int32)],
            device=wp.device_from_torch(device),
        )
        found = int(count.item())
        if found <= capacity:
            return pairs[:found].long()
        capacity = 2 * found
