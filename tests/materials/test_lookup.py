"""Stretching and bending lookups against hand-computed table values (DESIGN §2.1, §2.1b)."""

from __future__ import annotations

import math

import torch

from clothgrad.materials.lookup import (
    bending_stiffness,
    fold_direction,
    stretching_coefficients,
    stretching_coefficients_tabulated,
    stretching_grid,
)

F64 = torch.float64
TABLE = torch.arange(24, dtype=F64).reshape(6, 4) + 1.0  # row r, column j holds 4 r + j + 1


def coefficients_at(c00, c11, c01):
    return stretching_coefficients(TABLE, *(torch.tensor(c, dtype=F64) for c in (c00, c11, c01)))


def test_zero_strain_reads_row_zero_doubled():
    """At C = I (s = 0) every direction gives 2 × row 0."""
    torch.testing.assert_close(coefficients_at(1.0, 1.0, 0.0), 2 * TABLE[0])


def test_half_strain_along_u_mixes_rows_zero_and_one():
    """√λ − 1 = 1/12 along u (s = 0.5, a = 0): k = 2 (0.5 row0 + 0.5 row1)."""
    lam = (1 + 1 / 12) ** 2
    torch.testing.assert_close(coefficients_at(lam, 1.0, 0.0), 2 * (0.5 * TABLE[0] + 0.5 * TABLE[1]))


def test_full_strain_along_v_reads_the_90_degree_row():
    """Stretch beyond 1/6 along v (s = 1, a = 4) reads row 5."""
    torch.testing.assert_close(coefficients_at(1.0, 1.5, 0.0), 2 * TABLE[5])


def test_diagonal_stretch_reads_the_45_degree_row():
    """C00 = C11 with C01 > 0: eigenvector at 45°, a = 2, row 3."""
    c01 = 0.5  # λ = 1.5, √λ − 1 = 0.22 > 1/6 → s = 1
    torch.testing.assert_close(coefficients_at(1.0, 1.0, c01), 2 * TABLE[3])


def test_direction_between_samples_interpolates_linearly():
    """An eigenvector at 11.25° (a = 0.5) with s = 1 averages rows 1 and 2."""
    angle = math.pi / 16
    e = torch.tensor([math.cos(angle), math.sin(angle)], dtype=F64)
    c = torch.eye(2, dtype=F64) + 0.8 * torch.outer(e, e)  # λ = 1.8, s = 1
    k = coefficients_at(float(c[0, 0]), float(c[1, 1]), float(c[0, 1]))
    torch.testing.assert_close(k, 2 * (0.5 * TABLE[1] + 0.5 * TABLE[2]))


def test_negative_interpolated_coefficients_clamp_to_zero():
    """A negative table entry yields k = 0, not a negative stiffness."""
    table = TABLE.clone()
    table[0, 3] = -5.0
    k = stretching_coefficients(table, *(torch.tensor(v, dtype=F64) for v in (1.0, 1.0, 0.0)))
    assert k[3] == 0 and k[0] == 2 * table[0, 0]


def test_tabulated_lookup_hits_grid_nodes_and_interpolates_between():
    """DiffSim's grid: node (i, j, k) at G = (i/30 − 0.25, j/30 − 0.25, k/30); trilinear between."""
    grid = stretching_grid(TABLE)
    assert grid.shape == (30, 30, 30, 4)
    g = lambda i: torch.tensor(i / 30, dtype=F64)  # noqa: E731
    node = stretching_coefficients_tabulated(grid, g(10) - 0.25, g(7) - 0.25, g(3))
    torch.testing.assert_close(node, grid[10, 7, 3])
    torch.testing.assert_close(
        node, stretching_coefficients(TABLE, 2 * (g(10) - 0.25) + 1, 2 * (g(7) - 0.25) + 1, 2 * g(3))
    )
    mid = stretching_coefficients_tabulated(grid, g(10.5) - 0.25, g(7) - 0.25, g(3))
    torch.testing.assert_close(mid, 0.5 * (grid[10, 7, 3] + grid[11, 7, 3]))
    clamped = stretching_coefficients_tabulated(grid, torch.tensor(5.0, dtype=F64), g(7) - 0.25, g(3))
    torch.testing.assert_close(clamped, grid[29, 7, 3])


def test_bending_lookup_is_bilinear_and_clamped():
    """Rows by direction (0°, 45°, 90°), columns by curvature coordinate, clamped at both ends."""
    table = torch.arange(15, dtype=F64).reshape(3, 5)
    t = lambda r, c: bending_stiffness(table, torch.tensor(r, dtype=F64), torch.tensor(c, dtype=F64))  # noqa: E731
    assert t(0.0, 0.0) == 0.0 and t(2.0, 4.0) == 14.0
    assert t(1.0, 2.5) == 7.5  # row 1 (5..9), halfway between columns 2 and 3
    assert t(0.5, 1.0) == 0.5 * (1 + 6)
    assert t(-1.0, 9.0) == 4.0 and t(3.0, -2.0) == 10.0
    negative = -table
    assert bending_stiffness(negative, torch.tensor(1.0, dtype=F64), torch.tensor(1.0, dtype=F64)) == 0.0


def test_direction_folding_matches_arcsim():
    """Edge directions fold into [0°, 90°]: 180° → 0, −45° → 45°, 135° → 45°, 100° → 80°."""
    deg = torch.tensor([0.0, 180.0, -45.0, 135.0, 100.0, -90.0], dtype=F64) * math.pi / 180
    expected = torch.tensor([0.0, 0.0, 1.0, 1.0, 80 / 45, 2.0], dtype=F64)
    torch.testing.assert_close(fold_direction(deg), expected)


def test_lookups_are_differentiable_in_every_table_entry():
    """gradcheck of the direct and tabulated stretching and the bending lookups w.r.t. the tables."""
    c = [torch.tensor(v, dtype=F64) for v in ([1.05, 1.2], [0.98, 1.01], [0.03, -0.1])]
    table = TABLE.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: stretching_coefficients(t, *c), (table,))
    g = [(v - 1) / 2 for v in c[:2]] + [c[2] / 2]
    assert torch.autograd.gradcheck(lambda t: stretching_coefficients_tabulated(stretching_grid(t), *g), (table,))
    bend = torch.rand(3, 5, dtype=F64, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    rows, cols = torch.tensor([0.3, 1.7], dtype=F64), torch.tensor([0.2, 3.3], dtype=F64)
    assert torch.autograd.gradcheck(lambda t: bending_stiffness(t, rows, cols), (bend,))
