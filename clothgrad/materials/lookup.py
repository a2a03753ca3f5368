"""Material lookups in plain PyTorch (docs/method.md §1.2–1.3, docs/dialects.md).

These are the reference definitions: the Warp kernels in ``clothgrad.forces`` evaluate the same
formulas per element, and the tests compare the two. They are differentiable in every table entry.
"""

from __future__ import annotations

import math

import torch

STRETCHING_GRID_SIZE = 30
"""Nodes per axis of DiffSim's tabulated stretching lookup."""


def stretching_coefficients(
    table: torch.Tensor, c00: torch.Tensor, c11: torch.Tensor, c01: torch.Tensor
) -> torch.Tensor:
    """Strain-dependent stretching coefficients ``k = (k0, k1, k2, k3)`` [N/m].

    With ``C = FᵀF`` (right Cauchy-Green tensor in the material frame), ``λ`` its largest
    eigenvalue and ``(e0, e1) = (λ − C11, |C01|)`` its eigenvector in the first quadrant, the
    strain coordinate is ``s = clamp(6 (√λ − 1), 0, 1)`` and the direction coordinate
    ``a = 8 atan2(e1, e0) / π`` in [0, 4]; ``k = 2 max(0, bilinear(table, s, a))``.

    Args:
        table: Stretching table [N/m], shape [6, 4]: row 0 at s = 0, rows 1..5 at s = 1 for
            directions 0°, 22.5°, 45°, 67.5°, 90°.
        c00, c11, c01: Entries of C (dimensionless), any common shape [...].

    Returns:
        Coefficients [N/m], shape [..., 4].
    """
    half_trace = 0.5 * (c00 + c11)
    half_diff = 0.5 * (c00 - c11)
    radius_sq = half_diff * half_diff + c01 * c01
    positive = radius_sq > 0
    radius = torch.where(positive, torch.sqrt(torch.where(positive, radius_sq, 1.0)), 0.0)
    lam = half_trace + radius
    e0 = lam - c11
    e1 = c01.abs()
    degenerate = (e0 == 0) & (e1 == 0)
    angle = torch.atan2(e1, torch.where(degenerate, 1.0, e0))
    angle = torch.where(degenerate & (c00 < c11), math.pi / 2, angle)
    s = torch.clamp(6.0 * (torch.sqrt(lam) - 1.0), 0.0, 1.0)
    a = 8.0 * angle / math.pi
    row = torch.clamp(torch.floor(a), 0, 3).long()
    t = (a - row)[..., None]
    high = (1 - t) * table[1 + row] + t * table[2 + row]
    value = (1 - s)[..., None] * table[0] + s[..., None] * high
    return 2.0 * torch.clamp(value, min=0.0)


def stretching_grid(table: torch.Tensor) -> torch.Tensor:
    """DiffSim's pre-tabulated stretching coefficients on a 30³ Green-strain grid.

    Node ``(i, j, k)`` holds ``stretching_coefficients`` at ``G00 = i/30 − 0.25``,
    ``G11 = j/30 − 0.25``, ``G01 = k/30`` (``C = 2 G + I``).

    Args:
        table: Stretching table [N/m], shape [6, 4].

    Returns:
        Coefficients [N/m], shape [30, 30, 30, 4].
    """
    n = STRETCHING_GRID_SIZE
    ticks = torch.arange(n, dtype=table.dtype, device=table.device) / n
    g00, g11, g01 = torch.meshgrid(ticks - 0.25, ticks - 0.25, ticks, indexing="ij")
    return stretching_coefficients(table, 2 * g00 + 1, 2 * g11 + 1, 2 * g01)


def stretching_coefficients_tabulated(
    grid: torch.Tensor, g00: torch.Tensor, g11: torch.Tensor, g01: torch.Tensor
) -> torch.Tensor:
    """Trilinear lookup in ``stretching_grid`` at Green strain ``(G00, G11, |G01|)``.

    Fractional indices ``30 (G00 + 0.25)``, ``30 (G11 + 0.25)``, ``30 |G01|`` are clamped to
    [0, 29].

    Args:
        grid: Tabulated coefficients [N/m], shape [30, 30, 30, 4].
        g00, g11, g01: Green strain entries, common shape [...].

    Returns:
        Coefficients [N/m], shape [..., 4].
    """
    n = STRETCHING_GRID_SIZE
    coords = [
        torch.clamp(n * (g00 + 0.25), 0, n - 1),
        torch.clamp(n * (g11 + 0.25), 0, n - 1),
        torch.clamp(n * g01.abs(), 0, n - 1),
    ]
    lows = [torch.clamp(torch.floor(c), max=n - 2).long() for c in coords]
    fracs = [(c - lo)[..., None] for c, lo in zip(coords, lows)]
    result = 0
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                weight = (
                    (fracs[0] if di else 1 - fracs[0])
                    * (fracs[1] if dj else 1 - fracs[1])
                    * (fracs[2] if dk else 1 - fracs[2])
                )
                result = result + weight * grid[lows[0] + di, lows[1] + dj, lows[2] + dk]
    return result


def bending_stiffness(
    table: torch.Tensor, row_coordinate: torch.Tensor, curvature_coordinate: torch.Tensor
) -> torch.Tensor:
    """Bending stiffness ``ke`` [N·m] by bilinear lookup, clamped at 0.

    Args:
        table: Bending table [N·m], shape [3, 5]: rows at edge directions 0°, 45°, 90°; columns
            at curvature coordinates 0..4.
        row_coordinate: Edge direction in units of 45° (already folded or clamped), shape [...].
        curvature_coordinate: ``0.1 θ l / (A0 + A1)``, shape [...]; clamped to [0, 4] here.

    Returns:
        Stiffness [N·m], shape [...].
    """
    r = torch.clamp(row_coordinate, 0, 2)
    c = torch.clamp(curvature_coordinate, 0, 4)
    r0 = torch.clamp(torch.floor(r), max=1).long()
    c0 = torch.clamp(torch.floor(c), max=3).long()
    tr = r - r0
    tc = c - c0
    value = (
        (1 - tr) * (1 - tc) * table[r0, c0]
        + (1 - tr) * tc * table[r0, c0 + 1]
        + tr * (1 - tc) * table[r0 + 1, c0]
        + tr * tc * table[r0 + 1, c0 + 1]
    )
    return torch.clamp(value, min=0.0)


def fold_direction(angle: torch.Tensor) -> torch.Tensor:
    """ARCSim's folding of an edge direction into [0°, 90°], in units of 45° ([0, 2]).

    Args:
        angle: Edge direction ``atan2(du_y, du_x)`` [rad], any shape.

    Returns:
        Row coordinate in [0, 2], same shape.
    """
    a = (4.0 * angle / math.pi).abs()
    a = torch.where(a > 4, 8 - a, a)
    return torch.where(a > 2, 4 - a, a)
