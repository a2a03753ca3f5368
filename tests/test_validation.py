"""Bad input to the torch-facing API raises a clear error before any kernel runs (DESIGN §5)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import clothgrad as cg
from clothgrad.mesh import TriMesh, grid_mesh
from clothgrad.scene.spec import ClothSpec, ObstacleSpec, Scene

from conftest import gray_interlock, hanging_sheet

F64 = torch.float64


@pytest.fixture(scope="module")
def sim() -> cg.Simulator:
    return cg.Simulator(hanging_sheet(2))


def scene_with_mesh(mesh: TriMesh, **kwargs) -> Scene:
    return Scene(dt=kwargs.pop("dt", 0.01), cloths=(ClothSpec(mesh=mesh, material=gray_interlock()),), **kwargs)


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        (lambda s: dataclasses.replace(s, x=s.x[:-1]), ValueError, r"state.x must have shape"),
        (lambda s: dataclasses.replace(s, v=s.v.float()), TypeError, r"state.v must have dtype"),
        (lambda s: dataclasses.replace(s, x=torch.full_like(s.x, float("nan"))), ValueError, r"state.x contains NaN"),
        (lambda s: dataclasses.replace(s, v=s.v.to("meta")), ValueError, r"state.v must be on device"),
        (lambda s: dataclasses.replace(s, x=s.x.numpy()), TypeError, r"state.x must be a torch.Tensor"),
    ],
)
def test_bad_state(sim, change, error, message):
    """Wrong shape, dtype, device, type or NaN in the state is named in the error."""
    with pytest.raises(error, match=message):
        sim.step(change(sim.initial_state()))


@pytest.mark.parametrize(
    ("field", "value", "error", "message"),
    [
        ("density", torch.tensor(0.0, dtype=F64), ValueError, r"density must be positive"),
        ("density", torch.tensor(-0.1, dtype=F64), ValueError, r"density must be positive"),
        ("density", torch.tensor([0.1], dtype=F64), ValueError, r"params.density must have shape \[\]"),
        ("stretching", torch.full((6, 4), float("inf"), dtype=F64), ValueError, r"stretching contains NaN or inf"),
        ("stretching", -torch.ones(6, 4, dtype=F64), ValueError, r"k0 and k2"),
        ("bending", -torch.ones(3, 5, dtype=F64), ValueError, r"bending stiffness entries must be >= 0"),
        ("bending", torch.ones(5, 3, dtype=F64), ValueError, r"params.bending must have shape \[3, 5\]"),
        ("gravity", torch.zeros(3, dtype=torch.float32), TypeError, r"params.gravity must have dtype"),
        ("damping", torch.tensor(-1.0, dtype=F64), ValueError, r"damping must be >= 0"),
    ],
)
def test_bad_params(sim, field, value, error, message):
    """Non-positive density, negative stiffness, NaN/inf, wrong shapes and dtypes are rejected."""
    params = dataclasses.replace(sim.default_params(), **{field: value})
    with pytest.raises(error, match=message):
        sim.step(sim.initial_state(), params=params)


def test_bad_forces_and_targets(sim):
    """Control forces and handle targets must have the documented shapes."""
    state = sim.initial_state()
    with pytest.raises(ValueError, match=r"forces must have shape \[9, 3\]"):
        sim.step(state, forces=torch.zeros(8, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"forces must have shape \[4, 9, 3\]"):
        sim.rollout(4, forces=torch.zeros(3, 9, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"handle_targets must have shape \[2, 3\]"):
        sim.step(state, handle_targets=torch.zeros(3, 3, dtype=F64))
    with pytest.raises(ValueError, match="num_steps"):
        sim.rollout(-1)
    with pytest.raises(ValueError, match="checkpoint_every"):
        sim.rollout(3, checkpoint_every=0)


def test_bad_obstacle_positions():
    """Obstacle positions must be [2, Vo, 3] for a step, [T + 1, Vo, 3] for a rollout, finite."""
    plane = TriMesh(vertices=np.array([[-1.0, -1, -0.1], [1, -1, -0.1], [1, 1, -0.1], [-1, 1, -0.1]]),
                    faces=np.array([[0, 1, 2], [0, 2, 3]]), name="plane")
    sim = cg.Simulator(scene_with_mesh(grid_mesh(2, 2, width=0.2, height=0.2), obstacles=(ObstacleSpec(mesh=plane),)))
    state = sim.initial_state()
    with pytest.raises(ValueError, match=r"obstacle_vertices must have shape \[2, 4, 3\]"):
        sim.step(state, obstacle_vertices=torch.zeros(1, 4, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"obstacle_vertices must have shape \[4, 4, 3\]"):
        sim.rollout(3, obstacle_vertices=sim.obstacle_trajectory(2))
    trajectory = sim.obstacle_trajectory(3)
    trajectory[1, 0, 2] = float("nan")
    with pytest.raises(ValueError, match="obstacle_vertices contains NaN"):
        sim.rollout(3, obstacle_vertices=trajectory)
    with pytest.raises(TypeError, match="obstacle_vertices must be a torch.Tensor"):
        sim.rollout(3, obstacle_vertices=sim.obstacle_trajectory(3).numpy())
    with pytest.raises(ValueError, match="num_steps"):
        sim.obstacle_trajectory(-1)


def test_bad_simulator_options():
    """Unsupported dtype, non-positive dt and unknown backward modes are rejected."""
    scene = hanging_sheet(2)
    with pytest.raises(TypeError, match="dtype"):
        cg.Simulator(scene, dtype=torch.float16)
    with pytest.raises(ValueError, match="time step must be positive"):
        cg.Simulator(dataclasses.replace(scene, dt=0.0))
    with pytest.raises(ValueError, match="time step must be positive"):
        cg.Simulator(dataclasses.replace(scene, dt=-0.01))
    with pytest.raises(ValueError, match="collision_backward"):
        cg.Simulator(scene, collision_backward="adjoint")
    with pytest.raises(ValueError, match="contact_gradients"):
        cg.Simulator(scene, contact_gradients="none")
    with pytest.raises(TypeError, match="Scene"):
        cg.Simulator("wind")


def test_degenerate_and_non_manifold_meshes():
    """A face with a repeated vertex, a zero-area face and an edge with three faces are named."""
    mesh = grid_mesh(1, 1)
    repeated = dataclasses.replace(mesh, faces=np.array([[0, 1, 1], [0, 3, 2]]), face_uv=np.array([[0, 1, 1], [0, 3, 2]]))
    with pytest.raises(ValueError, match="face"):
        cg.Simulator(scene_with_mesh(repeated))
    flat = grid_mesh(1, 1)
    flat.uv = flat.uv * np.array([1.0, 0.0])
    with pytest.raises(ValueError, match="area"):
        cg.Simulator(scene_with_mesh(flat))
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], dtype=float)
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    fan = TriMesh(vertices=vertices, faces=faces, name="three-faces-on-one-edge")
    with pytest.raises(ValueError, match="three-faces-on-one-edge"):
        cg.Simulator(scene_with_mesh(fan))


def test_unknown_material_and_scene():
    """Unknown built-in names list the choices."""
    with pytest.raises(ValueError, match="gray-interlock"):
        cg.load_scene("wind", material="silk")
    with pytest.raises(ValueError, match="wind"):
        cg.load_scene("no-such-scene")


def _collapsed_states(sim: cg.Simulator) -> dict[str, cg.State]:
    """Degenerate states of the wind cloth: every vertex at one point, all on one line, one face
    with two coincident corners, and two far-apart vertices moved onto each other."""
    start = sim.initial_state()
    x = start.x
    line = torch.linspace(0.0, 1.0, x.shape[0], dtype=F64)[:, None] * torch.tensor([1.0, 0.5, -0.2], dtype=F64)
    corner = x.clone()
    a, b = sim.faces[0, :2].tolist()
    corner[b] = corner[a]
    apart = x.clone()
    apart[-1] = apart[0]
    states = {"point": torch.zeros_like(x) + torch.tensor([0.1, 0.2, 0.3], dtype=F64), "line": line,
              "face": corner, "vertices": apart}
    return {name: cg.State(x=value, v=start.v) for name, value in states.items()}


@pytest.mark.parametrize(
    ("case", "message"),
    [("point", r"collapsed: all vertices lie at one point"), ("line", r"collapsed: all vertices lie on one line"),
     ("face", r"2 degenerate faces \(zero area"), ("vertices", r"1 pairs of coincident vertices")],
)
def test_degenerate_state_is_rejected_before_any_step(monkeypatch, case, message):
    """A degenerate state passed to rollout or step raises ValueError before a step runs (the
    collapsed wind state used to run for over 17 minutes inside the zone QPs)."""
    sim = cg.Simulator(cg.load_scene("wind"))
    state = _collapsed_states(sim)[case]

    def no_step(*args, **kwargs):
        raise AssertionError("a step ran on a degenerate state")

    monkeypatch.setattr(sim, "_step", no_step)
    with pytest.raises(ValueError, match=r"state\.x .*" + message):
        sim.rollout(2, state=state)
    with pytest.raises(ValueError, match=message):
        sim.step(state)


def test_degenerate_scene_is_rejected_and_crumpled_cloth_is_not():
    """A scene whose cloth has coincident vertices (two sheets in the same place) is rejected
    when collisions are simulated and accepted without them; the crumpled 64 × 64 pyramid
    cloth (triangles at 3e-7 of their rest area) and a sliver at 1e-8 pass the check."""
    sheet = grid_mesh(2, 2, width=0.2, height=0.2)
    uv, face_uv = sheet.material_coordinates()
    double = TriMesh(
        vertices=np.concatenate([sheet.vertices, sheet.vertices]), faces=np.concatenate([sheet.faces, sheet.faces + 9]),
        uv=np.concatenate([uv, uv]), face_uv=np.concatenate([face_uv, face_uv + uv.shape[0]]), name="two-sheets",
    )
    with pytest.raises(ValueError, match=r"scene two-sheets: the initial positions has 9 pairs of coincident"):
        cg.Simulator(scene_with_mesh(double, name="two-sheets"))
    cg.Simulator(scene_with_mesh(double, disable=frozenset({"collision"})))

    from clothgrad.validation import check_geometry

    crumpled = cg.load_scene("pyramid", resolution=64).cloths[0].mesh
    uv, face_uv = crumpled.material_coordinates()
    d = uv[face_uv[:, 1:]] - uv[face_uv[:, :1]]
    rest = torch.as_tensor(0.5 * np.abs(d[:, 0, 0] * d[:, 1, 1] - d[:, 0, 1] * d[:, 1, 0]))
    faces = torch.as_tensor(crumpled.faces)
    check_geometry("pyramid64", torch.as_tensor(crumpled.vertices), faces, rest, coincident_vertices=True)
    sliver = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.5, 1e-8, 0]], dtype=F64)
    check_geometry("sliver", sliver, torch.tensor([[0, 1, 2]]), torch.tensor([0.5], dtype=F64), coincident_vertices=True)


def test_state_step_must_be_a_non_negative_int():
    """``State(step=-1)`` and a non-integer step are rejected where the state is made."""
    x = torch.zeros(3, 3, dtype=F64)
    with pytest.raises(ValueError, match=r"State.step must be >= 0.*-1"):
        cg.State(x=x, v=x, step=-1)
    for bad in (1.0, True, "2"):
        with pytest.raises(TypeError, match="State.step must be an int"):
            cg.State(x=x, v=x, step=bad)
    assert cg.State(x=x, v=x, step=np.int64(3)).step == 3


def test_unusable_device_is_named():
    """A device other than the CPU or CUDA, and CUDA where torch or Warp has none, raise a
    ValueError saying so (not torch's "Torch not compiled with CUDA enabled" from deep inside)."""
    scene = hanging_sheet(2)
    with pytest.raises(ValueError, match="device must be 'cpu' or a CUDA device"):
        cg.Simulator(scene, device="mps")
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ValueError, match="device 'cuda': torch sees no CUDA device"):
        cg.Simulator(scene, device="cuda")
