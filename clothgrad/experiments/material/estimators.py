"""The optimizers of material estimation: ours (SGD with momentum on gradients through the
simulator, the paper's), L-BFGS on central finite differences (the paper's baseline of Wang et
al.), and, beyond the paper, L-BFGS and Adam on the simulator's gradients, all with the same
loss, horizon schedule and budget (paper §4.2).

The loss of a horizon of ``h`` frames is the mean squared vertex distance [m²] between the
simulated and the observed frames 1 … h, everything simulated from the observed start state.
The horizon starts at one frame and grows by one whenever the loss falls below
``loss_threshold``, or stops falling (less than ``plateau_decrease`` relative decrease over
``plateau_iterations`` iterations), until it covers all input frames. The optimizers work on
``θ`` of :class:`~clothgrad.experiments.material.parametrization.AsinhMaterial` and see the loss in
units of ``loss_unit`` (a unit, not a change of the physics).

Ours adapts its learning rate by the "bold driver" rule (Battiti 1989): ×``lr_increase`` after an
iteration that lowered the loss; an iteration that raised it (or blew up) is undone, with
×``lr_decrease`` and the momentum forgotten; a new horizon is a new loss, so no comparison is made across a horizon change. This
replaces the paper's per-fabric tuning of the learning rate by one setting for all fabrics.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from clothgrad import SimulationError, Simulator
from clothgrad.experiments.material.observations import Observation
from clothgrad.experiments.material.parametrization import PARAMETER_COUNT, AsinhMaterial


@dataclass(frozen=True)
class EstimationSettings:
    """Loss, horizon schedule, stop rules and budgets (the same for every method), and each
    optimizer's own settings.

    Attributes:
        frames_input: Observed frames the estimation sees (1 … frames_input).
        frames_eval: Frames of the simulation error (1 … frames_eval).
        max_iterations: Optimizer iterations per run (the budget).
        max_rollouts: Simulations per run (``None``: no limit); L-BFGS needs 2 · 40 + 1 per
            loss evaluation.
        loss_threshold: Add a frame to the horizon once its loss is below this [m²].
        plateau_iterations, plateau_decrease: Add a frame also when the loss fell by less than
            the fraction ``plateau_decrease`` over the last ``plateau_iterations`` iterations.
        loss_tolerance: Stop once the loss over all input frames is below this [m²].
        loss_unit: The optimizers minimize ``loss / loss_unit`` [m²].
        learning_rate, momentum, lr_increase, lr_decrease: Ours: SGD with momentum, bold-driver
            learning rate (in units of θ per loss unit).
        adam_learning_rate: Adam's step size (in units of θ); ``lr_decrease`` cuts it after a
            failed step.
        adam_final_lr_factor: Adam's step size is multiplied by this once the horizon covers all
            input frames (the refinement of the final loss).
        lbfgs_learning_rate, lbfgs_history, lbfgs_line_search, fd_step: L-BFGS with a strong-Wolfe
            line search of at most ``lbfgs_line_search`` further loss evaluations per iteration,
            on central differences with step ``fd_step`` in θ (a relative step of the parameter).
    """

    frames_input: int = 25
    frames_eval: int = 50
    max_iterations: int = 150
    max_rollouts: int | None = None
    loss_threshold: float = 1e-5
    plateau_iterations: int = 3
    plateau_decrease: float = 0.05
    loss_tolerance: float = 1e-9
    loss_unit: float = 1e-4
    learning_rate: float = 0.1
    momentum: float = 0.9
    lr_increase: float = 1.1
    lr_decrease: float = 0.5
    adam_learning_rate: float = 0.05
    adam_final_lr_factor: float = 0.2
    lbfgs_learning_rate: float = 1.0
    lbfgs_history: int = 10
    lbfgs_line_search: int = 5
    fd_step: float = 1e-4

    def __post_init__(self) -> None:
        for name in ("frames_input", "frames_eval", "max_iterations", "plateau_iterations", "lbfgs_history",
                     "lbfgs_line_search"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"EstimationSettings.{name} must be a positive int, got {value!r}")
        if self.max_rollouts is not None and (not isinstance(self.max_rollouts, int) or self.max_rollouts < 1):
            raise ValueError(f"EstimationSettings.max_rollouts must be a positive int or None, got {self.max_rollouts!r}")
        for name in ("loss_threshold", "loss_tolerance", "loss_unit", "learning_rate", "adam_learning_rate",
                     "lbfgs_learning_rate", "fd_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EstimationSettings.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 < self.adam_final_lr_factor <= 1:
            raise ValueError(
                f"EstimationSettings.adam_final_lr_factor must be in (0, 1], got {self.adam_final_lr_factor!r}"
            )
        if not 0 <= self.momentum < 1:
            raise ValueError(f"EstimationSettings.momentum must be in [0, 1), got {self.momentum!r}")
        if not 0 <= self.plateau_decrease < 1:
            raise ValueError(f"EstimationSettings.plateau_decrease must be in [0, 1), got {self.plateau_decrease!r}")
        if not (self.lr_increase >= 1 and 0 < self.lr_decrease <= 1):
            raise ValueError("EstimationSettings: need lr_increase >= 1 and 0 < lr_decrease <= 1")


@dataclass
class EstimationRun:
    """One optimization: its estimate and every iteration.

    Attributes:
        theta: The final ``θ`` [40].
        history: One entry per iteration: ``iteration``, ``horizon`` (frames), ``loss`` [m²] at
            the iteration's start point, ``density`` kg/m², ``stretching`` [6][4] N/m,
            ``bending`` [3][5] N·m (that point's material), ``wall_s`` (cumulative, s),
            ``failure`` (only where the simulation blew up; ``loss`` is then ``None``),
            ``rollouts`` and ``steps`` (cumulative simulations and simulated steps).
        wall_s: Wall time of all iterations [s].
        cpu_s: CPU time of this process during them [s] (on a shared machine, what the run
            itself cost: with one thread it is the wall time the run would take alone).
        rollouts: Simulations run.
        steps: Steps simulated, over all rollouts.
        horizon_steps: Σ over iterations of the horizon's steps (the steps of one loss).
        stop_reason: Why it stopped.
    """

    theta: torch.Tensor
    history: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    cpu_s: float = 0.0
    rollouts: int = 0
    steps: int = 0
    horizon_steps: int = 0
    stop_reason: str = ""


class HorizonLoss:
    """The loss of a horizon, by simulation from the observed start state.

    Args:
        sim: The estimation's simulator (scene with the initial guess).
        observation: The observed trajectory.
        material: The parametrization.
    """

    def __init__(self, sim: Simulator, observation: Observation, material: AsinhMaterial):
        self.sim, self.observation, self.material = sim, observation, material
        self.frame_steps = sim.scene.frame_steps
        self.rollouts = 0
        self.steps = 0

    def __call__(self, theta: torch.Tensor, horizon: int) -> torch.Tensor:
        """Mean squared vertex distance [m²] over frames 1 … ``horizon`` (differentiable in θ)."""
        steps = horizon * self.frame_steps
        self.rollouts += 1
        self.steps += steps
        xs = self.sim.rollout(steps, state=self.observation.start, params=self.material.params(theta))
        simulated = xs[self.frame_steps :: self.frame_steps]
        return (simulated - self.observation.positions[1 : horizon + 1]).square().sum(-1).mean()


Progress = Callable[[dict[str, Any]], None]

CATASTROPHIC_RISE = 100.0
"""Adam: a step whose loss is more than this many times its start point's failed (one more
frame of horizon raises a per-frame mean loss by far less)."""
FAILURES_IN_A_ROW = 5
"""Adam: this many failed steps in a row end the run."""


def estimate_sgd(loss: HorizonLoss, settings: EstimationSettings, progress: Progress | None = None) -> EstimationRun:
    """Ours: SGD with momentum on the simulator's gradient, bold-driver learning rate.

    An iteration whose loss is higher than the last accepted one's, or whose simulation blew up
    (``SimulationError``; its loss is recorded as ``None`` with the error), is rejected: ``θ``
    goes back to that point (whose gradient is kept), the learning rate is cut and the momentum
    forgotten. The estimate is the last accepted point.
    """
    theta = loss.material.zeros().requires_grad_(True)
    optimizer = torch.optim.SGD([theta], lr=settings.learning_rate, momentum=settings.momentum)
    schedule = _Schedule(settings)
    run = EstimationRun(theta=theta)
    accepted: tuple[torch.Tensor, torch.Tensor, float] | None = None
    clock, cpu = time.perf_counter(), time.process_time()
    while True:
        horizon = schedule.horizon
        optimizer.zero_grad()
        # a step into a blow-up (loss inf) is rejected like any other uphill step
        current = _evaluate(loss, theta, horizon, settings, run, clock, can_fail=accepted is not None)
        if accepted is not None and current > accepted[2]:
            with torch.no_grad():
                theta.copy_(accepted[0])
            theta.grad = accepted[1].clone()
            optimizer.state[theta].pop("momentum_buffer", None)
            factor = settings.lr_decrease
        else:
            factor = settings.lr_increase if accepted is not None else 1.0
            accepted = (theta.detach().clone(), theta.grad.detach().clone(), current)
        for group in optimizer.param_groups:
            group["lr"] *= factor
        if progress is not None:
            progress(run.history[-1])
        if schedule.update(current, run, loss):
            break
        optimizer.step()
        if schedule.horizon != horizon:
            accepted = None  # a longer horizon is a new loss
    run.theta = accepted[0] if accepted is not None else theta.detach().clone()
    run.wall_s, run.cpu_s = time.perf_counter() - clock, time.process_time() - cpu
    return run


def estimate_adam(loss: HorizonLoss, settings: EstimationSettings, progress: Progress | None = None) -> EstimationRun:
    """Beyond the paper: Adam (``torch.optim.Adam``) on the simulator's gradient.

    The 40 entries' sensitivities differ by orders of magnitude even on the asinh scale (at the
    start on gray-interlock, 10 frames: ∂loss/∂θ is 1.7e-3 for the density, 1e-4–5e-4 for the
    stretching table's first row, 1e-7–6e-6 for the bending table), so one learning rate of
    SGD hardly moves the bending and the weakly coupled entries; Adam scales each entry's step
    by its gradient's running RMS. Every loss evaluation takes a step (no rejection of uphill
    steps: on the full horizon Adam often wanders to 10–1,600 times its best loss and comes back
    lower, and runs that went back to their best points instead ended worse, navy-sparkle-sweat
    at 5–11 % in three of three); the estimate is the point of lowest loss on the last horizon
    reached (a longer horizon is a new loss). Once the horizon covers all input frames the step
    size is cut by ``adam_final_lr_factor`` (0.2): the full horizon's loss has valleys narrower
    than the 5 % steps that serve the short horizons (arcsim navy-sparkle-sweat left a 1.3e-4 m²
    point for 4.5e-2 m² in 18 such steps, the density moving 7 % a step; with 1 % steps it
    reached 4e-5 m² on the same rounding, 2.6e-5 on another). Two rules send the iterate back
    to an earlier point, each dropping Adam's momentum (its first moment; the second, the per-entry scale, is
    kept, so the next step is a short one along the gradient there, not a fresh Adam's step of
    the full step size in every entry):

    - A *failed* step — its simulation blew up (``SimulationError``, recorded with loss
      ``None``), or its loss is more than ``CATASTROPHIC_RISE`` times that of the point it was
      taken from (recorded with its loss and a ``failure``) — is undone: the next step is taken
      from that point with its gradient (no second rollout) and a step size cut by
      ``lr_decrease``. ``FAILURES_IN_A_ROW`` failed steps in a row end the run.
    - A longer horizon starts from the best point of the last one when the last iterate's loss
      is over ``CATASTROPHIC_RISE`` times that point's: in the paper's dialect
      tango-red-jet-set climbed from 1e-5 to 0.15 m² in ten steps (each under the failure
      threshold, carried by Adam's momentum) while the plateau rule kept adding frames, and
      never came back.
    """
    theta = loss.material.zeros().requires_grad_(True)
    schedule = _Schedule(settings)
    final_factor = settings.adam_final_lr_factor
    optimizer = torch.optim.Adam([theta], lr=settings.adam_learning_rate * (final_factor if schedule.final else 1.0))
    run = EstimationRun(theta=theta)
    best: _Point | None = None  # of the current horizon
    last_good: _Point | None = None
    failures = 0
    clock, cpu = time.perf_counter(), time.process_time()
    while True:
        horizon = schedule.horizon
        optimizer.zero_grad()
        current = _evaluate(loss, theta, horizon, settings, run, clock, can_fail=last_good is not None)
        failed = math.isinf(current) or (last_good is not None and current > CATASTROPHIC_RISE * last_good.loss)
        if failed:
            failures += 1
            if not math.isinf(current):  # a blow-up's entry carries its error already
                run.history[-1]["failure"] = (
                    f"loss {current:.3g} m², over {CATASTROPHIC_RISE:g} × the last good point's {last_good.loss:.3g} m²"
                )
        else:
            failures = 0
            last_good = _Point(theta.detach().clone(), theta.grad.detach().clone(), current)
            if best is None or current < best.loss:
                best = last_good
        if progress is not None:
            progress(run.history[-1])
        if failures >= FAILURES_IN_A_ROW:
            run.stop_reason = f"{failures} failed steps in a row"
            break
        if schedule.update(math.inf if failed else current, run, loss):
            break
        if failed:
            for group in optimizer.param_groups:
                group["lr"] *= settings.lr_decrease
        if schedule.horizon != horizon:
            if schedule.final:
                for group in optimizer.param_groups:
                    group["lr"] *= final_factor
            start = best if best is not None else last_good  # no best: only failed steps on this horizon
            if failed or current > CATASTROPHIC_RISE * start.loss:
                _go_back(optimizer, theta, start, step=False)  # the longer horizon is evaluated there
            else:
                optimizer.step()
            best = None  # a longer horizon is a new loss
        elif failed:
            _go_back(optimizer, theta, last_good, step=True)
        else:
            optimizer.step()
    final = best if best is not None else last_good  # no best: a new horizon with only failed steps
    run.theta = final.theta
    run.wall_s, run.cpu_s = time.perf_counter() - clock, time.process_time() - cpu
    return run


@dataclass(frozen=True)
class _Point:
    """An evaluated point of an optimization: ``θ`` [40], its gradient [40] (loss units), its loss [m²]."""

    theta: torch.Tensor
    grad: torch.Tensor
    loss: float


def _go_back(optimizer: torch.optim.Adam, theta: torch.Tensor, point: _Point, *, step: bool) -> None:
    """Move ``theta`` back to ``point`` and drop Adam's first moment (keep its second); with
    ``step``, take the next step from there with the point's stored gradient."""
    with torch.no_grad():
        theta.copy_(point.theta)
    state = optimizer.state.get(theta)
    if state:
        state["exp_avg"].zero_()
    if step:
        theta.grad = point.grad.clone()
        optimizer.step()


def estimate_lbfgs(
    loss: HorizonLoss, settings: EstimationSettings, progress: Progress | None = None, *,
    gradient: Literal["fd", "autograd"] = "fd",
) -> EstimationRun:
    """L-BFGS (``torch.optim.LBFGS``, strong Wolfe) on the loss.

    With ``gradient="fd"`` (the baseline of Wang et al.) each loss evaluation costs 2 · 40 + 1
    simulations by central differences (no autograd); with ``"autograd"`` one simulation and its
    backward pass (the simulator's exact gradient). The L-BFGS memory starts afresh with each new
    horizon (a new loss). A line-search trial whose simulation blows up (``SimulationError``) is
    recorded as a failed iteration (loss ``None``, the error kept); the run goes back to the
    last iterate with a fresh memory, whose first step is a short gradient step; after two in a
    row the run stops there. A blow-up of the very first evaluation is raised.
    """
    if gradient not in ("fd", "autograd"):
        raise ValueError(f"gradient must be 'fd' or 'autograd', got {gradient!r}")
    theta = loss.material.zeros().requires_grad_(gradient == "autograd")
    schedule = _Schedule(settings)
    run = EstimationRun(theta=theta)
    clock, cpu = time.perf_counter(), time.process_time()
    horizon, optimizer = None, None
    while True:
        if optimizer is None or schedule.horizon != horizon:
            horizon = schedule.horizon
            optimizer = torch.optim.LBFGS(
                [theta], lr=settings.lbfgs_learning_rate, max_iter=1, max_eval=1 + settings.lbfgs_line_search,
                history_size=settings.lbfgs_history,
                line_search_fn="strong_wolfe", tolerance_grad=0.0, tolerance_change=0.0,  # the schedule decides when to stop
            )
        start = theta.detach().clone()
        first: list[float] = []

        def closure() -> torch.Tensor:
            if gradient == "fd":
                value, grad = _central_differences(loss, theta.detach(), horizon, settings.fd_step)
            else:
                with torch.enable_grad():
                    loss_value = loss(theta, horizon)
                    value, (grad,) = float(loss_value.detach()), torch.autograd.grad(loss_value, theta)
            theta.grad = grad / settings.loss_unit
            first.append(value)
            return torch.tensor(value / settings.loss_unit, dtype=theta.dtype)

        try:
            optimizer.step(closure)
        except SimulationError as error:  # a line-search trial blew up
            if not run.history:
                raise
            again = run.history[-1]["loss"] is None  # the last iteration blew up too
            with torch.no_grad():
                theta.copy_(start)
            _record(run, loss, start, horizon, None, clock, failure=str(error))
            if progress is not None:
                progress(run.history[-1])
            if again:
                run.stop_reason = f"two blow-ups in a row: {error}"
                break
            if schedule.update(math.inf, run, loss):  # counted like SGD's rejected blow-ups
                break
            optimizer = None  # back to the last iterate with a fresh memory: a short gradient step next
            continue
        _record(run, loss, start, horizon, first[0], clock)
        if progress is not None:
            progress(run.history[-1])
        if schedule.update(first[0], run, loss):
            break
    run.theta = theta.detach().clone()
    run.wall_s, run.cpu_s = time.perf_counter() - clock, time.process_time() - cpu
    return run


def _evaluate(loss: HorizonLoss, theta: torch.Tensor, horizon: int, settings: EstimationSettings, run: EstimationRun,
              clock: float, *, can_fail: bool) -> float:
    """One loss evaluation [m²] with its gradient in ``theta.grad`` (in loss units), recorded in
    the history; ``math.inf`` where the simulation blew up (recorded with loss ``None`` and the
    error), which is raised instead unless ``can_fail`` (there is a point to go back to)."""
    try:
        value = loss(theta, horizon)
        (value / settings.loss_unit).backward()
    except SimulationError as error:
        if not can_fail:
            raise
        _record(run, loss, theta, horizon, None, clock, failure=str(error))
        return math.inf
    current = float(value.detach())
    _record(run, loss, theta, horizon, current, clock)
    return current


def _central_differences(loss: HorizonLoss, theta: torch.Tensor, horizon: int, step: float) -> tuple[float, torch.Tensor]:
    """The loss [m²] and its central-difference gradient [40] (2 · 40 + 1 simulations)."""
    with torch.no_grad():
        value = float(loss(theta, horizon))
        gradient = torch.empty(PARAMETER_COUNT, dtype=theta.dtype)
        for i in range(PARAMETER_COUNT):
            offset = torch.zeros_like(theta)
            offset[i] = step
            gradient[i] = (float(loss(theta + offset, horizon)) - float(loss(theta - offset, horizon))) / (2 * step)
    return value, gradient


class _Schedule:
    """The growing horizon and the stop rules, shared by both optimizers."""

    def __init__(self, settings: EstimationSettings):
        self.settings = settings
        self.horizon = 1
        self.losses: list[float] = []

    @property
    def final(self) -> bool:
        """Whether the horizon covers all input frames."""
        return self.horizon == self.settings.frames_input

    def update(self, value: float, run: EstimationRun, loss: HorizonLoss) -> bool:
        """Account for one iteration's loss [m²]; returns whether to stop (``run.stop_reason`` set)."""
        s = self.settings
        self.losses.append(value)
        final = self.final
        if final and value < s.loss_tolerance:
            run.stop_reason = f"loss below {s.loss_tolerance:g} m² on all input frames"
        elif len(run.history) >= s.max_iterations:
            run.stop_reason = f"{s.max_iterations} iterations"
        elif s.max_rollouts is not None and loss.rollouts >= s.max_rollouts:
            run.stop_reason = f"{s.max_rollouts} rollouts"
        if run.stop_reason:
            return True
        window = self.losses[-s.plateau_iterations - 1 :]
        plateau = len(window) > s.plateau_iterations and min(window[1:]) > (1 - s.plateau_decrease) * window[0]
        if not final and (value < s.loss_threshold or plateau):
            self.horizon += 1
            self.losses = []
        return False


def _record(run: EstimationRun, loss: HorizonLoss, theta: torch.Tensor, horizon: int, value: float | None, clock: float,
            failure: str | None = None) -> None:
    material = loss.material.material(theta)
    steps = horizon * loss.frame_steps
    run.horizon_steps += steps
    run.rollouts, run.steps = loss.rollouts, loss.steps
    run.history.append({
        "iteration": len(run.history),
        "horizon": horizon,
        "loss": value,
        "density": float(material["density"]),
        "stretching": material["stretching"].tolist(),
        "bending": material["bending"].tolist(),
        "wall_s": time.perf_counter() - clock,
        "rollouts": loss.rollouts,
        "steps": loss.steps,
        **({"failure": failure} if failure else {}),
    })


ESTIMATORS: dict[str, Callable[..., EstimationRun]] = {
    "ours": estimate_sgd,
    "lbfgs_fd": functools.partial(estimate_lbfgs, gradient="fd"),
    "ours_lbfgs": functools.partial(estimate_lbfgs, gradient="autograd"),
    "ours_adam": estimate_adam,
}
"""The iterative methods by name."""
