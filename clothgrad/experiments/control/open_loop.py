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

import time

import torch
from tqdm import tqdm

from clothgrad.errors import SimulationError
from clothgrad.experiments.control.task import CORNER_NODES, BasketTask, MethodResult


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

    One sample is one rollout with its backward pass. The loop stops when a rollout's error is
    at most ``success_error`` or after ``budget`` samples; the best rollout is reported. A
    rollout that the simulator stops (``SimulationError``, e.g. a runaway) ends the training:
    the best rollout before it is reported, the failure in ``details["simulation_failure"]``.

    Args:
        task: The task (its settings fix K and the horizon).
        budget: Most samples (rollouts).
        step_limit: Largest change of one control per iteration [N].
        success_error: Stop once the metric is at most this.
        initial_controls: Start [K, 4, 3] N (default: :func:`hover_controls`).
        progress: Show a progress bar.
    """
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"budget must be a positive int, got {budget!r}")
    if not (step_limit > 0):
        raise ValueError(f"step_limit must be positive, got {step_limit}")
    start = hover_controls(task) if initial_controls is None else initial_controls
    controls = start.detach().clone().requires_grad_(True)
    step_size = free_flight_step(task)
    clock = time.perf_counter()
    curve, losses, gradient_norms = [], [], []
    best = None
    simulation_failure = None
    bar = tqdm(range(1, budget + 1), desc="ours (open loop)", unit="sample", disable=not progress)
    for sample in bar:
        try:
            positions = task.rollout_open_loop(controls)
        except SimulationError as failure:  # the training ran away: keep what it found
            if best is None:
                raise
            simulation_failure = f"sample {sample}: {failure}"
            break
        loss = task.loss(positions)
        error = task.error(positions)
        curve.append([sample, error])
        losses.append(float(loss.detach()))
        if best is None or error < best[0]:
            best = (error, sample, positions.detach(), controls.detach().clone())
        bar.set_postfix(error=f"{error:.3f}", best=f"{best[0]:.3f}")
        if error <= success_error:
            break
        (gradient,) = torch.autograd.grad(loss, controls)
        gradient_norms.append(float(gradient.norm()))
        with torch.no_grad():
            controls -= (step_size * gradient).clamp(-step_limit, step_limit)
    bar.close()
    error, samples, positions, best_controls = best
    return MethodResult(
        error=error,
        samples=samples,
        env_steps=0,
        simulated_steps=len(curve) * task.settings.horizon_steps,
        wall_s=time.perf_counter() - clock,
        curve=curve,
        positions=positions,
        details={"simulation_failure": simulation_failure, "losses": losses, "gradient_norms": gradient_norms,
                 "step_size": step_size, "step_limit": step_limit, "controls": best_controls.tolist()},
    )
