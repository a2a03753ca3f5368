"""Discrete-shell bending on interior edges (docs/method.md §1.3).

Hinge ``(x0, x1, x2, x3)``: edge ``e = x1 − x0``, ``x2`` opposite in the first face (normal
``nA = e × (x2 − x0)``), ``x3`` opposite in the second (``nB = (x3 − x0) × e``). The signed
dihedral angle is ``θ = atan2(ê·(n̂A × n̂B), n̂A·n̂B)`` and its gradient the closed form of
Bridson et al. 2003 ("Simulation of clothing with folds and wrinkles", §4):
``∇θ = −(|e| a, |e| b, ...)`` with ``a = nA/|nA|²``, ``b = nB/|nB|²`` (sign fixed by our
orientation of θ; checked against autograd in the tests).

Energy ``E = ke l² (θ − θ̄)² / (8 (A0 + A1))`` with ``l`` the rest length and ``A0 + A1`` the
rest areas; force ``−∂E/∂x`` with ``ke`` held at the current curvature; Gauss–Newton block
``−ke l² / (4 (A0 + A1)) ∇θ ∇θᵀ``.

The stiffness ``ke`` is read at curvature ``0.1 φ l / (A0 + A1)`` where ``φ`` is ``|θ|`` of the
current positions (ARCSim) or, with ``signed_lookup``, the signed angle of the positions
``lookup_x`` in the original DiffSim code's orientation: it measures the angle about
``x0 − x1``, i.e. ``φ = −θ``, so a fold that bends one way reads column 0 of the table.
"""

from functools import lru_cache

import torch
import warp as wp

from clothgrad.forces._warp import Arg, ElementKernel, block_targets, element_kernel_apply, warp_types


@lru_cache(maxsize=None)
def _kernel(dtype: torch.dtype) -> ElementKernel:
    T = warp_types(dtype)
    scalar, vec3, mat33 = T.scalar, T.vec3, T.mat33
    mat43 = wp.types.matrix((4, 3), scalar)
    tenth = wp.constant(scalar(0.1))

    @wp.func
    def stiffness(table: wp.array2d(dtype=scalar), row: scalar, column: scalar):
        r = wp.clamp(row, scalar(0.0), scalar(2.0))
        c = wp.clamp(column, scalar(0.0), scalar(4.0))
        r0 = wp.min(int(wp.floor(r)), 1)
        c0 = wp.min(int(wp.floor(c)), 3)
        tr = r - scalar(r0)
        tc = c - scalar(c0)
        value = (
            (scalar(1.0) - tr) * (scalar(1.0) - tc) * table[r0, c0]
            + (scalar(1.0) - tr) * tc * table[r0, c0 + 1]
            + tr * (scalar(1.0) - tc) * table[r0 + 1, c0]
            + tr * tc * table[r0 + 1, c0 + 1]
        )
        return wp.max(value, scalar(0.0))

    @wp.func
    def dihedral_angle(x0: vec3, x1: vec3, x2: vec3, x3: vec3):
        e = x1 - x0
        na = wp.cross(e, x2 - x0)
        nb = wp.cross(x3 - x0, e)
        theta = scalar(0.0)
        if wp.dot(na, na) > scalar(0.0) and wp.dot(nb, nb) > scalar(0.0):
            ua = wp.normalize(na)
            ub = wp.normalize(nb)
            theta = wp.atan2(wp.dot(wp.cross(ua, ub), wp.normalize(e)), wp.dot(ua, ub))
        return theta

    @wp.func
    def write_hinge(
        h: int, c: scalar, gap: scalar, grads: mat43, force: wp.array(dtype=vec3), target: wp.array(dtype=wp.int32),
        jac: wp.array(dtype=mat33),
    ):
        """Forces ``−c (θ − θ̄) ∇θ_i`` of hinge ``h``; its blocks ``−c ∇θ_i ∇θ_jᵀ`` added into
        ``jac`` at their targets."""
        for i in range(4):
            force[4 * h + i] = -c * gap * grads[i]
            for j in range(4):
                wp.atomic_add(jac, target[16 * h + 4 * i + j], -c * wp.outer(grads[i], grads[j]))

    # Warp's generated adjoint of the sixteen unrolled blocks costs ~4× their forward; written
    # out, with φ_i = ∂L/∂f_i and G_ij = ∂L/∂J_ij (read at the block's target): ∂L/∂c =
    # −(θ − θ̄) Σ φ_i·∇θ_i − Σ ∇θ_iᵀ G_ij ∇θ_j, ∂L/∂∇θ_i = −c (θ − θ̄) φ_i − c Σ_j (G_ij + G_jiᵀ) ∇θ_j.
    @wp.func_grad(write_hinge)
    def adjoint_write_hinge(
        h: int, c: scalar, gap: scalar, grads: mat43, force: wp.array(dtype=vec3), target: wp.array(dtype=wp.int32),
        jac: wp.array(dtype=mat33),
    ):
        adj_force = wp.adjoint[force]
        adj_jac = wp.adjoint[jac]
        along = scalar(0.0)  # Σ φ_i·∇θ_i
        quadratic = scalar(0.0)  # Σ ∇θ_iᵀ G_ij ∇θ_j
        adj_grads = mat43()
        for i in range(4):
            phi = adj_force[4 * h + i]
            along += wp.dot(phi, grads[i])
            pulled = -c * gap * phi
            for j in range(4):
                g_ij = adj_jac[target[16 * h + 4 * i + j]]
                g_ji = adj_jac[target[16 * h + 4 * j + i]]
                quadratic += wp.dot(grads[i], g_ij * grads[j])
                pulled -= c * (g_ij * grads[j] + wp.transpose(g_ji) * grads[j])
            adj_grads[i] = pulled
        wp.adjoint[c] += -gap * along - quadratic
        wp.adjoint[gap] += -c * along
        wp.adjoint[grads] += adj_grads

    # the backward pass reads none of the outputs: its replay of the forward skips the writes
    @wp.func_replay(write_hinge)
    def replay_write_hinge(
        h: int, c: scalar, gap: scalar, grads: mat43, force: wp.array(dtype=vec3), target: wp.array(dtype=wp.int32),
        jac: wp.array(dtype=mat33),
    ):
        pass

    @wp.kernel(module="unique")
    def bending(
        x: wp.array(dtype=vec3), lookup_x: wp.array(dtype=vec3), hinges: wp.array2d(dtype=wp.int32),
        rest_length: wp.array(dtype=scalar), rest_area: wp.array(dtype=scalar), rest_angle: wp.array(dtype=scalar),
        row: wp.array(dtype=scalar), table: wp.array2d(dtype=scalar), signed_lookup: int,
        block_target: wp.array(dtype=wp.int32), force: wp.array(dtype=vec3), jac: wp.array(dtype=mat33),
    ):
        h = wp.tid()
        x0 = x[hinges[h, 0]]
        x1 = x[hinges[h, 1]]
        x2 = x[hinges[h, 2]]
        x3 = x[hinges[h, 3]]
        e = x1 - x0
        na = wp.cross(e, x2 - x0)
        nb = wp.cross(x3 - x0, e)
        na2 = wp.dot(na, na)
        nb2 = wp.dot(nb, nb)
        grads = wp.matrix(shape=(4, 3), dtype=scalar)
        theta = scalar(0.0)
        if na2 > scalar(0.0) and nb2 > scalar(0.0):
            elen = wp.length(e)
            ehat = e / elen
            ua = na / wp.sqrt(na2)
            ub = nb / wp.sqrt(nb2)
            theta = wp.atan2(wp.dot(wp.cross(ua, ub), ehat), wp.dot(ua, ub))
            a = na / na2
            b = nb / nb2
            grads[0] = -(wp.dot(x2 - x1, ehat) * a + wp.dot(x3 - x1, ehat) * b)
            grads[1] = wp.dot(x2 - x0, ehat) * a + wp.dot(x3 - x0, ehat) * b
            grads[2] = -elen * a
            grads[3] = -elen * b
        curvature = wp.abs(theta)
        if signed_lookup != 0:
            curvature = -dihedral_angle(
                lookup_x[hinges[h, 0]], lookup_x[hinges[h, 1]], lookup_x[hinges[h, 2]], lookup_x[hinges[h, 3]]
            )
        length = rest_length[h]
        area = rest_area[h]
        ke = stiffness(table, row[h], tenth * curvature * length / area)
        c = ke * length * length / (scalar(4.0) * area)
        write_hinge(h, c, theta - rest_angle[h], grads, force, block_target, jac)

    inputs = (
        Arg(vec3), Arg(vec3), Arg(wp.int32, 2), Arg(scalar), Arg(scalar), Arg(scalar), Arg(scalar), Arg(scalar, 2), None,
        Arg(wp.int32),
    )
    return ElementKernel(bending, inputs, (Arg(vec3), Arg(mat33, summed=True)))


def bending_forces(
    x: torch.Tensor,
    hinges: torch.Tensor,
    rest_length: torch.Tensor,
    rest_area: torch.Tensor,
    rest_angle: torch.Tensor,
    row: torch.Tensor,
    table: torch.Tensor,
    *,
    signed_lookup: bool = False,
    lookup_x: torch.Tensor | None = None,
    block_target: torch.Tensor | None = None,
    block_count: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-hinge bending forces and Gauss–Newton blocks, differentiable in ``x`` and ``table``.

    Args:
        x: Vertex positions [m], [V, 3].
        hinges: ``(x0, x1, x2, x3)`` vertex indices per interior edge, int32 [H, 4].
        rest_length: Material-space edge lengths [m], [H].
        rest_area: Sum of the two faces' material areas [m²], [H].
        rest_angle: Rest dihedral angles [rad], [H].
        row: Row coordinate of the bending table (edge direction / 45°), [H].
        table: Bending table [N·m], [3, 5].
        signed_lookup: Read the stiffness at the signed angle of ``lookup_x`` in DiffSim's
            orientation (module docstring) instead of at |θ|.
        lookup_x: Positions [m], [V, 3], whose angles the signed lookup reads (default ``x``).
        block_target, block_count: The block of ``block_count`` each block ``[h, i, j]`` (at
            ``16 h + 4 i + j``) is added into, int [16 H] (``_warp.block_targets``); ``None``:
            the per-hinge blocks.

    Returns:
        ``(force [H, 4, 3], jacobian)`` in N and N/m: the blocks ``∂f_i/∂x_j`` [H, 4, 4, 3, 3],
        or with ``block_target`` their sums [block_count, 3, 3].
    """
    count = hinges.shape[0]
    target, blocks = block_targets(block_target, block_count, 16 * count, x.device)
    force, jac = element_kernel_apply(
        _kernel(x.dtype), count, [(4 * count, 3), (blocks, 3, 3)],
        x, x if lookup_x is None else lookup_x, hinges, rest_length, rest_area, rest_angle, row, table,
        int(signed_lookup), target,
    )
    return force.view(count, 4, 3), jac if block_target is not None else jac.view(count, 4, 4, 3, 3)
