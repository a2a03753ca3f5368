"""The estimated material as one vector of 40 numbers in a well-conditioned parametrization.

The optimizers see ``θ`` [40] = (density, stretching [6, 4] row-major, bending [3, 5]
row-major), and the physics sees ``P = P_init · exp(θ)`` entry by entry: a log scale about the
initial guess. One unit of ``θ`` is then the same relative change for every entry, whether it
is a density of 0.2 kg/m², a stiffness of 2000 N/m or a bending stiffness of 1e-4 N·m, so one
learning rate fits them all. The physics is untouched: the simulator gets SI values.

The log scale keeps each entry's sign (a measured stretching table has a few negative entries,
which the lookup clamps after interpolating): an entry whose true value has the other sign can
only approach zero.
"""

from __future__ import annotations

import dataclasses

import torch

from clothgrad import Params

PARAMETER_COUNT = 1 + 6 * 4 + 3 * 5
"""Estimated numbers: density (1), stretching (6 × 4), bending (3 × 5)."""


@dataclasses.dataclass(frozen=True)
class LogMaterial:
    """``P = P_init · exp(θ)`` for density, stretching and bending.

    Attributes:
        initial: The initial guess; its other fields (wind, gravity, ...) are passed through.
    """

    initial: Params

    def __post_init__(self) -> None:
        flat = self.flatten(self.initial)
        zero = (flat == 0).nonzero().flatten().tolist()
        if zero:
            raise ValueError(f"LogMaterial: the initial guess has zero entries {zero} (of the 40): a log scale cannot move them")

    @staticmethod
    def flatten(params: Params) -> torch.Tensor:
        """``[density, stretching.flatten(), bending.flatten()]`` [40]."""
        return torch.cat([params.density.reshape(1), params.stretching.reshape(-1), params.bending.reshape(-1)])

    def zeros(self) -> torch.Tensor:
        """``θ`` of the initial guess (zeros [40], the initial guess's dtype)."""
        return torch.zeros(PARAMETER_COUNT, dtype=self.initial.density.dtype, device=self.initial.density.device)

    def params(self, theta: torch.Tensor) -> Params:
        """The simulator's parameters for ``θ`` [40] (differentiable in ``θ``)."""
        if theta.shape != (PARAMETER_COUNT,):
            raise ValueError(f"LogMaterial: θ must have shape [{PARAMETER_COUNT}], got {tuple(theta.shape)}")
        values = self.flatten(self.initial) * torch.exp(theta)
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
