"""Continuous collision detection, narrow phase (docs/method.md §3; paper §3.3, eqs. 6–7).

A query is four points moving linearly over the step, ``x(t) = (1 − t) x0 + t x1`` with
``t ∈ [0, 1]``; ``x0`` and ``x1`` are float64 tensors of shape [N, 4, 3] [m]:

- vertex–face: rows ``(p, a, b, c)``, a point against the closed triangle ``abc``;
- edge–edge: rows ``(a0, a1, b0, b1)``, closed segment A against closed segment B.

The impact time ``t`` is the **first** time in [0, 1] at which the distance between the two
closed primitives is at most ``thickness`` (exactly touching when ``thickness = 0``). With
``thickness = 0`` it is the first root of the coplanarity cubic
``(x2 − x1) · ((x3 − x1) × (x4 − x1)) = 0`` at which the primitives touch; with
``thickness > 0`` it comes before that root (it is not the cubic's root followed by a proximity
test, as in ARCSim). Misses have ``t = NaN`` (and NaN weights and normals), so ``t`` alone also
says which queries hit.

How (see ``_ccd_kernels.py``): the first touch is a root of one of the query's feature
polynomials (face/lines, point–line, point–point, of degree ≤ 6) or of one of their derivatives
(tangential, sliding or coplanar contact, parallel edges); all such roots in [0, 1], and the end
points, are found by derivative-based root isolation and safeguarded Newton iteration, and each
is checked with the closed-primitive distance at that time, ``<= thickness + 1e-12 · A`` (``A``
the largest absolute coordinate of the query). No contact is missed on the exact benchmark
queries of Wang et al. 2021; a near miss closer than the rounding tolerance is reported as a hit
(a conservative false positive).

``ccd_may_hit`` is the cheap conservative prefilter the detector runs first: it rejects only
queries whose distance provably stays above ``thickness + 1e-9 · A`` over the whole step.

Results are not differentiable; ``impact_time_gradient`` gives ``∂t/∂(x0, x1)``.
"""

import math
from dataclasses import dataclass
from numbers import Real
from typing import Literal

import torch
import warp as wp

import clothgrad.forces._warp as _warp  # initializes Warp once, quietly
from clothgrad.collision._ccd_kernels import EDGE_EDGE, VERTEX_FACE, ccd_kernels
from clothgrad._warp_runtime import run_in_chunks

QueryKind = Literal["vf", "ee"]
_KINDS = {"vf": VERTEX_FACE, "ee": EDGE_EDGE}


@dataclass(frozen=True)
class CCDResult:
    """Impacts of a batch of N CCD queries, and what the collision response needs.

    Attributes:
        hit: Whether the primitives come within the thickness during the step, bool [N].
        t: First impact time (fraction of the step, in [0, 1]), float64 [N]; NaN where no hit.
        weights: Barycentric weights at ``t``, float64 [N, 4], such that
            ``Σ_k weights[:, k] x_k(t)`` is the closest point of A minus the closest point of B:
            vertex–face ``(1, −b1, −b2, −b3)`` with ``b`` the barycentric coordinates of the
            triangle's closest point; edge–edge ``(1 − s, s, −(1 − u), −u)`` with ``s``, ``u``
            the closest points' parameters on A and on B. NaN rows where no hit.
        normal: Unit contact normal at ``t``, float64 [N, 3], pointing from B (triangle, edge
            B) toward A (point, edge A), so ``Σ_k w_k x_k(t) · n >= 0``. It is the separation
            direction when the separation exceeds ``1e-9 · A``; otherwise (touching) the
            triangle's normal or ``e_A × e_B``, oriented against the approach
            (``n · Σ_k w_k (x1_k − x0_k) <= 0``); for degenerate geometry the reversed relative
            velocity; ``(0, 0, 1)`` if all of these vanish. NaN rows where no hit.
    """

    hit: torch.Tensor
    t: torch.Tensor
    weights: torch.Tensor
    normal: torch.Tensor


def _check_queries(x0: torch.Tensor, x1: torch.Tensor) -> None:
    for name, x in (("x0", x0), ("x1", x1)):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, not {type(x).__name__}")
        if x.dtype != torch.float64:
            raise TypeError(f"{name} must be float64, not {x.dtype}")
        if x.dim() != 3 or x.shape[1:] != (4, 3):
            raise ValueError(f"{name} must have shape [N, 4, 3], not {list(x.shape)}")
    if x0.shape != x1.shape:
        raise ValueError(f"x0 and x1 must have the same shape, not {list(x0.shape)} and {list(x1.shape)}")
    if x0.device != x1.device:
        raise ValueError(f"x0 and x1 must be on the same device, not {x0.device} and {x1.device}")
    for name, x in (("x0", x0), ("x1", x1)):
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} contains NaN or infinite coordinates")


def _check_thickness(thickness: float) -> float:
    if isinstance(thickness, bool) or not isinstance(thickness, Real):
        raise TypeError(f"thickness must be a real number, not {type(thickness).__name__}")
    value = float(thickness)
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"thickness must be finite and >= 0, not {value}")
    return value


def _check_kind(kind: str) -> int:
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {sorted(_KINDS)}, not {kind!r}")
    return _KINDS[kind]


def _detect(x0: torch.Tensor, x1: torch.Tensor, kind: QueryKind, thickness: float) -> CCDResult:
    code = _check_kind(kind)
    _check_queries(x0, x1)
    delta = _check_thickness(thickness)
    count, device = x0.shape[0], x0.device
    types = _warp.warp_types(torch.float64)
    hit = torch.zeros(count, dtype=torch.int32, device=device)
    t = torch.empty(count, dtype=torch.float64, device=device)
    weights = torch.empty(count, 4, dtype=torch.float64, device=device)
    normal = torch.empty(count, 3, dtype=torch.float64, device=device)
    if count > 0:
        kernel = ccd_kernels(torch.float64).ccd
        x0, x1 = x0.detach().contiguous(), x1.detach().contiguous()

        def chunk(start: int, stop: int) -> None:
            wp.launch(
                kernel,
                dim=stop - start,
                inputs=[
                    wp.from_torch(x0[start:stop], dtype=types.vec3, return_ctype=True),
                    wp.from_torch(x1[start:stop], dtype=types.vec3, return_ctype=True),
                    code,
                    delta,
                ],
                outputs=[
                    wp.from_torch(hit[start:stop], return_ctype=True),
                    wp.from_torch(t[start:stop], return_ctype=True),
                    wp.from_torch(weights[start:stop], dtype=types.vec4, return_ctype=True),
                    wp.from_torch(normal[start:stop], dtype=types.vec3, return_ctype=True),
                ],
                device=wp.device_from_torch(device),
            )

        # every query writes its own row: the rows split over threads
        run_in_chunks(count, chunk, kernel=kernel, device=device)
    hit = hit.bool()
    miss = ~hit
    t[miss] = math.nan
    weights[miss] = math.nan
    normal[miss] = math.nan
    return CCDResult(hit=hit, t=t, weights=weights, normal=normal)


def ccd_vertex_face_detailed(x0: torch.Tensor, x1: torch.Tensor, *, thickness: float = 0.0) -> CCDResult:
    """First impact of points against triangles moving linearly over a step.

    Args:
        x0: Rows ``(p, a, b, c)`` at the start of the step [m], float64 [N, 4, 3].
        x1: The same rows at the end of the step [m], float64 [N, 4, 3].
        thickness: Impact distance ``δ >= 0`` [m]: a hit is the point within ``δ`` of the
            closed triangle.

    Returns:
        The impacts: hit, first time, barycentric weights and normal at that time.

    Raises:
        TypeError: Non-tensor or non-float64 positions, non-numeric thickness.
        ValueError: Wrong shapes, mismatched devices, NaN/inf coordinates, negative or
            non-finite thickness.
    """
    return _detect(x0, x1, "vf", thickness)


def ccd_edge_edge_detailed(x0: torch.Tensor, x1: torch.Tensor, *, thickness: float = 0.0) -> CCDResult:
    """First impact of pairs of segments moving linearly over a step.

    Args:
        x0: Rows ``(a0, a1, b0, b1)`` (ends of edge A, ends of edge B) at the start of the step
            [m], float64 [N, 4, 3].
        x1: The same rows at the end of the step [m], float64 [N, 4, 3].
        thickness: Impact distance ``δ >= 0`` [m]: a hit is the closed segments within ``δ``.

    Returns:
        The impacts: hit, first time, segment-parameter weights and normal at that time.

    Raises:
        TypeError: Non-tensor or non-float64 positions, non-numeric thickness.
        ValueError: Wrong shapes, mismatched devices, NaN/inf coordinates, negative or
            non-finite thickness.
    """
    return _detect(x0, x1, "ee", thickness)


def ccd_vertex_face(
    x0: torch.Tensor, x1: torch.Tensor, *, thickness: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether and when points hit triangles; see ``ccd_vertex_face_detailed``.

    Returns:
        ``(hit, t)``: bool [N], and the first impact time float64 [N] (NaN where no hit).
    """
    result = _detect(x0, x1, "vf", thickness)
    return result.hit, result.t


def ccd_edge_edge(
    x0: torch.Tensor, x1: torch.Tensor, *, thickness: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether and when segments hit each other; see ``ccd_edge_edge_detailed``.

    Returns:
        ``(hit, t)``: bool [N], and the first impact time float64 [N] (NaN where no hit).
    """
    result = _detect(x0, x1, "ee", thickness)
    return result.hit, result.t


def ccd_may_hit(x0: torch.Tensor, x1: torch.Tensor, kind: QueryKind, *, thickness: float = 0.0) -> torch.Tensor:
    """Conservative prefilter of CCD queries: False only where no impact is possible.

    A query is rejected when lower bounds of the distance of its closed primitives cover the
    whole step above ``thickness + 1e-9 · A`` (``A`` the largest absolute coordinate of the
    query): gaps along fixed separating axes (the coordinate directions, the separation
    direction at a time) and the largest relative displacement, by conservative advancement
    (see ``_ccd_kernels.py``). Rejected queries never come within ``thickness``; kept ones may
    or may not (the full CCD decides). About 0.2 µs per query on one CPU core, against
    5–20 µs for the full CCD.

    Args:
        x0: Rows at the start of the step [m], float64 [N, 4, 3] (as for the CCD functions).
        x1: Rows at the end of the step [m], float64 [N, 4, 3].
        kind: ``"vf"`` (rows ``p, a, b, c``) or ``"ee"`` (rows ``a0, a1, b0, b1``).
        thickness: Impact distance ``δ >= 0`` [m].

    Returns:
        Whether each query may hit, bool [N].

    Raises:
        TypeError, ValueError: Invalid positions, kind or thickness.
    """
    code = _check_kind(kind)
    _check_queries(x0, x1)
    delta = _check_thickness(thickness)
    keep = torch.zeros(x0.shape[0], dtype=torch.int32, device=x0.device)
    if x0.shape[0] > 0:
        vec3 = _warp.warp_types(torch.float64).vec3
        wp.launch(
            ccd_kernels(torch.float64).prefilter,
            dim=x0.shape[0],
            inputs=[
                wp.from_torch(x0.detach().contiguous(), dtype=vec3),
                wp.from_torch(x1.detach().contiguous(), dtype=vec3),
                code,
                delta,
            ],
            outputs=[wp.from_torch(keep)],
            device=wp.device_from_torch(x0.device),
        )
    return keep.bool()


def impact_time_gradient(
    x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor, kind: QueryKind, *, thickness: float = 0.0
) -> torch.Tensor:
    """Derivative of the impact time with respect to the start and end positions.

    With ``thickness = 0``, ``t`` is a root of the coplanarity cubic and this is the paper's
    eqs. 6–7 chained through the cubic's coefficients. With ``thickness > 0``, ``t`` solves
    ``D(t) = δ`` (the distance reaching the thickness) and this is the implicit-function
    derivative of that equation. Both assume a transversal impact at ``t`` (the defining
    function crosses zero with a non-zero slope): tangential contacts give infinite or NaN
    values. Where the primitives already touch (or are closer than ``δ``) at ``t = 0`` the
    impact time stays 0 under small perturbations, but this returns the derivative of the
    defining equation's root all the same.
    With ``thickness = 0`` it is built from differentiable torch operations (second
    derivatives are available); with ``thickness > 0`` the weights and normal at ``t`` enter as
    constants.

    Args:
        x0: Rows at the start of the step [m], float64 [N, 4, 3] (as for the CCD functions).
        x1: Rows at the end of the step [m], float64 [N, 4, 3].
        t: Impact times from the CCD with the same thickness, float64 [N]; NaN rows (misses)
            give NaN gradients.
        kind: ``"vf"`` (rows ``p, a, b, c``) or ``"ee"`` (rows ``a0, a1, b0, b1``).
        thickness: The thickness ``δ >= 0`` [m] the CCD ran with.

    Returns:
        ``∂t/∂x0`` at ``[:, 0]`` and ``∂t/∂x1`` at ``[:, 1]`` [1/m], float64 [N, 2, 4, 3].

    Raises:
        TypeError, ValueError: Invalid positions, times, kind or thickness.
    """
    code = _check_kind(kind)
    _check_queries(x0, x1)
    delta = _check_thickness(thickness)
    if not isinstance(t, torch.Tensor) or t.dtype != torch.float64:
        raise TypeError("t must be a float64 torch.Tensor")
    if t.shape != (x0.shape[0],) or t.device != x0.device:
        raise ValueError(f"t must have shape [{x0.shape[0]}] on {x0.device}, not {list(t.shape)} on {t.device}")
    s = t[:, None, None]
    x = (1.0 - s) * x0 + s * x1
    velocity = x1 - x0
    if delta == 0.0:
        # Paper eqs. 6–7: for f(t) = a t³ + b t² + c t + d (the coplanarity cubic),
        # ∂t/∂(a, b, c, d) = −(t³, t², t, 1) / f'(t). Chaining through the coefficients,
        # Σ_m ∂t/∂coef_m · ∂coef_m/∂x = −(Σ_m t^m ∂coef_m/∂x) / f'(t) = −(∂f/∂x at fixed t) / f'(t),
        # and with y_k = (1 − t) x0_k + t x1_k, ∂f/∂x0_k = (1 − t) ∂f/∂y_k, ∂f/∂x1_k = t ∂f/∂y_k.
        # f = r2 · (r3 × r4), r_j = y_j − y_1: ∂f/∂r2 = r3 × r4, ∂f/∂r3 = r4 × r2, ∂f/∂r4 = r2 × r3.
        r2, r3, r4 = (x[:, j] - x[:, 0] for j in (1, 2, 3))
        df_dr = torch.stack(
            [torch.linalg.cross(r3, r4), torch.linalg.cross(r4, r2), torch.linalg.cross(r2, r3)], dim=1
        )
        df_dy = torch.cat([-df_dr.sum(dim=1, keepdim=True), df_dr], dim=1)
    else:
        # D(x(t)) = δ with D the closed-primitive distance. By the envelope theorem, at a unique
        # closest pair with D > 0, ∂D/∂y_k = w_k n (weights w, unit normal n at t), so
        # ∂t/∂x = −(∂D/∂x at fixed t) / (dD/dt), dD/dt = n · Σ_k w_k (x1_k − x0_k).
        weights, normal = _proximity(x0, x1, t, code)
        df_dy = weights[:, :, None] * normal[:, None, :]
    slope = (df_dy * velocity).sum(dim=(1, 2))
    dt_dy = -df_dy / slope[:, None, None]
    return torch.stack([(1.0 - s) * dt_dy, s * dt_dy], dim=1)


def _proximity(x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor, code: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights [N, 4] and normal [N, 3] of the closest points at times ``t`` (as in CCDResult)."""
    count, device = x0.shape[0], x0.device
    types = _warp.warp_types(torch.float64)
    weights = torch.empty(count, 4, dtype=torch.float64, device=device)
    normal = torch.empty(count, 3, dtype=torch.float64, device=device)
    if count > 0:
        kernel = ccd_kernels(torch.float64).proximity
        wp.launch(
            kernel,
            dim=count,
            inputs=[
                wp.from_torch(x0.detach().contiguous(), dtype=types.vec3),
                wp.from_torch(x1.detach().contiguous(), dtype=types.vec3),
                wp.from_torch(torch.nan_to_num(t.detach(), nan=0.0).contiguous()),
                code,
            ],
            outputs=[
                wp.from_torch(weights, dtype=types.vec4),
                wp.from_torch(normal, dtype=types.vec3),
            ],
            device=wp.device_from_torch(device),
        )
    miss = torch.isnan(t)
    weights[miss] = math.nan
    normal[miss] = math.nan
    return weights, normal
