"""Gradient health checks for users: autograd against central finite differences.

``gradcheck(loss, inputs)`` compares, for every named input, the directional derivative that
autograd gives (``∇L · d``) with the central difference ``(L(x + h d) − L(x − h d)) / 2h`` along
seeded random directions ``d`` scaled to the input's size, and reports the relative errors. Run it
in float64: in float32 the difference quotient is dominated by round-off.

Example::

    sim = clothgrad.Simulator(clothgrad.load_scene("wind"))
    state = sim.initial_state()
    def loss(v0, density):
        params = sim.default_params()
        params.density = density
        xs = sim.rollout(10, state=clothgrad.State(x=state.x, v=v0), params=params)
        return xs[-1, :, 2].mean()
    report = clothgrad.gradcheck(loss, {"v0": state.v, "density": sim.default_params().density}, verbose=True)

A simulation with contact is piecewise smooth: the check is meaningful where the perturbation
does not change which impacts happen (``h`` small enough, configurations not degenerate).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class DirectionCheck:
    """One direction's comparison.

    Attributes:
        analytic: Autograd's directional derivative ``∇L · d``.
        numeric: The central difference along ``d``.
        relative_error: ``|analytic − numeric| / max(|analytic|, |numeric|)`` (0 when both are 0,
            inf when either is NaN or inf).
        absolute_error: ``|analytic − numeric|`` (inf when either is NaN or inf).
    """

    analytic: float
    numeric: float
    relative_error: float
    absolute_error: float


@dataclass(frozen=True)
class GradientReport:
    """The result of ``gradcheck``: per input name, one ``DirectionCheck`` per direction.

    Attributes:
        checks: ``{name: [DirectionCheck, ...]}``.
        tolerance: The relative error ``ok`` accepts.
        atol: The absolute error ``ok`` accepts (a direction passes when either is met).
    """

    checks: dict[str, list[DirectionCheck]]
    tolerance: float
    atol: float = 0.0

    def max_error(self, name: str) -> float:
        """Largest relative error of one input over its directions."""
        return max(c.relative_error for c in self.checks[name])

    def passes(self, check: DirectionCheck) -> bool:
        """Whether one direction is within the relative tolerance or the absolute one."""
        return check.relative_error <= self.tolerance or check.absolute_error <= self.atol

    @property
    def ok(self) -> bool:
        """Whether every direction passes (relative error within ``tolerance``, or absolute error
        within ``atol``)."""
        return all(self.passes(c) for checks in self.checks.values() for c in checks)

    def __str__(self) -> str:
        width = max([len("input")] + [len(n) for n in self.checks])
        lines = [f"{'input':<{width}}  {'autograd':>13}  {'finite diff.':>13}  {'abs. error':>10}  {'rel. error':>10}"]
        for name, checks in self.checks.items():
            for c in checks:
                flag = "" if self.passes(c) else "  <-- above tolerance"
                lines.append(
                    f"{name:<{width}}  {c.analytic:>13.6e}  {c.numeric:>13.6e}  {c.absolute_error:>10.2e}  "
                    f"{c.relative_error:>10.2e}{flag}"
                )
        lines.append(f"(pass: rel. error <= {self.tolerance:g} or abs. error <= {self.atol:g})")
        return "\n".join(lines)


def gradcheck(
    loss: Callable[..., torch.Tensor],
    inputs: Mapping[str, torch.Tensor],
    *,
    directions: int = 1,
    step: float = 1e-5,
    scales: Mapping[str, float] | None = None,
    tolerance: float = 1e-4,
    atol: float = 0.0,
    seed: int = 0,
    verbose: bool = False,
) -> GradientReport:
    """Compare a scalar loss's gradient with central finite differences, input by input.

    Args:
        loss: Called as ``loss(**inputs)``; returns a scalar tensor.
        inputs: Named float64 tensors (the point of the check; not modified).
        directions: Random directions per input.
        step: Difference step ``h``, relative to the direction's scale.
        scales: Per-input scale of the directions (default: mean absolute value of the input,
            at least 1e-3): e.g. 0.01 for positions in metres, to perturb them on the scale of
            the deformation rather than of their coordinates.
        tolerance: Relative error the report's ``ok`` accepts.
        atol: Absolute error of a directional derivative the report's ``ok`` accepts instead
            (near an optimum, where the gradient is ~1e-9 and the relative error of the
            difference quotient is meaningless).
        seed: Seeds the directions (each input's also depends on its name).
        verbose: Print the report's table when done.

    Returns:
        The report (``print`` it for a table).

    Raises:
        TypeError: An input that is not a float64 tensor, or a loss that is not a scalar tensor
            (the message gives its shape).
        ValueError: No inputs, a non-finite input, a non-positive ``step``, ``directions`` or
            scale, or a negative ``tolerance`` or ``atol``.
    """
    if not inputs:
        raise ValueError("gradcheck needs at least one input")
    if isinstance(directions, bool) or not isinstance(directions, int) or directions < 1:
        raise ValueError(f"directions must be a positive int, got {directions!r}")
    if not (step > 0) or not (tolerance >= 0) or not (atol >= 0):
        raise ValueError(f"step must be > 0, tolerance and atol >= 0, got step={step}, tolerance={tolerance}, atol={atol}")
    for name, scale in (scales or {}).items():
        if not (scale > 0) or scale == float("inf"):
            raise ValueError(f"gradcheck scale of {name!r} must be positive and finite, got {scale}")
    for name, value in inputs.items():
        if not isinstance(value, torch.Tensor) or value.dtype != torch.float64:
            found = getattr(value, "dtype", type(value).__name__)
            raise TypeError(f"gradcheck input {name!r} must be a float64 tensor (finite differences need it), got {found}")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"gradcheck input {name!r} contains NaN or inf")
    base = {name: value.detach() for name, value in inputs.items()}
    checks: dict[str, list[DirectionCheck]] = {}
    for name, value in base.items():
        leaf = value.clone().requires_grad_(True)
        total = _scalar(loss(**{**base, name: leaf}), name)
        # a loss that does not depend on the input has a zero gradient
        grad = torch.autograd.grad(total, leaf, allow_unused=True)[0] if total.requires_grad else None
        grad = torch.zeros_like(value) if grad is None else grad
        generator = torch.Generator().manual_seed(seed + zlib.crc32(name.encode()))
        scale = (scales or {}).get(name)
        if scale is None:
            scale = max(float(value.abs().mean()) if value.numel() else 1.0, 1e-3)
        results = []
        for _ in range(directions):
            direction = scale * torch.randn(value.shape, generator=generator, dtype=torch.float64).to(value.device)
            with torch.no_grad():
                plus = _scalar(loss(**{**base, name: value + step * direction}), name)
                minus = _scalar(loss(**{**base, name: value - step * direction}), name)
            numeric = float((plus - minus) / (2 * step))
            analytic = float((grad * direction).sum())
            size = max(abs(analytic), abs(numeric))
            if not (math.isfinite(analytic) and math.isfinite(numeric)):
                error = absolute = math.inf
            else:
                absolute = abs(analytic - numeric)
                error = absolute / size if size > 0 else 0.0
            results.append(DirectionCheck(analytic=analytic, numeric=numeric, relative_error=error, absolute_error=absolute))
        checks[name] = results
    report = GradientReport(checks=checks, tolerance=tolerance, atol=atol)
    if verbose:
        print(report)
    return report


def _scalar(value: torch.Tensor, name: str) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"gradcheck: the loss must return a scalar tensor (checking {name!r}), got {type(value).__name__}")
    if value.numel() != 1:
        raise TypeError(
            f"gradcheck: the loss must return a scalar tensor (checking {name!r}), got a tensor of shape "
            f"{list(value.shape)}: reduce it (e.g. .sum() or .mean())"
        )
    return value.reshape(())
