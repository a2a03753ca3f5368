"""Material estimation (paper §4.2): metrics by hand, the optimizers' gradients, short runs
that must move toward the truth, observed frames from ``clothgrad simulate``, the command's
input errors, and a Ray sweep that must equal the serial run bit for bit.

Runs are ``--quick``-sized: horizons of a few frames of the 289-vertex wind scene.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import pytest
import torch

import clothgrad as cg
from clothgrad.cli import main
from clothgrad.experiments.material import EstimationSettings, run_material_experiment
from clothgrad.experiments.material.baseline import physical_estimate
from clothgrad.experiments.material.estimators import (
    HorizonLoss, _central_differences, estimate_adam, estimate_lbfgs, estimate_sgd,
)
from clothgrad.experiments.material.metrics import parameter_errors, relative_error, trajectory_error
from clothgrad.experiments.material.observations import simulate_observation
from clothgrad.experiments.material.parametrization import AsinhMaterial
from clothgrad.experiments.material.runs import INITIAL_GUESS, RunSpec, run_estimation

QUICK = EstimationSettings(frames_input=3, frames_eval=4, max_iterations=5, loss_threshold=1e-3)
"""A few seconds per run: the horizon grows every iteration (threshold 1e-3 m²) to 3 frames."""

TIMING = ("wall_s", "runtime_per_step_per_iter", "runtime_per_simulated_step", "cpu_per_step_per_iter")


def without_timings(value):
    """A result with its wall-clock fields removed (everything else must be reproducible)."""
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if k not in TIMING and k not in ("machine", "command", "workers")}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


def test_parameter_errors_by_hand():
    """Eq. 22 on hand-made tables: density, whole table, row 0, rows 1–5, bending."""
    truth = {"density": torch.tensor(0.2), "stretching": torch.ones(6, 4), "bending": torch.full((3, 5), 2.0)}
    stretching = torch.ones(6, 4)
    stretching[0] = 3.0  # row 0 off by 2 in each of 4 entries
    bending = truth["bending"].clone()
    bending[1, 2] = 5.0  # one entry off by 3
    errors = parameter_errors({"density": torch.tensor(0.25), "stretching": stretching, "bending": bending}, truth)
    assert errors["density_error"] == pytest.approx(0.25)
    assert errors["stretching_linear_error"] == pytest.approx(2.0)  # ‖(2, 2, 2, 2)‖ / ‖(1, 1, 1, 1)‖
    assert errors["stretching_nonlinear_error"] == 0.0
    assert errors["stretching_error"] == pytest.approx(4.0 / math.sqrt(24))
    assert errors["bending_error"] == pytest.approx(3.0 / math.sqrt(15 * 4.0))
    with pytest.raises(ValueError, match="shapes differ"):
        relative_error(torch.ones(3), torch.ones(4))
    with pytest.raises(ValueError, match="true value is zero"):
        relative_error(torch.ones(2), torch.zeros(2))


def test_trajectory_error_by_hand():
    """Eq. 23: mean over frames 1…T and vertices of the distance, over L; frame 0 left out."""
    observed = torch.zeros(3, 2, 3, dtype=torch.float64)
    simulated = observed.clone()
    simulated[0, 0] = 100.0  # frame 0 is the shared start: not counted
    simulated[1, 0] = torch.tensor([3.0, 4.0, 0.0])  # 5 m
    simulated[2, 1] = torch.tensor([0.0, 0.0, 1.0])  # 1 m
    assert trajectory_error(simulated, observed, cloth_size=2.0) == pytest.approx((5 + 0 + 0 + 1) / (2 * 2 * 2.0))
    with pytest.raises(ValueError, match="trajectories"):
        trajectory_error(simulated[:1], observed[:1])


def test_asinh_parametrization_is_a_log_scale_that_can_cross_zero():
    """θ = 0 is the initial guess; θ_0 = log 2 doubles the density (a log scale); a coupling
    entry changes sign along θ; ``theta`` inverts ``params``; a non-positive modulus is refused."""
    sim = cg.Simulator(cg.load_scene("wind", material=INITIAL_GUESS))
    material = AsinhMaterial(sim.params)
    start = material.params(material.zeros())
    torch.testing.assert_close(start.stretching, sim.params.stretching, rtol=1e-14, atol=0)
    theta = material.zeros()
    theta[0] = math.log(2.0)
    torch.testing.assert_close(material.params(theta).density, 2 * sim.params.density, rtol=1e-11, atol=0)
    k1 = 1 + 1  # stretching[0, 1], the linear coupling: positive in the initial guess
    theta = material.zeros()
    theta[k1] = -1.0
    assert sim.params.stretching[0, 1] > 0 > material.params(theta).stretching[0, 1]
    theta = torch.linspace(-1, 1, 40, dtype=torch.float64)
    torch.testing.assert_close(material.theta(material.params(theta)), theta, rtol=0, atol=1e-12)
    for name, index, entry in (("bending", (1, 2), 25 + 7), ("stretching", (3, 2), 1 + 14)):
        params = sim.params
        getattr(params, name)[index] = 0.0
        with pytest.raises(ValueError, match=f"entries \\[{entry}\\]"):
            AsinhMaterial(params)


def test_finite_differences_match_the_simulators_gradient():
    """The L-BFGS baseline's central differences and ours' autograd gradient agree (2 frames,
    smooth motion; relative difference ≤ 1e-5 of the gradient's norm: step 1e-4 in θ)."""
    observation = simulate_observation("tango-red-jet-set", "arcsim", 2)
    sim = cg.Simulator(cg.load_scene("wind", material=INITIAL_GUESS))
    loss = HorizonLoss(sim, observation, AsinhMaterial(sim.params))
    theta = loss.material.zeros().requires_grad_(True)
    value = loss(theta, 2)
    value.backward()
    fd_value, fd_gradient = _central_differences(loss, theta.detach(), 2, 1e-4)
    assert fd_value == value.item()
    assert loss.rollouts == 1 + 1 + 2 * 40
    assert (fd_gradient - theta.grad).norm() <= 1e-5 * theta.grad.norm()


def test_ours_lowers_the_loss_and_moves_the_density_toward_the_truth():
    """A few SGD iterations: the loss of the horizon falls and the density error shrinks."""
    settings = EstimationSettings(frames_input=6, frames_eval=6, max_iterations=8, loss_threshold=1.0)
    result = run_estimation(RunSpec("tango-red-jet-set", "ours", "arcsim", settings))
    losses = [entry["loss"] for entry in result["history"] if entry["horizon"] == 6]
    assert min(losses[1:]) < losses[0]
    initial = abs(result["history"][0]["density"] - result["truth"]["density"])
    assert abs(result["estimate"]["density"] - result["truth"]["density"]) < 0.5 * initial
    assert result["iterations"] == 8 and result["rollouts"] == 8
    assert result["steps"] == 2 * sum(entry["horizon"] for entry in result["history"])


def test_lbfgs_counts_its_rollouts_and_lowers_the_loss():
    """Finite-difference L-BFGS: 81 simulations per loss evaluation, and a lower loss after a step."""
    settings = EstimationSettings(frames_input=1, frames_eval=2, max_iterations=2)
    result = run_estimation(RunSpec("tango-red-jet-set", "lbfgs_fd", "arcsim", settings))
    assert result["rollouts"] % 81 == 0 and result["rollouts"] >= 2 * 81
    assert result["history"][1]["loss"] < result["history"][0]["loss"]


def test_baseline_is_isotropic_with_the_prior_bending():
    """The physical estimate: a positive density, rows [t, 0, t, t] with t > 0, the prior's bending."""
    observation = simulate_observation("gray-interlock", "arcsim", 5)
    sim = cg.Simulator(cg.load_scene("wind", material=INITIAL_GUESS))
    estimate = physical_estimate(sim, observation, sim.params, 5)
    t = estimate["stretching"][0, 0]
    assert estimate["density"] > 0 and t > 0
    assert torch.equal(estimate["stretching"], t * torch.tensor([1.0, 0.0, 1.0, 1.0], dtype=t.dtype).expand(6, 4))
    assert torch.equal(estimate["bending"], sim.params.bending)


def test_observed_frames_written_by_clothgrad_simulate_give_the_simulated_result(tmp_path):
    """`clothgrad simulate wind` frames (frame_NNNN.obj, one per frame time, 17 digits) are the
    built-in observation bit for bit, so the estimate is identical."""
    assert main(["simulate", "wind", "--material", "navy-sparkle-sweat", "--steps", "8", "--out", str(tmp_path / "sim"),
                 "--no-video"]) == 0
    common = dict(fabrics=["navy-sparkle-sweat"], methods=["ours", "baseline"], settings=QUICK, progress=False)
    read = run_material_experiment(observed_frames=tmp_path / "sim" / "frames", **common)
    simulated = run_material_experiment(**common)
    assert read["results"]["ours"]["navy-sparkle-sweat"]["observation"].endswith("frames")
    for method in ("ours", "baseline"):
        a, b = read["results"][method]["navy-sparkle-sweat"], simulated["results"][method]["navy-sparkle-sweat"]
        assert without_timings({**a, "observation": None}) == without_timings({**b, "observation": None})


def test_material_command_names_the_bad_observed_file(tmp_path, capsys):
    """--observed-frames errors exit 2 and name the file: a missing frame, a wrong vertex count,
    a NaN, and a folder mixing the two naming schemes."""
    assert main(["simulate", "basket", "--steps", "8", "--out", str(tmp_path / "basket"), "--no-video"]) == 0
    assert main(["simulate", "wind", "--steps", "8", "--out", str(tmp_path / "wind"), "--no-video"]) == 0
    frames = tmp_path / "wind" / "frames"
    args = ["experiment", "material", "--quick", "--methods", "baseline", "--fabrics", "gray-interlock",
            "--json", str(tmp_path / "r.json")]
    short = args + ["--frames-eval", "2", "--frames-input", "2", "--observed-frames"]

    def fails(argv, message):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        assert re.search(message, capsys.readouterr().err), message

    fails(args + ["--observed-frames", str(frames)], "missing frame .*frame_0005.obj")  # --quick needs frames 0-6
    fails(short + [str(tmp_path / "basket" / "frames")], "frame_0000.obj: 81 vertices, the scene's cloth has 289")
    bad = frames / "frame_0002.obj"
    bad.write_text(bad.read_text().replace("\nv ", "\nv nan ", 1))
    fails(short + [str(frames)], "frame_0002.obj:")
    (frames / "0000_00.obj").write_text((frames / "frame_0000.obj").read_text())
    fails(short + [str(frames)], "mixes frame files")


def test_ray_sweep_equals_the_serial_run(tmp_path):
    """Two fabrics × (ours, baseline), --quick, on a local two-worker Ray instance started and
    stopped by the command: the same JSON as the serial run except wall-clock times."""
    common = ["experiment", "material", "--fabrics", "gray-interlock", "tango-red-jet-set", "--methods", "ours", "baseline",
              "--frames-input", "3", "--frames-eval", "4", "--max-iterations", "5", "--loss-threshold", "1e-3"]
    assert main(common + ["--workers", "2", "--json", str(tmp_path / "ray.json")]) == 0
    ray_result = json.loads((tmp_path / "ray.json").read_text())
    serial = run_material_experiment(["gray-interlock", "tango-red-jet-set"], ["ours", "baseline"], settings=QUICK, progress=False)
    serial = json.loads(json.dumps(serial))
    assert ray_result["workers"] == 2 and set(ray_result["results"]["ours"]) == {"gray-interlock", "tango-red-jet-set"}
    for key in ("results", "summary"):
        assert without_timings(ray_result[key]) == without_timings(serial[key])
    assert set(ray_result["summary"]["ours"]) >= {"density_error", "simulation_error", "runtime_per_step_per_iter"}
    assert (tmp_path / "ray_plots" / "errors.png").is_file() and (tmp_path / "ray_plots" / "loss_curves.png").is_file()
    assert (tmp_path / "ray_plots" / "strip_ours_gray-interlock.png").is_file()


class _QuadraticLoss:
    """A stand-in for HorizonLoss: ``(θ − θ*)ᵀ D (θ − θ*)`` [m²] with the simulator-free
    interface the optimizers use; call ``blow_up_at`` raises ``SimulationError`` instead, calls
    ``spike_at`` return the loss times ``spike`` (one factor, or one per call)."""

    frame_steps = 2

    def __init__(self, blow_up_at: int | None = None, spike_at: tuple[int, ...] = (),
                 spike: float | tuple[float, ...] = 1e4):
        sim = cg.Simulator(cg.load_scene("wind", material=INITIAL_GUESS))
        self.material = AsinhMaterial(sim.params)
        self.target = torch.linspace(-0.3, 0.3, 40, dtype=torch.float64)
        self.weights = torch.logspace(-6, -5, 40, dtype=torch.float64)
        self.rollouts = self.steps = 0
        self.blow_up_at = blow_up_at
        self.spikes = dict(zip(spike_at, spike)) if isinstance(spike, tuple) else dict.fromkeys(spike_at, spike)

    def __call__(self, theta, horizon):
        self.rollouts += 1
        self.steps += horizon * self.frame_steps
        if self.rollouts == self.blow_up_at:
            raise cg.SimulationError(3, "runaway velocity")
        value = (self.weights * (theta - self.target) ** 2).sum()
        return self.spikes.get(self.rollouts, 1.0) * value


def test_sgd_rejects_uphill_steps_and_blow_ups():
    """Ours on a quadratic: the accepted losses never rise, a blow-up is recorded as a rejected
    iteration (loss None, the error kept), and the estimate is the best accepted point."""
    settings = EstimationSettings(frames_input=1, max_iterations=40, learning_rate=2.0)
    run = estimate_sgd(_QuadraticLoss(blow_up_at=5), settings)
    failed = [entry for entry in run.history if entry["loss"] is None]
    assert len(failed) == 1 and "runaway velocity" in failed[0]["failure"] and failed[0]["iteration"] == 4
    best = min(entry["loss"] for entry in run.history if entry["loss"] is not None)
    final = float(_QuadraticLoss()(run.theta, 1))
    assert final == best < 0.5 * run.history[0]["loss"]
    with pytest.raises(cg.SimulationError):
        estimate_sgd(_QuadraticLoss(blow_up_at=1), settings)


def test_lbfgs_restarts_from_the_last_iterate_after_a_blow_up():
    """L-BFGS on a quadratic: a line-search trial that blows up is recorded as a failed
    iteration, the run goes on from the last iterate and still lowers the loss; a blow-up of
    the very first evaluation is raised."""
    settings = EstimationSettings(frames_input=1, max_iterations=8)
    reported = []
    run = estimate_lbfgs(_QuadraticLoss(blow_up_at=4), settings, reported.append, gradient="autograd")
    failed = [entry for entry in run.history if entry["loss"] is None]
    assert len(failed) == 1 and "runaway velocity" in failed[0]["failure"]
    assert len(run.history) == 8 and run.history[-1]["loss"] is not None
    assert reported == run.history  # the failed iteration is reported at once, like SGD's
    assert float(_QuadraticLoss()(run.theta, 1)) < 0.5 * run.history[0]["loss"]
    with pytest.raises(cg.SimulationError):
        estimate_lbfgs(_QuadraticLoss(blow_up_at=1), settings, gradient="autograd")


def test_adam_recovers_from_a_blow_up_and_returns_its_best_point():
    """Adam on a quadratic whose 40 curvatures span a decade (the per-entry scaling it is there
    for): a blow-up is recorded (loss None), and the next step is a shorter one from the last
    point that simulated, with its gradient (no second rollout there); the estimate is the
    lowest loss seen, far below the start; a blow-up of the very first evaluation is raised."""
    settings = EstimationSettings(frames_input=1, max_iterations=60, adam_learning_rate=0.05)
    run = estimate_adam(_QuadraticLoss(blow_up_at=6), settings)
    failed = [entry for entry in run.history if entry["loss"] is None]
    assert len(failed) == 1 and "runaway velocity" in failed[0]["failure"] and failed[0]["iteration"] == 5
    density = [entry["density"] for entry in run.history]
    assert 0 < abs(density[6] - density[4]) < abs(density[5] - density[4])  # a shorter step from the last good point
    assert run.rollouts == len(run.history) <= 60  # one rollout per iteration (none for the undone step)
    best = min(entry["loss"] for entry in run.history if entry["loss"] is not None)
    final = float(_QuadraticLoss()(run.theta, 1))
    assert final == best < 0.05 * run.history[0]["loss"]
    with pytest.raises(cg.SimulationError):
        estimate_adam(_QuadraticLoss(blow_up_at=1), settings)


def test_adam_undoes_a_catastrophic_step_and_stops_after_five_failures_in_a_row():
    """A step whose loss jumps 10⁴-fold is a failed step like a blow-up (recorded with its loss
    and the reason, undone); five failed steps in a row end the run at its best point."""
    settings = EstimationSettings(frames_input=1, max_iterations=60, adam_learning_rate=0.05)
    run = estimate_adam(_QuadraticLoss(spike_at=(4,)), settings)
    failed = [entry for entry in run.history if "failure" in entry]
    assert [entry["iteration"] for entry in failed] == [3] and "over 100 × the last good point" in failed[0]["failure"]
    assert len(run.history) == 60 and float(_QuadraticLoss()(run.theta, 1)) < 0.05 * run.history[0]["loss"]
    run = estimate_adam(_QuadraticLoss(spike_at=(4, 5, 6, 7, 8)), settings)
    assert len(run.history) == 8 and run.stop_reason == "5 failed steps in a row"
    assert float(_QuadraticLoss()(run.theta, 1)) == min(entry["loss"] for entry in run.history[:3])


def test_adam_starts_a_longer_horizon_from_the_last_ones_best_point_after_a_catastrophic_rise():
    """Losses far too high for three evaluations (not failures: each under 100 × the one
    before) make the plateau rule add a frame: when the last one is over 100 × the horizon's
    best, the longer horizon's first point is that best point; after a milder rise (20 ×) it
    is the next step from the last iterate."""
    settings = EstimationSettings(frames_input=2, max_iterations=12, adam_learning_rate=0.05, loss_threshold=1e-30)
    for spike, restarts in (((30.0, 900.0, 27000.0, 27000.0), True), (20.0, False)):
        run = estimate_adam(_QuadraticLoss(spike_at=(5, 6, 7, 8), spike=spike), settings)
        assert not any("failure" in entry for entry in run.history)
        horizons = [entry["horizon"] for entry in run.history]
        assert horizons[:7] == [1] * 7 and horizons[7] == 2
        assert (run.history[7]["density"] == run.history[3]["density"]) == restarts  # the best of horizon 1


def _theta_of(loss: _QuadraticLoss, entry: dict) -> torch.Tensor:
    """``θ`` [40] of a history entry's material."""
    params = dataclasses.replace(
        loss.material.initial, density=torch.tensor(entry["density"], dtype=torch.float64),
        stretching=torch.tensor(entry["stretching"], dtype=torch.float64),
        bending=torch.tensor(entry["bending"], dtype=torch.float64),
    )
    return loss.material.theta(params)


@pytest.mark.parametrize(("frames_input", "final_factor", "step"), [(1, 0.2, 0.01), (2, 0.2, 0.01), (2, 1.0, 0.05)])
def test_adam_takes_shorter_steps_once_the_horizon_covers_all_input_frames(frames_input, final_factor, step):
    """Adam's first step moves every entry of θ by its step size: 0.05 × adam_final_lr_factor
    once the horizon covers all input frames, whether it grew there (after the first
    iteration: the loss is below the threshold) or started there; 0.05 with the factor 1."""
    settings = EstimationSettings(frames_input=frames_input, max_iterations=3, adam_learning_rate=0.05,
                                  adam_final_lr_factor=final_factor, loss_threshold=1.0)
    loss = _QuadraticLoss()
    run = estimate_adam(loss, settings)
    assert [entry["horizon"] for entry in run.history] == [1, frames_input, frames_input]
    first_step = _theta_of(loss, run.history[1]) - _theta_of(loss, run.history[0])
    # rtol: Adam's ε = 1e-8 against the smallest entry's gradient, 4.7e-4 loss units
    torch.testing.assert_close(first_step.abs(), torch.full((40,), step, dtype=torch.float64), rtol=1e-4, atol=0)


@pytest.mark.parametrize("factor", [0.0, -0.2, 1.5])
def test_adam_final_lr_factor_outside_0_1_is_an_error(factor):
    with pytest.raises(ValueError, match=r"adam_final_lr_factor must be in \(0, 1\]"):
        EstimationSettings(adam_final_lr_factor=factor)
