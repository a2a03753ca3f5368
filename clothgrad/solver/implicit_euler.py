"""One linearised backward-Euler step (Baraff–Witkin; docs/method.md §2).

``A Δv = b`` with ``A = M − h ∂f/∂v − h² ∂f/∂x`` and ``b = h (f + h ∂f/∂x v)``; then
``v⁺ = v + Δv`` and ``x⁺ = x + h v⁺``. Every quantity is a differentiable torch expression of
``x``, ``v``, the parameters, control forces and handle targets; the element kernels and the
linear solve carry their own exact adjoints.
"""

from __future__ import annotations

import dataclasses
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
from clothgrad.solver.blocks import block_matvec, block_sums
from clothgrad.solver.linear import LinearSolver, block_solve
from clothgrad.solver.patterns import GrowingPattern, PatternCache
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
        linear_solver: Factorizes the implicit matrix (keeps its symbolic analyses between
            steps; its ``reports`` describe the step's factorizations).
        contact_pattern: The block pattern grown by contacts, kept between steps (``None``: one
            of the step's own, static pattern plus its contact blocks).
        stretching_grid: The tabulated stretching lookup of ``params.stretching``
            (``stretching_grid``, [30, 30, 30, 4] N/m) when the scene tabulates and the caller
            has it already; ``None``: tabulated in the step.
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
    linear_solver: LinearSolver = field(default_factory=LinearSolver)
    contact_pattern: GrowingPattern | None = None
    stretching_grid: torch.Tensor | None = None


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

    # the kernels add their matrix blocks into the pattern's blocks ([B, 3, 3] each)
    blocks = model.pattern.block_count
    stretch_f, stretch_j = stretching_forces(
        x, model.face_indices_i32, model.face_weight_u, model.face_weight_v, model.face_area,
        params.stretching, tabulated=scene.stretching_lookup == "tabulated", grid=inputs.stretching_grid,
        block_target=model.face_block_target, block_count=blocks,
    )
    bend_f, bend_j = bending_forces(
        x, model.hinge_indices, model.hinge_rest_length, model.hinge_rest_area, model.hinge_rest_angle,
        model.hinge_row, params.bending, signed_lookup=scene.bending_lookup == "signed", lookup_x=geometry_x,
        block_target=model.hinge_block_target, block_count=blocks,
    )
    wind_f, wind_j = wind_forces(
        geometry_x, v, model.face_indices_i32, model.face_area, params.wind_velocity, params.wind_density,
        params.wind_drag, with_jacobian=scene.wind_jacobian, block_target=model.face_block_target, block_count=blocks,
    )

    force = model.face_vertex_scatter((stretch_f + wind_f).reshape(-1, 3)) + model.hinge_vertex_scatter(bend_f.reshape(-1, 3))
    jx = stretch_j + bend_j
    jx_v = block_matvec(jx, cols, model.block_row_scatter, v)  # of the internal forces, handles below
    damp_f, jv = damping_forces(jx, jx_v, params.damping)
    force = force + damp_f
    if scene.wind_jacobian:
        jv = jv + wind_j

    mass = params.density * model.vertex_area
    force = force + gravity_forces(mass, params.gravity)
    if model.handle_count:
        stiffness = scene.magic.handle_stiffness * inputs.handle_weights
        handle_f, handle_c = handle_forces(x, model.handle_nodes, inputs.handle_targets, stiffness)
        force = force.index_add(0, model.handle_nodes, handle_f)
        eye = torch.eye(3, dtype=x.dtype, device=x.device)
        jx = jx.index_add(0, model.diagonal_blocks[model.handle_nodes], handle_c[:, None, None] * eye)
        jx_v = jx_v.index_add(0, model.handle_nodes, handle_c[:, None] * v[model.handle_nodes])
    if inputs.forces is not None:
        force = force + inputs.forces

    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    matrix = -h * jv - (h * h) * jx
    matrix = matrix.index_add(0, model.diagonal_blocks, mass[:, None, None] * eye)
    pattern = model.pattern
    if inputs.contacts is not None and inputs.contacts.count:
        contact = _ContactTerms(model, x, v, mass, inputs)
        force, jx_v, matrix, pattern = contact.add_repulsion(force, jx_v, matrix, h)
        if contact.has_friction:
            if scene.friction_bound == "step":
                # Coulomb bounds the friction impulse by μ × the normal impulse the step applies,
                # not by the repulsion force at its start: at a fast touchdown the latter is far
                # larger (the implicit solve lets the cloth come to rest in the layer instead).
                # The normal forces are read off the step without friction (friction is
                # tangential: on a flat contact it leaves them unchanged).
                v_frictionless = v + block_solve(matrix, h * (force + h * jx_v), pattern, inputs.linear_solver)
                normal_force = contact.step_normal_force(v_frictionless, h)
            else:
                normal_force = contact.repulsion.magnitude
            force, matrix = contact.add_friction(force, matrix, normal_force, h)
    rhs = h * (force + h * jx_v)
    dv = block_solve(matrix, rhs, pattern, inputs.linear_solver)
    v_next = v + dv
    return x + h * v_next, v_next


class _ContactTerms:
    """The contacts' repulsion and friction in the implicit system (the matrix pattern grows by
    the blocks between cloth vertices of cloth–cloth pairs).

    A crumpled 64 × 64 cloth has ~100k close pairs whose 1.8M blocks between cloth vertices fall
    onto ~92k distinct blocks: the pairs' blocks, [P, 4, 4, 3, 3], are summed into the pattern by
    one ``index_add`` per term over all their slots (those with an obstacle vertex, which has no
    block, into a block that is dropped), not copied out slot by slot first.
    """

    def __init__(self, model: Model, x: torch.Tensor, v: torch.Tensor, mass: torch.Tensor, inputs: StepInputs):
        scene = model.scene
        contacts = inputs.contacts
        self.model, self.detached = model, not inputs.contact_gradients
        positions = torch.cat([x, inputs.obstacle_positions])
        velocities = torch.cat([v, inputs.obstacle_velocities])
        # ∂f/∂x v runs over obstacle vertices too (they move during the step); only the
        # repulsion's own value and blocks are detached by the original's cut
        self.all_velocities = velocities
        inverse_mass = torch.cat([1.0 / mass, mass.new_zeros(model.obstacle_vertex_count)])
        if self.detached:
            positions, velocities, inverse_mass = positions.detach(), velocities.detach(), inverse_mass.detach()
            if contacts.weights is not None:
                contacts = dataclasses.replace(contacts, weights=contacts.weights.detach(), normal=contacts.normal.detach())
        self.velocities, self.inverse_mass = velocities, inverse_mass
        self.repulsion = repulsion_forces(positions, contacts, scene.magic.repulsion_thickness)
        self.vertices = contacts.vertices
        self.free = self.vertices < model.vertex_count
        self.mu = torch.where(self.free.all(1), scene.friction, scene.obstacle_friction).to(x.dtype)
        self.has_friction = bool((self.mu > 0).any())
        patterns = inputs.contact_pattern
        if patterns is None:
            patterns = GrowingPattern(PatternCache(model.pattern))
        self.pattern, self.static_index, slots = patterns.locate(self.vertices, self.free)
        self.slots = slots.reshape(-1)

    def _summed(self, blocks: torch.Tensor, factor: float) -> torch.Tensor:
        """``factor ×`` the pairs' blocks [P, 4, 4, 3, 3] summed onto the pattern, [B, 3, 3]."""
        count = self.pattern.block_count
        return block_sums(blocks.reshape(-1, 3, 3), self.slots, count + 1, factor)[:count]

    def add_repulsion(self, force, jx_v, matrix, h: float):
        """Force [V, 3], ``∂f/∂x v`` [V, 3] and matrix with the repulsion; the grown pattern."""
        free, verts = self.free, self.vertices
        cloth = free.nonzero(as_tuple=True)
        force = force.index_add(0, verts[cloth], self.repulsion.force[cloth])
        coupling = torch.einsum("pklij,plj->pki", self.repulsion.jacobian, self.all_velocities[verts])
        jx_v = jx_v.index_add(0, verts[cloth], coupling[cloth])
        grown = self._summed(self.repulsion.jacobian, -(h * h)).index_add(0, self.static_index, matrix)
        return force, jx_v, grown, self.pattern

    def step_normal_force(self, v_next: torch.Tensor, h: float) -> torch.Tensor:
        """The repulsion force each pair exerts over a step ending at velocities ``v_next``
        ([V, 3] m/s), as the linearised system applies it: ``f_n − (∂f_n/∂d)·h n·Σ_k w_k v⁺_k``
        (obstacle vertices at their scripted velocities), clamped at 0 [N], [P]."""
        rep = self.repulsion
        velocities = torch.cat([v_next, self.all_velocities[self.model.vertex_count:]])
        approach = torch.einsum("pk,pki,pi->p", rep.weights, velocities[self.vertices], rep.normal)
        force = (rep.magnitude - rep.normal_stiffness * h * approach).clamp(min=0.0)
        return force.detach() if self.detached else force

    def add_friction(self, force, matrix, normal_force: torch.Tensor, h: float):
        """Force and matrix with friction bounded by ``μ × normal_force`` [N], [P] (after
        ``add_repulsion``)."""
        rep = self.repulsion
        friction_f, friction_jv = friction_forces(
            self.velocities, self.vertices, rep.weights, rep.normal, normal_force, self.mu, self.inverse_mass, h
        )
        force = force.index_add(0, self.vertices[self.free], friction_f[self.free])
        return force, matrix + self._summed(friction_jv, -h)
