"""Tests of the rollout writers and renderers (clothgrad.viz.frames)."""

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from clothgrad.mesh import grid_mesh, read_obj, read_ply
from clothgrad.viz import render_strip, render_video, write_frames


def wavy_rollout(frames: int = 4, cells: int = 3) -> tuple[torch.Tensor, np.ndarray]:
    """A grid sheet rippling over ``frames`` frames: positions [frames, V, 3], faces [F, 3]."""
    mesh = grid_mesh(cells, cells)
    x = torch.tensor(mesh.vertices)
    t = torch.arange(frames, dtype=torch.float64)[:, None]
    z = 0.2 * torch.sin(3.0 * x[:, 0] + t) * x[:, 1]
    return torch.stack([x[:, 0].expand_as(z), x[:, 1].expand_as(z), z], dim=-1), mesh.faces


def pyramid_obstacle() -> tuple[np.ndarray, np.ndarray]:
    """A small open pyramid under the sheet: vertices [5, 3] m, faces [4, 3]."""
    vertices = np.array([[0, 0, 0.3], [1, 0, 0.3], [1, 1, 0.3], [0, 1, 0.3], [0.5, 0.5, -0.4]])
    return vertices, np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])


def test_obj_frames_round_trip_with_material_coordinates(tmp_path: Path):
    """OBJ frames read back with the written positions, the mesh's faces and its uv."""
    positions, _ = wavy_rollout()
    mesh = grid_mesh(3, 3)
    mesh.velocities = np.ones_like(mesh.vertices)
    paths = write_frames(tmp_path / "frames", positions, mesh.faces, mesh=mesh)
    assert [p.name for p in paths] == [f"frame_{k:04d}.obj" for k in range(4)]
    for path, expected in zip(paths, positions.numpy()):
        frame = read_obj(path)
        np.testing.assert_array_equal(frame.vertices, expected)
        np.testing.assert_array_equal(frame.faces, mesh.faces)
        np.testing.assert_array_equal(frame.uv, mesh.uv)
        assert frame.velocities is None


def test_ply_frames_round_trip(tmp_path: Path):
    """PLY frames read back with the written positions and faces."""
    positions, faces = wavy_rollout(frames=2)
    paths = write_frames(tmp_path, positions.numpy(), faces, fmt="ply")
    for path, expected in zip(paths, positions.numpy()):
        frame = read_ply(path)
        np.testing.assert_array_equal(frame.vertices, expected)
        np.testing.assert_array_equal(frame.faces, faces)


def test_write_frames_rejects_foreign_mesh_and_bad_shapes(tmp_path: Path):
    """A mesh with other faces, an unknown format or [V, 3] positions raise ValueError."""
    positions, faces = wavy_rollout()
    with pytest.raises(ValueError, match="differ"):
        write_frames(tmp_path, positions, faces, mesh=grid_mesh(3, 3, diagonal="left"))
    with pytest.raises(ValueError, match="fmt"):
        write_frames(tmp_path, positions, faces, fmt="stl")
    with pytest.raises(ValueError, match=r"\[T \+ 1, V, 3\]"):
        write_frames(tmp_path, positions[0], faces)


def test_strip_png_has_one_panel_per_frame_and_is_not_blank(tmp_path: Path):
    """The strip is 260 px per panel × 300 px and has both light and dark pixels."""
    positions, faces = wavy_rollout(frames=5)
    path = render_strip(
        tmp_path / "strip.png", positions, faces, count=3, obstacles=[pyramid_obstacle()],
        title="wavy", times=[0.0, 0.02, 0.04, 0.06, 0.08],
    )
    image = imageio.imread(path)
    assert image.shape[:2] == (300, 3 * 260)
    gray = image[..., :3].astype(float).mean(axis=-1)
    assert gray.std() > 10.0
    assert (gray < 128).mean() > 0.01


def test_strip_accepts_moving_obstacles_and_checks_their_shape(tmp_path: Path):
    """Per-frame obstacle vertices [T + 1, Vo, 3] render; a wrong frame count raises."""
    positions, faces = wavy_rollout(frames=3)
    vertices, obstacle_faces = pyramid_obstacle()
    moving = vertices + np.array([0.0, 0.0, 0.1])[None, None] * np.arange(3)[:, None, None]
    path = render_strip(tmp_path / "a.png", positions, faces, obstacles=[(moving, obstacle_faces)])
    assert path.is_file()
    with pytest.raises(ValueError, match=r"obstacles\[0\]"):
        render_strip(tmp_path / "b.png", positions, faces, obstacles=[(moving[:2], obstacle_faces)])


def test_video_has_one_frame_per_position(tmp_path: Path):
    """A 3-frame rollout gives an MP4 that reads back as three 640 × 480 RGB frames."""
    positions, faces = wavy_rollout(frames=3)
    path = render_video(
        tmp_path / "v.mp4", positions, faces, obstacles=[pyramid_obstacle()], times=[0.0, 0.02, 0.04]
    )
    with imageio.get_reader(path) as reader:
        frames = [frame for frame in reader]  # not list(reader): its len() is inf
    assert len(frames) == 3
    assert frames[0].shape == (480, 640, 3)
    assert frames[0].std() > 10.0


def test_strip_panels_have_a_scale_bar(tmp_path: Path):
    """Without a title or time stamps the only black in a strip is each panel's scale bar
    and its label, so every panel has black pixels; a wrong number of times is rejected."""
    positions, faces = wavy_rollout(frames=3)
    image = imageio.imread(render_strip(tmp_path / "s.png", positions, faces, count=3))
    black = (image[..., :3] < 40).all(axis=-1)
    for panel in np.split(black, 3, axis=1):
        assert panel.sum() > 20
    with pytest.raises(ValueError, match="one time per frame"):
        render_strip(tmp_path / "t.png", positions, faces, times=[0.0, 0.1])
