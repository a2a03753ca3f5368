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

from clothgrad.forces._warp import Arg, ElementKernel, block_targets, element_kernel_apply, warp_types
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
        force: wp.array(dtype=vec3), target: wp.array(dtype=wp.int32), jac: wp.array(dtype=mat33),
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
                wp.atomic_add(jac, target[9 * f + 3 * a + b], -area * h)

    # Warp's generated adjoint of the nine unrolled blocks above costs ~9× the kernel's forward
    # (every temporary of the unrolled loops gets an adjoint), so the adjoint is written out:
    # with φ_a = ∂L/∂f_a and G_ab = ∂L/∂J_ab, the pullbacks to k, x_u, x_v, the weights and the
    # area go through the sums S_uu = Σ wu_a wu_b G_ab, S_vv (wv_a wv_b), S_uv (wu_a wv_b),
    # S_vu (wv_a wu_b) and, per vertex a, the sums of G's row a and column a by the weights.
    @wp.func_grad(write_element)
    def adjoint_write_element(
        f: int, k: vec4, xu: vec3, xv: vec3, wu: vec3, wv: vec3, area: scalar,
        force: wp.array(dtype=vec3), target: wp.array(dtype=wp.int32), jac: wp.array(dtype=mat33),
    ):
        half = scalar(0.5)
        zero = scalar(0.0)
        g00 = half * (wp.dot(xu, xu) - scalar(1.0))
        g11 = half * (wp.dot(xv, xv) - scalar(1.0))
        g01 = half * wp.dot(xu, xv)
        s00 = k[0] * g00 + k[1] * g11
        s11 = k[1] * g00 + k[2] * g11
        g00p = wp.max(g00, zero)
        g11p = wp.max(g11, zero)
        uu = wp.outer(xu, xu)
        vv = wp.outer(xv, xv)
        uv = wp.outer(xu, xv)
        eye = wp.identity(n=3, dtype=scalar)
        adj_force = wp.adjoint[force]
        adj_jac = wp.adjoint[jac]
        # forces: f_a = −A (s00 wu_a xu + s11 wv_a xv + k3 g01 (wu_a xv + wv_a xu))
        pu = vec3()
        pv = vec3()
        adj_wu = vec3()
        adj_wv = vec3()
        adj_area = zero
        along_u = s00 * xu + k[3] * g01 * xv
        along_v = s11 * xv + k[3] * g01 * xu
        for a in range(3):
            phi = adj_force[3 * f + a]
            pu += wu[a] * phi
            pv += wv[a] * phi
            adj_wu[a] = -area * wp.dot(phi, along_u)
            adj_wv[a] = -area * wp.dot(phi, along_v)
            adj_area -= wp.dot(phi, wu[a] * along_u + wv[a] * along_v)
        pu = -area * pu
        pv = -area * pv
        adj_s00 = wp.dot(pu, xu)
        adj_s11 = wp.dot(pv, xv)
        mixed = wp.dot(pu, xv) + wp.dot(pv, xu)
        adj_k = vec4(adj_s00 * g00, adj_s00 * g11 + adj_s11 * g00, adj_s11 * g11, g01 * mixed)
        adj_g00 = k[0] * adj_s00 + k[1] * adj_s11
        adj_g11 = k[1] * adj_s00 + k[2] * adj_s11
        adj_g01 = k[3] * mixed
        adj_xu = s00 * pu + k[3] * g01 * pv
        adj_xv = s11 * pv + k[3] * g01 * pu
        # blocks: J_ab = −A h_ab (the forward's h); sums of G = ∂L/∂J (scaled by −A at the end)
        suu = mat33()
        svv = mat33()
        suv = mat33()
        svu = mat33()
        shear = zero  # Σ_ab s_aᵀ G_ab s_b with s_a = wu_a xv + wv_a xu
        shear_u = vec3()  # ∂shear/∂xu
        shear_v = vec3()
        s = wp.matrix_from_rows(wu[0] * xv + wv[0] * xu, wu[1] * xv + wv[1] * xu, wu[2] * xv + wv[2] * xu)
        for a in range(3):
            s_a = s[a]
            m1 = mat33()  # Σ_b wu_b G_ab
            n1 = mat33()  # Σ_b wv_b G_ab
            m2 = mat33()  # Σ_b wu_b G_ba
            n2 = mat33()  # Σ_b wv_b G_ba
            t = vec3()  # ∂shear/∂s_a = Σ_b G_ab s_b + G_baᵀ s_b
            for b in range(3):
                s_b = s[b]
                g_ab = adj_jac[target[9 * f + 3 * a + b]]
                g_ba = adj_jac[target[9 * f + 3 * b + a]]
                m1 += wu[b] * g_ab
                n1 += wv[b] * g_ab
                m2 += wu[b] * g_ba
                n2 += wv[b] * g_ba
                t += g_ab * s_b + wp.transpose(g_ba) * s_b
                shear += wp.dot(s_a, g_ab * s_b)
            suu += wu[a] * m1
            svv += wv[a] * n1
            suv += wu[a] * n1
            svu += wv[a] * m1
            shear_u += wv[a] * t
            shear_v += wu[a] * t
            m = m1 + m2
            n = n1 + n2
            adj_wu[a] += -area * (
                k[0] * (wp.ddot(m, uu) + g00p * wp.trace(m))
                + k[1] * (wp.ddot(n1, uv) + wp.ddot(n2, wp.transpose(uv)) + g11p * wp.trace(m))
                + half * k[3] * wp.dot(xv, t)
            )
            adj_wv[a] += -area * (
                k[2] * (wp.ddot(n, vv) + g11p * wp.trace(n))
                + k[1] * (wp.ddot(m1, wp.transpose(uv)) + wp.ddot(m2, uv) + g00p * wp.trace(n))
                + half * k[3] * wp.dot(xu, t)
            )
        on_k0 = wp.ddot(suu, uu) + g00p * wp.trace(suu)
        on_k2 = wp.ddot(svv, vv) + g11p * wp.trace(svv)
        on_k1 = wp.ddot(suv, uv) + wp.ddot(svu, wp.transpose(uv)) + g00p * wp.trace(svv) + g11p * wp.trace(suu)
        on_k3 = half * shear
        adj_k += -area * vec4(on_k0, on_k1, on_k2, on_k3)
        adj_area -= k[0] * on_k0 + k[1] * on_k1 + k[2] * on_k2 + k[3] * on_k3
        adj_g00p = -area * (k[0] * wp.trace(suu) + k[1] * wp.trace(svv))
        adj_g11p = -area * (k[2] * wp.trace(svv) + k[1] * wp.trace(suu))
        if g00 > zero:
            adj_g00 += adj_g00p
        if g11 > zero:
            adj_g11 += adj_g11p
        adj_xu += -area * (
            k[0] * ((suu + wp.transpose(suu)) * xu) + k[1] * (suv * xv + wp.transpose(svu) * xv) + half * k[3] * shear_u
        )
        adj_xv += -area * (
            k[2] * ((svv + wp.transpose(svv)) * xv) + k[1] * (wp.transpose(suv) * xu + svu * xu) + half * k[3] * shear_v
        )
        # the strains: g00 = ½(xu·xu − 1), g11 = ½(xv·xv − 1), g01 = ½ xu·xv
        adj_xu += adj_g00 * xu + half * adj_g01 * xv
        adj_xv += adj_g11 * xv + half * adj_g01 * xu
        wp.adjoint[k] += adj_k
        wp.adjoint[xu] += adj_xu
        wp.adjoint[xv] += adj_xv
        wp.adjoint[wu] += adj_wu
        wp.adjoint[wv] += adj_wv
        wp.adjoint[area] += adj_area

    # the backward pass reads none of the outputs: its replay of the forward skips the writes
    @wp.func_replay(write_element)
    def replay_write_element(
        f: int, k: vec4, xu: vec3, xv: vec3, wu: vec3, wv: vec3, area: scalar,
        force: wp.array(dtype=vec3), target: wp.array(dtype=wp.int32), jac: wp.array(dtype=mat33),
    ):
        pass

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
        block_target: wp.array(dtype=wp.int32), force: wp.array(dtype=vec3), jac: wp.array(dtype=mat33),
    ):
        f = wp.tid()
        wu = weight_u[f]
        wv = weight_v[f]
        xu, xv = deformation(x, faces, f, wu, wv)
        k = direct_coefficients(table, wp.dot(xu, xu), wp.dot(xv, xv), wp.dot(xu, xv))
        write_element(f, k, xu, xv, wu, wv, area[f], force, block_target, jac)

    @wp.kernel(module="unique")
    def stretching_tabulated(
        x: wp.array(dtype=vec3), faces: wp.array2d(dtype=wp.int32), weight_u: wp.array(dtype=vec3),
        weight_v: wp.array(dtype=vec3), area: wp.array(dtype=scalar), grid: wp.array(dtype=vec4),
        block_target: wp.array(dtype=wp.int32), force: wp.array(dtype=vec3), jac: wp.array(dtype=mat33),
    ):
        f = wp.tid()
        wu = weight_u[f]
        wv = weight_v[f]
        xu, xv = deformation(x, faces, f, wu, wv)
        half = scalar(0.5)
        k = tabulated_coefficients(
            grid, half * (wp.dot(xu, xu) - scalar(1.0)), half * (wp.dot(xv, xv) - scalar(1.0)), half * wp.dot(xu, xv)
        )
        write_element(f, k, xu, xv, wu, wv, area[f], force, block_target, jac)

    common = (Arg(vec3), Arg(wp.int32, 2), Arg(vec3), Arg(vec3), Arg(scalar))
    outputs = (Arg(vec3), Arg(mat33, summed=True))
    return (
        ElementKernel(stretching_direct, common + (Arg(scalar, 2), Arg(wp.int32)), outputs),
        ElementKernel(stretching_tabulated, common + (Arg(vec4), Arg(wp.int32)), outputs),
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
    block_target: torch.Tensor | None = None,
    block_count: int | None = None,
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
        block_target, block_count: The block of ``block_count`` each block ``[f, a, b]`` (at
            ``9 f + 3 a + b``) is added into, int [9 F] (``_warp.block_targets``); ``None``: the
            per-face blocks.

    Returns:
        ``(force [F, 3, 3], jacobian)``: force [N] on each face's vertex ``a``, and the blocks
        ``∂f_a/∂x_b`` [N/m] at ``[f, a, b]`` of [F, 3, 3, 3, 3], or with ``block_target`` their
        sums [block_count, 3, 3].
    """
    direct, tab = _kernels(x.dtype)
    face_count = faces.shape[0]
    if tabulated:
        spec, lookup = tab, (stretching_grid(table) if grid is None else grid).reshape(-1, 4)
    else:
        spec, lookup = direct, table
    target, blocks = block_targets(block_target, block_count, 9 * face_count, x.device)
    force, jac = element_kernel_apply(
        spec, face_count, [(3 * face_count, 3), (blocks, 3, 3)], x, faces, weight_u, weight_v, area, lookup, target
    )
    return force.view(face_count, 3, 3), jac if block_target is not None else jac.view(face_count, 3, 3, 3, 3)
