"""The basket motion-control task (paper §4.3) as a Gymnasium environment.

One environment step is one policy interval (``policy_interval_steps`` simulation steps,
0.1 s by default) with the action's corner forces held; an episode is the task's horizon (7 s,
70 steps) and ends with ``terminated`` (the task has a fixed length, and the elapsed time is
part of the observation). Forces act during the control window only (the first 3 s); later
actions are ignored.

- observation (float32, [6 V + 1]): node positions relative to the target [m], node velocities
  [m/s] (V = 81 nodes, flattened), and the elapsed fraction of the episode;
- action (float32, [12] in [−1, 1]): corner forces in units of ``max_force`` [N], corners 0–3,
  x, y, z each;
- reward: −‖centre of mass − target‖ [m] at the end of the step;
- info: ``distance`` [m], ``error`` (the task's metric so far: the smallest distance / 0.7 m),
  ``simulated_steps``; ``simulation_error`` when the simulation blew up (the episode then
  terminates at the last good state).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from clothgrad import SimulationError, State
from clothgrad.experiments.control.task import CLOTH_SIZE, CORNER_NODES, BasketTask, TaskSettings


class BasketEnv(gymnasium.Env):
    """Drop the cloth into the basket (``clothgrad/Basket-v0``).

    Args:
        settings: The task's time schedule (default: the paper's 7 s horizon, 3 s of control).
        max_force: Force [N] of a unit action component (actions are clipped to [−1, 1]).
        dtype: Simulation dtype.
    """

    metadata = {"render_modes": []}

    def __init__(self, settings: TaskSettings | None = None, *, max_force: float = 1.0, dtype: torch.dtype = torch.float64):
        if not (max_force > 0) or not np.isfinite(max_force):
            raise ValueError(f"max_force must be positive and finite, got {max_force}")
        self.task = BasketTask(settings or TaskSettings(), dtype=dtype)
        self.max_force = float(max_force)
        vertex_count = self.task.sim.num_vertices
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(6 * vertex_count + 1,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3 * len(CORNER_NODES),), dtype=np.float32)
        self._state: State | None = None
        self._best_distance = np.inf

    @property
    def episode_steps(self) -> int:
        """Environment steps per episode."""
        s = self.task.settings
        return s.horizon_steps // s.policy_interval_steps

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._state = self.task.sim.initial_state()
        self._best_distance = self._distance(self._state)
        return self.observe(self._state), {"distance": self._best_distance, "error": self._best_distance / CLOTH_SIZE}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("BasketEnv.step called before reset")
        s, sim = self.task.settings, self.task.sim
        corner = self.corner_forces(action)
        info: dict[str, Any] = {}
        state = self._state
        with torch.no_grad():
            try:
                for _ in range(s.policy_interval_steps):
                    forces = self.task.spread(corner if state.step < s.control_steps else torch.zeros_like(corner))
                    state = sim.step(state, forces=forces)
            except SimulationError as error:
                info["simulation_error"] = str(error)
        self._state = state
        distance = self._distance(state)
        self._best_distance = min(self._best_distance, distance)
        terminated = state.step >= s.horizon_steps or "simulation_error" in info
        info.update(distance=distance, error=self._best_distance / CLOTH_SIZE, simulated_steps=state.step)
        return self.observe(state), -distance, terminated, False, info

    def corner_forces(self, action) -> torch.Tensor:
        """Corner forces [N], [4, 3], of an action [12] (clipped to [-1, 1], times ``max_force``)."""
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(len(CORNER_NODES), 3), -1.0, 1.0)
        return torch.as_tensor(self.max_force * action, dtype=self.task.target.dtype)

    def observe(self, state: State) -> np.ndarray:
        """The observation of a state (float32, [6 V + 1])."""
        elapsed = state.step / self.task.settings.horizon_steps
        parts = [(state.x - self.task.target).reshape(-1), state.v.reshape(-1), state.x.new_tensor([elapsed])]
        return torch.cat(parts).numpy().astype(np.float32)

    def _distance(self, state: State) -> float:
        return float((self.task.centre_of_mass(state.x) - self.task.target).norm())
