"""Warp kernels of the continuous collision detection narrow phase (docs/method.md §3).

One thread per query. A query is four moving points, rows ``X0`` at ``t = 0`` and ``X1`` at
``t = 1`` (``X(t) = (1 − t) X0 + t X1``): vertex–face ``(p, a, b, c)`` or edge–edge
``(a0, a1, b0, b1)``. The impact time is the first ``t ∈ [0, 1]`` with ``D(t) <= δ``, ``D`` the
distance between the closed primitives and ``δ`` the thickness.

Why the candidate times are complete: at the first touch ``t*`` (if ``t* > 0``) the closest
point lies in the relative interior of one *feature* (face / two lines, point–line, point–point)
and the distance to that feature's affine hull equals ``δ``. So ``t*`` is a root of the feature
polynomial ``g`` (``δ = 0``: the coplanarity cubic for the face or the two lines; otherwise
``g = dist² · norm² − δ² · norm²``, of degree 2, 4 or 6). Simple roots are isolated between the
roots of ``g'`` (found recursively, down to a linear polynomial) and refined by safeguarded
Newton iteration. Every evaluation re-expands ``g`` around the current time from the positions
there, and signs come from a sign-equivalent function of those positions (``dist_plane − δ``
for the face or the lines), computed exactly as the distance check computes that feature's
distance, so a root returned on the inside of ``D = δ`` also passes that check. Multiple roots
(tangential contact, sliding, coplanar motion, parallel edges, where ``g >= 0`` touches zero)
are roots of some derivative of ``g``: every root of every derivative in ``[0, 1]`` is a
candidate too, as are ``t = 0`` and ``t = 1``. Each candidate is accepted iff the distance of
the closed primitives there is at most ``δ + tol``, ``tol`` a relative rounding tolerance; the
earliest accepted candidate is the impact time. A feature whose polynomial is certified
positive on ``[0, 1]`` (all Bernstein coefficients above a rounding margin) is skipped, and so is
one certified positive on ``[0, t]`` once a candidate at ``t`` was accepted (its roots could only
come later); with ``δ = 0`` a sign-definite coplanarity cubic proves a miss at once.

The prefilter ``may_hit`` is a cheap conservative test run before the full CCD (by the detector,
inside its broad-phase traversal): it returns False only when a lower bound of ``D(t)`` over the
whole step exceeds ``δ + PREFILTER_RTOL · A``, far above the CCD's own acceptance tolerance. Two
bounds, each valid over the rest of the step from a time ``t``:

- a fixed separating axis ``m`` (unit; first the six coordinate directions from ``t = 0``, then
  the separation direction at ``t``):
  ``D(t') >= G(t') = min_A m · x(t') − max_B m · x(t')``, a concave function of ``t'`` (the
  projections are linear in ``t'``): it stays above the limit on ``[t, 1]`` if it is above it at
  both ends, and otherwise lies above its chord;
- relative motion: ``D`` changes at most at rate ``b = max_A |d_i − d_r| + max_B |d_j − d_r|``
  (``d`` the displacements, ``r`` any of the four vertices; the weights of each side sum to
  one), so ``D(t') >= G(t) − (t' − t) b``.

Advancing ``t`` to the first time either bound could reach the limit (conservative
advancement), a query is rejected once ``[0, 1]`` is covered. Both bounds hold for the exact
distance whatever the axis (a rounding-noise axis only weakens them), so no pair that comes
within ``δ`` is ever rejected.
"""

from functools import lru_cache
from typing import Any, NamedTuple

import torch
import warp as wp

from clothgrad.forces._warp import warp_types

VERTEX_FACE = 0
"""Query kind: rows ``(p, a, b, c)``, a point against a triangle."""
EDGE_EDGE = 1
"""Query kind: rows ``(a0, a1, b0, b1)``, segment A against segment B."""

DISTANCE_RTOL = 1e-12
"""Accept a candidate time when ``D(t) <= δ + DISTANCE_RTOL · A``, ``A`` the largest absolute
coordinate of the query: positions at ``t`` carry rounding errors of a few ``1e-16 · A``."""
MARGIN_RTOL = 1e-9
"""A feature polynomial of length-degree ``k`` is skipped only if its Bernstein coefficients all
exceed ``MARGIN_RTOL · L^k``, with ``L`` bounding its inputs: far above the coefficients'
rounding errors (``~1e-15 · L^k``), so no root is ever skipped."""
PREFILTER_RTOL = 1e-9
"""The prefilter rejects a query only if a lower bound of its distance over the step exceeds
``δ + PREFILTER_RTOL · A``: the bound's rounding errors (``~1e-15 · A``) and the CCD's acceptance
tolerance (``DISTANCE_RTOL · A``) are both far below that margin."""
SEPARATION_RTOL = 1e-9
"""The contact normal is the separation direction when the separation exceeds
``SEPARATION_RTOL · A`` (otherwise that direction is rounding noise)."""

_TRIPLE = 0  # u · (v × w): the face and the point, or the two lines
_POINT_LINE = 1  # point u relative to a line of direction v
_POINT_POINT = 2  # point u relative to a point
_CANDIDATE_CAPACITY = 21  # 6 + 5 + ... + 1 roots over the derivative levels of a sextic
_ADVANCE_STEPS = 16  # prefilter steps before giving up (the CCD then decides)
_ROOT_ITERATIONS = 100  # Newton converges in a few; pure bisection needs ~60 to reach 1e-18


class CCDKernels(NamedTuple):
    """The Warp kernels (and the prefilter function) of one floating dtype.

    Attributes:
        ccd: ``ccd(x0, x1, kind, thickness, hit, toi, weights, normal)`` finds the first impact
            of each query.
        proximity: ``proximity(x0, x1, toi, kind, weights, normal)`` evaluates the closest
            points at given times.
        prefilter: ``prefilter(x0, x1, kind, thickness, keep)`` writes ``may_hit`` of each
            query (1 or 0).
        may_hit: The ``wp.func`` ``may_hit(kind, x0, x1, thickness) -> bool`` (``x0``, ``x1``
            4×3 matrices of rows), False only for queries proven never to come within the
            thickness; for use inside other kernels.
    """

    ccd: Any
    proximity: Any
    prefilter: Any
    may_hit: Any


@lru_cache(maxsize=None)
def ccd_kernels(dtype: torch.dtype) -> CCDKernels:
    """The CCD, proximity and prefilter kernels for one torch floating dtype."""
    T = warp_types(dtype)
    scalar, vec3, vec4 = T.scalar, T.vec3, T.vec4
    mat43 = wp.types.matrix((4, 3), scalar)
    vec7 = wp.types.vector(7, scalar)
    vec_cand = wp.types.vector(_CANDIDATE_CAPACITY, scalar)
    distance_rtol = wp.constant(scalar(DISTANCE_RTOL))
    margin_rtol = wp.constant(scalar(MARGIN_RTOL))
    separation_rtol = wp.constant(scalar(SEPARATION_RTOL))
    prefilter_rtol = wp.constant(scalar(PREFILTER_RTOL))
    margin_absolute_share = wp.constant(scalar(1e-3))
    sliver_rtol = wp.constant(scalar(1e-9))
    time_tolerance = wp.constant(scalar(1e-18))
    probe_step = wp.constant(scalar(1e-17))

    # ---- positions and features ------------------------------------------------------------

    @wp.func
    def positions_at(x0: mat43, x1: mat43, t: scalar):
        return (scalar(1.0) - t) * x0 + t * x1

    @wp.func
    def feature_vectors(kind: int, feature: int, x: mat43):
        """Feature type and relative vectors (u, v, w) of one feature of the query at x."""
        ftype = int(_POINT_POINT)
        zero = vec3()
        u = zero
        v = zero
        w = zero
        if kind == VERTEX_FACE:
            # rows p, a, b, c: face; edges ab, bc, ca; vertices a, b, c
            if feature == 0:
                ftype = _TRIPLE
                u = x[0] - x[1]
                v = x[2] - x[1]
                w = x[3] - x[1]
            elif feature < 4:
                ftype = _POINT_LINE
                i = feature
                j = i % 3 + 1
                u = x[0] - x[i]
                v = x[j] - x[i]
            else:
                u = x[0] - x[feature - 3]
        else:
            # rows a0, a1, b0, b1: lines; endpoints against the other line; endpoint pairs
            if feature == 0:
                ftype = _TRIPLE
                u = x[2] - x[0]
                v = x[1] - x[0]
                w = x[3] - x[2]
            elif feature < 5:
                ftype = _POINT_LINE
                point = feature - 1  # a0, a1 against line B; b0, b1 against line A
                origin = wp.where(point < 2, 2, 0)
                u = x[point] - x[origin]
                v = x[origin + 1] - x[origin]
            else:
                pair = feature - 5
                u = x[pair // 2] - x[2 + pair % 2]
        return ftype, u, v, w

    # ---- polynomials: c[k] is the coefficient of t^k -------------------------------------

    @wp.func
    def certainly_positive(c: vec7, degree: int, margin: scalar):
        """True if every Bernstein coefficient on [0, 1] exceeds margin (so p > margin there).

        b_i = Σ_k C(i, k) a_k with a_k = c_k / C(n, k), summed by Pascal's rule."""
        a = vec7()
        binomial = scalar(1.0)
        for k in range(degree + 1):
            a[k] = c[k] / binomial
            binomial = binomial * scalar(degree - k) / scalar(k + 1)
        for j in range(1, degree + 1):
            for ii in range(degree - j + 1):
                i = degree - ii
                a[i] = a[i] + a[i - 1]
        positive = bool(True)
        for i in range(degree + 1):
            if a[i] <= margin:
                positive = False
        return positive

    @wp.func
    def rescaled(c: vec7, degree: int, end: scalar):
        """Coefficients of p(s · end) in s (so [0, 1] in s is [0, end] in t)."""
        scaled = vec7()
        power = scalar(1.0)
        for k in range(degree + 1):
            scaled[k] = c[k] * power
            power = power * end
        return scaled

    @wp.func
    def square_quadratic(q0: vec3, q1: vec3, q2: vec3):
        """Coefficients of |q0 + t q1 + t² q2|² (degree 4)."""
        m = vec7()
        m[0] = wp.dot(q0, q0)
        m[1] = scalar(2.0) * wp.dot(q0, q1)
        m[2] = wp.dot(q1, q1) + scalar(2.0) * wp.dot(q0, q2)
        m[3] = scalar(2.0) * wp.dot(q1, q2)
        m[4] = wp.dot(q2, q2)
        return m

    @wp.func
    def feature_poly(
        ftype: int, u0: vec3, du: vec3, v0: vec3, dv: vec3, w0: vec3, dw: vec3, delta: scalar
    ):
        """Feature polynomial g (coefficients, degree, length-degree) for u(t) = u0 + t du, ..."""
        c = vec7()
        degree = int(2)
        length_degree = int(2)
        if ftype == _TRIPLE:
            # n(t) = v × w, f(t) = u · n: the coplanarity cubic (paper eq. 6)
            n0 = wp.cross(v0, w0)
            n1 = wp.cross(v0, dw) + wp.cross(dv, w0)
            n2 = wp.cross(dv, dw)
            f = vec4(wp.dot(u0, n0), wp.dot(u0, n1) + wp.dot(du, n0), wp.dot(u0, n2) + wp.dot(du, n1), wp.dot(du, n2))
            if delta == scalar(0.0):
                for k in range(4):
                    c[k] = f[k]
                degree = 3
                length_degree = 3
            else:
                m = square_quadratic(n0, n1, n2)
                for i in range(4):
                    for j in range(4):
                        c[i + j] = c[i + j] + f[i] * f[j]
                for k in range(5):
                    c[k] = c[k] - delta * delta * m[k]
                degree = 6
                length_degree = 6
        elif ftype == _POINT_LINE:
            # |u × v|² − δ² |v|²
            c = square_quadratic(wp.cross(u0, v0), wp.cross(u0, dv) + wp.cross(du, v0), wp.cross(du, dv))
            c[0] = c[0] - delta * delta * wp.dot(v0, v0)
            c[1] = c[1] - delta * delta * scalar(2.0) * wp.dot(v0, dv)
            c[2] = c[2] - delta * delta * wp.dot(dv, dv)
            degree = 4
            length_degree = 4
        else:
            # |u|² − δ²
            c[0] = wp.dot(u0, u0) - delta * delta
            c[1] = scalar(2.0) * wp.dot(u0, du)
            c[2] = wp.dot(du, du)
        return c, degree, length_degree

    @wp.func
    def plane_distance(u: vec3, v: vec3, w: vec3):
        """|u · (v × w)| / |v × w|, the distance of u from the plane spanned by v and w.

        The single formula behind both the face/lines feature test and the distance check."""
        n = wp.cross(v, w)
        return wp.abs(wp.dot(u, n)) / wp.length(n)

    @wp.func
    def feature_direct(ftype: int, u: vec3, v: vec3, w: vec3, delta: scalar):
        """A function with the sign of g (negative: closer than δ to the feature's hull)."""
        value = scalar(0.0)
        if ftype == _TRIPLE:
            if delta == scalar(0.0):
                value = wp.dot(u, wp.cross(v, w))
            else:
                value = plane_distance(u, v, w) - delta
        elif ftype == _POINT_LINE:
            value = wp.length(wp.cross(u, v)) - delta * wp.length(v)
        else:
            value = wp.length(u) - delta
        return value

    @wp.func
    def level_value(
        kind: int, feature: int, order: int, x0: mat43, x1: mat43, du: vec3, dv: vec3, dw: vec3,
        delta: scalar, t: scalar,
    ):
        """(A value with the sign of g^(order)(t), the Newton step for g^(order) at t).

        The polynomial is re-expanded around t (Taylor coefficients from the positions at t), so
        rounding errors stay relative to the local magnitudes, not to the coefficients at
        t = 0. At order 0 the sign comes from the direct, better conditioned function."""
        ftype, u, v, w = feature_vectors(kind, feature, positions_at(x0, x1, t))
        c, degree, length_degree = feature_poly(ftype, u, du, v, dv, w, dw, delta)
        value = c[order]
        if order == 0:
            value = feature_direct(ftype, u, v, w, delta)
        # g^(order)(t + τ) / order! = c[order] + (order + 1) c[order + 1] τ + ...
        return value, -c[order] / (scalar(order + 1) * c[order + 1])

    @wp.func
    def interval_root(
        kind: int, feature: int, order: int, x0: mat43, x1: mat43, du: vec3, dv: vec3, dw: vec3,
        delta: scalar, lo_in: scalar, hi_in: scalar, f_lo: scalar, f_hi: scalar,
    ):
        """(found, root) of a function monotone on [lo, hi] with end values f_lo, f_hi.

        Safeguarded Newton (rtsafe): a Newton step when it stays inside the bracket and at
        least halves the previous step, a bisection otherwise. A root of g itself is returned
        on the negative side (within the thickness), probing outward from the converged
        iterate, so that the distance check agrees with the feature test."""
        found = int(0)
        root = lo_in
        if f_lo == scalar(0.0):
            found = 1
        elif f_hi == scalar(0.0):
            found = 1
            root = hi_in
        elif (f_lo < scalar(0.0)) != (f_hi < scalar(0.0)):
            found = 1
            lo_negative = f_lo < scalar(0.0)
            lo = lo_in
            hi = hi_in
            t = scalar(0.5) * (lo + hi)
            value = scalar(0.0)
            previous_step = hi - lo
            for iteration in range(_ROOT_ITERATIONS):
                value, newton = level_value(kind, feature, order, x0, x1, du, dv, dw, delta, t)
                if value == scalar(0.0):
                    break
                if (value < scalar(0.0)) == lo_negative:
                    lo = t
                else:
                    hi = t
                target = t + newton
                if target > lo and target < hi and wp.abs(newton) <= scalar(0.5) * previous_step:
                    previous_step = wp.abs(newton)
                else:
                    target = scalar(0.5) * (lo + hi)
                    previous_step = hi - lo
                if target == t or previous_step <= time_tolerance:
                    break
                t = target
            if order == 0 and value > scalar(0.0):
                # step toward the negative end, doubling, until the sign flips (or the end)
                negative_end = wp.where(lo_negative, lo, hi)
                step = wp.where(lo_negative, -probe_step, probe_step)
                probe = negative_end
                for doubling in range(64):
                    candidate = t + step
                    if (candidate <= lo) or (candidate >= hi):
                        break
                    probe_value, probe_newton = level_value(kind, feature, order, x0, x1, du, dv, dw, delta, candidate)
                    if probe_value <= scalar(0.0):
                        probe = candidate
                        break
                    step = scalar(2.0) * step
                t = probe
            root = t
        return found, root

    @wp.func
    def feature_candidates(
        kind: int, feature: int, degree: int, x0: mat43, x1: mat43, du: vec3, dv: vec3, dw: vec3,
        delta: scalar,
    ):
        """All roots in [0, 1] of g and of its derivatives (each level isolated by the next)."""
        candidates = vec_cand()
        count = int(0)
        critical = vec7()  # sorted interior roots of the level below (the derivative)
        critical_count = int(0)
        for level in range(degree):
            order = degree - 1 - level
            roots = vec7()
            root_count = int(0)
            lo = scalar(0.0)
            f_lo, newton = level_value(kind, feature, order, x0, x1, du, dv, dw, delta, lo)
            for i in range(critical_count + 1):
                hi = scalar(1.0)
                if i < critical_count:
                    hi = critical[i]
                f_hi, newton = level_value(kind, feature, order, x0, x1, du, dv, dw, delta, hi)
                found, root = interval_root(kind, feature, order, x0, x1, du, dv, dw, delta, lo, hi, f_lo, f_hi)
                if found == 1:
                    if root_count == 0 or root > roots[root_count - 1]:
                        roots[root_count] = root
                        root_count += 1
                lo = hi
                f_lo = f_hi
            critical_count = int(0)
            for i in range(root_count):
                candidates[count] = roots[i]
                count += 1
                if roots[i] > scalar(0.0) and roots[i] < scalar(1.0):
                    critical[critical_count] = roots[i]
                    critical_count += 1
        return candidates, count

    # ---- geometry ------------------------------------------------------------------------

    @wp.func
    def segment_parameter(p: vec3, a: vec3, b: vec3):
        """Parameter in [0, 1] of the point of segment ab closest to p."""
        e = b - a
        ee = wp.dot(e, e)
        s = scalar(0.0)
        if ee > scalar(0.0):
            s = wp.clamp(wp.dot(p - a, e) / ee, scalar(0.0), scalar(1.0))
        return s

    @wp.func
    def point_triangle(p: vec3, a: vec3, b: vec3, c: vec3):
        """Distance from p to the closed triangle abc, and the closest point's barycentrics.

        The minimum over the closest point of each edge and, when the projection is inside,
        the distance to the plane, so degenerate triangles need no special case."""
        s = segment_parameter(p, a, b)
        best = wp.length(p - (a + s * (b - a)))
        bary = vec3(scalar(1.0) - s, s, scalar(0.0))
        s = segment_parameter(p, b, c)
        d = wp.length(p - (b + s * (c - b)))
        if d < best:
            best = d
            bary = vec3(scalar(0.0), scalar(1.0) - s, s)
        s = segment_parameter(p, c, a)
        d = wp.length(p - (c + s * (a - c)))
        if d < best:
            best = d
            bary = vec3(s, scalar(0.0), scalar(1.0) - s)
        n = wp.cross(b - a, c - a)
        nn = wp.dot(n, n)
        if nn > scalar(0.0):
            lb = wp.dot(wp.cross(p - a, c - a), n) / nn
            lc = wp.dot(wp.cross(b - a, p - a), n) / nn
            la = scalar(1.0) - lb - lc
            if la >= scalar(0.0) and lb >= scalar(0.0) and lc >= scalar(0.0):
                d = plane_distance(p - a, b - a, c - a)
                if d < best:
                    best = d
                    bary = vec3(la, lb, lc)
        return best, bary

    @wp.func
    def segment_segment(a0: vec3, a1: vec3, b0: vec3, b1: vec3):
        """Distance between the closed segments a0a1 and b0b1, and the closest points'
        parameters (s on A, u on B): the minimum over each end against the other segment and,
        when the closest points of the lines are inside both, the distance of the lines."""
        u = segment_parameter(a0, b0, b1)
        best = wp.length(a0 - (b0 + u * (b1 - b0)))
        s_best = scalar(0.0)
        u_best = u
        u = segment_parameter(a1, b0, b1)
        d = wp.length(a1 - (b0 + u * (b1 - b0)))
        if d < best:
            best = d
            s_best = scalar(1.0)
            u_best = u
        s = segment_parameter(b0, a0, a1)
        d = wp.length((a0 + s * (a1 - a0)) - b0)
        if d < best:
            best = d
            s_best = s
            u_best = scalar(0.0)
        s = segment_parameter(b1, a0, a1)
        d = wp.length((a0 + s * (a1 - a0)) - b1)
        if d < best:
            best = d
            s_best = s
            u_best = scalar(1.0)
        da = a1 - a0
        db = b1 - b0
        n = wp.cross(da, db)
        nn = wp.dot(n, n)
        if nn > scalar(0.0):
            r = b0 - a0
            s = wp.dot(wp.cross(r, db), n) / nn
            u = wp.dot(wp.cross(r, da), n) / nn
            if s >= scalar(0.0) and s <= scalar(1.0) and u >= scalar(0.0) and u <= scalar(1.0):
                d = plane_distance(r, da, db)
                if d < best:
                    best = d
                    s_best = s
                    u_best = u
        return best, s_best, u_best

    @wp.func
    def proximity_at(kind: int, x: mat43):
        """Distance and weights w (Σ w_k x_k = closest point of A − closest point of B)."""
        d = scalar(0.0)
        w = vec4()
        if kind == VERTEX_FACE:
            d, bary = point_triangle(x[0], x[1], x[2], x[3])
            w = vec4(scalar(1.0), -bary[0], -bary[1], -bary[2])
        else:
            d, s, u = segment_segment(x[0], x[1], x[2], x[3])
            w = vec4(scalar(1.0) - s, s, u - scalar(1.0), -u)
        return d, w

    @wp.func
    def contact_normal(kind: int, x: mat43, x0: mat43, x1: mat43, w: vec4, coordinate_scale: scalar, edge_scale: scalar):
        """Unit normal from B (triangle / edge B) toward A (point / edge A); see ccd.py."""
        separation = vec3()
        relative_velocity = vec3()
        for k in range(4):
            separation = separation + w[k] * x[k]
            relative_velocity = relative_velocity + w[k] * (x1[k] - x0[k])
        n = vec3(scalar(0.0), scalar(0.0), scalar(1.0))
        length = wp.length(separation)
        if length > separation_rtol * coordinate_scale:
            n = separation / length
        else:
            g = vec3()
            if kind == VERTEX_FACE:
                g = wp.cross(x[2] - x[1], x[3] - x[1])
            else:
                g = wp.cross(x[1] - x[0], x[3] - x[2])
            g_length = wp.length(g)
            speed = wp.length(relative_velocity)
            if g_length > sliver_rtol * edge_scale * edge_scale:
                n = g / g_length
                if wp.dot(n, relative_velocity) > scalar(0.0):
                    n = -n
            elif speed > scalar(0.0):
                n = -relative_velocity / speed
        return n

    @wp.func
    def earliest_hit(
        kind: int, x0: mat43, x1: mat43, candidates: vec_cand, count: int, best_in: scalar, limit: scalar
    ):
        best = best_in
        for i in range(count):
            t = candidates[i]
            if t < best:
                d, w = proximity_at(kind, positions_at(x0, x1, t))
                if d <= limit:
                    best = t
        return best

    @wp.func
    def coordinate_scale_of(x0: mat43, x1: mat43):
        """Largest absolute coordinate A of a query."""
        coordinate_scale = scalar(0.0)
        for k in range(4):
            for i in range(3):
                coordinate_scale = wp.max(coordinate_scale, wp.max(wp.abs(x0[k, i]), wp.abs(x1[k, i])))
        return coordinate_scale

    @wp.func
    def query_scales(x0: mat43, x1: mat43):
        """Largest absolute coordinate A, and the largest offset from the first row."""
        edge_scale = scalar(0.0)
        for k in range(4):
            edge_scale = wp.max(edge_scale, wp.max(wp.length(x0[k] - x0[0]), wp.length(x1[k] - x1[0])))
        return coordinate_scale_of(x0, x1), edge_scale

    @wp.func
    def load(x: wp.array2d(dtype=vec3), i: int):
        return wp.matrix_from_rows(x[i, 0], x[i, 1], x[i, 2], x[i, 3])

    @wp.kernel(module="unique", enable_backward=False)
    def ccd(
        x0_in: wp.array2d(dtype=vec3), x1_in: wp.array2d(dtype=vec3), kind: int, delta: scalar,
        hit: wp.array(dtype=wp.int32), toi: wp.array(dtype=scalar), weights: wp.array(dtype=vec4),
        normal: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        x0 = load(x0_in, i)
        x1 = load(x1_in, i)
        coordinate_scale, edge_scale = query_scales(x0, x1)
        limit = delta + distance_rtol * coordinate_scale
        # Bounds the inputs of every feature polynomial: relative vectors (<= 2 edge_scale), their
        # changes (<= 4 edge_scale), the thickness, and the rounding of the relative vectors.
        length_bound = scalar(4.0) * edge_scale + delta + margin_absolute_share * coordinate_scale
        feature_count = wp.where(kind == VERTEX_FACE, 7, 9)
        best = scalar(2.0)
        apart = bool(False)  # proven never to touch
        d0, w0 = proximity_at(kind, x0)
        if d0 <= limit:
            best = scalar(0.0)
        for feature in range(feature_count):
            if best == scalar(0.0) or apart:
                break
            ftype, ua, va, wa = feature_vectors(kind, feature, x0)
            ftype, ub, vb, wb = feature_vectors(kind, feature, x1)
            c, degree, length_degree = feature_poly(ftype, ua, ub - ua, va, vb - va, wa, wb - wa, delta)
            margin = margin_rtol * wp.pow(length_bound, scalar(length_degree))
            if ftype == _TRIPLE and delta == scalar(0.0):
                if certainly_positive(c, degree, margin) or certainly_positive(-c, degree, margin):
                    # never coplanar, so never touching: nothing else can hit
                    apart = True
                    continue
            elif certainly_positive(c, degree, margin):
                continue
            # after a contact at best only an earlier one matters: skip the feature if g is
            # certified positive on [0, best] (g(s · best) in s on [0, 1]); otherwise its roots
            # are searched on all of [0, 1], so each root is the one found without the skip
            if best < scalar(1.0) and certainly_positive(rescaled(c, degree, best), degree, margin):
                continue
            candidates, count = feature_candidates(kind, feature, degree, x0, x1, ub - ua, vb - va, wb - wa, delta)
            best = earliest_hit(kind, x0, x1, candidates, count, best, limit)
        if best > scalar(1.0) and not apart:
            d1, w1 = proximity_at(kind, x1)
            if d1 <= limit:
                best = scalar(1.0)
        if best <= scalar(1.0):
            x = positions_at(x0, x1, best)
            d, w = proximity_at(kind, x)
            hit[i] = 1
            toi[i] = best
            weights[i] = w
            normal[i] = contact_normal(kind, x, x0, x1, w, coordinate_scale, edge_scale)
        else:
            hit[i] = 0
            toi[i] = scalar(0.0)
            weights[i] = vec4()
            normal[i] = vec3()

    @wp.kernel(module="unique", enable_backward=False)
    def proximity(
        x0_in: wp.array2d(dtype=vec3), x1_in: wp.array2d(dtype=vec3), toi: wp.array(dtype=scalar),
        kind: int, weights: wp.array(dtype=vec4), normal: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        x0 = load(x0_in, i)
        x1 = load(x1_in, i)
        coordinate_scale, edge_scale = query_scales(x0, x1)
        x = positions_at(x0, x1, toi[i])
        d, w = proximity_at(kind, x)
        weights[i] = w
        normal[i] = contact_normal(kind, x, x0, x1, w, coordinate_scale, edge_scale)

    # ---- prefilter ----------------------------------------------------------------------

    @wp.func
    def axis_gap(kind: int, x: mat43, m: vec3):
        """min over A of m · x − max over B of m · x (A: the point / edge A, B: the rest)."""
        low = wp.dot(m, x[0])
        high = wp.dot(m, x[3])
        if kind == VERTEX_FACE:
            high = wp.max(high, wp.max(wp.dot(m, x[1]), wp.dot(m, x[2])))
        else:
            low = wp.min(low, wp.dot(m, x[1]))
            high = wp.max(high, wp.dot(m, x[2]))
        return low - high

    @wp.func
    def separation_axis(kind: int, x: mat43):
        """(distance, unit separation direction from B to A; zero if they touch) at x."""
        d, w = proximity_at(kind, x)
        separation = vec3()
        for k in range(4):
            separation = separation + w[k] * x[k]
        length = wp.length(separation)
        m = vec3()
        if length > scalar(0.0):
            m = separation / length
        return d, m

    @wp.func
    def motion_bound(kind: int, x0: mat43, x1: mat43):
        """b = min over r of (max_A |d_i − d_r| + max_B |d_j − d_r|), d = x1 − x0 [m]."""
        b = scalar(-1.0)
        for r in range(4):
            reference = x1[r] - x0[r]
            a_side = wp.length(x1[0] - x0[0] - reference)
            b_side = wp.length(x1[3] - x0[3] - reference)
            if kind == VERTEX_FACE:
                b_side = wp.max(b_side, wp.max(wp.length(x1[1] - x0[1] - reference), wp.length(x1[2] - x0[2] - reference)))
            else:
                a_side = wp.max(a_side, wp.length(x1[1] - x0[1] - reference))
                b_side = wp.max(b_side, wp.length(x1[2] - x0[2] - reference))
            if b < scalar(0.0) or a_side + b_side < b:
                b = a_side + b_side
        return b

    @wp.func
    def apart_along_coordinates(kind: int, x0: mat43, x1: mat43, limit: scalar):
        """True if along one coordinate axis (either sign) the gap exceeds limit at both ends."""
        apart = bool(False)
        for axis in range(6):
            m = vec3()
            m[axis % 3] = wp.where(axis < 3, scalar(1.0), scalar(-1.0))
            if wp.min(axis_gap(kind, x0, m), axis_gap(kind, x1, m)) > limit:
                apart = True
        return apart

    @wp.func
    def advancement_may_hit(kind: int, x0: mat43, x1: mat43, limit: scalar):
        """Conservative advancement from t = 0; False once D > limit is proven on [0, 1].

        At time t, with the separation axis m there and the axis gap G(t) = G (a lower bound
        of D(t)), D stays above the limit on the rest of the step if the gap along m does at
        t = 1 (concavity), and otherwise at least until the earlier of the gap's chord and of
        G − (t' − t) b reaching the limit."""
        b = scalar(-1.0)
        t = scalar(0.0)
        result = bool(True)
        for iteration in range(_ADVANCE_STEPS):
            x = positions_at(x0, x1, t)
            d, m = separation_axis(kind, x)
            if d <= limit:
                break
            here = axis_gap(kind, x, m)
            there = axis_gap(kind, x1, m)
            if here <= limit:
                break  # no usable axis (touching within rounding): let the CCD decide
            if there > limit:
                result = False
                break
            if b < scalar(0.0):
                b = motion_bound(kind, x0, x1)
            if b * (scalar(1.0) - t) < here - limit:
                result = False
                break
            chord = (here - limit) / (here - there) * (scalar(1.0) - t)
            t = t + wp.max(chord, (here - limit) / b)
        return result

    @wp.func
    def may_hit(kind: int, x0: mat43, x1: mat43, delta: scalar):
        """False only if the primitives provably stay farther than δ apart over the step."""
        limit = delta + prefilter_rtol * coordinate_scale_of(x0, x1)
        result = bool(False)
        # most pairs are apart along a coordinate axis at both ends: the cheapest test first
        if not apart_along_coordinates(kind, x0, x1, limit):
            result = advancement_may_hit(kind, x0, x1, limit)
        return result

    @wp.kernel(module="unique", enable_backward=False)
    def prefilter(
        x0_in: wp.array2d(dtype=vec3), x1_in: wp.array2d(dtype=vec3), kind: int, delta: scalar,
        keep: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        keep[i] = wp.where(may_hit(kind, load(x0_in, i), load(x1_in, i), delta), 1, 0)

    return CCDKernels(ccd=ccd, proximity=proximity, prefilter=prefilter, may_hit=may_hit)
