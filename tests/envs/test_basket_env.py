"""Tests of the Gymnasium environment clothgrad/Basket-v0 and the PPO baseline on it."""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium.utils.env_checker import check_env

from clothgrad.envs import BASKET_ENV_ID, BasketEnv
from clothgrad.experiments.control import TaskSettings
from clothgrad.experiments.control.ppo import train_ppo

SHORT = TaskSettings(horizon_steps=20, control_steps=10, interval_steps=10, policy_interval_steps=5, checkpoint_every=None)


def test_registered_environment_passes_gymnasium_check_env():
    """``gymnasium.make('clothgrad/Basket-v0')`` builds the environment and it passes check_env."""
    env = gymnasium.make(BASKET_ENV_ID, settings=SHORT)
    assert isinstance(env.unwrapped, BasketEnv)
    check_env(env.unwrapped, skip_render_check=True)


def test_episode_has_the_task_length_reward_and_info():
    """An episode lasts horizon / interval steps; reward is −distance of the centre of mass."""
    env = BasketEnv(SHORT)
    observation, info = env.reset(seed=0)
    assert observation.shape == (6 * 81 + 1,) and observation.dtype == np.float32
    steps, terminated = 0, False
    while not terminated:
        observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert not truncated
        assert reward == -info["distance"]
    assert steps == env.episode_steps == 4
    assert info["simulated_steps"] == 20
    assert observation[-1] == 1.0  # elapsed fraction


def test_one_ppo_update_runs():
    """stable-baselines3's PPO collects one rollout of 8 environment steps and updates on it."""
    result = train_ppo(SHORT, budget=8, rollout_steps=8, batch_size=4, progress=False)
    assert result.env_steps == 8 and result.samples == 8
    assert result.details["updates"] >= 1
    assert result.simulated_steps == 8 * 5 + 20
    assert [s for s, _ in result.curve] == [4, 8]  # two episodes of 4 steps
    assert np.isfinite(result.error)
