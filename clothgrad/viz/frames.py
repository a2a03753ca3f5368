"""Rollouts to files: OBJ/PLY frame sequences, a PNG strip of frames and an MP4 video.

Rendering uses Matplotlib's Agg canvas directly (no ``pyplot``, so no global backend state):
each frame is a shaded 3-D triangle surface in a view box fixed over the whole rollout (cloth
and obstacles together) with equal scaling on all axes.

Obstacles are given as ``(vertices, faces)`` pairs; ``vertices`` is either one static pose
[Vo, 3] or one pose per saved frame [T + 1, Vo, 3] (moving obstacles).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, Union

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from clothgrad.mesh import TriMesh, write_obj, write_ply

ArrayLike = Union[torch.Tensor, np.ndarray]
Obstacles = Sequence[tuple[ArrayLike, ArrayLike]]
FrameFormat = Literal["obj", "ply"]

_CLOTH_RGB = np.array([0.24, 0.47, 0.78])
_CLOTH_EDGE = (0.05, 0.1, 0.2, 0.25)
_OBSTACLE_FACE = (0.55, 0.55, 0.55, 0.25)
_OBSTACLE_EDGE = (0.3, 0.3, 0.3, 0.6)
_LIGHT = np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7])
_AMBIENT = 0.35
_DEFAULT_VIEW = (20.0, -60.0)
_ZOOM = 1.15  # Matplotlib leaves wide margins around 3-D axes
_PANEL_INCHES = (2.6, 3.0)
_VIDEO_INCHES = (6.4, 4.8)  # 640 × 480 px at 100 dpi: both multiples of 16, as H.264 wants
_DPI = 100


def write_frames(
    directory: str | os.PathLike,
    positions: ArrayLike,
    faces: ArrayLike,
    *,
    fmt: FrameFormat = "obj",
    mesh: TriMesh | None = None,
) -> list[Path]:
    """Writes one mesh file per saved frame: ``frame_0000.obj``, ``frame_0001.obj``, ...

    Args:
        directory: Output folder (created if missing; existing frames are overwritten).
        positions: Vertex positions [m], [T + 1, V, 3] (tensor or array).
        faces: Vertex indices of each triangle, int [F, 3].
        fmt: ``"obj"`` (ARCSim OBJ dialect) or ``"ply"`` (ASCII PLY, geometry only).
        mesh: The simulated mesh; with it, OBJ frames keep its material coordinates
            (``vt`` lines and ``f n/t`` faces). Its velocities are not written (they belong to
            the initial state only). Its faces must equal ``faces``.

    Returns:
        The written paths, in frame order.

    Raises:
        ValueError: For bad shapes, an unknown ``fmt``, or a ``mesh`` whose faces differ.
    """
    frames = _as_positions(positions)
    faces = _as_faces(faces, frames.shape[1])
    if fmt not in ("obj", "ply"):
        raise ValueError(f"write_frames: fmt must be 'obj' or 'ply', got {fmt!r}")
    if mesh is None:
        mesh = TriMesh(vertices=frames[0], faces=faces, name="frames")
    elif not np.array_equal(mesh.faces, faces):
        raise ValueError(f"write_frames: the faces of mesh {mesh.name!r} differ from `faces`")
    mesh = dataclasses.replace(mesh, velocities=None)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    digits = max(4, len(str(frames.shape[0] - 1)))
    paths = []
    for k, frame in enumerate(frames):
        path = directory / f"frame_{k:0{digits}d}.{fmt}"
        if fmt == "obj":
            write_obj(path, mesh, positions=frame)
        else:
            write_ply(path, frame, faces)
        paths.append(path)
    return paths


def render_strip(
    path_png: str | os.PathLike,
    positions: ArrayLike,
    faces: ArrayLike,
    *,
    count: int = 6,
    obstacles: Obstacles = (),
    title: str | None = None,
    times: Sequence[float] | None = None,
    view: tuple[float, float] = _DEFAULT_VIEW,
) -> Path:
    """Renders ``count`` evenly spaced frames side by side into a PNG.

    Each panel has a scale bar: a black bar along x with its length in metres.

    Args:
        path_png: The PNG file to write.
        positions: Vertex positions [m], [T + 1, V, 3].
        faces: Cloth triangles, int [F, 3].
        count: Number of panels (at most T + 1; first and last frame always included).
        obstacles: ``(vertices [Vo, 3] or [T + 1, Vo, 3] m, faces [Fo, 3])`` per obstacle,
            drawn translucent grey.
        title: Figure title.
        times: Time of each frame [s], T + 1 values; when given, each panel is stamped with
            its time.
        view: Camera ``(elevation, azimuth)`` [degrees].

    Returns:
        The path written.

    Raises:
        ValueError: For bad shapes, ``count < 1`` or a wrong number of ``times``.
    """
    scene = _RenderScene.build(positions, faces, obstacles, times)
    if count < 1:
        raise ValueError(f"render_strip: count must be >= 1, got {count}")
    shown = np.unique(np.linspace(0, scene.frame_count - 1, count).round().astype(int))
    width, height = _PANEL_INCHES
    figure = Figure(figsize=(width * len(shown), height), dpi=_DPI)
    FigureCanvasAgg(figure)
    for i, k in enumerate(shown):
        panel = _Panel(figure.add_subplot(1, len(shown), i + 1, projection="3d"), scene, view)
        panel.show(int(k))
    if title:
        figure.suptitle(title)
    figure.subplots_adjust(left=0.0, right=1.0, bottom=0.08, top=0.9 if title else 1.0, wspace=0.0)
    figure.savefig(path_png)
    return Path(path_png)


def render_video(
    path_mp4: str | os.PathLike,
    positions: ArrayLike,
    faces: ArrayLike,
    *,
    fps: float = 25,
    obstacles: Obstacles = (),
    times: Sequence[float] | None = None,
    view: tuple[float, float] = _DEFAULT_VIEW,
) -> Path:
    """Renders every saved frame into an H.264 MP4 (640 × 480 px), with a scale bar.

    One figure is drawn once and its collections are updated per frame. The ffmpeg binary is
    the one shipped with ``imageio-ffmpeg``. For real-time playback pass
    ``fps = 1 / (time between frames)``.

    Args:
        path_mp4: The video file to write.
        positions: Vertex positions [m], [T + 1, V, 3].
        faces: Cloth triangles, int [F, 3].
        fps: Frames per second of the video.
        obstacles: ``(vertices [Vo, 3] or [T + 1, Vo, 3] m, faces [Fo, 3])`` per obstacle.
        times: Time of each frame [s], T + 1 values; when given, frames are time-stamped.
        view: Camera ``(elevation, azimuth)`` [degrees].

    Returns:
        The path written.

    Raises:
        ValueError: For bad shapes, a non-positive ``fps`` or a wrong number of ``times``.
    """
    import imageio.v2 as imageio

    scene = _RenderScene.build(positions, faces, obstacles, times)
    if not fps > 0:
        raise ValueError(f"render_video: fps must be positive, got {fps}")
    figure = Figure(figsize=_VIDEO_INCHES, dpi=_DPI)
    canvas = FigureCanvasAgg(figure)
    panel = _Panel(figure.add_axes((0.0, 0.05, 1.0, 0.95), projection="3d"), scene, view)
    writer = imageio.get_writer(path_mp4, format="FFMPEG", mode="I", fps=fps, codec="libx264")
    with writer:
        for k in range(scene.frame_count):
            panel.show(k)
            canvas.draw()
            writer.append_data(np.asarray(canvas.buffer_rgba())[..., :3].copy())
    return Path(path_mp4)


@dataclasses.dataclass(frozen=True)
class _RenderScene:
    """What is drawn, as NumPy arrays, and the fixed view box.

    Attributes:
        cloth: Cloth positions [m], [T + 1, V, 3].
        cloth_faces: Cloth triangles, int64 [F, 3].
        obstacles: Per obstacle: positions per frame [m], [T + 1, Vo, 3], and faces [Fo, 3].
        box_min, box_max: Corners of the view box [m], [3] (cubic padding around everything).
        times: Time of each frame [s], [T + 1], or ``None``.
    """

    cloth: np.ndarray
    cloth_faces: np.ndarray
    obstacles: tuple[tuple[np.ndarray, np.ndarray], ...]
    box_min: np.ndarray
    box_max: np.ndarray
    times: np.ndarray | None

    @property
    def frame_count(self) -> int:
        return int(self.cloth.shape[0])

    @staticmethod
    def build(
        positions: ArrayLike, faces: ArrayLike, obstacles: Obstacles, times: Sequence[float] | None
    ) -> "_RenderScene":
        """Checks and converts the inputs and computes the view box over all frames."""
        cloth = _as_positions(positions)
        frame_count = cloth.shape[0]
        if times is not None:
            times = np.asarray(times, dtype=np.float64)
            if times.shape != (frame_count,):
                raise ValueError(f"times must hold one time per frame ({frame_count}), got shape {times.shape}")
        solids = []
        for i, (vertices, obstacle_faces) in enumerate(obstacles):
            frames = _as_obstacle_frames(vertices, frame_count, where=f"obstacles[{i}]")
            solids.append((frames, _as_faces(obstacle_faces, frames.shape[1])))
        points = np.concatenate([cloth.reshape(-1, 3)] + [f.reshape(-1, 3) for f, _ in solids])
        low, high = points.min(axis=0), points.max(axis=0)
        # Pad by a fraction of the largest extent so flat cloth still gets a visible box.
        pad = 0.05 * max(float((high - low).max()), 1e-3)
        return _RenderScene(
            cloth=cloth,
            cloth_faces=_as_faces(faces, cloth.shape[1]),
            obstacles=tuple(solids),
            box_min=low - pad,
            box_max=high + pad,
            times=times,
        )


class _Panel:
    """One 3-D axes showing the scene at a chosen frame (its collections are reused)."""

    def __init__(self, axes: Axes, scene: _RenderScene, view: tuple[float, float]):
        self.axes, self.scene = axes, scene
        axes.set_xlim(scene.box_min[0], scene.box_max[0])
        axes.set_ylim(scene.box_min[1], scene.box_max[1])
        axes.set_zlim(scene.box_min[2], scene.box_max[2])
        axes.set_box_aspect(scene.box_max - scene.box_min, zoom=_ZOOM)  # equal scaling
        axes.view_init(elev=view[0], azim=view[1])
        axes.set_axis_off()
        self.solids = [
            axes.add_collection3d(Poly3DCollection(
                frames[0][solid_faces], facecolors=_OBSTACLE_FACE, edgecolors=_OBSTACLE_EDGE,
                linewidths=0.5,
            ))
            for frames, solid_faces in scene.obstacles
        ]
        self.cloth = axes.add_collection3d(Poly3DCollection(
            scene.cloth[0][scene.cloth_faces], edgecolors=_CLOTH_EDGE, linewidths=0.2,
        ))
        self.stamp = axes.text2D(0.5, 0.0, "", transform=axes.transAxes, ha="center", va="top")
        self._draw_scale_bar()

    def _draw_scale_bar(self) -> None:
        """A bar along x at the near bottom edge of the view box, about a quarter of its width
        long (1, 2 or 5 × a power of ten metres), labelled with its length."""
        low, high = self.scene.box_min, self.scene.box_max
        length = _round_length(0.25 * float(high[0] - low[0]))
        start = np.array([low[0], low[1], low[2]])
        end = start + np.array([length, 0.0, 0.0])
        self.axes.plot(*np.stack([start, end]).T, color="black", linewidth=2.5, solid_capstyle="butt")
        below = 0.5 * (start + end) - np.array([0.0, 0.0, 0.04 * float(high[2] - low[2])])
        self.axes.text(*below, f"{length:g} m", ha="center", va="top", fontsize=8)

    def show(self, frame: int) -> None:
        """Moves every collection to ``frame`` and stamps its time (when the scene has times)."""
        for collection, (frames, solid_faces) in zip(self.solids, self.scene.obstacles):
            collection.set_verts(frames[frame][solid_faces])
        triangles = self.scene.cloth[frame][self.scene.cloth_faces]
        self.cloth.set_verts(triangles)
        self.cloth.set_facecolor(_shade(triangles))
        times = self.scene.times
        self.stamp.set_text("" if times is None else f"t = {times[frame]:.2f} s")


def _round_length(target: float) -> float:
    """The largest of 1, 2, 5 × 10^k not above ``target`` [m] (> 0)."""
    power = 10.0 ** math.floor(math.log10(target))
    return max(m * power for m in (1.0, 2.0, 5.0) if m * power <= target * (1 + 1e-9))


def _shade(triangles: np.ndarray) -> np.ndarray:
    """Two-sided Lambert shading of triangles [F, 3, 3] (m) → RGBA colours [F, 4]."""
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    intensity = _AMBIENT + (1.0 - _AMBIENT) * np.abs(normals @ _LIGHT)
    rgb = np.clip(intensity[:, None] * _CLOTH_RGB, 0.0, 1.0)
    return np.concatenate([rgb, np.ones((rgb.shape[0], 1))], axis=1)


def _as_numpy(values: ArrayLike) -> np.ndarray:
    """A tensor (detached, moved to the host) or array as a NumPy array."""
    if isinstance(values, torch.Tensor):
        return values.detach().cpu().numpy()
    return np.asarray(values)


def _as_positions(positions: ArrayLike) -> np.ndarray:
    """Frame positions as float64 [T + 1, V, 3], checked finite."""
    frames = _as_numpy(positions).astype(np.float64, copy=False)
    if frames.ndim != 3 or frames.shape[2] != 3 or frames.shape[0] < 1:
        raise ValueError(f"positions must have shape [T + 1, V, 3], got {tuple(frames.shape)}")
    if not np.all(np.isfinite(frames)):
        raise ValueError("positions contain non-finite values")
    return frames


def _as_faces(faces: ArrayLike, vertex_count: int) -> np.ndarray:
    """Triangles as int64 [F, 3], checked against ``vertex_count``."""
    triangles = _as_numpy(faces).astype(np.int64, copy=False)
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise ValueError(f"faces must have shape [F, 3], got {tuple(triangles.shape)}")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= vertex_count):
        raise ValueError(f"faces index outside the {vertex_count} vertices")
    return triangles


def _as_obstacle_frames(vertices: ArrayLike, frame_count: int, *, where: str) -> np.ndarray:
    """Obstacle positions [Vo, 3] (static) or [T + 1, Vo, 3] as float64 [T + 1, Vo, 3]."""
    array = _as_numpy(vertices).astype(np.float64, copy=False)
    if array.ndim == 2 and array.shape[1] == 3:
        return np.broadcast_to(array, (frame_count, *array.shape))
    if array.ndim == 3 and array.shape[0] == frame_count and array.shape[2] == 3:
        return array
    raise ValueError(
        f"{where}: vertices must have shape [Vo, 3] or [{frame_count}, Vo, 3], "
        f"got {tuple(array.shape)}"
    )
