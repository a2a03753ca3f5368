"""Coulomb friction at close pairs, linearised into the implicit system (docs/method.md §1.6).

For a pair with weights ``w``, normal ``n`` and repulsion force magnitude ``f_n``, the relative
tangential velocity is ``v_t = (I − n nᵀ) Σ_k w_k v_k``. Friction acts like a viscous drag
``f_k = −c w_k v_t`` with ``c = min(μ f_n / |v_t|, 1 / (h Σ_k w_k² / m_k))``: Coulomb's bound
``|f| ≤ μ f_n`` where the pair slides fast, and, where that would reverse the sliding within one
step, the drag that just stops it (obstacle vertices have infinite mass). A pair at rest
(``v_t = 0``) gets that stopping drag, the limit of ``c`` as ``|v_t| → 0``, as in ARCSim: no
force now, but the step cannot set it sliding freely. The velocity block is
``∂f_k/∂v_l = −c w_k w_l (I − n nᵀ)`` (with ``c`` held fixed).
"""

from __future__ import annotations

import torch


def friction_forces(
    velocities: torch.Tensor,
    vertices: torch.Tensor,
    weights: torch.Tensor,
    normal: torch.Tensor,
    normal_force: torch.Tensor,
    mu: torch.Tensor,
    inverse_mass: torch.Tensor,
    dt: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pair friction forces and velocity blocks.

    Args:
        velocities: Velocities of all (cloth then obstacle) vertices [m/s], [N, 3].
        vertices: The pairs' vertices, int64 [P, 4].
        weights: Closest-point weights [P, 4].
        normal: Unit normals [P, 3].
        normal_force: Repulsion force magnitude f_n [N], [P].
        mu: Friction coefficient per pair, [P].
        inverse_mass: Inverse masses of all vertices [1/kg], [N] (0 for obstacles).
        dt: Time step h [s].

    Returns:
        ``(force [P, 4, 3] N, jacobian_v [P, 4, 4, 3, 3] N·s/m)``.
    """
    tangent = torch.eye(3, dtype=normal.dtype, device=normal.device) - normal[:, :, None] * normal[:, None, :]
    v_rel = (weights[:, :, None] * velocities[vertices]).sum(1)
    v_t = torch.einsum("pij,pj->pi", tangent, v_rel)
    speed = v_t.norm(dim=1)
    effective = (weights**2 * inverse_mass[vertices]).sum(1)
    stop = 1.0 / (dt * effective.clamp(min=torch.finfo(normal.dtype).tiny))
    coulomb = mu * normal_force / speed.clamp(min=torch.finfo(normal.dtype).tiny)
    c = torch.where(speed > 0, torch.minimum(coulomb, stop), stop)
    c = torch.where((normal_force > 0) & (mu > 0), c, torch.zeros_like(c))
    force = -(c[:, None] * weights)[:, :, None] * v_t[:, None, :]
    coupling = -(c[:, None, None] * weights[:, :, None] * weights[:, None, :])
    jacobian = coupling[:, :, :, None, None] * tangent[:, None, None]
    return force, jacobian
