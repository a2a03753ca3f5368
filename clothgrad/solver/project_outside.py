"""DiffSim's ``project_outside``: vertices too close to a contact are moved out before ``x += h v``.

After the implicit solve, the original code (ARCSim's ``IneqCon::project``) looks at each
proximity constraint at the start positions: where the separation ``d = n·Σ_k w_k x_k`` is below
the projection thickness ``δ_p``, it proposes to move each free vertex ``k`` of the pair by
``Δx_k = −(w_k / m_k) / (Σ_free w_j² / m_j) (d − δ_p) n`` (the mass-weighted least change that
closes the gap). A vertex proposed several moves takes their average weighted by each move's
squared length. The displacement is a constant of the backward pass (the original detaches it).
"""

from __future__ import annotations

import torch

from clothgrad.forces.repulsion import ContactPairs, contact_geometry


def project_outside(
    positions: torch.Tensor, contacts: ContactPairs, inverse_mass: torch.Tensor, projection_thickness: float,
    vertex_count: int,
) -> torch.Tensor:
    """The displacement of the cloth vertices [m], [V, 3] (detached).

    Args:
        positions: Start positions of all (cloth then obstacle) vertices [m], [N, 3].
        contacts: The step's proximity pairs.
        inverse_mass: Inverse masses of all vertices [1/kg], [N] (0 for obstacle vertices).
        projection_thickness: δ_p [m].
        vertex_count: Number of cloth vertices V.
    """
    with torch.no_grad():
        weights, normal, distance = contact_geometry(positions.detach(), contacts)
        inverse_mass = inverse_mass.detach()
        verts = contacts.vertices
        free = verts < vertex_count
        gap = distance - projection_thickness
        active = gap < 0
        share = torch.where(free, weights * inverse_mass[verts], 0.0)  # w_k / m_k
        effective = (share * weights).sum(1)  # Σ_free w_k² / m_k
        scale = torch.where(active & (effective > 0), -gap / torch.where(effective > 0, effective, 1.0), 0.0)
        move = (share * scale[:, None])[:, :, None] * normal[:, None, :]  # [P, 4, 3]
        move_sq = (move * move).sum(2)
        keep = free & (move_sq > 0)
        target = verts[keep]
        total = positions.new_zeros(vertex_count, 3).index_add_(0, target, move_sq[keep][:, None] * move[keep])
        weight = positions.new_zeros(vertex_count).index_add_(0, target, move_sq[keep])
        return torch.where(weight[:, None] > 0, total / torch.where(weight > 0, weight, 1.0)[:, None], 0.0)
