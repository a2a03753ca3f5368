"""Broad phase: candidate vertex–face and edge–edge pairs from swept, inflated bounding boxes.

Primitives live in one combined vertex numbering: cloth vertices ``[0, V)`` then obstacle
vertices ``[V, V + Vo)``. A bounding volume hierarchy (``warp.Bvh``) over the swept boxes of all
faces answers one box query per vertex, another over all edges one query per cloth edge; pairs
that share a vertex or lie entirely on obstacles are skipped. Memory and work are proportional
to the number of primitives plus the number of candidates, never to their product.

Warp's BVH stores float32 boxes; the float64 boxes are widened outward by a relative margin
before rounding, so the float32 test never rejects a pair whose float64 boxes overlap. The trees
are built once and refitted on later calls (the topology is fixed).
"""

from dataclasses import dataclass
from functools import lru_cache

import torch
import warp as wp

import clothgrad.forces._warp  # noqa: F401  (initializes Warp once, quietly)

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
    @wp.kernel(module="unique")
    def vertex_face_candidates(
        bvh: wp.uint64, lowers: wp.array(dtype=wp.vec3), uppers: wp.array(dtype=wp.vec3),
        faces: wp.array2d(dtype=wp.int32), cloth_vertex_count: int, capacity: int,
        count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32),
    ):
        vertex = wp.tid()
        query = wp.bvh_query_aabb(bvh, lowers[vertex], uppers[vertex])
        face = int(0)
        while wp.bvh_query_next(query, face):
            a = faces[face, 0]
            b = faces[face, 1]
            c = faces[face, 2]
            if vertex == a or vertex == b or vertex == c:
                continue
            if vertex >= cloth_vertex_count and a >= cloth_vertex_count:
                continue
            slot = wp.atomic_add(count, 0, 1)
            if slot < capacity:
                pairs[slot, 0] = vertex
                pairs[slot, 1] = face

    @wp.kernel(module="unique")
    def edge_edge_candidates(
        bvh: wp.uint64, lowers: wp.array(dtype=wp.vec3), uppers: wp.array(dtype=wp.vec3),
        edges: wp.array2d(dtype=wp.int32), cloth_edge_count: int, capacity: int,
        count: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32),
    ):
        edge = wp.tid()
        query = wp.bvh_query_aabb(bvh, lowers[edge], uppers[edge])
        other = int(0)
        a0 = edges[edge, 0]
        a1 = edges[edge, 1]
        while wp.bvh_query_next(query, other):
            if other < cloth_edge_count and other <= edge:
                continue
            b0 = edges[other, 0]
            b1 = edges[other, 1]
            if a0 == b0 or a0 == b1 or a1 == b0 or a1 == b1:
                continue
            slot = wp.atomic_add(count, 0, 1)
            if slot < capacity:
                pairs[slot, 0] = edge
                pairs[slot, 1] = other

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

    return vertex_face_candidates, edge_edge_candidates, edge_face_candidates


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
        self._face_tree: _BoxTree | None = None
        self._edge_tree: _BoxTree | None = None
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
        vertex_face_kernel, edge_edge_kernel, _ = _kernels()
        p = self.primitives
        extent = float(torch.cat([x0, x1]).abs().max()) if x0.numel() else 1.0
        margin = _ROUNDING_MARGIN * max(extent, 1.0) + thickness
        vertex_index = torch.arange(x0.shape[0], device=x0.device)[:, None]
        face_box = swept_boxes(x0, x1, p.faces, margin)
        edge_box = swept_boxes(x0, x1, p.edges, margin)
        vert_low, vert_high = (b.to(torch.float32).contiguous() for b in swept_boxes(x0, x1, vertex_index, margin))
        self._face_tree = self._fit(self._face_tree, face_box)
        self._edge_tree = self._fit(self._edge_tree, edge_box)

        vertex_face = _run_query(
            vertex_face_kernel, self._face_tree.bvh, wp.from_torch(vert_low, dtype=wp.vec3),
            wp.from_torch(vert_high, dtype=wp.vec3), self._faces, p.cloth_vertex_count, 4 * x0.shape[0], x0.device,
        )
        cloth_edges = p.cloth_edge_count
        edge_edge = _run_query(
            edge_edge_kernel, self._edge_tree.bvh, self._edge_tree.lower_array[:cloth_edges],
            self._edge_tree.upper_array[:cloth_edges], self._edges, cloth_edges, 4 * cloth_edges, x0.device,
        )
        return vertex_face, edge_edge

    def edge_face_pairs(self, x: torch.Tensor) -> torch.Tensor:
        """(edge, face) pairs of all edges and faces whose boxes at positions ``x`` overlap
        (sharing no vertex, not both on obstacles), int64 [P, 2]; for intersection checks."""
        p = self.primitives
        margin = _ROUNDING_MARGIN * max(float(x.abs().max()) if x.numel() else 1.0, 1.0)
        face_tree = _BoxTree(*swept_boxes(x, x, p.faces, margin))
        low, high = (b.to(torch.float32).contiguous() for b in swept_boxes(x, x, p.edges, margin))
        pairs = _run_query(
            _kernels()[2], face_tree.bvh, wp.from_torch(low, dtype=wp.vec3), wp.from_torch(high, dtype=wp.vec3),
            self._edges, p.cloth_vertex_count, 4 * p.edges.shape[0], x.device, extra=self._faces,
        )
        return pairs

    @staticmethod
    def _fit(tree: "_BoxTree | None", box: tuple[torch.Tensor, torch.Tensor]) -> _BoxTree:
        if tree is None:
            return _BoxTree(*box)
        tree.refit(*box)
        return tree


def _run_query(
    kernel, bvh: wp.Bvh, query_lower, query_upper, elements: wp.array, limit: int, count_hint: int, device,
    *, extra: wp.array | None = None,
) -> torch.Tensor:
    capacity = max(64, count_hint)
    while True:
        count = torch.zeros(1, dtype=torch.int32, device=device)
        pairs = torch.empty(capacity, 2, dtype=torch.int32, device=device)
        arrays = [elements] if extra is None else [elements, extra]
        wp.launch(
            kernel, dim=query_lower.shape[0],
            inputs=[bvh.id, query_lower, query_upper, *arrays, limit, capacity],
            outputs=[wp.from_torch(count), wp.from_torch(pairs, dtype=wp.int32)],
            device=wp.device_from_torch(device),
        )
        found = int(count.item())
        if found <= capacity:
            return pairs[:found].long()
        capacity = 2 * found
