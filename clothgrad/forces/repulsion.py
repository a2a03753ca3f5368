"""Repulsion between close primitives (ARCSim's proximity penalty; docs/method.md §1.5).

For a vertex–face or edge–edge pair at distance ``d < δ_r`` (the repulsion thickness) the energy
is ``k v³ / (6 δ_r)`` with ``v = δ_r − d`` and ``k = collision_stiffness × (smallest cloth area of
the two primitives)``. With the closest-point weights ``w`` and normal ``n`` held fixed,
``d = n·Σ_k w_k x_k``, so the force on the pair's vertex k is ``f_k = k v² / (2 δ_r) w_k n`` and
the matrix block ``∂f_k/∂x_l = −(k v / δ_r) w_k w_l n nᵀ``. The backward differentiates all of it
(the closest points' dependence on x included). Pairs may come with their geometry (weights and
normal) already chosen, as the ``diffsim`` dialect's constraints do; ``d`` is then ``n·Σ_k w_k x_k``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from clothgrad.collision.proximity import closest_points


@dataclass
class ContactPairs:
    """Close pairs found at the start of a step (combined cloth + obstacle numbering).

    Attributes:
        vertices: int64 [P, 4] (vertex–face: point, a, b, c; edge–edge: a0, a1, b0, b1).
        edge_edge: bool [P].
        stiffness: ``collision_stiffness × min area`` [N/m], [P].
        weights: Fixed closest-point weights [P, 4], or ``None`` to take the closest points of
            the primitives.
        normal: Fixed unit normals [P, 3] (with ``weights``).
    """

    vertices: torch.Tensor
    edge_edge: torch.Tensor
    stiffness: torch.Tensor
    weights: torch.Tensor | None = None
    normal: torch.Tensor | None = None

    @property
    def count(self) -> int:
        return int(self.vertices.shape[0])


@dataclass
class Repulsion:
    """Repulsion of P pairs: forces [P, 4, 3] N, blocks [P, 4, 4, 3, 3] N/m, and the contact
    geometry friction needs: weights [P, 4], unit normals [P, 3], force magnitudes f_n [P] N and
    their rate of growth as the pair closes, ``−∂f_n/∂d = k v / δ_r`` [P] N/m."""

    force: torch.Tensor
    jacobian: torch.Tensor
    weights: torch.Tensor
    normal: torch.Tensor
    magnitude: torch.Tensor
    normal_stiffness: torch.Tensor


def contact_geometry(positions: torch.Tensor, contacts: ContactPairs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weights [P, 4], unit normals [P, 3] and distances [P] [m] of the pairs at ``positions``
    ([N, 3], combined numbering): their fixed geometry if they carry one, else their closest points."""
    if contacts.weights is None:
        closest = closest_points(positions[contacts.vertices], contacts.edge_edge)
        return closest.weights, closest.normal, closest.distance
    separation = (contacts.weights[:, :, None] * positions[contacts.vertices]).sum(1)
    return contacts.weights, contacts.normal, (separation * contacts.normal).sum(1)


def repulsion_forces(positions: torch.Tensor, contacts: ContactPairs, thickness: float) -> Repulsion:
    """Per-pair repulsion forces and matrix blocks.

    Args:
        positions: Positions of all (cloth then obstacle) vertices [m], [N, 3].
        contacts: The close pairs.
        thickness: Repulsion thickness δ_r [m].
    """
    weights, normal, distance = contact_geometry(positions, contacts)
    depth = torch.clamp(thickness - distance, min=0.0)
    k = contacts.stiffness
    magnitude = k * depth**2 / (2 * thickness)
    force = (magnitude[:, None] * weights)[:, :, None] * normal[:, None, :]
    nn = normal[:, :, None] * normal[:, None, :]
    stiffness = k * depth / thickness
    coupling = -stiffness[:, None, None] * weights[:, :, None] * weights[:, None, :]
    jacobian = coupling[:, :, :, None, None] * nn[:, None, None]
    return Repulsion(
        force=force, jacobian=jacobian, weights=weights, normal=normal, magnitude=magnitude,
        normal_stiffness=stiffness,
    )
