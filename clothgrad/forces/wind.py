"""Aerodynamic force of a uniform wind on each face (ARCSim's wind model; docs/method.md §1.4).

Per face with material area ``A`` and unit normal ``n``: ``v_rel = w − (v0 + v1 + v2)/3``,
``v_n = n·v_rel`` and ``f = ρ A |v_n| v_n n + c_d A (v_rel − v_n n)``, a third to each vertex.
Its exact velocity Jacobian, ``∂f_a/∂v_b = −(2 ρ A |v_n| n nᵀ + c_d A (I − n nᵀ)) / 9``, enters
the implicit matrix (DiffSim leaves it out: ``with_jacobian=False``). Positions enter only
through the normals (DiffSim reads its cached ones: pass ``State.geometry_x``).
"""

from functools import lru_cache

import torch
import warp as wp

from clothgrad.forces._warp import Arg, ElementKernel, block_targets, element_kernel_apply, warp_types


@lru_cache(maxsize=None)
def _kernel(dtype: torch.dtype) -> ElementKernel:
    T = warp_types(dtype)
    scalar, vec3, mat33 = T.scalar, T.vec3, T.mat33
    third = wp.constant(scalar(1.0 / 3.0))
    ninth = wp.constant(scalar(1.0 / 9.0))

    @wp.kernel(module="unique")
    def wind(
        x: wp.array(dtype=vec3), v: wp.array(dtype=vec3), faces: wp.array2d(dtype=wp.int32),
        area: wp.array(dtype=scalar), wind_velocity: wp.array(dtype=vec3), air_density: wp.array(dtype=scalar),
        drag: wp.array(dtype=scalar), with_jacobian: int, block_target: wp.array(dtype=wp.int32),
        force: wp.array(dtype=vec3), jac: wp.array(dtype=mat33),
    ):
        f = wp.tid()
        i0 = faces[f, 0]
        i1 = faces[f, 1]
        i2 = faces[f, 2]
        n = wp.normalize(wp.cross(x[i1] - x[i0], x[i2] - x[i0]))
        v_rel = wind_velocity[0] - third * (v[i0] + v[i1] + v[i2])
        v_n = wp.dot(n, v_rel)
        a = area[f]
        rho = air_density[0]
        cd = drag[0]
        total = rho * a * wp.abs(v_n) * v_n * n + cd * a * (v_rel - v_n * n)
        for i in range(3):
            force[3 * f + i] = third * total
        if with_jacobian != 0:
            nn = wp.outer(n, n)
            block = -ninth * (scalar(2.0) * rho * a * wp.abs(v_n) * nn + cd * a * (wp.identity(n=3, dtype=scalar) - nn))
            for k in range(9):
                wp.atomic_add(jac, block_target[9 * f + k], block)

    inputs = (Arg(vec3), Arg(vec3), Arg(wp.int32, 2), Arg(scalar), Arg(vec3), Arg(scalar), Arg(scalar), None, Arg(wp.int32))
    return ElementKernel(wind, inputs, (Arg(vec3), Arg(mat33, summed=True)))


def wind_forces(
    x: torch.Tensor,
    v: torch.Tensor,
    faces: torch.Tensor,
    area: torch.Tensor,
    wind_velocity: torch.Tensor,
    air_density: torch.Tensor,
    drag: torch.Tensor,
    *,
    with_jacobian: bool = True,
    block_target: torch.Tensor | None = None,
    block_count: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-face wind forces and velocity-Jacobian blocks.

    Differentiable in ``x``, ``v``, ``wind_velocity``, ``air_density`` and ``drag``.

    Args:
        x: Vertex positions [m] that give the face normals, [V, 3].
        v: Vertex velocities [m/s], [V, 3].
        faces: Vertex indices, int32 [F, 3].
        area: Material-space face areas [m²], [F].
        wind_velocity: Wind velocity [m/s], [3].
        air_density: Air density factor ρ [kg/m³], [] tensor.
        drag: Tangential drag coefficient c_d [kg/(m² s)], [] tensor.
        with_jacobian: Fill the blocks (else they are zero).
        block_target, block_count: The block of ``block_count`` each block ``[f, a, b]`` (at
            ``9 f + 3 a + b``) is added into, int [9 F] (``_warp.block_targets``); ``None``: the
            per-face blocks.

    Returns:
        ``(force [F, 3, 3] N, jacobian_v N·s/m)``: the blocks ``∂f_a/∂v_b`` at ``[f, a, b]`` of
        [F, 3, 3, 3, 3], or with ``block_target`` their sums [block_count, 3, 3].
    """
    count = faces.shape[0]
    target, blocks = block_targets(block_target, block_count, 9 * count, x.device)
    force, jac = element_kernel_apply(
        _kernel(x.dtype), count, [(3 * count, 3), (blocks, 3, 3)],
        x, v, faces, area, wind_velocity.reshape(1, 3), air_density.reshape(1), drag.reshape(1), int(with_jacobian),
        target,
    )
    return force.view(count, 3, 3), jac if block_target is not None else jac.view(count, 3, 3, 3, 3)
