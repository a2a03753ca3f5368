"""Anisotropic nonlinear membrane stretching (Wang et al. 2011, as in ARCSim; docs/method.md §1.2).

Per face, with deformation gradient columns ``xu = F[:, 0]``, ``xv = F[:, 1]`` and Green strain
``G = ½ (FᵀF − I)``, the energy is ``A ψ(G)`` with
``ψ = ½ k0 G00² + k1 G00 G11 + ½ k2 G11² + k3 G01²`` and ``k`` looked up at the current strain.
Each vertex ``a`` of the face enters the deformation gradient with weights ``(wu_a, wv_a)``
(from ``Dm⁻¹``), so ``∂G00/∂x_a = wu_a xu``, ``∂G11/∂x_a = wv_a xv``,
``∂G01/∂x_a = ½ (wu_a xv + wv_a xu)``.

The matrix block is ARCSim's positive semidefinite approximation of the Hessian: the ``G01``
geometric term is dropped and ``G00, G11`` are clamped at 0 in the geometric terms.
"""


import math
from functools import lru_cache

import torch
import warp as wp

from clothgrad.forces._warp import Arg, ElementKernel, element_kernel_apply, warp_types
from clothgrad.materials.lookup import STRETCHING_GRID_SIZE, stretching_grid


@lru_cache(maxsize=None)
def _kernels(dtype: torch.dtype) -> tuple[ElementKernel, ElementKernel]:
    T = warp_types(dtype)
    scalar, vec3, vec4, mat33 = T.scalar, T.vec3, T.vec4, T.mat33
    n_grid = STRETCHING_GRID_SIZE
    grid_scale = float(STRETCHING_GRID_SIZE)
    grid_max = float(STRETCHING_GRID_SIZE - 1)
    # Typed constants: a bare Python float becomes a float32 literal in Warp's generated code.
    half_pi = wp.constant(scalar(0.5 * math.pi))
    eight_over_pi = wp.constant(scalar(8.0 / math.pi))

    @wp.func
    def direct_coefficients(table: wp.array2d(dtype=scalar), c00: scalar, c11: scalar, c01: scalar):
        half_diff = scalar(0.5) * (c00 - c11)
        radius_sq = half_diff * half_diff + c01 * c01
        radius = scalar(0.0)
        if radius_sq > scalar(0.0):
            radius = wp.sqrt(radius_sq)
        lam = scalar(0.5) * (c00 + c11) + radius
        e0 = lam - c11
        e1 = wp.abs(c01)
        angle = scalar(0.0)
        if e0 == scalar(0.0) and e1 == scalar(0.0):
            if c00 < c11:
                angle = half_pi
        else:
            angle = wp.atan2(e1, e0)
        s = wp.clamp(scalar(6.0) * (wp.sqrt(lam) - scalar(1.0)), scalar(0.0), scalar(1.0))
        a = eight_over_pi * angle
        row = wp.clamp(int(wp.floor(a)), 0, 3)
        t = a - scalar(row)
        k = vec4()
        for j in range(4):
            high = (scalar(1.0) - t) * table[1 + row, j] + t * table[2 + row, j]
            value = (scalar(1.0) - s) * table[0, j] + s * high
            k[j] = scalar(2.0) * wp.max(value, scalar(0.0))
        return k

    @wp.func
    def grid_coordinate(g: scalar):
        return wp.clamp(scalar(grid_scale) * g, scalar(0.0), scalar(grid_max))

    @wp.func
    def tabulated_coefficients(grid: wp.array(dtype=vec4), g00: scalar, g11: scalar, g01: scalar):
        ci = grid_coordinate(g00 + scalar(0.25))
        cj = grid_coordinate(g11 + scalar(0.25))
        ck = grid_coordinate(wp.abs(g01))
        i0 = wp.min(int(wp.floor(ci)), n_grid - 2)
        j0 = wp.min(int(wp.floor(cj)), n_grid - 2)
        k0 = wp.min(int(wp.floor(ck)), n_grid - 2)
        ti = ci - scalar(i0)
        tj = cj - scalar(j0)
        tk = ck - scalar(k0)
        k = vec4()
        for di in range(2):
            wi = wp.where(di == 1, ti, scalar(1.0) - ti)
            for dj in range(2):
                wj = wp.where(dj == 1, tj, scalar(1.0) - tj)
                for dk in range(2):
                    wk = wp.where(dk == 1, tk, scalar(1.0) - tk)
                    node = ((i0 + di) * n_grid + (j0 + dj)) * n_grid + (k0 + dk)
                    k = k + (wi * wj * wk) * grid[node]
        return k

    @wp.func
    def write_element(
        f: int, k: vec4, xu: vec3, xv: vec3, wu: vec3, wv: vec3, area: scalar,
        force: wp.array(dtype=vec3), jac: wp.array(dtype=mat33),
    ):
        g00 = scalar(0.5) * (wp.dot(xu, xu) - scalar(1.0))
        g11 = scalar(0.5) * (wp.dot(xv, xv) - scalar(1.0))
        g01 = scalar(0.5) * wp.dot(xu, xv)
        s00 = k[0] * g00 + k[1] * g11
        s11 = k[1] * g00 + k[2] * g11
        g00p = wp.max(g00, scalar(0.0))
        g11p = wp.max(g11, scalar(0.0))
        uu = wp.outer(xu, xu)
        vv = wp.outer(xv, xv)
        uv = wp.outer(xu, xv)
        eye = wp.identity(n=3, dtype=scalar)
        for a in range(3):
            force[3 * f + a] = -area * (s00 * wu[a] * xu + s11 * wv[a] * xv + k[3] * g01 * (wu[a] * xv + wv[a] * xu))
            shear_a = wu[a] * xv + wv[a] * xu
            for b in range(3):
                shear_b = wu[b] * xv + wv[b] * xu
                uab = wu[a] * wu[b]
                vab = wv[a] * wv[b]
                h = (
                    k[0] * uab * (uu + g00p * eye)
                    + k[2] * vab * (vv + g11p * eye)
                    + k[1] * (wu[a] * wv[b] * uv + wv[a] * wu[b] * wp.transpose(uv) + (g00p * vab + g11p * uab) * eye)
                    + scalar(0.5) * k[3] * wp.outer(shear_a, shear_b)
                )
                jac[9 * f + 3 * a + b] = -area * h

    @wp.func
    def deformation(x: wp.array(dtype=vec3), faces: wp.array2d(dtype=wp.int32), f: int, wu: vec3, wv: vec3):
        x0 = x[faces[f, 0]]
        x1 = x[faces[f, 1]]
        x2 = x[faces[f, 2]]
        xu = wu[0] * x0 + wu[1] * x1 + wu[2] * x2
        xv = wv[0] * x0 + wv[1] * x1 + wv[2] * x2
        return xu, xv

    @wp.kernel(module="unique")
    def stretching_direct(
        x: wp.array(dtype=vec3), faces: wp.array2d(dtype=wp.int32), weight_u: wp.array(dtype=vec3),
        weight_v: wp.array(dtype=vec3), area: wp.array(dtype=scalar), table: wp.array2d(dtype=scalar),
        force: wp.array(dtype=vec3), jac: wp.array(dtype=mat33),
    ):
        f = wp.tid()
        wu = weight_u[f]
        wv = weight_v[f]
        xu, xv = deformation(x, faces, f, wu, wv)
        k = direct_coefficients(table, wp.dot(xu, xu), wp.dot(xv, xv), wp.dot(xu, xv))
        write_element(f, k, xu, xv, wu, wv, area[f], force, jac)

    @wp.kernel(module="unique")
    def stretching_tabulated(
        x: wp.array(dtype=vec3), faces: wp.array2d(dtype=wp.int32), weight_u: wp.array(dtype=vec3),
        weight_v: wp.array(dtype=vec3), area: wp.array(dtype=scalar), grid: wp.array(dtype=vec4),
        force: wp.array(dtype=vec3), jac: wp.array(dtype=mat33),
    ):
        f = wp.tid()
        wu = weight_u[f]
        wv = weight_v[f]
        xu, xv = deformation(x, faces, f, wu, wv)
        half = scalar(0.5)
        k = tabulated_coefficients(
            grid, half * (wp.dot(xu, xu) - scalar(1.0)), half * (wp.dot(xv, xv) - scalar(1.0)), half * wp.dot(xu, xv)
        )
        write_element(f, k, xu, xv, wu, wv, area[f], force, jac)

    common = (Arg(vec3), Arg(wp.int32, 2), Arg(vec3), Arg(vec3), Arg(scalar))
    outputs = (Arg(vec3), Arg(mat33))
    return (
        ElementKernel(stretching_direct, common + (Arg(scalar, 2),), outputs),
        ElementKernel(stretching_tabulated, common + (Arg(vec4),), outputs),
    )


def stretching_forces(
    x: torch.Tensor,
    faces: torch.Tensor,
    weight_u: torch.Tensor,
    weight_v: torch.Tensor,
    area: torch.Tensor,
    table: torch.Tensor,
    *,
    tabulated: bool = False,
    grid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-face stretching forces and matrix blocks, differentiable in ``x`` and ``table``.

    Args:
        x: Vertex positions [m], shape [V, 3].
        faces: Vertex indices, int32 [F, 3].
        weight_u: Weights of the three vertices in ``F[:, 0]`` (from ``Dm⁻¹``) [1/m], [F, 3].
        weight_v: Weights in ``F[:, 1]`` [1/m], [F, 3].
        area: Material-space face areas [m²], [F].
        table: Stretching table [N/m], [6, 4].
        tabulated: Use DiffSim's 30³ tabulated lookup instead of direct evaluation.
        grid: With ``tabulated``, ``stretching_grid(table)`` when the caller has it already (a
            rollout tabulates once for all its steps); ``None``: tabulated here.

    Returns:
        ``(force [F, 3, 3], jacobian [F, 3, 3, 3, 3])``: force [N] on each face's vertex ``a``,
        and the block ``∂f_a/∂x_b`` [N/m] at ``[f, a, b]``.
    """
    direct, tab = _kernels(x.dtype)
    face_count = faces.shape[0]
    if tabulated:
        spec, lookup = tab, (stretching_grid(table) if grid is None else grid).reshape(-1, 4)
    else:
        spec, lookup = direct, table
    force, jac = element_kernel_apply(
        spec, face_count, [(3 * face_count, 3), (9 * face_count, 3, 3)], x, faces, weight_u, weight_v, area, lookup
    )
    return force.view(face_count, 3, 3), jac.view(face_count, 3, 3, 3, 3)
