"""Time-varying state and differentiable parameters of a simulation (torch tensors)."""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass

import torch


@dataclass
class State:
    """The cloth at one instant.

    Attributes:
        x: Vertex positions [m], shape [V, 3].
        v: Vertex velocities [m/s], shape [V, 3].
        step: Number of steps taken since the initial state (time = step · dt); handle
            schedules and scripted motions are evaluated from it.
        geometry_x: Positions [m], [V, 3], at which the ``diffsim`` dialect's cached
            world-space data (face and vertex normals, dihedral angles of the bending lookup)
            were last computed; the original refreshes them after each implicit solve (from the
            step's start positions) and after a collision response that found impacts.
            ``None`` means ``x`` (a fresh state). Other dialects ignore it.
    """

    x: torch.Tensor
    v: torch.Tensor
    step: int = 0
    geometry_x: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if isinstance(self.step, bool) or not isinstance(self.step, numbers.Integral):
            raise TypeError(f"State.step must be an int (steps since the initial state), got {self.step!r}")
        if self.step < 0:
            raise ValueError(f"State.step must be >= 0 (steps since the initial state), got {self.step}")
        self.step = int(self.step)


PARAM_SHAPES: dict[str, tuple[int, ...]] = {
    "density": (),
    "stretching": (6, 4),
    "bending": (3, 5),
    "wind_velocity": (3,),
    "gravity": (3,),
    "wind_density": (),
    "wind_drag": (),
    "damping": (),
}
"""Shape of each ``Params`` field."""


@dataclass
class Params:
    """Physical parameters, each a tensor that may require grad.

    ``Simulator.params`` returns a fresh copy on every access (so setting ``requires_grad`` on
    it never touches the simulator's defaults); ``dataclasses.replace`` builds variants.

    Attributes:
        density: Area density [kg/m²], shape [].
        stretching: Stretching table [N/m], shape [6, 4] (docs/method.md §1.2).
        bending: Bending table [N·m], shape [3, 5].
        wind_velocity: Wind velocity [m/s], shape [3].
        gravity: Gravitational acceleration [m/s²], shape [3].
        wind_density: Air density factor ρ of the wind model [kg/m³], shape [].
        wind_drag: Tangential drag coefficient [kg/(m² s)], shape [].
        damping: Stiffness-proportional damping coefficient [s], shape [].
    """

    density: torch.Tensor
    stretching: torch.Tensor
    bending: torch.Tensor
    wind_velocity: torch.Tensor
    gravity: torch.Tensor
    wind_density: torch.Tensor
    wind_drag: torch.Tensor
    damping: torch.Tensor

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """All fields in declaration order."""
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self))

    @classmethod
    def from_tensors(cls, tensors: tuple[torch.Tensor, ...]) -> "Params":
        """Inverse of ``tensors``."""
        return cls(*tensors)
