"""Warp force kernels against the plain-torch references of tests/forces/reference.py."""

from __future__ import annotations

import pytest
import torch

from clothgrad.forces.bending import bending_forces
from clothgrad.forces.stretching import stretching_forces
from clothgrad.forces.wind import wind_forces
from clothgrad.model import Model

from conftest import hanging_sheet
from forces import reference as ref

F64 = torch.float64


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(hanging_sheet(3), dtype=F64, device=torch.device("cpu"))


def deformed(model: Model, scale: float, noise: float, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = model.initial_x * scale
    return x + noise * torch.randn(x.shape, generator=g, dtype=F64)


def stretch_args(model):
    return model.face_indices_i32, model.face_weight_u, model.face_weight_v, model.face_area


def table(model) -> torch.Tensor:
    return torch.tensor(model.material.stretching, dtype=F64)


@pytest.mark.parametrize("tabulated", [False, True])
def test_stretching_force_is_minus_energy_gradient(model, tabulated):
    """Stretching forces equal −∂E/∂x of the energy with k held at the current strain."""
    x = deformed(model, 1.05, 0.01)
    faces, wu, wv, area = stretch_args(model)
    force, _ = stretching_forces(x, faces, wu, wv, area, table(model), tabulated=tabulated)
    k = ref.stretching_coefficients_at(x, faces, wu, wv, table(model), tabulated=tabulated)
    xr = x.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(ref.stretching_energy(xr, faces, wu, wv, area, k), xr)
    total = torch.zeros_like(x).index_add_(0, model.face_indices.reshape(-1), force.reshape(-1, 3))
    torch.testing.assert_close(total, -grad, rtol=1e-12, atol=1e-12 * grad.abs().max().item())


def test_stretching_blocks_are_the_psd_hessian(model):
    """Blocks = −(true Hessian − the dropped G01 geometric term) when G00, G11 >= 0."""
    x = deformed(model, 1.08, 0.001)
    faces, wu, wv, area = stretch_args(model)
    _, jac = stretching_forces(x, faces, wu, wv, area, table(model))
    k = ref.stretching_coefficients_at(x, faces, wu, wv, table(model))
    xu, xv = ref.deformation_columns(x, faces, wu, wv)
    assert bool((((xu * xu).sum(-1) > 1) & ((xv * xv).sum(-1) > 1)).all()), "test needs stretched faces"
    g01 = 0.5 * (xu * xv).sum(-1)
    eye = torch.eye(3, dtype=F64)
    for f in range(model.face_count):
        corners = x[model.face_indices[f]].clone()

        def face_energy(c, f=f):
            xf = x.clone()
            xf[model.face_indices[f]] = c.reshape(3, 3)
            return ref.stretching_energy(xf[model.face_indices[f : f + 1]].reshape(3, 3), torch.arange(3)[None],
                                         wu[f : f + 1], wv[f : f + 1], area[f : f + 1], k[f : f + 1])

        hess = torch.autograd.functional.hessian(face_energy, corners.reshape(-1)).reshape(3, 3, 3, 3)
        hess = hess.permute(0, 2, 1, 3)  # [a, b, i, j]
        dropped = area[f] * k[f, 3] * g01[f] * (torch.outer(wu[f], wv[f]) + torch.outer(wv[f], wu[f]))
        expected = -(hess - dropped[:, :, None, None] * eye)
        torch.testing.assert_close(jac[f], expected, rtol=1e-10, atol=1e-10 * hess.abs().max().item())


@pytest.mark.parametrize("scale", [1.05, 0.97])  # stretched, and compressed (clamped geometric terms)
@pytest.mark.parametrize("tabulated", [False, True])
def test_stretching_kernel_gradcheck(model, tabulated, scale):
    """The stretching kernel's adjoint (the blocks' written out, the lookup's Warp's) matches
    finite differences, forces and blocks, in every floating-point input: positions, table,
    the rest-shape weights and the areas."""
    x = deformed(model, scale, 0.01).requires_grad_(True)
    t = table(model).requires_grad_(True)
    faces, wu, wv, area = stretch_args(model)
    wu, wv, area = (a.clone().requires_grad_(True) for a in (wu, wv, area))
    fn = lambda x, t, wu, wv, area: stretching_forces(x, faces, wu, wv, area, t, tabulated=tabulated)  # noqa: E731
    # fast_mode checks random projections of the Jacobian (the 30³ grid makes full mode slow)
    assert torch.autograd.gradcheck(fn, (x, t, wu, wv, area), eps=1e-7, atol=1e-5, rtol=1e-6, fast_mode=tabulated)


def bend_args(model):
    return (model.hinge_indices, model.hinge_rest_length, model.hinge_rest_area, model.hinge_rest_angle,
            model.hinge_row, torch.tensor(model.material.bending, dtype=F64))


@pytest.mark.parametrize("signed", [False, True])
def test_bending_against_autograd_of_dihedral_angle(model, signed):
    """Bending forces and Gauss–Newton blocks match the reference built on autograd of θ (the
    signed lookup reads the angles of other positions, as DiffSim's cached geometry)."""
    x = deformed(model, 1.0, 0.02)
    lookup_x = deformed(model, 1.0, 0.02, seed=5) if signed else None
    args = bend_args(model)
    force, jac = bending_forces(x, *args, signed_lookup=signed, lookup_x=lookup_x)
    ref_force, ref_jac = ref.bending_reference(x, *args, signed=signed, lookup_x=lookup_x)
    torch.testing.assert_close(force, ref_force, rtol=1e-9, atol=1e-9 * ref_force.abs().max().item())
    torch.testing.assert_close(jac, ref_jac, rtol=1e-9, atol=1e-9 * ref_jac.abs().max().item())
    assert ref_force.abs().max() > 0


def test_dihedral_angle_of_a_right_angle_fold():
    """A hinge folded by 90° has |θ| = π/2, and the sign flips with the fold direction."""
    hinge = torch.tensor([[0, 1, 2, 3]], dtype=torch.int32)
    base = [[0, 0, 0], [1, 0, 0], [0.5, 1, 0]]
    up = torch.tensor(base + [[0.5, 0, 1]], dtype=F64)
    down = torch.tensor(base + [[0.5, 0, -1]], dtype=F64)
    theta_up = ref.dihedral_angle(up, hinge)
    theta_down = ref.dihedral_angle(down, hinge)
    torch.testing.assert_close(theta_up.abs(), torch.tensor([torch.pi / 2], dtype=F64))
    torch.testing.assert_close(theta_down, -theta_up)


def test_bending_kernel_gradcheck(model):
    """The bending kernel's adjoint (the blocks' written out, the angle's and lookup's Warp's)
    matches finite differences in x, the table and the rest lengths, areas and angles."""
    x = deformed(model, 1.0, 0.02).requires_grad_(True)
    hinges, length, area, angle, row, tab = bend_args(model)
    tab, length, area, angle = (a.clone().requires_grad_(True) for a in (tab, length, area, angle))
    fn = lambda x, t, length, area, angle: bending_forces(x, hinges, length, area, angle, row, t)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (x, tab, length, area, angle), eps=1e-7, atol=1e-9, rtol=1e-6)


def wind_inputs(model, seed=3):
    g = torch.Generator().manual_seed(seed)
    x = deformed(model, 1.0, 0.02)
    v = 0.3 * torch.randn(x.shape, generator=g, dtype=F64)
    return x, v, torch.tensor([2.0, 4.0, -1.0], dtype=F64), torch.tensor(1.2, dtype=F64), torch.tensor(0.3, dtype=F64)


def test_wind_force_and_velocity_jacobian(model):
    """Wind forces match the reference; blocks equal the exact ∂f/∂v from autograd."""
    x, v, w, rho, cd = wind_inputs(model)
    faces, area = model.face_indices_i32, model.face_area
    force, jac = wind_forces(x, v, faces, area, w, rho, cd)
    torch.testing.assert_close(force, ref.wind_reference(x, v, faces, area, w, rho, cd), rtol=1e-12, atol=1e-14)
    for f in range(model.face_count):
        def face_force(vf, f=f):
            vv = v.clone()
            vv[model.face_indices[f]] = vf
            return ref.wind_reference(x, vv, faces[f : f + 1], area[f : f + 1], w, rho, cd)[0]

        exact = torch.autograd.functional.jacobian(face_force, v[model.face_indices[f]])  # [a, i, b, j]
        torch.testing.assert_close(jac[f], exact.permute(0, 2, 1, 3), rtol=1e-12, atol=1e-14)


def test_wind_without_jacobian_has_zero_blocks(model):
    """DiffSim's wind (with_jacobian=False) leaves the matrix blocks zero, forces unchanged."""
    x, v, w, rho, cd = wind_inputs(model)
    f1, _ = wind_forces(x, v, model.face_indices_i32, model.face_area, w, rho, cd)
    f2, j2 = wind_forces(x, v, model.face_indices_i32, model.face_area, w, rho, cd, with_jacobian=False)
    assert torch.equal(f1, f2) and not j2.any()


def test_wind_kernel_gradcheck(model):
    """The wind kernel's adjoint matches finite differences in x, v, wind, density and drag."""
    inputs = [t.clone().requires_grad_(True) for t in wind_inputs(model)]
    fn = lambda x, v, w, r, c: wind_forces(x, v, model.face_indices_i32, model.face_area, w, r, c)  # noqa: E731
    assert torch.autograd.gradcheck(fn, tuple(inputs), eps=1e-7, atol=1e-8, rtol=1e-6)


def _pattern_targets(model: Model) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The model's block targets of the face [9F] and hinge [16H] blocks, and the block count."""
    return model.face_block_target, model.hinge_block_target, model.pattern.block_count


def _scatter_sum(blocks: torch.Tensor, target: torch.Tensor, count: int) -> torch.Tensor:
    """Per-element blocks summed into ``count`` blocks in element order (a CSR scatter-sum)."""
    flat = blocks.reshape(-1, 3, 3)
    order = torch.argsort(target.long(), stable=True)
    total = torch.zeros(count, 3, 3, dtype=flat.dtype)
    for k in order.tolist():  # one at a time: exactly the order of a row of the CSR product
        total[target[k]] += flat[k]
    return total


def _summed_cases(model: Model):
    """(name, per-element call, summed call, the per-element output's targets) of each kernel."""
    face_target, hinge_target, count = _pattern_targets(model)
    faces, wu, wv, area = stretch_args(model)
    x = deformed(model, 1.05, 0.01)
    x_bent = deformed(model, 1.0, 0.02)
    wind_x, v, w, rho, cd = wind_inputs(model)
    cases = []
    for tabulated in (False, True):
        call = lambda **kw: stretching_forces(x, faces, wu, wv, area, table(model), tabulated=tabulated, **kw)  # noqa: E731
        cases.append((f"stretching tabulated={tabulated}", call, face_target))
    cases.append(("bending", lambda **kw: bending_forces(x_bent, *bend_args(model), **kw), hinge_target))
    cases.append(("wind", lambda **kw: wind_forces(wind_x, v, faces, area, w, rho, cd, **kw), face_target))
    return cases, count


def test_summed_blocks_equal_the_scatter_sum_bit_for_bit(model):
    """With ``block_target`` each kernel adds its blocks into the pattern's blocks: on the CPU in
    element order, so the sums equal a scatter-sum of the per-element blocks sorted by element
    bit for bit (the simulator's trajectories did not change by a bit when assembly moved into
    the kernels); the forces are the same."""
    cases, count = _summed_cases(model)
    for name, call, target in cases:
        force, per_element = call()
        summed_force, summed = call(block_target=target, block_count=count)
        assert summed.shape == (count, 3, 3), name
        assert torch.equal(summed, _scatter_sum(per_element, target, count)), name
        assert torch.equal(summed_force, force), name
        assert summed.abs().max() > 0, name


def test_summed_blocks_gradcheck(model):
    """The adjoints read each block's gradient at its target (blocks shared by several
    elements): finite differences agree for the summed stretching, bending and wind blocks."""
    face_target, hinge_target, count = _pattern_targets(model)
    faces, wu, wv, area = stretch_args(model)
    x = deformed(model, 1.05, 0.01).requires_grad_(True)
    t = table(model).requires_grad_(True)
    stretch = lambda x, t: stretching_forces(x, faces, wu, wv, area, t, block_target=face_target, block_count=count)  # noqa: E731
    assert torch.autograd.gradcheck(stretch, (x, t), eps=1e-7, atol=1e-5, rtol=1e-6)
    hinges, length, rest_area, angle, row, tab = bend_args(model)
    xb = deformed(model, 1.0, 0.02).requires_grad_(True)
    tab = tab.clone().requires_grad_(True)
    bend = lambda x, t: bending_forces(  # noqa: E731
        x, hinges, length, rest_area, angle, row, t, block_target=hinge_target, block_count=count
    )
    assert torch.autograd.gradcheck(bend, (xb, tab), eps=1e-7, atol=1e-9, rtol=1e-6)
    wind_in = [a.clone().requires_grad_(True) for a in wind_inputs(model)]
    wind = lambda x, v, w, r, c: wind_forces(  # noqa: E731
        x, v, faces, area, w, r, c, block_target=face_target, block_count=count
    )
    assert torch.autograd.gradcheck(wind, tuple(wind_in), eps=1e-7, atol=1e-8, rtol=1e-6)


def test_block_target_is_checked(model):
    """A block target of the wrong length, out of range, or without a block count is refused
    before the kernel runs."""
    faces, wu, wv, area = stretch_args(model)
    x = deformed(model, 1.0, 0.0)
    call = lambda **kw: stretching_forces(x, faces, wu, wv, area, table(model), **kw)  # noqa: E731
    target, count = model.face_block_target, model.pattern.block_count
    with pytest.raises(ValueError, match="must have shape"):
        call(block_target=target[:-1], block_count=count)
    with pytest.raises(ValueError, match="out of range"):
        call(block_target=target, block_count=int(target.max()))
    with pytest.raises(ValueError, match="needs the block count"):
        call(block_target=target)
