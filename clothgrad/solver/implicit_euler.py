"""One linearised backward-Euler step (Baraff–Witkin; DESIGN §2.2).

``A Δv = b`` with ``A = M − h ∂f/∂v − h² ∂f/∂x`` and ``b = h (f + h ∂f/∂x v)``; then
``v⁺ = v + Δv`` and ``x⁺ = x + h v⁺``. Every quantity is a differentiable torch expression of
``x``, ``v``, the parameters, control forces and handle targets; the element kernels and the
linear solve carry their own exact adjoints.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
from clothgrad.solver.linear import LinearSolver, block_solve
from clothgrad.solver.patterns import GrowingPattern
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
        linear_solver: Factorizes the implicit matrix (keeps its symbolic analyses between
            steps; its ``last_report`` describes the step's solve).
        contact_pattern: The block pattern grown by contacts, kept between steps.
    """

    dt: float
    forces: torch.Tensor | None
    handle_targets: torch.Tensor
    handle_weights: torch.Tensor
    contacts: ContactPairs | None = None
    obstacle_positions: torch.Tensor | None = None
    obstacle_velocities: torch.Tensor | None = None
    contact_gradients: bool = True
    linear_solver: LinearSolver = field(default_factory=LinearSolver)
    contact_pattern: GrowingPattern | None = None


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

    stretch_f, stretch_j = stretching_forces(
        x, model.face_indices_i32, model.face_weight_u, model.face_weight_v, model.face_area,
        params.stretching, tabulated=scene.stretching_lookup == "tabulated",
    )
    bend_f, bend_j = bending_forces(
        x, model.hinge_indices, model.hinge_rest_length, model.hinge_rest_area, model.hinge_rest_angle,
        model.hinge_row, params.bending, signed_curvature=scene.bending_lookup == "unfolded",
    )
    wind_f, wind_j = wind_forces(
        x, v, model.face_indices_i32, model.face_area, params.wind_velocity, params.wind_density,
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
        if inputs.contact_pattern is None:
            inputs.contact_pattern = GrowingPattern(model.pattern)
        force, jx_v, matrix, pattern = _add_contacts(model, x, v, mass, inputs, force, jx_v, matrix, h)
    rhs = h * (force + h * jx_v)
    dv = block_solve(matrix, rhs, pattern, inputs.linear_solver)
    v_next = v + dv
    return x + h * v_next, v_next


def _add_contacts(model: Model, x, v, mass, inputs: StepInputs, force, jx_v, matrix, h: float):
    """Add the contacts' repulsion and friction to the force, ``∂f/∂x v`` and the matrix (whose
    pattern grows by the blocks between cloth vertices of cloth–cloth pairs).

    A crumpled 64 × 64 cloth has ~100k close pairs whose 1.8M blocks between cloth vertices fall
    onto ~92k distinct blocks: the pair blocks are summed into the pattern once per term
    (``index_add`` with the term's factor), and ``∂f/∂x v`` is read off the summed blocks.
    """
    contacts = inputs.contacts
    scene = model.scene
    positions = torch.cat([x, inputs.obstacle_positions])
    velocities = torch.cat([v, inputs.obstacle_velocities])
    inverse_mass = torch.cat([1.0 / mass, mass.new_zeros(model.obstacle_vertex_count)])
    if not inputs.contact_gradients:
        positions, velocities, inverse_mass = positions.detach(), velocities.detach(), inverse_mass.detach()
    repulsion = repulsion_forces(positions, contacts, scene.magic.repulsion_thickness)
    verts = contacts.vertices
    free = verts < model.vertex_count
    mu = torch.where(free.all(1), scene.friction, scene.obstacle_friction).to(x.dtype)
    friction_f, friction_jv = friction_forces(
        velocities, verts, repulsion.weights, repulsion.normal, repulsion.magnitude, mu, inverse_mass, h
    )
    cloth = free.nonzero(as_tuple=True)
    force = force.index_add(0, verts[cloth], (repulsion.force + friction_f)[cloth])
    # every slot (k, l) of every pair is summed; slots with an obstacle vertex (no block: the
    # obstacles are not unknowns) go to a block that is dropped
    both = free[:, :, None] & free[:, None, :]
    keys = verts[:, :, None] * model.vertex_count + verts[:, None, :]
    pattern, static_index, located = inputs.contact_pattern.locate(keys[both])
    dropped = pattern.block_count
    slot = torch.full(keys.shape, dropped, dtype=torch.int64, device=x.device).masked_scatter(both, located).reshape(-1)
    blocks = matrix.new_zeros(dropped + 1, 3, 3)
    contact_jx = blocks.index_add(0, slot, repulsion.jacobian.reshape(-1, 3, 3))[:dropped]
    contact_jv = blocks.index_add(0, slot, friction_jv.reshape(-1, 3, 3))[:dropped]
    jx_v = jx_v + block_matvec(contact_jx, pattern.cols.to(x.device), inputs.contact_pattern.row_scatter(x.device), v)
    grown = (-(h * h)) * contact_jx - h * contact_jv
    grown = grown.index_add(0, static_index, matrix)
    return force, jx_v, grown, pattern
