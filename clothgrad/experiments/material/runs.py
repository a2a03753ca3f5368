"""One (fabric, method) run of material estimation, self-contained so it can run anywhere
(in-process or as a Ray task) and give bitwise the same result on CPU."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import torch

from clothgrad import SimulationError, Simulator, load_scene
from clothgrad.experiments.material.baseline import physical_estimate
from clothgrad.experiments.material.estimators import ESTIMATORS, EstimationSettings, HorizonLoss, Progress
from clothgrad.experiments.observed import simulation_error
from clothgrad.experiments.material.metrics import PARAMETER_METRICS, parameter_errors, trajectory_error
from clothgrad.experiments.material.observations import Observation, read_observation, simulate_observation
from clothgrad.experiments.material.parametrization import AsinhMaterial

METHODS: tuple[str, ...] = ("baseline", "lbfgs_fd", "ours", "ours_lbfgs", "ours_adam")
"""The methods, in Table 2's order: the physical estimate, finite-difference L-BFGS, SGD on
gradients through the simulator (the paper's), and, beyond the paper, L-BFGS and Adam on the
simulator's gradients (the command line's choices, which load without torch, repeat them; a
test keeps the two equal)."""

PAPER_METHODS: tuple[str, ...] = ("ours", "lbfgs_fd", "baseline")
"""The paper's three methods (the default)."""

INITIAL_GUESS = "init_mat"
"""The original's initial guess (the mean of 8 fabrics; README §1.4), as the scene's material."""

RUN_METRICS: tuple[str, ...] = (
    *PARAMETER_METRICS, "simulation_error", "runtime_per_step_per_iter", "runtime_per_simulated_step",
    "cpu_per_step_per_iter", "iterations", "rollouts",
)
"""The numbers of one run that the summary averages over fabrics."""

CLOTH_SIZE = 1.0
"""``L`` of eq. 23 [m]: the wind cloth is 1 m × 1 m."""


@dataclass(frozen=True)
class RunSpec:
    """What one run needs.

    Attributes:
        fabric: The true fabric.
        method: One of ``METHODS``.
        dialect: ``"arcsim"`` or ``"diffsim"``.
        settings: Loss, schedule and budgets.
        observed_frames: Folder of observed OBJ frames, or ``None`` to simulate them.
    """

    fabric: str
    method: str
    dialect: str
    settings: EstimationSettings
    observed_frames: str | None = None


def observe(spec: RunSpec) -> Observation:
    """The run's observation, frames 0 … frames_eval."""
    frames = max(spec.settings.frames_eval, spec.settings.frames_input)
    if spec.observed_frames is None:
        return simulate_observation(spec.fabric, spec.dialect, frames)
    return read_observation(spec.fabric, spec.dialect, frames, spec.observed_frames)


def run_estimation(spec: RunSpec, progress: Progress | None = None) -> dict[str, Any]:
    """Observe, estimate, evaluate: one (fabric, method) result.

    Runs with one torch thread (restored afterwards), so a run gives the same bits in any process.
    A simulation that blows up where no optimizer step can be rejected (the start, a finite
    difference, the evaluation) ends the run with ``"error"`` and every metric ``None``.

    Returns:
        ``{"fabric", "method", "dialect", the five parameter errors, "simulation_error",
        "runtime_per_step_per_iter" (s: wall time of the iterations / Σ of their horizons' steps;
        None for the baseline), "runtime_per_simulated_step" (wall time / all simulated steps),
        "cpu_per_step_per_iter" (CPU time of the process / Σ of the horizons' steps),
        "iterations", "rollouts", "steps", "wall_s", "stop_reason", "estimate": {density,
        stretching, bending}, "truth": {...}, "history": [...], "frame_error": [F]}``.
    """
    if spec.method not in METHODS:
        raise ValueError(f"unknown method {spec.method!r}; choose from {', '.join(METHODS)}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(spec, progress)
    except SimulationError as error:  # one failed run must not end a sweep: it is reported
        return {"fabric": spec.fabric, "method": spec.method, "dialect": spec.dialect,
                **{metric: None for metric in RUN_METRICS}, "error": str(error)}
    finally:
        torch.set_num_threads(threads)


def _run(spec: RunSpec, progress: Progress | None) -> dict[str, Any]:
    settings = spec.settings
    observation = observe(spec)
    sim = Simulator(load_scene("wind", material=INITIAL_GUESS, dialect=spec.dialect))
    material = AsinhMaterial(sim.params)
    clock = time.perf_counter()
    if spec.method == "baseline":
        estimate = physical_estimate(sim, observation, sim.params, settings.frames_input)
        run = None
    else:
        run = ESTIMATORS[spec.method](HorizonLoss(sim, observation, material), settings, progress)
        estimate = material.material(run.theta)
    wall_s = time.perf_counter() - clock
    simulated, observed = _evaluation(sim, observation, material, estimate, settings.frames_eval)
    result = {
        "fabric": spec.fabric,
        "method": spec.method,
        "dialect": spec.dialect,
        **parameter_errors(estimate, observation.truth),
        "simulation_error": trajectory_error(simulated, observed, CLOTH_SIZE),
        "runtime_per_step_per_iter": run.wall_s / run.horizon_steps if run else None,
        "runtime_per_simulated_step": run.wall_s / run.steps if run else None,
        "cpu_per_step_per_iter": run.cpu_s / run.horizon_steps if run else None,
        "iterations": len(run.history) if run else 0,
        "rollouts": run.rollouts if run else 0,
        "steps": run.steps if run else 0,
        "wall_s": wall_s,
        "stop_reason": run.stop_reason if run else "closed form",
        "observation": observation.source,
        "estimate": {k: v.tolist() for k, v in estimate.items()},
        "truth": {k: v.tolist() for k, v in observation.truth.items()},
        "settings": asdict(settings),
        "history": run.history if run else [],
        "frame_error": simulation_error(simulated, observed, CLOTH_SIZE).tolist(),
    }
    return result


def _evaluation(sim: Simulator, observation: Observation, material: AsinhMaterial, estimate: dict[str, torch.Tensor],
                frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The estimate's simulated and the observed frames 0 … frames [m], [frames + 1, V, 3]."""
    params = material.params(material.zeros())
    params.density, params.stretching, params.bending = estimate["density"], estimate["stretching"], estimate["bending"]
    with torch.no_grad():
        xs = sim.rollout(frames * sim.scene.frame_steps, state=observation.start, params=params)[:: sim.scene.frame_steps]
    return xs, observation.positions[: frames + 1]
