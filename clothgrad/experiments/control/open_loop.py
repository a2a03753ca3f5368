"""Method "ours" of Table 3: open-loop corner forces optimized by gradient descent through the
simulator (through its contacts with the table, the obstacle and the basket).

Gradient descent on the 36 controls u (N) with a step size that comes from the physics: in
contact-free flight the final centre of mass is affine in the controls, ``c_T = c_free + J u``,
where a force held on step n moves it by ``dt² (T − n) / M`` per newton (implicit Euler,
M the cloth's mass), the same for each corner and axis, so ``J Jᵀ = λ I₃`` with
``λ = 4 Σ_k w_k² / M²``, ``w_k = dt² Σ_{n in interval k} (T − n)``. The step ``u ← u − ∇L / λ``
is then the Gauss–Newton step: it puts the contact-free final centre of mass on the target in
one iteration. Contacts make the gradient locally huge (1e3–1e9 × the flight value where the
cloth grazes an edge), so each entry's step is clipped to ``step_limit``.

The start is the gravity-compensating force (each corner pulls up with a quarter of the cloth's
weight): from rest on the table (zero forces) the gradient is almost zero, because the table
holds the cloth and the friction makes it crawl (Adam moved it 1 cm per sample).
"""

from __future__ import annotations

import torch

from clothgrad.experiments.control.task import CORNER_NODES, BasketTask, MethodResult
from clothgrad.experiments.control.training import check_positive, train_through_simulator


def free_flight_step(task: BasketTask, interval_steps: int | None = None) -> float:
    """The Gauss–Newton step size 1 / λ [N²/m²] of contact-free flight (module docstring).

    Args:
        task: The task (its mass, time step, horizon and control window).
        interval_steps: Steps over which each force is held (default: the open-loop controls'
            ``interval_steps``; a closed-loop policy holds its forces ``policy_interval_steps``).
    """
    s, dt = task.settings, task.sim.dt
    interval = s.interval_steps if interval_steps is None else interval_steps
    if s.control_steps % interval:
        raise ValueError(f"control_steps ({s.control_steps}) must be a multiple of interval_steps ({interval})")
    steps = torch.arange(s.control_steps, dtype=torch.float64)
    weights = (dt**2 * (s.horizon_steps - steps)).reshape(-1, interval).sum(1)
    return task.total_mass**2 / (len(CORNER_NODES) * float((weights**2).sum()))


def hover_controls(task: BasketTask) -> torch.Tensor:
    """Corner forces [K, 4, 3] N that carry the cloth's weight (a quarter on each corner)."""
    controls = torch.zeros(task.settings.interval_count, len(CORNER_NODES), 3, dtype=task.target.dtype)
    controls[..., :] = -task.total_mass * task.gravity / len(CORNER_NODES)
    return controls


def optimize_controls(
    task: BasketTask,
    *,
    budget: int = 50,
    step_limit: float = 0.1,
    success_error: float = 0.1,
    initial_controls: torch.Tensor | None = None,
    progress: bool = True,
) -> MethodResult:
    """Optimize the piecewise-constant corner forces [K, 4, 3] N by gradient descent on ``task.loss``.

    The loop (samples, success stop, best rollout, a runaway ending it) is
    :func:`~clothgrad.experiments.control.training.train_through_simulator`'s.

    Args:
        task: The task (its settings fix K and the horizon).
        budget: Most samples (rollouts).
        step_limit: Largest change of one control per iteration [N].
        success_error: Stop once the metric is at most this.
        initial_controls: Start [K, 4, 3] N (default: :func:`hover_controls`).
        progress: Show a progress bar.
    """
    check_positive("step_limit", step_limit)
    start = hover_controls(task) if initial_controls is None else initial_controls
    controls = start.detach().clone().requires_grad_(True)
    step_size = free_flight_step(task)
    gradient_norms: list[float] = []

    def rollout() -> tuple[torch.Tensor, torch.Tensor]:
        return task.rollout_open_loop(controls), controls.detach().clone()

    def improve(loss: torch.Tensor) -> None:
        (gradient,) = torch.autograd.grad(loss, controls)
        gradient_norms.append(float(gradient.norm()))
        with torch.no_grad():
            controls.sub_((step_size * gradient).clamp(-step_limit, step_limit))

    return train_through_simulator(
        task, name="ours (open loop)", budget=budget, success_error=success_error, rollout=rollout,
        improve=improve, controls_key="controls", progress=progress,
        details={"gradient_norms": gradient_norms, "step_size": step_size, "step_limit": step_limit},
    )
