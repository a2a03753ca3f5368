"""The triangle mesh container shared by cloth and obstacles."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class TriMesh:
    """A triangle mesh as read from a file (NumPy, host memory).

    ARCSim distinguishes *nodes* (points in world space, the simulation vertices) from *vertices*
    (points in material space); a seam maps one node to several material-space vertices. Faces
    index both: ``faces`` into ``vertices`` (nodes) and ``face_uv`` into ``uv``.

    Attributes:
        vertices: World positions of the nodes [m], float64 [V, 3], in file order.
        faces: Node indices of each triangle, int64 [F, 3], counter-clockwise.
        uv: Material-space coordinates [m], float64 [T, 2], or ``None`` when the file has none.
        face_uv: Indices into ``uv`` for each face corner, int64 [F, 3], or ``None``.
        velocities: Initial node velocities [m/s], float64 [V, 3], or ``None`` (``nv`` lines).
        name: Where the mesh came from (file name or generator), for error messages.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    velocities: np.ndarray | None = None
    name: str = field(default="<mesh>")

    @property
    def vertex_count(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def face_count(self) -> int:
        return int(self.faces.shape[0])

    def material_coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """Material-space coordinates and per-corner indices, falling back to the world shape.

        Without ``vt`` lines the rest shape is the initial world shape: each face is laid flat
        in its own plane (ARCSim does the same for meshes without material coordinates).

        Returns:
            ``(uv [T, 2], face_uv [F, 3])``; without ``vt`` lines ``T = 3 F`` (one flattened
            copy of each face).
        """
        if self.uv is not None and self.face_uv is not None:
            return self.uv, self.face_uv
        corners = self.vertices[self.faces]  # [F, 3, 3]
        e1 = corners[:, 1] - corners[:, 0]
        e2 = corners[:, 2] - corners[:, 0]
        len1 = np.linalg.norm(e1, axis=1)
        t1 = e1 / np.maximum(len1, 1e-300)[:, None]
        u2 = np.einsum("fi,fi->f", e2, t1)
        v2 = np.linalg.norm(e2 - u2[:, None] * t1, axis=1)
        uv = np.zeros((self.face_count, 3, 2))
        uv[:, 1, 0] = len1
        uv[:, 2, 0] = u2
        uv[:, 2, 1] = v2
        return uv.reshape(-1, 2), np.arange(3 * self.face_count, dtype=np.int64).reshape(-1, 3)
