"""The physical baseline of the paper (§4.2): density from force over acceleration, an isotropic
stretching table from the largest vertical strain, bending = the prior.

Only what a camera and an anemometer give is used: the observed positions, the known wind and
gravity, the cloth's rest shape. The supports' reaction is not observed; it is zero at the start
(the handles sit at their targets), so the density comes from the first frame's balance along
the wind, where gravity does not act: ``d · A · a_w = F_w``, with ``a_w = 2 (c_1 − c_0 − v_0 Δ) /
Δ²`` the centre of mass's acceleration along the wind over the first frame (``Δ`` the frame
time, ``v_0`` the start velocity), ``F_w`` the wind force (ARCSim's model) on the start geometry
and velocities, ``A`` the material area. Where that is not positive (the cloth moved against
the wind), the estimate is not physical and the prior's density is kept.

Stretching: the cloth hangs under its weight ``M g``, carried across its width ``W``; the mean
tension over the height of a uniformly loaded hanging sheet is ``M g / (2 W)``. With the largest
(over the input frames) mean Green strain ``ε`` along the material axis that hangs vertically,
an isotropic table with zero Poisson coupling, ``[t, 0, t, t]`` in every row (as ARCSim's
isotropic ``paper`` material), has stress ``2 t ε`` (the lookup doubles the table): ``t = M g /
(4 W ε)``.
"""

from __future__ import annotations

import torch

from clothgrad import Params, Simulator
from clothgrad.experiments.material.observations import Observation
from clothgrad.forces.wind import wind_forces


def physical_estimate(sim: Simulator, observation: Observation, prior: Params, frames_input: int) -> dict[str, torch.Tensor]:
    """The baseline's material from frames 0 … ``frames_input`` (at least 1).

    Args:
        sim: A simulator of the scene (its rest shape, wind and gravity are used).
        observation: The observed trajectory.
        prior: The initial guess; its bending table is the estimate's.
        frames_input: Input frames after frame 0.

    Returns:
        ``{"density" [] kg/m², "stretching" [6, 4] N/m, "bending" [3, 5] N·m}``.
    """
    if frames_input < 1:
        raise ValueError(f"physical_estimate: needs at least 1 input frame, got {frames_input}")
    model, params = sim.model, sim.params
    frame_time = sim.dt * sim.scene.frame_steps
    x = observation.positions[: frames_input + 1].to(sim.dtype)
    vertex_area = model.vertex_area
    area = vertex_area.sum()
    centre = (vertex_area[:, None] * x[:2]).sum(dim=1) / area  # [2, 3]
    start_velocity = (vertex_area[:, None] * observation.start.v).sum(dim=0) / area
    acceleration = 2 * (centre[1] - centre[0] - start_velocity * frame_time) / frame_time**2
    force, _ = wind_forces(
        x[0], observation.start.v, model.face_indices_i32, model.face_area, params.wind_velocity,
        params.wind_density, params.wind_drag, with_jacobian=False,
    )
    direction = params.wind_velocity / params.wind_velocity.norm()
    density = (force.sum(dim=(0, 1)) @ direction) / (area * (acceleration @ direction))
    if not density > 0:
        density = prior.density

    strain = _largest_vertical_strain(sim, x)
    uv, _ = model.mesh.material_coordinates()
    vertical = _vertical_axis(sim, x[0])
    width = float(uv[:, 1 - vertical].max() - uv[:, 1 - vertical].min())
    weight = density * area * params.gravity.norm()
    table_value = weight / (4 * width * strain)
    stretching = table_value * torch.tensor([1.0, 0.0, 1.0, 1.0], dtype=sim.dtype).expand(6, 4)
    return {"density": density.detach(), "stretching": stretching.detach().clone(), "bending": prior.bending.detach().clone()}


def _vertical_axis(sim: Simulator, x: torch.Tensor) -> int:
    """0 (u) or 1 (v): the material axis whose image is closer to the gravity direction."""
    columns = _deformation_columns(sim, x)
    down = sim.params.gravity / sim.params.gravity.norm()
    alignment = [float((column @ down).abs().mean()) for column in columns]
    return int(alignment[1] > alignment[0])


def _largest_vertical_strain(sim: Simulator, frames: torch.Tensor) -> torch.Tensor:
    """max over frames of the mean Green strain ``½ (|F e_a|² − 1)`` along the vertical axis ``a``."""
    axis = _vertical_axis(sim, frames[0])
    strains = torch.stack([0.5 * (_deformation_columns(sim, x)[axis].square().sum(-1) - 1).mean() for x in frames])
    largest = strains.max()
    if not largest > 0:
        raise ValueError("physical_estimate: the observed cloth is never stretched vertically")
    return largest


def _deformation_columns(sim: Simulator, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The columns ``F e_u``, ``F e_v`` [F, 3] of each face's deformation gradient."""
    corners = x[sim.model.face_indices]  # [F, 3, 3]
    return (
        (sim.model.face_weight_u[..., None] * corners).sum(1),
        (sim.model.face_weight_v[..., None] * corners).sum(1),
    )
