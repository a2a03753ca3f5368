"""One linearised backward-Euler step (Baraff–Witkin; DESIGN §2.2).

``A Δv = b`` with ``A = M − h ∂f/∂v − h² ∂f/∂x`` and ``b = h (f + h ∂f/∂x v)``; then
``v⁺ = v + Δv`` and ``x⁺ = x + h v⁺``. Every quantity is a differentiable torch expression of
``x``, ``v``, the parameters, control forces and handle targets; the element kernels and the
linear solve carry their own exact adjoints.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from clothgrad.forces.bending import bending_forces
from clothgrad.forces.damping import damping_forces
from clothgrad.forces.friction import friction_forces
from clothgrad.forces.gravity import gravity_forces
from clothgrad.forces.handles import handle_forces
from clothgrad.forces.repulsion import ContactPairs, repulsion_forces
from clothgrad.forces.stretching import stretching_forces
from clothgrad.forces.wind import wind_forces
from clothgrad.model import Model
from clothgrad.solver.blocks import block_matvec
from clothgrad.solver.linear import block_solve
from clothgrad.state import Params


@dataclass
class StepInputs:
    """Per-step inputs besides the state and parameters.

    Attributes:
        dt: Time step h [s].
        forces: External control forces [N], [V, 3], or ``None``.
        handle_targets: Handle targets [m], [N, 3].
        handle_weights: Handle schedule weights in [0, 1], [N].
        contacts: Close pairs for repulsion (found at the start of the step), or ``None``.
        obstacle_positions: Obstacle vertex positions at the start of the step [m], [Vo, 3].
        obstacle_velocities: Obstacle vertex velocities during the step [m/s], [Vo, 3].
        contact_gradients: Differentiate repulsion and friction (``False``: their forces and
            blocks are constants of the backward pass, the original code's cut).
        geometry_x: Positions [m], [V, 3], whose face normals the wind and whose dihedral
            angles the bending lookup read when the scene caches world-space geometry (the
            ``diffsim`` dialect; ``State.geometry_x``); ``None``: the current positions.
    """

    dt: float
    forces: torch.Tensor | None
    handle_targets: torch.Tensor
    handle_weights: torch.Tensor
    contacts: ContactPairs | None = None
    obstacle_positions: torch.Tensor | None = None
    obstacle_velocities: torch.Tensor | None = None
    contact_gradients: bool = True
    geometry_x: torch.Tensor | None = None


def implicit_euler_step(
    model: Model, x: torch.Tensor, v: torch.Tensor, params: Params, inputs: StepInputs
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advance positions [m] and velocities [m/s] ([V, 3] each) by one step.

    Returns:
        ``(x⁺, v⁺)``, each [V, 3].
    """
    h = inputs.dt
    scene = model.scene
    cols = model.block_cols
    geometry_x = x if inputs.geometry_x is None else inputs.geometry_x

    stretch_f, stretch_j = stretching_forces(
        x, model.face_indices_i32, model.face_weight_u, model.face_weight_v, model.face_area,
        params.stretching, tabulated=scene.stretching_lookup == "tabulated",
    )
    bend_f, bend_j = bending_forces(
        x, model.hinge_indices, model.hinge_rest_length, model.hinge_rest_area, model.hinge_rest_angle,
        model.hinge_row, params.bending, signed_lookup=scene.bending_lookup == "signed", lookup_x=geometry_x,
    )
    wind_f, wind_j = wind_forces(
        geometry_x, v, model.face_indices_i32, model.face_area, params.wind_velocity, params.wind_density,
        params.wind_drag, with_jacobian=scene.wind_jacobian,
    )

    force = model.element_vertex_scatter(torch.cat([(stretch_f + wind_f).reshape(-1, 3), bend_f.reshape(-1, 3)]))
    jx = model.element_block_scatter(torch.cat([stretch_j.reshape(-1, 3, 3), bend_j.reshape(-1, 3, 3)]))
    damp_f, jv = damping_forces(jx, cols, model.block_row_scatter, v, params.damping)
    force = force + damp_f
    if scene.wind_jacobian:
        jv = jv + model.face_block_scatter(wind_j.reshape(-1, 3, 3))

    mass = params.density * model.vertex_area
    force = force + gravity_forces(mass, params.gravity)
    if model.handle_count:
        stiffness = scene.magic.handle_stiffness * inputs.handle_weights
        handle_f, handle_c = handle_forces(x, model.handle_nodes, inputs.handle_targets, stiffness)
        force = force.index_add(0, model.handle_nodes, handle_f)
        eye = torch.eye(3, dtype=x.dtype, device=x.device)
        jx = jx.index_add(0, model.diagonal_blocks[model.handle_nodes], handle_c[:, None, None] * eye)
    if inputs.forces is not None:
        force = force + inputs.forces

    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    matrix = -h * jv - (h * h) * jx
    matrix = matrix.index_add(0, model.diagonal_blocks, mass[:, None, None] * eye)
    jx_v = block_matvec(jx, cols, model.block_row_scatter, v)
    pattern = model.pattern
    if inputs.contacts is not None and inputs.contacts.count:
        force, jx_v, matrix, pattern = _add_contacts(model, x, v, mass, inputs, force, jx_v, matrix, h)
    rhs = h * (force + h * jx_v)
    dv = block_solve(matrix, rhs, pattern)
    v_next = v + dv
    return x + h * v_next, v_next


def _add_contacts(model: Model, x, v, mass, inputs: StepInputs, force, jx_v, matrix, h: float):
    """Add the contacts' repulsion and friction to the force, ``∂f/∂x v`` and the matrix (whose
    pattern grows by the blocks between cloth vertices of cloth–cloth pairs)."""
    contacts = inputs.contacts
    scene = model.scene
    positions = torch.cat([x, inputs.obstacle_positions])
    velocities = torch.cat([v, inputs.obstacle_velocities])
    inverse_mass = torch.cat([1.0 / mass, mass.new_zeros(model.obstacle_vertex_count)])
    if not inputs.contact_gradients:
        positions, velocities, inverse_mass = positions.detach(), velocities.detach(), inverse_mass.detach()
        if contacts.weights is not None:
            contacts = dataclasses.replace(contacts, weights=contacts.weights.detach(), normal=contacts.normal.detach())
    repulsion = repulsion_forces(positions, contacts, scene.magic.repulsion_thickness)
    verts = contacts.vertices
    free = verts < model.vertex_count
    mu = torch.where(free.all(1), scene.friction, scene.obstacle_friction).to(x.dtype)
    friction_f, friction_jv = friction_forces(
        velocities, verts, repulsion.weights, repulsion.normal, repulsion.magnitude, mu, inverse_mass, h
    )
    force = force.index_add(0, verts[free], (repulsion.force + friction_f)[free])
    both = free[:, :, None] & free[:, None, :]
    rows = verts[:, :, None].expand(-1, 4, 4)[both]
    cols = verts[:, None, :].expand(-1, 4, 4)[both]
    jx_blocks = repulsion.jacobian[both]
    jx_v = jx_v.index_add(0, rows, torch.bmm(jx_blocks, v[cols].unsqueeze(-1)).squeeze(-1))
    pattern, static_index, extra_index = model.extended_pattern(rows, cols)
    grown = matrix.new_zeros(pattern.block_count, 3, 3).index_add(0, static_index, matrix)
    grown = grown.index_add(0, extra_index, -(h * h) * jx_blocks - h * friction_jv[both])
    return force, jx_v, grown, pattern
