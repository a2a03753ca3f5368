"""Tests of the motion-control experiment (paper §4.3): the task, its gradients, the methods."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from clothgrad.errors import SimulationError
from clothgrad.experiments.control import BasketTask, TaskSettings
from clothgrad.experiments.control.fc_policy import FCPolicy, force_space_step, make_policy, train_fc_policy
from clothgrad.experiments.control.open_loop import optimize_controls
from clothgrad.experiments.control.point_mass import point_mass_forces
from clothgrad.experiments.control.task import CORNER_NODES

# 9 steps of 0.01 s: the cloth, 1.7 cm above the table, lands on it (impacts in steps 1-4, then
# repulsion and friction)
TABLE_CONTACT = TaskSettings(horizon_steps=9, control_steps=9, interval_steps=3, policy_interval_steps=3,
                             checkpoint_every=None)


@pytest.fixture(scope="module")
def contact_task() -> BasketTask:
    return BasketTask(TABLE_CONTACT)


def test_final_loss_gradient_matches_central_differences_through_table_contact(contact_task: BasketTask):
    """d(final loss)/d(36 corner controls) equals central differences (float64) while the cloth
    lands on the table (impact zones, then repulsion and friction), to 1e-5 of the largest entry
    (the difference quotient's own error at h = 1e-6 N is ~3e-7)."""
    task = contact_task
    generator = torch.Generator().manual_seed(3)
    # sideways and downward pushes: the cloth slides on the table
    start = 0.05 * torch.randn(3, 4, 3, generator=generator, dtype=torch.float64)
    start[..., 2] -= 0.05
    controls = start.clone().requires_grad_(True)
    positions = task.rollout_open_loop(controls)
    stats = task.sim.stats()
    assert sum(stats["impacts"]) > 0 and stats["proximity_pairs"][-1] > 0, "the rollout must touch the table"
    task.loss(positions).backward()
    analytic = controls.grad.reshape(-1)

    step = 1e-6  # N
    numeric = torch.empty(36, dtype=torch.float64)
    with torch.no_grad():
        for i in range(36):
            delta = torch.zeros(36, dtype=torch.float64)
            delta[i] = step
            plus = task.loss(task.rollout_open_loop(start + delta.reshape(3, 4, 3)))
            minus = task.loss(task.rollout_open_loop(start - delta.reshape(3, 4, 3)))
            numeric[i] = (plus - minus) / (2 * step)
    assert analytic.shape == (36,)
    assert float(numeric.abs().max()) > 0
    assert torch.allclose(analytic, numeric, rtol=0, atol=1e-5 * float(numeric.abs().max()))


def test_schedule_holds_each_control_for_its_interval_on_the_corners_only(contact_task: BasketTask):
    """Control k acts on the four corners during steps k·interval … (k+1)·interval − 1."""
    controls = torch.arange(36, dtype=torch.float64).reshape(3, 4, 3)
    forces = contact_task.schedule(controls)
    assert forces.shape == (9, 81, 3)
    assert torch.equal(forces[3:6, list(CORNER_NODES)], controls[1].expand(3, 4, 3))
    assert forces[:, 4:].abs().max() == 0


def test_bad_controls_and_settings_are_rejected(contact_task: BasketTask):
    """Wrong control shapes and inconsistent schedules raise ValueError naming the problem."""
    with pytest.raises(ValueError, match="controls must have shape"):
        contact_task.schedule(torch.zeros(2, 4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="multiple of interval_steps"):
        TaskSettings(control_steps=300, interval_steps=70)
    with pytest.raises(ValueError, match="exceeds horizon_steps"):
        TaskSettings(horizon_steps=100, control_steps=300)
    with pytest.raises(ValueError, match="checkpoint_every"):
        TaskSettings(checkpoint_every=15)


def test_point_mass_forces_bring_a_point_mass_to_rest_at_the_target():
    """Integrated on a point mass, the baseline's piecewise-constant forces end at the target at
    rest (to the O(h²) error of holding the force over 0.1 s)."""
    task = BasketTask(TaskSettings())
    forces = point_mass_forces(task)  # [30, 4, 3]
    h = task.settings.policy_interval_steps * task.sim.dt
    position = task.centre_of_mass(task.sim.initial_state().x)
    velocity = torch.zeros(3, dtype=torch.float64)
    for corner_forces in forces:
        acceleration = corner_forces.sum(0) / task.total_mass + task.gravity
        position = position + velocity * h + 0.5 * acceleration * h**2
        velocity = velocity + acceleration * h
    assert float(velocity.norm()) < 1e-9
    assert float((position - task.target).norm()) < 5e-3


def test_open_loop_loss_decreases():
    """A few gradient steps on the 36 controls lower the final loss of a short rollout (from the
    gravity-compensating start, floating free of the table)."""
    task = BasketTask(TaskSettings(horizon_steps=30, control_steps=30, interval_steps=10, checkpoint_every=10))
    result = optimize_controls(task, budget=3, success_error=0.0, progress=False)
    losses = result.details["losses"]
    assert len(losses) == 3 and len(result.details["gradient_norms"]) == 3
    assert losses[2] < losses[1] < losses[0]
    assert result.error == min(e for _, e in result.curve)


class _RunawayFromSecondRollout(BasketTask):
    """The task whose simulator stops every rollout after the first (as at a runaway velocity)."""

    def __init__(self, settings: TaskSettings):
        super().__init__(settings)
        self.rollouts = 0

    def _count(self) -> None:
        self.rollouts += 1
        if self.rollouts > 1:
            raise SimulationError(3, "runaway velocity 1e+03 m/s > max_speed 1e+03 m/s")

    def rollout_open_loop(self, controls):
        self._count()
        return super().rollout_open_loop(controls)

    def rollout_closed_loop(self, policy):
        self._count()
        return super().rollout_closed_loop(policy)


@pytest.mark.parametrize("method", ["ours", "ours_fc"])
def test_a_simulation_failure_ends_training_with_the_best_rollout_before_it(method: str):
    """A rollout the simulator stops ends the training; the result is the best rollout before it
    and names the failure. A failure of the very first rollout is raised."""
    train = optimize_controls if method == "ours" else train_fc_policy
    task = _RunawayFromSecondRollout(TABLE_CONTACT)
    result = train(task, budget=5, success_error=0.0, progress=False)
    assert result.samples == 1 and [s for s, _ in result.curve] == [1]
    assert result.details["simulation_failure"].startswith("sample 2: ")
    assert "runaway velocity" in result.details["simulation_failure"]
    task.rollouts = 1
    with pytest.raises(SimulationError, match="runaway"):
        train(task, budget=5, success_error=0.0, progress=False)


def _free_flight(task: BasketTask) -> BasketTask:
    """The task without obstacles, collisions or repulsion: contact-free flight."""
    import dataclasses

    scene = task.sim.scene
    task.sim = type(task.sim)(dataclasses.replace(scene, obstacles=(), disable=scene.disable | {"proximity", "collision"}))
    return task


def test_free_flight_step_is_the_gauss_newton_step():
    """In contact-free flight (collisions off, no table) one gradient step with the physics step
    size puts the final centre of mass on the target: the loss drops by > 1e6×."""
    from clothgrad.experiments.control.open_loop import free_flight_step, hover_controls

    task = _free_flight(BasketTask(TaskSettings(horizon_steps=30, control_steps=30, interval_steps=10, checkpoint_every=None)))
    controls = (hover_controls(task) + 0.3).requires_grad_(True)
    loss = task.loss(task.rollout_open_loop(controls))
    (gradient,) = torch.autograd.grad(loss, controls)
    with torch.no_grad():
        after = task.loss(task.rollout_open_loop(controls - free_flight_step(task) * gradient))
    assert float(after) < 1e-6 * float(loss.detach())


def test_initial_policy_is_the_weight_carrying_constant(contact_task: BasketTask):
    """The FC policy starts as the constant force that carries the cloth's weight (a quarter on
    each corner), whatever the state: zero output weights, the hover forces as output bias."""
    from clothgrad.experiments.control.open_loop import hover_controls

    policy = make_policy(contact_task)
    observations = torch.randn(5, 6 * 81, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    forces = policy(observations)
    assert forces.shape == (5, 4, 3)
    assert torch.equal(forces, hover_controls(contact_task)[0].expand(5, 4, 3))


def test_tangent_kernel_equals_the_jacobian_product_of_autograd(contact_task: BasketTask):
    """The closed-form ``J' J'ᵀ`` of the FC policy (all parameters but the output bias) equals
    J' J'ᵀ with J' from torch.func.jacrev (float64, to round-off), at states where some hidden
    units are off."""
    torch.manual_seed(4)
    policy = FCPolicy(5, contact_task.target, hidden=16)
    observations = torch.randn(3, 6 * 5, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    params = {name: p.detach() for name, p in policy.named_parameters()}
    jacobians = torch.func.jacrev(lambda values: torch.func.functional_call(policy, values, (observations,)))(params)
    features = ["network.0.weight", "network.0.bias", "network.2.weight"]
    assert set(params) == {*features, "network.2.bias"}
    jacobian = torch.cat([jacobians[name].reshape(36, -1) for name in features], dim=1)
    expected = jacobian @ jacobian.T
    kernel = policy.tangent_kernel(observations)
    assert 0 < float((policy.network[0](observations) > 0).double().mean()) < 1
    assert torch.allclose(kernel, expected, rtol=1e-12, atol=1e-12 * float(expected.abs().max()))


def test_force_space_step_moves_the_forces_at_the_visited_states_by_the_wanted_change(contact_task: BasketTask):
    """The force-space step realizes the wanted force change at the given observations (its
    constant part by the output bias, the rest by a Levenberg-Marquardt step of the weights):
    exactly (to the damping) from the initial policy, whose forces are affine in the only
    parameters with a non-zero Jacobian (the output layer); to second order in the change from
    a random policy."""
    generator = torch.Generator().manual_seed(1)
    observations = torch.randn(6, 6 * 81, dtype=torch.float64, generator=generator)
    change = 1e-4 * torch.randn(6, 4, 3, dtype=torch.float64, generator=generator)
    policy = make_policy(contact_task)
    assert force_space_step(policy, observations, change, step_limit=1.0, damping=1e-10) < 1e-6
    torch.manual_seed(2)
    random_policy = FCPolicy(81, contact_task.target)
    before = random_policy(observations).detach()
    residual = force_space_step(random_policy, observations, change, step_limit=1.0, damping=1e-10)
    assert residual < 1e-2
    assert torch.allclose(random_policy(observations).detach() - before, change, rtol=0, atol=1e-2 * float(change.abs().max()))


def test_force_step_is_clipped_after_its_constant_part_is_taken(contact_task: BasketTask):
    """A contact spike (one query's step 1e6 × the others', of the other sign) moves the
    constant force by +step_limit, as the open-loop method's sum-then-clip would (clipping each
    query first would have averaged to the small entries' sign), and the forces at the visited
    states follow it on average (the clipped rest is centred, so its fit does not cancel it)."""
    policy = make_policy(contact_task)
    observations = torch.randn(10, 6 * 81, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    step = torch.full((10, 4, 3), -0.02, dtype=torch.float64)
    step[3] = 1e4
    bias = policy.network[-1].bias.detach().clone()
    before = policy(observations).detach()
    force_space_step(policy, observations, step, step_limit=0.1, damping=0.1)
    assert torch.allclose(policy.network[-1].bias.detach() - bias, torch.full((12,), 0.1, dtype=torch.float64))
    # the forces at the visited states move by the constant part on average: the rest's fit is centred
    realized = (policy(observations).detach() - before).mean(dim=0)
    assert torch.allclose(realized, torch.full((4, 3), 0.1, dtype=torch.float64), rtol=0.05)
    assert float(step.clamp(-0.1, 0.1).mean()) < 0


def test_fc_training_steps_are_scaled_like_the_gauss_newton_step_in_free_flight():
    """In contact-free flight, three force-space steps of the policy from a constant force that
    misses (loss 9.4 m²) lower the loss at every step and by > 1000× in all: the step size of
    the open-loop method, applied to the policy's forces, is the right scale for it too."""
    task = _free_flight(BasketTask(TaskSettings(horizon_steps=30, control_steps=30, interval_steps=10,
                                                policy_interval_steps=10, checkpoint_every=None)))
    result = train_fc_policy(task, budget=4, step_limit=1e3, success_error=0.0, progress=False)
    losses = result.details["losses"]
    assert losses[0] > 1
    assert losses[3] < losses[2] < losses[1] < losses[0]
    assert losses[3] < 1e-3 * losses[0]


def test_fc_policy_parameters_receive_finite_nonzero_gradients(contact_task: BasketTask):
    """Backpropagating the final loss through a rollout with the FC policy in the loop gives every
    parameter tensor a finite, non-zero gradient."""
    torch.manual_seed(0)
    policy = FCPolicy(contact_task.sim.num_vertices, contact_task.target)
    assert [tuple(p.shape) for p in policy.parameters()] == [(200, 486), (200,), (12, 200), (12,)]
    positions = contact_task.rollout_closed_loop(lambda step, state: policy(policy.observe(state.x, state.v)))
    contact_task.loss(positions).backward()
    for name, parameter in policy.named_parameters():
        assert parameter.grad is not None, name
        assert bool(torch.isfinite(parameter.grad).all()), name
        assert float(parameter.grad.abs().max()) > 0, name


def test_fc_training_reports_samples_and_curve(contact_task: BasketTask):
    """``train_fc_policy`` counts one sample per rollout and reports the best one."""
    result = train_fc_policy(contact_task, budget=2, success_error=0.0, progress=False)
    assert [s for s, _ in result.curve] == [1, 2]
    assert result.simulated_steps == 2 * 9 and result.env_steps == 2 * 3
    assert result.positions.shape == (10, 81, 3)
    assert len(result.details["losses"]) == 2 and len(result.details["fit_residuals"]) == 2
    assert torch.tensor(result.details["forces"]).shape == (3, 4, 3)


def test_cli_quick_run_writes_the_documented_json(tmp_path: Path):
    """``experiment control --quick`` prints Table 3 and writes JSON with every method's fields,
    the paper's numbers, the plot and the video."""
    from clothgrad.cli import main

    path = tmp_path / "control.json"
    assert main(["experiment", "control", "--quick", "--no-progress", "--json", str(path)]) == 0
    result = json.loads(path.read_text())
    assert {"results", "paper", "command", "versions", "machine"} <= result.keys()
    assert set(result["results"]) == {"ours", "ours_fc", "point_mass", "ppo"}
    for method, entry in result["results"].items():
        assert {"error", "samples", "env_steps", "simulated_steps", "wall_s", "curve", "best_rollout"} <= entry.keys(), method
        assert entry["error"] > 0
    assert result["paper"]["ours"] == {"error": 0.17, "samples": 53}
    assert result["results"]["ppo"]["env_steps"] >= 20
    assert {"gymnasium", "stable_baselines3"} <= result["versions"].keys()
    assert (tmp_path / "control.png").stat().st_size > 0
    assert Path(result["video"]).stat().st_size > 0
