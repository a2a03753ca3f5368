"""The PPO baseline of Table 3: stable-baselines3's PPO on ``clothgrad/Basket-v0``.

The paper used Ray RLlib's PPO (the same algorithm). Samples are counted as RL libraries count
them, in environment steps (one step = one policy interval of 10 simulation steps); the
simulated steps are reported too. The reported error is the trained policy's deterministic
(mean-action) rollout; the curve holds the error of every training episode.
"""

from __future__ import annotations

import time

import torch
from tqdm import tqdm

from clothgrad.experiments.control.task import MethodResult, TaskSettings


def train_ppo(
    settings: TaskSettings,
    *,
    budget: int = 10_000,
    max_force: float = 1.0,
    rollout_steps: int = 1000,
    batch_size: int = 100,
    seed: int = 0,
    progress: bool = True,
) -> MethodResult:
    """Train PPO for ``budget`` environment steps, then evaluate its mean action once.

    Args:
        settings: The task's schedule (also the environment's).
        budget: Environment steps of training (rounded up to whole PPO rollouts).
        max_force: Force [N] of a unit action.
        rollout_steps: Environment steps per PPO update (``n_steps``), at most ``budget``.
        batch_size: PPO minibatch size.
        seed: Seeds PPO (the environment is deterministic).
        progress: Show a progress bar.
    """
    import gymnasium
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from clothgrad.envs import BASKET_ENV_ID

    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"budget must be a positive int, got {budget!r}")
    rollout_steps = min(rollout_steps, budget)
    env = gymnasium.make(BASKET_ENV_ID, settings=settings, max_force=max_force)
    model = PPO(
        "MlpPolicy", env, n_steps=rollout_steps, batch_size=min(batch_size, rollout_steps), seed=seed,
        device="cpu", verbose=0,
    )
    curve: list[list[float]] = []
    failures: list[str] = []

    class _Episodes(BaseCallback):
        """Records each finished training episode's error and drives the progress bar."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=budget, desc="ppo", unit="env step", disable=not progress)

        def _on_step(self) -> bool:
            self.bar.update(1)
            for done, info in zip(self.locals["dones"], self.locals["infos"]):
                if done:
                    curve.append([self.num_timesteps, info["error"]])
                    if "simulation_error" in info:
                        failures.append(info["simulation_error"])
                    self.bar.set_postfix(error=f"{info['error']:.3f}")
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    clock = time.perf_counter()
    model.learn(total_timesteps=budget, callback=_Episodes())
    env_steps = model.num_timesteps
    positions, error = _evaluate(model, env)
    interval = settings.policy_interval_steps
    return MethodResult(
        error=error,
        samples=env_steps,
        env_steps=env_steps,
        simulated_steps=env_steps * interval + settings.horizon_steps,
        wall_s=time.perf_counter() - clock,
        curve=curve,
        positions=positions,
        details={
            "episodes": len(curve),
            "best_training_episode_error": min((e for _, e in curve), default=None),
            "simulation_failures": len(failures),
            "max_force": max_force,
            "rollout_steps": rollout_steps,
            "updates": model._n_updates,
        },
    )


def _evaluate(model, env) -> tuple[torch.Tensor, float]:
    """The trained policy's mean-action rollout: positions [m], [T + 1, V, 3], and its error."""
    base = env.unwrapped

    def policy(step: int, state) -> torch.Tensor:
        action, _ = model.predict(base.observe(state), deterministic=True)
        return base.corner_forces(action)

    with torch.no_grad():
        positions = base.task.rollout_closed_loop(policy)
    return positions, base.task.error(positions)
