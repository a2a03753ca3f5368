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
- each pair found is tested, inside the same traversal, first against the float64 boxes of its
  two elements at the ends of ``_TIME_SLABS`` equal sub-intervals of the step (``EndBoxes``):
  the pair is dropped when in every sub-interval some coordinate axis separates the boxes by
  more than the prefilter's limit at both of its ends (the gap along a fixed axis is concave in
  time, so it stays above the limit in between). That is the first test of the CCD's
  conservative prefilter (``_ccd_kernels.may_hit``), made sharper by the sub-intervals and cheap
  by reading two boxes instead of eight vertex positions; the survivors then get the full
  prefilter on the float64 positions, so only the few pairs that may hit leave the kernel;
- with a ``moved`` mask only the moved vertices, and the faces and edges touching them, are
  queried (the faces against the vertex tree), so later passes of the impact-zone loop cost in
  proportion to what moved.
"""

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import torch
import warp as wp

import clothgrad.forces._warp  # noqa: F401  (initializes Warp once, quietly)
from clothgrad._warp_runtime import run_in_chunks
from clothgrad.collision._ccd_kernels import EDGE_EDGE, PREFILTER_RTOL, VERTEX_FACE, ccd_kernels

_ROUNDING_MARGIN = 1e-6
"""Relative widening of the float32 boxes [fraction of the scene's extent]."""
_TIME_SLABS = 2
"""Equal sub-intervals of the step whose end boxes the in-traversal separation test reads."""
_CAPACITY_GROWTH = 2
"""A pair kernel's first output capacity: this many times what the same query found last ..."""
_CAPACITY_PER_QUERY = 8
"""... and at least this many pairs per query (8 bytes each, written only when found): the first
pass after a zone solve finds ~3 a query where the pass before found ~0.3 (on the paper's
dialect's 64² pyramid 17 of 167 launches of its first 6 steps ran twice: ~0.3 s a step)."""
_RESEARCHED_SHARE = 0.2
"""``close_candidates`` searches only around the moved vertices while they are at most this share
(on the 64 × 64 pyramid: 15 % moved 0.09 s instead of 0.28, 27 % 0.22 s instead of 0.16)."""


@wp.struct
class EndBoxes:
    """Float64 boxes of elements at the times ``s / _TIME_SLABS`` of the step (``s = 0 …
    _TIME_SLABS``), and each element's largest absolute coordinate over the step.

    Attributes:
        lower, upper: Box corners [m], vec3d [M, _TIME_SLABS + 1].
        scale: Largest absolute coordinate of the element's vertices at t = 0 and t = 1 [m], [M].
    """

    lower: wp.array2d(dtype=wp.vec3d)
    upper: wp.array2d(dtype=wp.vec3d)
    scale: wp.array(dtype=wp.float64)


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
    prefilter_rtol = wp.constant(wp.float64(PREFILTER_RTOL))

    @wp.func
    def apart_in_every_slab(a: EndBoxes, i: int, b: EndBoxes, j: int, thickness: wp.float64):
        # True if in every sub-interval a coordinate axis separates box i of a from box j of b
        # by more than may_hit's limit, δ + PREFILTER_RTOL · A (A the pair's largest coordinate),
        # at both ends of the sub-interval
        limit = thickness + prefilter_rtol * wp.max(a.scale[i], b.scale[j])
        for slab in range(_TIME_SLABS):
            apart = bool(False)
            for axis in range(3):
                above = wp.min(a.lower[i, slab][axis] - b.upper[j, slab][axis], a.lower[i, slab + 1][axis] - b.upper[j, slab + 1][axis])
                below = wp.min(b.lower[j, slab][axis] - a.upper[i, slab][axis], b.lower[j, slab + 1][axis] - a.upper[i, slab + 1][axis])
                if above > limit or below > limit:
                    apart = True
            if not apart:
                return False
        return True

    @wp.func
    def apart_at_end(a: EndBoxes, i: int, b: EndBoxes, j: int, thickness: wp.float64):
        # True if at the end of the step (t = 1) a coordinate axis separates box i of a from box
        # j of b by more than may_hit's limit: apart_in_every_slab of the motionless step at the
        # end positions, with A over both ends of the step (a larger limit, still conservative)
        limit = thickness + prefilter_rtol * wp.max(a.scale[i], b.scale[j])
        for axis in range(3):
            if a.lower[i, _TIME_SLABS][axis] - b.upper[j, _TIME_SLABS][axis] > limit:
                return True
            if b.lower[j, _TIME_SLABS][axis] - a.upper[i, _TIME_SLABS][axis] > limit:
                return True
        return False

    @wp.func
    def record(
        output: int, first: int, second: int, capacity: int, count: wp.array(dtype=wp.int32),
        pairs: wp.array2d(dtype=wp.int32),
    ):
        # appends (first, second) to output list ``output`` (its length is count[output])
        slot = wp.atomic_add(count, output, 1)
        if slot < capacity:
            pairs[slot, 0] = first
            pairs[slot, 1] = second

    # The pair kernels run one thread per query element ``queries[tid]``, walk the tree of the
    # other elements and, when ``prefilter`` is 1, keep only the pairs that pass the CCD's
    # conservative prefilter on the float64 positions ``x0``, ``x1``. The vertex and edge
    # queries also collect, when ``close_thickness >= 0``, a second list: the pairs that pass
    # the prefilter of the motionless step at the end positions ``x1`` with that thickness
    # (``close_candidates(x1, close_thickness)``, given tree boxes inflated by it).

    @wp.func
    def pair_may_hit(
        kind: int, p0: int, p1: int, p2: int, p3: int, x0: wp.array(dtype=wp.vec3d), x1: wp.array(dtype=wp.vec3d),
        boxes_a: EndBoxes, i: int, boxes_b: EndBoxes, j: int, thickness: wp.float64,
    ):
        # the CCD prefilter of the motion x0 → x1 of the pair (vertices p0 … p3) of element i of
        # boxes_a and element j of boxes_b: the end-box separation first, then may_hit
        if apart_in_every_slab(boxes_a, i, boxes_b, j, thickness):
            return False
        start = wp.matrix_from_rows(x0[p0], x0[p1], x0[p2], x0[p3])
        end = wp.matrix_from_rows(x1[p0], x1[p1], x1[p2], x1[p3])
        return may_hit(kind, start, end, thickness)

    @wp.func
    def pair_close_at_end(
        kind: int, p0: int, p1: int, p2: int, p3: int, x1: wp.array(dtype=wp.vec3d), boxes_a: EndBoxes, i: int,
        boxes_b: EndBoxes, j: int, thickness: wp.float64,
    ):
        # the same prefilter for the motionless step at the end positions x1
        if apart_at_end(boxes_a, i, boxes_b, j, thickness):
            return False
        end = wp.matrix_from_rows(x1[p0], x1[p1], x1[p2], x1[p3])
        return may_hit(kind, end, end, thickness)

    @wp.func
    def keep_pair(
        kind: int, p0: int, p1: int, p2: int, p3: int, x0: wp.array(dtype=wp.vec3d), x1: wp.array(dtype=wp.vec3d),
        boxes_a: EndBoxes, i: int, boxes_b: EndBoxes, j: int, thickness: wp.float64, prefilter: int,
        close_thickness: wp.float64, first: int, second: int, capacity: int, close_capacity: int,
        count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32), close_pairs: wp.array2d(dtype=wp.int32),
    ):
        # records (first, second) in list 0 unless the prefilter (when on) rules the motion out,
        # and in list 1 when close_thickness >= 0 and the pair may be that close at the end
        if prefilter == 0 or pair_may_hit(kind, p0, p1, p2, p3, x0, x1, boxes_a, i, boxes_b, j, thickness):
            record(0, first, second, capacity, count, pairs)
        if close_thickness >= wp.float64(0.0):
            if pair_close_at_end(kind, p0, p1, p2, p3, x1, boxes_a, i, boxes_b, j, close_thickness):
                record(1, first, second, close_capacity, count, close_pairs)

    @wp.func
    def keep_vertex_face(
        vertex: int, face: int, faces: wp.array2d(dtype=wp.int32), x0: wp.array(dtype=wp.vec3d),
        x1: wp.array(dtype=wp.vec3d), vertex_boxes: EndBoxes, face_boxes: EndBoxes, thickness: wp.float64,
        prefilter: int, cloth_vertex_count: int, close_thickness: wp.float64, capacity: int, close_capacity: int,
        count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32), close_pairs: wp.array2d(dtype=wp.int32),
    ):
        # records (vertex, face) unless they share a vertex, both are on obstacles, or the
        # prefilter proves they never come within the thickness (and the same for the close list)
        a = faces[face, 0]
        b = faces[face, 1]
        c = faces[face, 2]
        if vertex == a or vertex == b or vertex == c:
            return
        if vertex >= cloth_vertex_count and a >= cloth_vertex_count:
            return
        keep_pair(
            VERTEX_FACE, vertex, a, b, c, x0, x1, vertex_boxes, vertex, face_boxes, face, thickness, prefilter,
            close_thickness, vertex, face, capacity, close_capacity, count, pairs, close_pairs,
        )

    @wp.kernel(module="unique", enable_backward=False)
    def vertex_face_by_vertex(
        bvh: wp.uint64, queries: wp.array(dtype=wp.int32), lowers: wp.array(dtype=wp.vec3),
        uppers: wp.array(dtype=wp.vec3), faces: wp.array2d(dtype=wp.int32), x0: wp.array(dtype=wp.vec3d),
        x1: wp.array(dtype=wp.vec3d), vertex_boxes: EndBoxes, face_boxes: EndBoxes, thickness: wp.float64,
        prefilter: int, close_thickness: wp.float64, cloth_vertex_count: int, capacity: int, close_capacity: int,
        count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32), close_pairs: wp.array2d(dtype=wp.int32),
    ):
        vertex = queries[wp.tid()]
        query = wp.bvh_query_aabb(bvh, lowers[vertex], uppers[vertex])
        face = int(0)
        while wp.bvh_query_next(query, face):
            keep_vertex_face(
                vertex, face, faces, x0, x1, vertex_boxes, face_boxes, thickness, prefilter, cloth_vertex_count,
                close_thickness, capacity, close_capacity, count, pairs, close_pairs,
            )

    @wp.kernel(module="unique", enable_backward=False)
    def vertex_face_by_face(
        bvh: wp.uint64, queries: wp.array(dtype=wp.int32), lowers: wp.array(dtype=wp.vec3),
        uppers: wp.array(dtype=wp.vec3), faces: wp.array2d(dtype=wp.int32), skip_vertex: wp.array(dtype=wp.int32),
        x0: wp.array(dtype=wp.vec3d), x1: wp.array(dtype=wp.vec3d), vertex_boxes: EndBoxes, face_boxes: EndBoxes,
        thickness: wp.float64, prefilter: int, cloth_vertex_count: int, capacity: int, count: wp.array(dtype=wp.int32),
        pairs: wp.array2d(dtype=wp.int32),
    ):
        # the vertices flagged in skip_vertex are queried by vertex_face_by_vertex instead
        face = queries[wp.tid()]
        query = wp.bvh_query_aabb(bvh, lowers[face], uppers[face])
        vertex = int(0)
        while wp.bvh_query_next(query, vertex):
            if skip_vertex[vertex] == 0:
                keep_vertex_face(
                    vertex, face, faces, x0, x1, vertex_boxes, face_boxes, thickness, prefilter, cloth_vertex_count,
                    wp.float64(-1.0), capacity, 0, count, pairs, pairs,
                )

    @wp.kernel(module="unique", enable_backward=False)
    def edge_edge_by_edge(
        bvh: wp.uint64, queries: wp.array(dtype=wp.int32), lowers: wp.array(dtype=wp.vec3),
        uppers: wp.array(dtype=wp.vec3), edges: wp.array2d(dtype=wp.int32), queried: wp.array(dtype=wp.int32),
        x0: wp.array(dtype=wp.vec3d), x1: wp.array(dtype=wp.vec3d), edge_boxes: EndBoxes, thickness: wp.float64,
        prefilter: int, close_thickness: wp.float64, cloth_edge_count: int, capacity: int, close_capacity: int,
        count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32), close_pairs: wp.array2d(dtype=wp.int32),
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
            keep_pair(
                EDGE_EDGE, a0, a1, b0, b1, x0, x1, edge_boxes, edge, edge_boxes, other, thickness, prefilter,
                close_thickness, wp.min(edge, other), wp.max(edge, other), capacity, close_capacity, count, pairs,
                close_pairs,
            )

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
            record(0, edge, face, capacity, count, pairs)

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


class ElementBoxes:
    """The boxes of one set of elements (faces, edges or vertices), in buffers kept from call to
    call: the ``EndBoxes`` of a motion ``x0 → x1`` and the float32 tree boxes, swept from ``x0``
    to ``x1_boxes`` and inflated (``swept_boxes`` rounded to float32), with the BVH over them
    (built on the first ``fit``, refitted after: the topology is fixed).

    The Warp views of the buffers are made once: wrapping a tensor for Warp costs 5–15 µs, and
    a broad-phase call used to wrap ~36 of them (a third of its time on the 289-vertex wind mesh).

    Args:
        elements: Vertex indices, int32 [M, k] (contiguous; k = 1 for vertices).

    Attributes:
        end_boxes: The ``EndBoxes`` of the last ``fit`` (its arrays are ``slab_lower``,
            ``slab_upper`` float64 [M, _TIME_SLABS + 1, 3] and ``scale`` float64 [M]).
        tree: The tree boxes (``tree.lower``, ``tree.upper``, float32 [M, 3]) and their BVH
            (``tree.bvh``, from the first ``fit`` on).
    """

    def __init__(self, elements: torch.Tensor):
        count, device = elements.shape[0], elements.device
        self.elements = elements
        self.elements_array = wp.from_torch(elements, dtype=wp.int32)
        self.slab_lower = torch.empty(count, _TIME_SLABS + 1, 3, dtype=torch.float64, device=device)
        self.slab_upper = torch.empty_like(self.slab_lower)
        self.scale = torch.empty(count, dtype=torch.float64, device=device)
        self.end_boxes = EndBoxes()
        self.end_boxes.lower = wp.from_torch(self.slab_lower, dtype=wp.vec3d)
        self.end_boxes.upper = wp.from_torch(self.slab_upper, dtype=wp.vec3d)
        self.end_boxes.scale = wp.from_torch(self.scale)
        tree_lower = torch.empty(count, 3, dtype=torch.float32, device=device)
        self.tree = _BoxTree(tree_lower, torch.empty_like(tree_lower), build=False)
        self._device = _warp_device(device)

    def fit(self, x0: Any, x1: Any, x1_boxes: Any, margin: float) -> None:
        """Compute both boxes of every element in one kernel launch and refit the tree.

        Args:
            x0, x1, x1_boxes: Positions [m], Warp vec3d arrays (or their ``from_torch``
                descriptors) [N, 3].
            margin: Inflation of the tree boxes [m].
        """
        if self.elements.shape[0]:
            wp.launch(
                _element_box_kernel(), dim=self.elements.shape[0],
                inputs=[x0, x1, x1_boxes, self.elements_array, wp.float64(margin)],
                outputs=[self.end_boxes, self.tree.lower_array, self.tree.upper_array],
                device=self._device,
            )
        self.tree.refit()


@lru_cache(maxsize=None)
def _element_box_kernel():
    @wp.func
    def rounded(v: wp.vec3d):
        return wp.vec3(wp.float32(v[0]), wp.float32(v[1]), wp.float32(v[2]))

    @wp.kernel(module="unique", enable_backward=False)
    def element_box(
        x0: wp.array(dtype=wp.vec3d), x1: wp.array(dtype=wp.vec3d), x1_boxes: wp.array(dtype=wp.vec3d),
        elements: wp.array2d(dtype=wp.int32), margin: wp.float64,
        boxes: EndBoxes, tree_lower: wp.array(dtype=wp.vec3), tree_upper: wp.array(dtype=wp.vec3),
    ):
        element = wp.tid()
        scale = wp.float64(0.0)
        for slab_end in range(_TIME_SLABS + 1):
            # as the CCD's positions_at: exactly the end positions at t = 0 and t = 1
            t = wp.float64(slab_end) / wp.float64(_TIME_SLABS)
            first = elements[element, 0]
            low = (wp.float64(1.0) - t) * x0[first] + t * x1[first]
            high = low
            for k in range(1, elements.shape[1]):
                vertex = elements[element, k]
                x = (wp.float64(1.0) - t) * x0[vertex] + t * x1[vertex]
                low = wp.min(low, x)
                high = wp.max(high, x)
            boxes.lower[element, slab_end] = low
            boxes.upper[element, slab_end] = high
            if slab_end == 0 or slab_end == _TIME_SLABS:
                scale = wp.max(scale, wp.max(wp.max(wp.abs(low[0]), wp.abs(low[1])), wp.abs(low[2])))
                scale = wp.max(scale, wp.max(wp.max(wp.abs(high[0]), wp.abs(high[1])), wp.abs(high[2])))
        boxes.scale[element] = scale
        first = elements[element, 0]
        low = wp.min(x0[first], x1_boxes[first])
        high = wp.max(x0[first], x1_boxes[first])
        for k in range(1, elements.shape[1]):
            vertex = elements[element, k]
            low = wp.min(low, wp.min(x0[vertex], x1_boxes[vertex]))
            high = wp.max(high, wp.max(x0[vertex], x1_boxes[vertex]))
        inflate = wp.vec3d(margin, margin, margin)
        tree_lower[element] = rounded(low - inflate)
        tree_upper[element] = rounded(high + inflate)

    return element_box


@lru_cache(maxsize=None)
def _leaf_order_kernel():
    @wp.kernel(module="unique", enable_backward=False)
    def leaf_order(bvh: wp.uint64, order: wp.array(dtype=wp.int32)):
        # every leaf, in the order a box query meets them (one thread)
        everything = wp.vec3(3.0e38, 3.0e38, 3.0e38)
        query = wp.bvh_query_aabb(bvh, -everything, everything)
        leaf = int(0)
        count = int(0)
        while wp.bvh_query_next(query, leaf):
            order[count] = leaf
            count += 1

    return leaf_order


class _BoxTree:
    """A float32 BVH over boxes that keeps its buffers, so later calls refit instead of rebuild.

    Args:
        lower, upper: The boxes [m], [M, 3] (kept as float32 buffers; ``refit`` rereads them).
        build: Build the tree now (else on the first ``refit``, once the buffers are filled).
    """

    def __init__(self, lower: torch.Tensor, upper: torch.Tensor, *, build: bool = True):
        self.lower = lower.to(torch.float32).contiguous()
        self.upper = upper.to(torch.float32).contiguous()
        self.lower_array = wp.from_torch(self.lower, dtype=wp.vec3)
        self.upper_array = wp.from_torch(self.upper, dtype=wp.vec3)
        self.bvh: wp.Bvh | None = wp.Bvh(self.lower_array, self.upper_array) if build else None
        self._leaf_rank: torch.Tensor | None = None

    def leaf_rank(self) -> torch.Tensor:
        """The place of every box in the order in which box queries meet them, int64 [M].

        A query walks the tree depth first, its children in a fixed order, so any query meets
        the boxes it overlaps in this order: it depends on the tree's topology alone, which is
        fixed once the tree is built (found once, by a query that overlaps everything).
        """
        if self._leaf_rank is None:
            count, device = self.lower.shape[0], self.lower.device
            order = torch.empty(count, dtype=torch.int32, device=device)
            wp.launch(
                _leaf_order_kernel(), dim=1, inputs=[self.bvh.id], outputs=[wp.from_torch(order)],
                device=_warp_device(device),
            )
            rank = torch.empty(count, dtype=torch.int64, device=device)
            rank[order.long()] = torch.arange(count, device=device)
            self._leaf_rank = rank
        return self._leaf_rank

    def refit(self) -> None:
        """Refit the tree to the current contents of its buffers (build it on the first call)."""
        if self.bvh is None:
            self.bvh = wp.Bvh(self.lower_array, self.upper_array)
        else:
            self.bvh.refit()


class BroadPhase:
    """Candidate pairs of one primitive set, with BVHs refitted from call to call.

    Args:
        primitives: Faces and edges in the combined numbering.
    """

    def __init__(self, primitives: PrimitiveSet):
        self.primitives = primitives
        self._last_found: dict[tuple[str, bool, float], int] = {}
        self._faces = ElementBoxes(primitives.faces.to(torch.int32).contiguous())
        self._edges = ElementBoxes(primitives.edges.to(torch.int32).contiguous())
        self._vertices: ElementBoxes | None = None  # all vertices, cloth then obstacle: made on the first call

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
        self, x0: torch.Tensor, x1: torch.Tensor, thickness: float, *, moved: torch.Tensor | None = None,
        close_thickness: float | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """Pairs that may come within ``thickness`` during the straight-line motion ``x0 → x1``.

        A superset of the pairs for which the CCD reports an impact: the boxes are swept in the
        frame moving with the mean cloth displacement, and every pair found passes the CCD
        prefilter (``ccd_may_hit``) in float64.

        Args:
            x0, x1: Start and end positions of all (cloth then obstacle) vertices [m], [N, 3].
            thickness: Impact distance δ [m].
            moved: Optional bool mask [N]: only pairs with a vertex in it are returned.
            close_thickness: With ``moved=None``: also return the close candidates at the end
                positions, from the same traversal (the tree boxes are inflated by the larger of
                the two thicknesses); ``None``: not.

        Returns:
            ``(vertex_face [P, 2], edge_edge [Q, 2])`` int64, as in ``candidate_pairs``, each
            sorted by (first, second) primitive (the same order on every device); with
            ``close_thickness``, then the close candidates ``(vertex_face, edge_edge)`` at ``x1``:
            a superset of the pairs closer than ``close_thickness`` there, which holds every pair
            of ``close_candidates(x1, close_thickness)``, in the same (traversal) order.
        """
        if close_thickness is not None and moved is not None:
            raise ValueError("close candidates come only with a full pass (moved=None)")
        x0, x1 = x0.detach().double().contiguous(), x1.detach().double().contiguous()
        cloth = self.primitives.cloth_vertex_count
        shift = (x1[:cloth] - x0[:cloth]).mean(0) if cloth else x0.new_zeros(3)
        found = self._pairs(x0, x1, x1 - shift, thickness, moved=moved, prefilter=True, close_thickness=close_thickness)
        impacts = (_sorted_pairs(found[0]), _sorted_pairs(found[1]))
        return impacts if close_thickness is None else (*impacts, found[2], found[3])

    def close_candidates(
        self, x: torch.Tensor, thickness: float, *,
        known: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The pairs of ``candidate_pairs(x, x, thickness)`` that may be closer than
        ``thickness`` (the CCD prefilter of a motionless step), in the same order.

        Args:
            x: Positions of all (cloth then obstacle) vertices [m], [N, 3].
            thickness: Distance bound [m].
            known: Optional ``(x_known, vertex_face, edge_edge)``: candidates at positions
                ``x_known`` that hold every pair of ``close_candidates(x_known, thickness)`` in
                its order (e.g. the close lists of ``impact_candidates``). Unless more than
                ``_RESEARCHED_SHARE`` of the vertices moved since, only the pairs with a vertex
                whose position differs are searched again (``_reused_close_candidates``).

        Returns:
            ``(vertex_face [P, 2], edge_edge [Q, 2])`` int64: a superset of the pairs closer than
            ``thickness``, without the pairs provably farther than ``thickness + 1e-9 · A``; with
            ``known``, a superset of these, in the same relative order.
        """
        x = x.detach().double().contiguous()
        if known is not None:
            moved = (x != known[0]).any(1)
            if int(moved.sum()) <= _RESEARCHED_SHARE * moved.shape[0]:
                return self._reused_close_candidates(x, thickness, moved, known[1], known[2])
        return self._pairs(x, x, x, thickness, moved=None, prefilter=True)

    def _reused_close_candidates(
        self, x: torch.Tensor, thickness: float, moved: torch.Tensor, vertex_face: torch.Tensor, edge_edge: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``close_candidates(x, thickness, known=...)`` from the known candidates of the pairs
        that did not move and a search for those with a vertex in ``moved`` [N].

        A pair's test reads its own vertices only, so a known pair of unmoved vertices is still
        a candidate, and one the known list lacks is not. The lists of a full search come in
        query order (vertex, lower edge), each query's pairs in the order the tree meets its
        partners (``_BoxTree.leaf_rank``): sorting the merged lists by both restores it.
        """
        if not bool(moved.any()):
            return vertex_face, edge_edge
        p = self.primitives
        found_vf, found_ee = self._pairs(x, x, x, thickness, moved=moved, prefilter=True)
        kept_vf = ~(moved[vertex_face[:, 0]] | moved[p.faces.long()[vertex_face[:, 1]]].any(1))
        kept_ee = ~moved[p.edges.long()[edge_edge].reshape(-1, 4)].any(1)
        pairs = []
        for known_pairs, kept, found, tree in (
            (vertex_face, kept_vf, found_vf, self._faces.tree), (edge_edge, kept_ee, found_ee, self._edges.tree),
        ):
            merged = torch.cat([known_pairs[kept], found])
            rank = tree.leaf_rank()
            pairs.append(merged[torch.argsort(merged[:, 0] * rank.shape[0] + rank[merged[:, 1]])])
        return pairs[0], pairs[1]

    def edge_face_pairs(self, x: torch.Tensor) -> torch.Tensor:
        """(edge, face) pairs of all edges and faces whose boxes at positions ``x`` overlap
        (sharing no vertex, not both on obstacles), int64 [P, 2]; for intersection checks."""
        p = self.primitives
        margin = _ROUNDING_MARGIN * max(float(x.abs().max()) if x.numel() else 1.0, 1.0)
        face_tree = _BoxTree(*swept_boxes(x, x, p.faces, margin))
        low, high = (b.to(torch.float32).contiguous() for b in swept_boxes(x, x, p.edges, margin))
        (pairs,) = _run_query(
            _kernels()[3], face_tree.bvh, None, wp.from_torch(low, dtype=wp.vec3), wp.from_torch(high, dtype=wp.vec3),
            self._edges.elements_array, [self._faces.elements_array], p.cloth_vertex_count, [4 * p.edges.shape[0]],
            x.device,
        )
        return pairs

    def _pairs(
        self, x0: torch.Tensor, x1: torch.Tensor, x1_boxes: torch.Tensor, thickness: float, *,
        moved: torch.Tensor | None, prefilter: bool, close_thickness: float | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """Vertex–face and edge–edge pairs of boxes swept from ``x0`` to ``x1_boxes`` (float64
        [N, 3] [m]); the prefilter, if on, tests the motion ``x0 → x1``; with ``close_thickness``
        (and ``moved=None``) then the vertex–face and edge–edge close candidates at ``x1``."""
        by_vertex, by_face, by_edge, _ = _kernels()
        p = self.primitives
        device = x0.device
        extent = float(torch.cat([x0, x1_boxes]).abs().max()) if x0.numel() else 1.0
        margin = _ROUNDING_MARGIN * max(extent, 1.0) + max(thickness, close_thickness or 0.0)
        if self._vertices is None:
            self._vertices = ElementBoxes(torch.arange(x0.shape[0], dtype=torch.int32, device=device)[:, None])
        faces, edges, vertices = self._faces, self._edges, self._vertices
        x_args = [_vec3d(x0), _vec3d(x1)]
        box_ends = _vec3d(x1_boxes)
        for elements in (faces, edges, vertices):
            elements.fit(*x_args, box_ends, margin)
        close = -1.0 if close_thickness is None else float(close_thickness)
        vf_filter = [*x_args, vertices.end_boxes, faces.end_boxes, float(thickness), int(prefilter)]
        ee_filter = [*x_args, edges.end_boxes, float(thickness), int(prefilter)]
        edge_count = p.edges.shape[0]
        if moved is None:
            vertex_queries = torch.arange(x0.shape[0], dtype=torch.int32, device=device)
            edge_queried = torch.arange(edge_count, device=device) < p.cloth_edge_count
        else:
            moved = moved.to(device=device, dtype=torch.bool)
            vertex_queries = _indices(moved)
            edge_queried = moved[p.edges.long()].any(1)
        purpose = (prefilter, float(thickness), close)
        vertex_face = self._query(
            by_vertex, purpose, faces, vertex_queries, vertices, faces, vf_filter, p.cloth_vertex_count, close,
        )
        if moved is not None:
            face_queries = _indices(moved[p.faces.long()].any(1))
            skip_vertex = wp.from_torch(moved.to(torch.int32), return_ctype=True)
            (from_faces,) = self._query(
                by_face, purpose, vertices, face_queries, faces, faces, [skip_vertex, *vf_filter], p.cloth_vertex_count,
            )
            vertex_face = (torch.cat([vertex_face[0], from_faces]), vertex_face[1])
        queried = wp.from_torch(edge_queried.to(torch.int32), return_ctype=True)
        edge_edge = self._query(
            by_edge, purpose, edges, _indices(edge_queried), edges, edges, [queried, *ee_filter], p.cloth_edge_count,
            close,
        )
        pairs = (vertex_face[0], edge_edge[0])
        return pairs if close_thickness is None else (*pairs, vertex_face[1], edge_edge[1])

    def _query(
        self, kernel, purpose: tuple[bool, float, float], tree_elements: ElementBoxes, queries: torch.Tensor,
        query_elements: ElementBoxes, elements: ElementBoxes, extra: list, limit: int,
        close_thickness: float | None = None,
    ) -> list[torch.Tensor]:
        """``_run_query`` on the tree of ``tree_elements`` with the tree boxes of
        ``query_elements`` and the vertex indices of ``elements`` (and, for the kernels with a
        close list, ``close_thickness``: negative for none), with first output capacities from
        what the same kernel found on its last call for the same ``purpose`` (prefilter on or
        off, thicknesses), so it rarely has to run twice."""
        lists = 1 if close_thickness is None else 2
        keys = [(kernel.key, *purpose, k) for k in range(lists)]
        expected = (1 if purpose[0] else 4) * _CAPACITY_PER_QUERY * queries.shape[0]
        hints = [max(expected, _CAPACITY_GROWTH * self._last_found.get(key, 0)) for key in keys]
        boxes = query_elements.tree
        if close_thickness is not None:
            extra = [*extra, wp.float64(close_thickness)]
        found = _run_query(
            kernel, tree_elements.tree.bvh, queries, boxes.lower_array, boxes.upper_array, elements.elements_array,
            extra, limit, hints, queries.device,
        )
        for key, pairs in zip(keys, found):
            self._last_found[key] = pairs.shape[0]
        return found


def _vec3d(positions: torch.Tensor) -> Any:
    """A Warp vec3d view of float64 [N, 3] contiguous positions (a bare descriptor, which keeps
    the tensor alive: cheaper to make than a ``wp.array``)."""
    return wp.from_torch(positions, dtype=wp.vec3d, return_ctype=True)


@lru_cache(maxsize=None)
def _warp_device(device: torch.device) -> Any:
    """The Warp device of a torch device (looked up once)."""
    return wp.device_from_torch(device)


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
    elements: wp.array, extra: list, limit: int, count_hints: list[int], device: torch.device,
) -> list[torch.Tensor]:
    """Launch a pair kernel (one thread per query), growing its outputs until the pairs fit.

    The kernel's inputs are ``bvh, [queries,] query_lower, query_upper, elements, *extra, limit,
    *capacities`` and its outputs ``count, *pairs`` (``queries`` int32 [K] element indices, or
    ``None`` for one query per box; one capacity and one pair list per entry of
    ``count_hints``, whose lengths are ``count[k]``). Given ``queries``, the launch is split
    over threads (``run_in_chunks``), with the same result.

    Returns:
        The pairs found, int64 [P_k, 2], for each list.
    """
    lists = len(count_hints)
    if queries is not None and queries.shape[0] == 0:
        return [torch.zeros(0, 2, dtype=torch.int64, device=device) for _ in range(lists)]
    if queries is None:
        return _run_query_chunk(kernel, bvh, [], query_lower.shape[0], query_lower, query_upper, elements, extra, limit,
                                count_hints, device)
    queries = queries.contiguous()
    total = queries.shape[0]

    def chunk(start: int, stop: int) -> list[torch.Tensor]:
        # each chunk has outputs of its own; in chunk order they are the pairs of one launch
        index = [wp.from_torch(queries[start:stop], return_ctype=True)]
        hints = [hint * (stop - start) // total for hint in count_hints]
        return _run_query_chunk(kernel, bvh, index, stop - start, query_lower, query_upper, elements, extra, limit,
                                hints, device)

    chunks = run_in_chunks(total, chunk, kernel=kernel, device=device)
    if len(chunks) == 1:
        return chunks[0]
    return [torch.cat([c[k] for c in chunks]) for k in range(lists)]


def _run_query_chunk(
    kernel, bvh: wp.Bvh, index: list, dim: int, query_lower: wp.array, query_upper: wp.array, elements: wp.array,
    extra: list, limit: int, count_hints: list[int], device: torch.device,
) -> list[torch.Tensor]:
    """One launch of ``_run_query`` on ``dim`` queries (``index``: their indices, or empty for
    one per box), growing its outputs until the pairs fit; int64 [P_k, 2] each."""
    capacities = [max(64, hint) for hint in count_hints]
    while True:
        count = torch.zeros(len(capacities), dtype=torch.int32, device=device)
        pairs = [torch.empty(capacity, 2, dtype=torch.int32, device=device) for capacity in capacities]
        wp.launch(
            kernel, dim=dim,
            inputs=[bvh.id, *index, query_lower, query_upper, elements, *extra, limit, *capacities],
            outputs=[
                wp.from_torch(count, return_ctype=True),
                *(wp.from_torch(p, dtype=wp.int32, return_ctype=True) for p in pairs),
            ],
            device=_warp_device(device),
        )
        found = count.tolist()
        if all(f <= c for f, c in zip(found, capacities)):
            return [p[:f].long() for p, f in zip(pairs, found)]
        capacities = [c if f <= c else 2 * f for f, c in zip(found, capacities)]
