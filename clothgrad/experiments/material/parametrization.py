"""The estimated material as one vector of 40 numbers in a well-conditioned parametrization.

The optimizers see ``θ`` [40] = (density, stretching [6, 4] row-major, bending [3, 5]
row-major), and the physics sees, entry by entry,

    P = s · sinh(θ + asinh(P_init / s)),

an "asinh scale" about the initial guess: for ``|P| ≫ s`` it is a log scale (one unit of ``θ``
is the same relative change whether the entry is a density of 0.2 kg/m², a stiffness of 2000 N/m
or a bending stiffness of 1e-4 N·m, so one learning rate fits them all), and near zero it is
linear with slope ``s``, so an entry can change sign. That matters for the stretching table's
coupling and shear columns (``k1``, ``k3``): every measured fabric has 1–4 entries there whose
sign differs from the initial guess's (``k1`` of row 0, the linear coupling, in five of them),
which a plain log scale could never reach; their ``s`` is ``LINEAR_FRACTION`` of the largest
magnitude in the initial stretching table. The density, the stretch moduli (``k0``, ``k2``) and
the bending table must stay positive (the simulator refuses negative moduli): their ``s`` is
``1e-6`` of the entry, a log scale. The physics is untouched: the simulator gets SI values.
"""

from __future__ import annotations

import dataclasses

import torch

from clothgrad import Params

PARAMETER_COUNT = 1 + 6 * 4 + 3 * 5
"""Estimated numbers: density (1), stretching (6 × 4), bending (3 × 5)."""

LINEAR_FRACTION = 0.1
"""Linear range of the asinh scale of a signed entry, as a fraction of the largest |stretching entry|."""

SIGNED_COLUMNS = (1, 3)
"""Stretching columns that may change sign: the coupling ``k1`` and the shear ``k3``."""

_LOG_SCALE = 1e-6
"""``s / |P_init|`` of the positive entries: far inside the log regime."""


@dataclasses.dataclass(frozen=True)
class AsinhMaterial:
    """``P = s · sinh(θ + asinh(P_init / s))`` for density, stretching and bending.

    Attributes:
        initial: The initial guess; its other fields (wind, gravity, ...) are passed through.
    """

    initial: Params

    def __post_init__(self) -> None:
        flat = self.flatten(self.initial)
        if not self.initial.stretching.abs().max() > 0:
            raise ValueError("AsinhMaterial: the initial guess's stretching table is all zero: it gives no scale")
        positive = torch.ones(PARAMETER_COUNT, dtype=torch.bool)
        positive[1:25] = torch.tensor([c not in SIGNED_COLUMNS for _ in range(6) for c in range(4)])
        bad = (positive & ~(flat > 0)).nonzero().flatten().tolist()
        if bad:
            raise ValueError(
                f"AsinhMaterial: entries {bad} (of the 40) of the initial guess must be positive: the density, the "
                "stretch moduli k0, k2 and the bending table are on a log scale"
            )

    @staticmethod
    def flatten(params: Params) -> torch.Tensor:
        """``[density, stretching.flatten(), bending.flatten()]`` [40]."""
        return torch.cat([params.density.reshape(1), params.stretching.reshape(-1), params.bending.reshape(-1)])

    @property
    def scale(self) -> torch.Tensor:
        """``s`` [40], in the units of each entry."""
        p = self.initial
        log_scale = _LOG_SCALE * self.flatten(p).abs()
        signed = torch.zeros(6, 4, dtype=torch.bool, device=p.stretching.device)
        signed[:, list(SIGNED_COLUMNS)] = True
        linear = LINEAR_FRACTION * p.stretching.abs().max()
        stretching = torch.where(signed, linear, log_scale[1:25].reshape(6, 4)).reshape(-1)
        return torch.cat([log_scale[:1], stretching, log_scale[25:]])

    def zeros(self) -> torch.Tensor:
        """``θ`` of the initial guess (zeros [40], the initial guess's dtype)."""
        return torch.zeros(PARAMETER_COUNT, dtype=self.initial.density.dtype, device=self.initial.density.device)

    def theta(self, params: Params) -> torch.Tensor:
        """``θ`` [40] of a material (the inverse of :meth:`params`)."""
        s = self.scale
        return torch.asinh(self.flatten(params) / s) - torch.asinh(self.flatten(self.initial) / s)

    def params(self, theta: torch.Tensor) -> Params:
        """The simulator's parameters for ``θ`` [40] (differentiable in ``θ``)."""
        if theta.shape != (PARAMETER_COUNT,):
            raise ValueError(f"AsinhMaterial: θ must have shape [{PARAMETER_COUNT}], got {tuple(theta.shape)}")
        s = self.scale
        values = s * torch.sinh(theta + torch.asinh(self.flatten(self.initial) / s))
        return dataclasses.replace(
            self.initial,
            density=values[0],
            stretching=values[1:25].reshape(6, 4),
            bending=values[25:].reshape(3, 5),
        )

    def material(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{"density" [] kg/m², "stretching" [6, 4] N/m, "bending" [3, 5] N·m}`` for ``θ`` (detached)."""
        with torch.no_grad():
            params = self.params(theta.detach())
        return {"density": params.density, "stretching": params.stretching, "bending": params.bending}


def material_of(params: Params) -> dict[str, torch.Tensor]:
    """The material fields of ``params`` (detached copies)."""
    return {name: getattr(params, name).detach().clone() for name in ("density", "stretching", "bending")}
