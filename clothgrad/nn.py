"""The simulator as a ``torch.nn.Module``: learnable physical parameters, ``.to()``, saving.

``ClothSimulator`` holds a :class:`~clothgrad.Simulator` and the scene's :class:`~clothgrad.Params`
as module tensors: the ones named in ``learn`` are ``nn.Parameter`` s (seen by optimizers,
``parameters()``, ``state_dict()``, ``print``), the others buffers. Calling it runs a rollout
with those parameters::

    model = clothgrad.nn.ClothSimulator(clothgrad.load_scene("wind"), learn=("density", "wind_velocity"))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    xs = model(25)                         # [26, V, 3] m
    ((xs - target) ** 2).mean().backward()
    optimizer.step()

``model.to(torch.float32)`` (or another device) converts the tensors and rebuilds the simulator
in that dtype and on that device; a dtype the simulator does not support raises before anything
is converted. ``torch.save(model, path)`` stores the scene and the options with the tensors (the
simulator is rebuilt on load: ``torch.load(path, weights_only=False)``, for files you trust);
``torch.save(model.state_dict(), path)`` stores only the tensors, for
``ClothSimulator(scene).load_state_dict(torch.load(path))``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import nn

from clothgrad.scene.spec import Scene
from clothgrad.simulator import ForceSchedule, ObstacleSchedule, Simulator, TargetSchedule
from clothgrad.state import PARAM_SHAPES, Params, State

PARAM_NAMES = tuple(field.name for field in dataclasses.fields(Params))
"""The ``Params`` fields, the names ``learn`` may hold."""


class ClothSimulator(nn.Module):
    """A scene's simulator with its physical parameters as module tensors.

    Args:
        scene: The scene (``clothgrad.load_scene``).
        learn: The ``Params`` fields to make ``nn.Parameter`` s (default density, stretching,
            bending); the rest are buffers (saved and moved with the module, not optimized).
        dtype: ``torch.float64`` (default) or ``torch.float32``.
        device: Device of the simulator and the tensors.
        **options: Further ``Simulator`` options (``collision_backward``, ``contact_gradients``,
            ``max_speed``, ``initial_intersections``).

    Raises:
        ValueError: An unknown name in ``learn`` (the message lists the fields).
    """

    def __init__(
        self,
        scene: Scene,
        *,
        learn: Iterable[str] = ("density", "stretching", "bending"),
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
        **options: Any,
    ):
        super().__init__()
        learn = tuple(learn)
        unknown = [name for name in learn if name not in PARAM_NAMES]
        if unknown:
            raise ValueError(f"ClothSimulator: unknown parameters {unknown} in learn; Params fields: {', '.join(PARAM_NAMES)}")
        self.simulator = Simulator(scene, dtype=dtype, device=device, **options)
        self.learned = learn
        for name, value in dataclasses.asdict(self.simulator.default_params()).items():
            if name in learn:
                self.register_parameter(name, nn.Parameter(value))
            else:
                self.register_buffer(name, value)

    def params(self) -> Params:
        """The module's tensors as ``Params`` (the parameters themselves, not copies)."""
        return Params(**{name: getattr(self, name) for name in PARAM_NAMES})

    def initial_state(self) -> State:
        """The scene's initial state (new tensors) in the module's dtype and on its device."""
        return self.simulator.initial_state()

    def forward(
        self,
        num_steps: int,
        *,
        state: State | None = None,
        forces: ForceSchedule = None,
        handle_targets: TargetSchedule = None,
        obstacle_vertices: ObstacleSchedule = None,
        checkpoint_every: int | None = None,
    ) -> torch.Tensor:
        """A rollout with the module's parameters: positions [m], [num_steps + 1, V, 3]
        (``Simulator.rollout``)."""
        return self.simulator.rollout(
            num_steps, state=state, params=self.params(), forces=forces, handle_targets=handle_targets,
            obstacle_vertices=obstacle_vertices, checkpoint_every=checkpoint_every,
        )

    def step(self, state: State, **inputs: Any) -> State:
        """One step with the module's parameters (``Simulator.step``; ``forces``,
        ``handle_targets``, ``obstacle_vertices`` as there)."""
        return self.simulator.step(state, params=self.params(), **inputs)

    def _apply(self, fn: Callable[[torch.Tensor], torch.Tensor], recurse: bool = True) -> "ClothSimulator":
        # .to()/.double()/.cuda() convert the tensors through ``fn``; the simulator's static data
        # (rest shape, masses, kernels) follow: it is rebuilt in the new dtype / on the new
        # device first, so an unsupported target raises before any tensor changes
        probe = fn(torch.zeros((), dtype=self.simulator.dtype, device=self.simulator.device))
        if (probe.dtype, probe.device) != (self.simulator.dtype, self.simulator.device):
            options = {**self.simulator.options(), "dtype": probe.dtype, "device": probe.device}
            try:
                simulator = Simulator(self.simulator.scene, **options)
            except TypeError as error:
                raise TypeError(f"ClothSimulator cannot move to {probe.dtype} on {probe.device}: {error}") from error
            self.simulator = simulator
        return super()._apply(fn, recurse)

    def extra_repr(self) -> str:
        sim = self.simulator
        shapes = ", ".join(
            f"{name}{list(PARAM_SHAPES[name])}" for name in self.learned
        )
        return (
            f"scene={sim.scene.name!r}, vertices={sim.num_vertices}, dt={sim.dt:g} s, dialect={sim.scene.dialect}, "
            f"dtype={sim.dtype}, device={sim.device},\nlearn=({shapes})"
        )
