"""Plain-PyTorch reference implementations of the force terms, independent of the Warp kernels.

Forces come from autograd of the energies (with the material lookups held fixed, as the model
prescribes); matrix blocks from autograd Jacobians or the closed forms of DESIGN §2.1.
"""

import torch

from clothgrad.materials.lookup import (
    bending_stiffness,
    stretching_coefficients,
    stretching_coefficients_tabulated,
    stretching_grid,
)


def deformation_columns(x, faces, weight_u, weight_v):
    corners = x[faces.long()]  # [F, 3, 3]
    xu = (weight_u[..., None] * corners).sum(1)
    xv = (weight_v[..., None] * corners).sum(1)
    return xu, xv


def stretching_coefficients_at(x, faces, weight_u, weight_v, table, tabulated=False):
    xu, xv = deformation_columns(x, faces, weight_u, weight_v)
    c00, c11, c01 = (xu * xu).sum(-1), (xv * xv).sum(-1), (xu * xv).sum(-1)
    if tabulated:
        return stretching_coefficients_tabulated(stretching_grid(table), (c00 - 1) / 2, (c11 - 1) / 2, c01 / 2)
    return stretching_coefficients(table, c00, c11, c01)


def stretching_energy(x, faces, weight_u, weight_v, area, k):
    """Total stretching energy [J] for fixed coefficients k [F, 4]."""
    xu, xv = deformation_columns(x, faces, weight_u, weight_v)
    g00 = 0.5 * ((xu * xu).sum(-1) - 1)
    g11 = 0.5 * ((xv * xv).sum(-1) - 1)
    g01 = 0.5 * (xu * xv).sum(-1)
    psi = 0.5 * k[:, 0] * g00**2 + k[:, 1] * g00 * g11 + 0.5 * k[:, 2] * g11**2 + k[:, 3] * g01**2
    return (area * psi).sum()


def dihedral_angle(x, hinges):
    """Signed dihedral angle θ [rad] per hinge, [H]."""
    h = hinges.long()
    x0, x1, x2, x3 = (x[h[:, i]] for i in range(4))
    e = x1 - x0
    na = torch.linalg.cross(e, x2 - x0)
    nb = torch.linalg.cross(x3 - x0, e)
    ua = na / na.norm(dim=-1, keepdim=True)
    ub = nb / nb.norm(dim=-1, keepdim=True)
    ehat = e / e.norm(dim=-1, keepdim=True)
    return torch.atan2((torch.linalg.cross(ua, ub) * ehat).sum(-1), (ua * ub).sum(-1))


def bending_reference(x, hinges, rest_length, rest_area, rest_angle, row, table, signed=False, lookup_x=None):
    """Per-hinge forces [H, 4, 3] and Gauss–Newton blocks [H, 4, 4, 3, 3] via autograd of θ; the
    signed lookup reads −θ of ``lookup_x`` (DiffSim's orientation)."""
    xr = x.detach().clone().requires_grad_(True)
    theta = dihedral_angle(xr, hinges)
    grads = []
    for i in range(theta.shape[0]):
        (g,) = torch.autograd.grad(theta[i], xr, retain_graph=True)
        grads.append(g[hinges[i].long()])
    grad_theta = torch.stack(grads)  # [H, 4, 3]
    theta = theta.detach()
    lookup = x if lookup_x is None else lookup_x
    curvature = -dihedral_angle(lookup, hinges) if signed else theta.abs()
    ke = bending_stiffness(table, row, 0.1 * curvature * rest_length / rest_area)
    c = ke * rest_length**2 / (4 * rest_area)
    force = -(c * (theta - rest_angle))[:, None, None] * grad_theta
    jac = -c[:, None, None, None, None] * torch.einsum("hai,hbj->habij", grad_theta, grad_theta)
    return force, jac


def wind_reference(x, v, faces, area, wind_velocity, air_density, drag):
    """Per-face wind forces [F, 3, 3] (a third of the face force on each vertex)."""
    f = faces.long()
    n = torch.linalg.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
    n = n / n.norm(dim=-1, keepdim=True)
    v_rel = wind_velocity - v[f].mean(1)
    v_n = (n * v_rel).sum(-1, keepdim=True)
    a = area[:, None]
    total = air_density * a * v_n.abs() * v_n * n + drag * a * (v_rel - v_n * n)
    return (total / 3)[:, None, :].expand(-1, 3, -1)
