"""The static part of a simulation: topology, rest shape, handles, obstacles (built once).

All cloths of a scene are concatenated into one mesh (their node indices offset in scene order).
Arrays follow ``<entity>_<attribute>`` naming; counts are ``<entity>_count``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from clothgrad.materials.lookup import fold_direction
from clothgrad.collision.broadphase import PrimitiveSet
from clothgrad.collision.closest_per_side import PrimitiveAdjacency
from clothgrad.mesh import TriMesh, build_topology, mesh_edges, validate_mesh
from clothgrad.scene.spec import HandleSpec, MaterialSpec, ObstacleSpec, Scene
from clothgrad.solver.blocks import Scatter


@dataclass(frozen=True)
class BlockPattern:
    """Sparsity pattern of a 3V × 3V matrix made of 3 × 3 blocks.

    Attributes:
        rows: Block row of each stored block, int64 [B] (sorted by row, then column).
        cols: Block column of each stored block, int64 [B].
        vertex_count: V.
        csc_indptr, csc_indices: SciPy CSC structure of the scalar 3V × 3V matrix.
        csc_order: Position in ``blocks.reshape(-1)`` of each CSC entry, int64 [9B].
    """

    rows: torch.Tensor
    cols: torch.Tensor
    vertex_count: int
    csc_indptr: np.ndarray
    csc_indices: np.ndarray
    csc_order: np.ndarray

    @property
    def block_count(self) -> int:
        return int(self.rows.shape[0])

    @staticmethod
    def from_pairs(rows: np.ndarray, cols: np.ndarray, vertex_count: int) -> tuple["BlockPattern", np.ndarray]:
        """Build the pattern holding every (row, col) pair given (duplicates allowed).

        Returns:
            The pattern, and for each input pair the index of its block, int64 [N].
        """
        import scipy.sparse as sp

        keys = rows.astype(np.int64) * vertex_count + cols.astype(np.int64)
        unique, inverse = np.unique(keys, return_inverse=True)
        brow, bcol = unique // vertex_count, unique % vertex_count
        count = unique.shape[0]
        order = np.arange(9 * count, dtype=np.float64).reshape(count, 3, 3)
        indptr = np.searchsorted(brow, np.arange(vertex_count + 1))
        csc = sp.bsr_matrix((order, bcol, indptr), shape=(3 * vertex_count, 3 * vertex_count)).tocsc()
        csc.sort_indices()
        pattern = BlockPattern(
            rows=torch.from_numpy(brow),
            cols=torch.from_numpy(bcol),
            vertex_count=vertex_count,
            csc_indptr=csc.indptr.astype(np.int32),
            csc_indices=csc.indices.astype(np.int32),
            csc_order=csc.data.astype(np.int64),
        )
        return pattern, inverse.astype(np.int64)


@dataclass(frozen=True)
class HandleGroup:
    """One scene handle: nodes, their anchors and its schedule.

    Attributes:
        slots: Positions of this group's nodes in ``Model.handle_nodes``, int64 [N].
        spec: The scene's handle specification.
    """

    slots: np.ndarray
    spec: HandleSpec

    def weight(self, time: float) -> float:
        """Stiffness multiplier in [0, 1] at ``time`` [s], ARCSim's handle strength: 1 from
        ``start_time`` to ``end_time``, then ``(1 − (t − end) / (fade + 1e-6))⁴`` until
        ``end_time + fade_time``, 0 outside."""
        s = self.spec
        if time < s.start_time or time > s.end_time + s.fade_time:
            return 0.0
        if time <= s.end_time:
            return 1.0
        return (1.0 - (time - s.end_time) / (s.fade_time + 1e-6)) ** 4


class Model:
    """Static simulation data on one device and dtype.

    Attributes:
        vertex_count, face_count, hinge_count: Sizes.
        face_indices: Vertex indices, int64 [F, 3] (``face_indices_i32`` for kernels).
        face_area: Material-space areas [m²], [F].
        face_weight_u, face_weight_v: Weights of a face's vertices in the columns of the
            deformation gradient (rows of ``Dm⁻¹`` combined) [1/m], [F, 3] each.
        vertex_area: Lumped material area per vertex [m²], [V] (mass = density · area).
        hinge_indices: ``(x0, x1, x2, x3)`` per interior edge, int32 [H, 4].
        hinge_rest_length: Material-space edge length [m], [H].
        hinge_rest_area: Material area of the two faces [m²], [H].
        hinge_rest_angle: Rest dihedral angle [rad], [H] (0: cloth is flat in material space).
        hinge_row: Bending-table row coordinate (edge direction / 45°, folded into [0°, 90°]), [H].
        handle_nodes: Handled vertices, int64 [N]; ``handle_anchors`` their initial positions
            [m], [N, 3].
        pattern: Block pattern of the implicit matrix (faces, hinges, diagonal).
        diagonal_blocks: Pattern block of each vertex.
        face_vertex_scatter, hinge_vertex_scatter: Sum per-corner face forces [3F] / hinge forces
            [4H] into vertices; ``block_row_scatter`` sums over block rows (for mat-vecs).
        face_block_target, hinge_block_target: The pattern block each face block [9F] / hinge
            block [16H] is added into by the force kernels, int32 (``forces._warp.block_targets``).
        material: The cloth material (all cloths must share one).
        initial_x, initial_v: Initial positions [m] and velocities [m/s], [V, 3].
        obstacle_faces: All obstacles' faces in obstacle vertex numbering, int64 [Fo, 3];
            ``obstacle_vertices(time)`` their positions [m], [Vo, 3].
        primitives: Faces and edges of cloth and obstacles in the combined numbering (cloth
            vertices first, then obstacle vertices), for collision detection;
            ``proximity_adjacency`` their edge–face adjacency when the scene selects the closest
            proximity pair per side (``None`` otherwise).
    """

    def __init__(self, scene: Scene, *, dtype: torch.dtype, device: torch.device):
        self.scene = scene
        self.dtype = dtype
        self.device = device
        mesh = _concatenate_cloths(scene)
        validate_mesh(mesh)
        self.mesh = mesh
        self.material = _shared_material(scene)
        topology = build_topology(mesh.faces, mesh.vertex_count, name=mesh.name)
        self.topology = topology
        self.vertex_count = mesh.vertex_count
        self.face_count = mesh.face_count
        self.hinge_count = topology.hinge_count

        uv, face_uv = mesh.material_coordinates()
        corners_uv = uv[face_uv]  # [F, 3, 2]
        dm = np.stack([corners_uv[:, 1] - corners_uv[:, 0], corners_uv[:, 2] - corners_uv[:, 0]], axis=-1)
        det = dm[:, 0, 0] * dm[:, 1, 1] - dm[:, 0, 1] * dm[:, 1, 0]
        dm_inv = np.linalg.inv(dm)
        weight_u = np.stack([-(dm_inv[:, 0, 0] + dm_inv[:, 1, 0]), dm_inv[:, 0, 0], dm_inv[:, 1, 0]], axis=-1)
        weight_v = np.stack([-(dm_inv[:, 0, 1] + dm_inv[:, 1, 1]), dm_inv[:, 0, 1], dm_inv[:, 1, 1]], axis=-1)
        face_area = 0.5 * np.abs(det)
        vertex_area = np.zeros(self.vertex_count)
        np.add.at(vertex_area, mesh.faces.reshape(-1), np.repeat(face_area / 3.0, 3))

        hinge_length, hinge_angle = _hinge_material_geometry(mesh.faces, corners_uv, topology)
        # DiffSim reads the row with reflection padding, which is the same folding
        row = fold_direction(torch.from_numpy(hinge_angle)).numpy()

        as_float = lambda a: torch.as_tensor(np.array(a), dtype=dtype, device=device)  # noqa: E731
        as_index = lambda a, t: torch.as_tensor(np.array(a), dtype=t, device=device)  # noqa: E731
        self.face_indices = as_index(mesh.faces, torch.int64)
        self.face_indices_i32 = as_index(mesh.faces, torch.int32)
        self.face_area = as_float(face_area)
        self.face_weight_u = as_float(weight_u)
        self.face_weight_v = as_float(weight_v)
        self.vertex_area = as_float(vertex_area)
        self.hinge_indices = as_index(topology.hinges, torch.int32)
        self.hinge_rest_length = as_float(hinge_length)
        self.hinge_rest_area = as_float(face_area[topology.hinge_faces].sum(axis=1))
        self.hinge_rest_angle = torch.zeros(self.hinge_count, dtype=dtype, device=device)
        self.hinge_row = as_float(row)
        self.initial_x = as_float(mesh.vertices)
        velocities = mesh.velocities if mesh.velocities is not None else np.zeros_like(mesh.vertices)
        self.initial_v = as_float(velocities)

        self._build_pattern(mesh.faces, topology.hinges)
        self._build_handles(scene.handles, mesh.vertices)
        self._build_obstacles(scene.obstacles)
        self.primitives = PrimitiveSet(
            faces=torch.cat([self.face_indices, self.obstacle_faces + self.vertex_count]).to(torch.int32),
            edges=torch.as_tensor(
                np.concatenate([topology.edges, mesh_edges(self.obstacle_faces.cpu().numpy()) + self.vertex_count]),
                dtype=torch.int32, device=device,
            ),
            cloth_vertex_count=self.vertex_count,
            cloth_edge_count=topology.edge_count,
        )
        self._build_primitive_areas(face_area, vertex_area, topology)
        self.proximity_adjacency = None
        if scene.proximity_selection == "closest_per_side":
            self.proximity_adjacency = PrimitiveAdjacency.build(
                self.primitives.faces.cpu().numpy(), self.primitives.edges.cpu().numpy(), self.vertex_count,
                self.face_count, topology.edge_count,
            )
            self._proximity_edge_faces = torch.as_tensor(self.proximity_adjacency.edge_faces, device=device)

    def _build_primitive_areas(self, face_area: np.ndarray, vertex_area: np.ndarray, topology) -> None:
        """Cloth areas of every primitive in the combined numbering (obstacles: +inf), for the
        repulsion stiffness ``collision_stiffness × min(areas)``."""
        edge_faces = topology.edge_faces
        edge_area = np.where(edge_faces >= 0, face_area[np.maximum(edge_faces, 0)], 0.0).sum(axis=1) / 3.0
        obstacle_edges = self.primitives.edges.shape[0] - topology.edge_count
        as_float = lambda a: torch.as_tensor(a, dtype=self.dtype, device=self.device)  # noqa: E731
        self.primitive_vertex_area = as_float(np.concatenate([vertex_area, np.full(self.obstacle_vertex_count, np.inf)]))
        self.primitive_face_area = as_float(np.concatenate([face_area, np.full(self.obstacle_faces.shape[0], np.inf)]))
        self.primitive_edge_area = as_float(np.concatenate([edge_area, np.full(obstacle_edges, np.inf)]))

    def _build_obstacles(self, obstacles: tuple[ObstacleSpec, ...]) -> None:
        vertices, faces, groups = [], [], []
        offset = 0
        for i, obstacle in enumerate(obstacles):
            validate_mesh(obstacle.mesh, require_manifold=False)
            if obstacle.start_time > 0 or np.isfinite(obstacle.end_time):
                raise ValueError(
                    f"obstacle {i} ({obstacle.mesh.name}): obstacles appearing or vanishing during the "
                    "simulation (start_time/end_time) are not supported"
                )
            count = obstacle.mesh.vertex_count
            vertices.append(obstacle.mesh.vertices)
            faces.append(obstacle.mesh.faces + offset)
            groups.append((slice(offset, offset + count), obstacle.motion))
            offset += count
        rest = np.concatenate(vertices) if vertices else np.zeros((0, 3))
        self.obstacle_rest_vertices = rest
        self.obstacle_faces = torch.as_tensor(
            np.concatenate(faces) if faces else np.zeros((0, 3), dtype=np.int64), dtype=torch.int64, device=self.device
        )
        self._obstacle_groups = tuple(groups)
        self.obstacle_vertex_count = rest.shape[0]

    def contact_areas(self, obstacle_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """ARCSim's areas of every primitive for the repulsion stiffness, obstacles included:
        cloth primitives their material areas, obstacle faces their world areas at
        ``obstacle_positions`` [m], [Vo, 3], obstacle vertices and edges a third of their faces'.

        Returns:
            ``(vertex [N], face [F + Fo], edge [E + Eo])`` areas [m²], combined numbering.
        """
        faces = self.obstacle_faces
        corners = obstacle_positions[faces]
        obstacle_face = 0.5 * torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]).norm(dim=1)
        obstacle_vertex = obstacle_face.new_zeros(self.obstacle_vertex_count).index_add_(
            0, faces.reshape(-1), obstacle_face.repeat_interleave(3) / 3.0
        )
        face = torch.cat([self.primitive_face_area[: self.face_count], obstacle_face])
        vertex = torch.cat([self.primitive_vertex_area[: self.vertex_count], obstacle_vertex])
        adjacent = self._proximity_edge_faces
        edge = torch.where(adjacent >= 0, face[adjacent.clamp(min=0)], 0.0).sum(1) / 3.0
        return vertex, face, edge

    def obstacle_vertices(self, time: float) -> torch.Tensor:
        """Obstacle vertex positions [m] at ``time`` [s], [Vo, 3] (scripted motions applied)."""
        positions = self.obstacle_rest_vertices.copy()
        for vertex_slice, motion in self._obstacle_groups:
            if motion is not None:
                positions[vertex_slice] = motion.transform_at(time).apply(positions[vertex_slice])
        return torch.as_tensor(positions, dtype=self.dtype, device=self.device)

    def _build_pattern(self, faces: np.ndarray, hinges: np.ndarray) -> None:
        v = self.vertex_count
        face_rows = np.repeat(faces, 3, axis=1).reshape(-1)
        face_cols = np.tile(faces, (1, 3)).reshape(-1)
        hinge_rows = np.repeat(hinges, 4, axis=1).reshape(-1)
        hinge_cols = np.tile(hinges, (1, 4)).reshape(-1)
        diag = np.arange(v)
        rows = np.concatenate([face_rows, hinge_rows, diag])
        cols = np.concatenate([face_cols, hinge_cols, diag])
        pattern, index = BlockPattern.from_pairs(rows, cols, v)
        nf, nh = face_rows.shape[0], hinge_rows.shape[0]
        to_device = lambda a: torch.as_tensor(a, device=self.device)  # noqa: E731
        self.pattern = pattern
        self.block_rows = pattern.rows.to(self.device)
        self.block_cols = pattern.cols.to(self.device)
        self.diagonal_blocks = to_device(index[nf + nh :])
        self.face_vertex_scatter = Scatter(to_device(faces.flatten()), v)
        self.hinge_vertex_scatter = Scatter(to_device(hinges.flatten()), v)
        self.face_block_target = to_device(index[:nf].astype(np.int32))
        self.hinge_block_target = to_device(index[nf : nf + nh].astype(np.int32))
        self.block_row_scatter = Scatter(self.block_rows, v)

    def extended_pattern(self, rows: torch.Tensor, cols: torch.Tensor) -> tuple[BlockPattern, torch.Tensor, torch.Tensor]:
        """The static pattern plus the blocks (rows, cols) of this step's contacts.

        Returns:
            The pattern, the new index of every static block [B], and of every extra block [Q].
        """
        static_rows, static_cols = self.pattern.rows.numpy(), self.pattern.cols.numpy()
        all_rows = np.concatenate([static_rows, rows.cpu().numpy()])
        all_cols = np.concatenate([static_cols, cols.cpu().numpy()])
        pattern, index = BlockPattern.from_pairs(all_rows, all_cols, self.vertex_count)
        index = torch.as_tensor(index, device=self.device)
        count = static_rows.shape[0]
        return pattern, index[:count], index[count:]

    def _build_handles(self, handles: tuple[HandleSpec, ...], positions: np.ndarray) -> None:
        nodes = [np.asarray(h.nodes, dtype=np.int64).reshape(-1) for h in handles]
        all_nodes = np.concatenate(nodes) if nodes else np.zeros(0, dtype=np.int64)
        for h, n in zip(handles, nodes):
            bad = n[(n < 0) | (n >= self.vertex_count)]
            if bad.size:
                raise ValueError(f"handle nodes {bad.tolist()} out of range [0, {self.vertex_count})")
        offsets = np.cumsum([0] + [n.shape[0] for n in nodes])
        self.handle_groups = tuple(
            HandleGroup(slots=np.arange(offsets[i], offsets[i + 1]), spec=h) for i, h in enumerate(handles)
        )
        self.handle_nodes = torch.as_tensor(all_nodes, device=self.device)
        self.handle_anchors = torch.as_tensor(positions[all_nodes], dtype=self.dtype, device=self.device)

    @property
    def handle_count(self) -> int:
        return int(self.handle_nodes.shape[0])

    def handle_targets(self, time: float) -> torch.Tensor:
        """Scripted handle targets [m], [N, 3]: anchors moved by their handle's motion."""
        targets = self.handle_anchors.clone()
        for group in self.handle_groups:
            if group.spec.motion is not None:
                tf = group.spec.motion.transform_at(time)
                anchors = self.handle_anchors[group.slots].cpu().numpy()
                moved = torch.as_tensor(tf.apply(anchors), dtype=self.dtype, device=self.device)
                targets[torch.as_tensor(group.slots, device=self.device)] = moved
        return targets

    def handle_weights(self, time: float) -> torch.Tensor:
        """Stiffness multipliers in [0, 1] per handled node at ``time`` [s], [N]."""
        weights = np.zeros(self.handle_count)
        for group in self.handle_groups:
            weights[group.slots] = group.weight(time)
        return torch.as_tensor(weights, dtype=self.dtype, device=self.device)


def _concatenate_cloths(scene: Scene) -> TriMesh:
    if not scene.cloths:
        raise ValueError(f"scene {scene.name} has no cloth")
    meshes = [c.mesh for c in scene.cloths]
    if len(meshes) == 1:
        return meshes[0]
    vertices, faces, uvs, face_uvs, velocities = [], [], [], [], []
    v_offset = uv_offset = 0
    for m in meshes:
        uv, face_uv = m.material_coordinates()
        vertices.append(m.vertices)
        faces.append(m.faces + v_offset)
        uvs.append(uv)
        face_uvs.append(face_uv + uv_offset)
        velocities.append(m.velocities if m.velocities is not None else np.zeros_like(m.vertices))
        v_offset += m.vertex_count
        uv_offset += uv.shape[0]
    return TriMesh(
        vertices=np.concatenate(vertices),
        faces=np.concatenate(faces),
        uv=np.concatenate(uvs),
        face_uv=np.concatenate(face_uvs),
        velocities=np.concatenate(velocities),
        name=" + ".join(m.name for m in meshes),
    )


def _shared_material(scene: Scene) -> MaterialSpec:
    first = scene.cloths[0].material
    for cloth in scene.cloths[1:]:
        m = cloth.material
        same = (
            m.density == first.density
            and np.array_equal(m.stretching, first.stretching)
            and np.array_equal(m.bending, first.bending)
            and m.damping == first.damping
        )
        if not same:
            raise ValueError(
                f"scene {scene.name}: all cloths must share one material (got {first.name} and {m.name}); "
                "per-cloth materials are not supported yet"
            )
    return first


def _hinge_material_geometry(
    faces: np.ndarray, corners_uv: np.ndarray, topology
) -> tuple[np.ndarray, np.ndarray]:
    """Material-space length [m] and direction angle [rad] of each hinge edge x0 → x1.

    The direction is read in the hinge's first face (where the edge has ARCSim's orientation).
    """
    first_face = topology.hinge_faces[:, 0]
    face_nodes = faces[first_face]  # [H, 3]
    corner0 = np.argmax(face_nodes == topology.hinges[:, 0:1], axis=1)
    corner1 = np.argmax(face_nodes == topology.hinges[:, 1:2], axis=1)
    du = corners_uv[first_face, corner1] - corners_uv[first_face, corner0]
    return np.linalg.norm(du, axis=1), np.arctan2(du[:, 1], du[:, 0])
