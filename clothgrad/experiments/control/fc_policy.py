"""Method "ours + FC" of Table 3: a two-layer fully-connected policy in the simulation loop,
trained by backpropagation through the whole rollout.

The policy is the original work's shape, Linear(486, 200) → ReLU → Linear(200, 12): the 81
nodes' positions (relative to the target) and velocities in, the four corners' forces out. It
starts as the open-loop method does, carrying the cloth's weight: the output bias holds the
gravity-compensating corner forces and the output weights start 100× smaller than PyTorch's
default, so the first policy is nearly that constant. Adam trains it on the final loss; the
gradient's norm is clipped to 1 before each step (contacts make it locally huge).
"""

from __future__ import annotations

import time

import torch
from torch import nn
from tqdm import tqdm

from clothgrad.experiments.control.open_loop import hover_controls
from clothgrad.experiments.control.task import CORNER_NODES, BasketTask, MethodResult


class FCPolicy(nn.Module):
    """State feedback: cloth positions [m] and velocities [m/s] → corner forces [N], [4, 3].

    Args:
        vertex_count: Number of cloth nodes V (input size 6 V).
        target: Target position [m], [3]; positions enter relative to it.
        hidden: Hidden layer width.
        force_scale: Force [N] of a unit network output.
    """

    def __init__(
        self, vertex_count: int, target: torch.Tensor, *, hidden: int = 200, force_scale: float = 1.0,
        initial_forces: torch.Tensor | None = None,
    ):
        super().__init__()
        self.network = nn.Sequential(
            nn.Linear(6 * vertex_count, hidden), nn.ReLU(), nn.Linear(hidden, 3 * len(CORNER_NODES))
        )
        self.register_buffer("target", target.detach().clone())
        self.force_scale = float(force_scale)
        if initial_forces is not None:
            output = self.network[-1]
            with torch.no_grad():
                output.weight.mul_(0.01)
                output.bias.copy_(initial_forces.reshape(-1) / self.force_scale)

    def forward(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Corner forces [N], [4, 3], for positions x and velocities v [V, 3]."""
        features = torch.cat([(x - self.target).reshape(-1), v.reshape(-1)])
        return self.force_scale * self.network(features).reshape(len(CORNER_NODES), 3)


def train_fc_policy(
    task: BasketTask,
    *,
    budget: int = 100,
    learning_rate: float = 1e-3,
    max_gradient_norm: float = 1.0,
    success_error: float = 0.1,
    seed: int = 0,
    progress: bool = True,
) -> MethodResult:
    """Train an :class:`FCPolicy` with Adam on ``task.loss`` through the simulator.

    One sample is one rollout with the policy in the loop and its backward pass. Stops at
    ``success_error`` or after ``budget`` samples; the best rollout is reported.
    """
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"budget must be a positive int, got {budget!r}")
    torch.manual_seed(seed)
    hover = hover_controls(task)[0]
    policy = FCPolicy(task.sim.num_vertices, task.target.float(), initial_forces=hover.float()).to(task.target.dtype)
    optimizer = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    clock = time.perf_counter()
    curve, losses, best = [], [], None
    bar = tqdm(range(1, budget + 1), desc="ours + FC", unit="sample", disable=not progress)
    for sample in bar:
        optimizer.zero_grad()
        positions = task.rollout_closed_loop(lambda step, state: policy(state.x, state.v))
        loss = task.loss(positions)
        error = task.error(positions)
        curve.append([sample, error])
        losses.append(float(loss.detach()))
        if best is None or error < best[0]:
            best = (error, sample, positions.detach())
        bar.set_postfix(error=f"{error:.3f}", best=f"{best[0]:.3f}")
        if error <= success_error:
            break
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), max_gradient_norm)
        optimizer.step()
    bar.close()
    error, samples, positions = best
    s = task.settings
    return MethodResult(
        error=error,
        samples=samples,
        env_steps=len(curve) * (s.control_steps // s.policy_interval_steps),
        simulated_steps=len(curve) * s.horizon_steps,
        wall_s=time.perf_counter() - clock,
        curve=curve,
        positions=positions,
        details={"losses": losses, "learning_rate": learning_rate, "max_gradient_norm": max_gradient_norm,
                 "parameters": sum(p.numel() for p in policy.parameters())},
    )
