"""The motion-control task of the paper (§4.3, Table 3): drop the cloth into the basket.

The built-in ``basket`` scene: a 0.7 m × 0.7 m cloth (8 × 8 cells, 81 nodes) lying on a table
at x ∈ [−3.7, −3.0] m, y ∈ [0, 0.7] m, z = 2 m; an open box basket with its bottom centre at
(0, 0, −0.7) m; a vertical plane x = −0.562 m (y ∈ [−0.615, 0.615], z ∈ [0.598, 1.828] m) in
between, 7 cm in front of the basket's wall. Control: external forces [N] on the four corner
nodes (0–3) during the first ``control_steps``, piecewise constant over ``interval_steps``.
The metric is the smallest distance of the cloth's centre of mass to the target over the
rollout, divided by the cloth's size (0.7 m): under 0.5 the cloth lies in the basket.

Every method of the experiment (open-loop controls, the FC policy, the point mass, PPO's
Gymnasium environment) simulates the task through :class:`BasketTask`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from clothgrad import Simulator, State, load_scene

CORNER_NODES = (0, 1, 2, 3)
"""The cloth's four corner nodes (ARCSim's refined squares number them first)."""

TARGET = (0.0, 0.0, -0.7)
"""Centre of the basket bottom [m]."""

CLOTH_SIZE = 0.7
"""Side of the cloth [m], the metric's unit length."""


@dataclass(frozen=True)
class TaskSettings:
    """The task's time schedule (counts of simulation steps of dt = 0.01 s).

    Attributes:
        horizon_steps: Steps of one rollout (paper: 700 = 7 s).
        control_steps: Steps during which the corner forces act (paper: 300 = 3 s).
        interval_steps: Steps per piecewise-constant interval of the open-loop controls (paper:
            100 = 1 s; 3 intervals × 4 corners × 3 components = 36 numbers).
        policy_interval_steps: Steps between two queries of a closed-loop policy (the FC
            policy, the point mass, one environment step of PPO); 10 = 0.1 s.
        checkpoint_every: Segment length of checkpointed backpropagation (None: keep every
            step's graph); a multiple of ``policy_interval_steps``.
    """

    horizon_steps: int = 700
    control_steps: int = 300
    interval_steps: int = 100
    policy_interval_steps: int = 10
    checkpoint_every: int | None = 100

    def __post_init__(self):
        for name in ("horizon_steps", "control_steps", "interval_steps", "policy_interval_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.control_steps > self.horizon_steps:
            raise ValueError(f"control_steps ({self.control_steps}) exceeds horizon_steps ({self.horizon_steps})")
        if self.control_steps % self.interval_steps:
            raise ValueError(
                f"control_steps ({self.control_steps}) must be a multiple of interval_steps ({self.interval_steps})"
            )
        if self.control_steps % self.policy_interval_steps:
            raise ValueError(
                f"control_steps ({self.control_steps}) must be a multiple of policy_interval_steps "
                f"({self.policy_interval_steps})"
            )
        every = self.checkpoint_every
        if every is not None and (isinstance(every, bool) or not isinstance(every, int) or every < 1):
            raise ValueError(f"checkpoint_every must be a positive int or None, got {every!r}")
        # a recomputed segment must start with a policy query (held forces are not replayed)
        if every is not None and every % self.policy_interval_steps:
            raise ValueError(
                f"checkpoint_every ({every}) must be a multiple of policy_interval_steps ({self.policy_interval_steps})"
            )

    @property
    def interval_count(self) -> int:
        """Number K of control intervals."""
        return self.control_steps // self.interval_steps


PolicyForces = Callable[[int, State], torch.Tensor]
"""A closed-loop controller: ``(step, state) -> corner forces [4, 3] N``."""


class BasketTask:
    """The basket scene with its control schedule, centre of mass, loss and metric.

    Args:
        settings: The time schedule.
        dtype: Simulation dtype (float64 for gradient checks).
        scene_overrides: Passed to ``load_scene("basket", ...)`` (e.g. ``material``).
    """

    def __init__(self, settings: TaskSettings = TaskSettings(), *, dtype: torch.dtype = torch.float64, **scene_overrides):
        self.settings = settings
        self.sim = Simulator(load_scene("basket", **scene_overrides), dtype=dtype)
        sim = self.sim
        self.corners = torch.tensor(CORNER_NODES, dtype=torch.int64, device=sim.device)
        self.target = torch.tensor(TARGET, dtype=dtype, device=sim.device)
        # lumped vertex masses [kg], [V]: density · material area
        self.masses = sim.model.vertex_area * sim.default_params().density
        self.total_mass = float(self.masses.sum())
        self.gravity = sim.default_params().gravity

    # -------------------------------------------------------------------------- quantities
    def centre_of_mass(self, positions: torch.Tensor) -> torch.Tensor:
        """Mass-weighted centre [m] of positions [..., V, 3] → [..., 3]."""
        return torch.einsum("...vc,v->...c", positions, self.masses) / self.total_mass

    def distances(self, positions: torch.Tensor) -> torch.Tensor:
        """Distance [m] of the centre of mass to the target, per frame: [T + 1, V, 3] → [T + 1]."""
        return (self.centre_of_mass(positions) - self.target).norm(dim=-1)

    def error(self, positions: torch.Tensor) -> float:
        """The metric: smallest centre-of-mass distance over the rollout / cloth size (0.7 m)."""
        return float(self.distances(positions.detach()).min()) / CLOTH_SIZE

    def loss(self, positions: torch.Tensor) -> torch.Tensor:
        """½ ‖centre of mass − target‖² [m²] at the end of the rollout (a scalar tensor)."""
        return 0.5 * ((self.centre_of_mass(positions[-1]) - self.target) ** 2).sum()

    def spread(self, corner_forces: torch.Tensor) -> torch.Tensor:
        """Per-vertex forces [N], [..., V, 3], from corner forces [..., 4, 3] (zero elsewhere)."""
        shape = (*corner_forces.shape[:-2], self.sim.num_vertices, 3)
        zeros = corner_forces.new_zeros(shape)
        return zeros.index_copy(-2, self.corners, corner_forces)

    # ----------------------------------------------------------------------------- rollouts
    def schedule(self, controls: torch.Tensor) -> torch.Tensor:
        """Open-loop forces [N], [T, V, 3], from piecewise-constant corner controls [K, 4, 3].

        Control k acts during steps ``k·interval … (k+1)·interval − 1``; no force after the
        control window.
        """
        s = self.settings
        expected = (s.interval_count, len(CORNER_NODES), 3)
        if tuple(controls.shape) != expected:
            raise ValueError(f"controls must have shape {list(expected)} (intervals, corners, xyz), got {list(controls.shape)}")
        active = controls.repeat_interleave(s.interval_steps, dim=0)
        idle = controls.new_zeros(s.horizon_steps - s.control_steps, len(CORNER_NODES), 3)
        return self.spread(torch.cat([active, idle]))

    def rollout_open_loop(self, controls: torch.Tensor) -> torch.Tensor:
        """Positions [m], [T + 1, V, 3], under piecewise-constant corner controls [K, 4, 3] N."""
        return self.sim.rollout(
            self.settings.horizon_steps, forces=self.schedule(controls),
            checkpoint_every=self.settings.checkpoint_every,
        )

    def rollout_closed_loop(self, policy: PolicyForces) -> torch.Tensor:
        """Positions [m], [T + 1, V, 3], with ``policy(step, state)`` → corner forces [4, 3] N.

        The policy is queried every ``policy_interval_steps`` and its forces held in between
        (none after the control window).
        """
        s = self.settings
        held: dict[str, torch.Tensor] = {}
        zero = self.spread(self.target.new_zeros(len(CORNER_NODES), 3))

        def forces(step: int, state: State) -> torch.Tensor:
            if step >= s.control_steps:
                return zero
            if step % s.policy_interval_steps == 0:
                held["forces"] = self.spread(policy(step, state))
            return held["forces"]

        return self.sim.rollout(s.horizon_steps, forces=forces, checkpoint_every=s.checkpoint_every)


@dataclass
class MethodResult:
    """What one method achieved.

    Attributes:
        error: The metric of the best rollout (smallest centre-of-mass distance / 0.7 m).
        samples: Samples used until that rollout: rollouts (forward + backward) for the
            gradient methods, environment steps for PPO (the RL convention), 0 for the point mass.
        env_steps: Environment steps (policy queries of ``policy_interval_steps`` each; 0 for
            the open-loop method).
        simulated_steps: Simulation steps run for training and evaluation (recomputation by
            checkpointing not counted).
        wall_s: Wall time [s].
        curve: ``[[samples, error], ...]``: the error of each evaluated rollout.
        positions: The best rollout's positions [m], [T + 1, V, 3] (for the video; not in JSON).
        details: Method-specific numbers (losses, controls, hyperparameters).
    """

    error: float
    samples: int
    env_steps: int
    simulated_steps: int
    wall_s: float
    curve: list[list[float]]
    positions: torch.Tensor
    details: dict

    def summary(self) -> dict:
        """The JSON fields (everything but the positions)."""
        return {
            "error": self.error, "samples": self.samples, "env_steps": self.env_steps,
            "simulated_steps": self.simulated_steps, "wall_s": self.wall_s, "curve": self.curve,
            **self.details,
        }
