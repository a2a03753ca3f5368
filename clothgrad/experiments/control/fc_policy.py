"""Method "ours + FC" of Table 3: a two-layer fully-connected policy in the simulation loop,
trained by backpropagation through the whole rollout.

**The policy** is the original work's shape, Linear(486, 200) → ReLU → Linear(200, 12): the 81
nodes' positions and velocities in, the four corners' forces [N] out, queried every policy
interval (0.1 s) of the control window and held in between.

**Observation.** Positions enter relative to the target and divided by the start's distance to
it (4.32 m); velocities divided by that distance per control window (4.32 m / 3 s): both are
O(1) over the task, so that the network's kernel tells the visited states apart. (Raw metres
and m/s work too, but a unit change of the weights then means very different forces at rest on
the table and in flight.)

**Initialization.** The output bias holds the weight-carrying corner forces (a quarter of the
cloth's weight on each corner, the open-loop method's start) and the output weights are zero:
the first policy is that constant, and it knows nothing of any solution. The hidden layer keeps
PyTorch's default (seeded) initialization. From rest on the table a zero force would leave the
gradient almost zero (the table holds the cloth and friction makes it crawl).

**Training: a Gauss–Newton step in the space of the policy's forces.** One sample is one rollout
with the policy in the loop and one backward pass through all of it, which gives the gradient
``g_q = ∂L/∂F_q`` of the final loss with respect to the forces the policy put out at each query
q (read off a zero offset added to them; it includes the effect of those forces on later
observations), and ``∂L/∂θ = Σ_q J_qᵀ g_q`` with ``J_q = ∂F_q/∂θ`` at the visited state. Plain
gradient steps on θ (Adam, lr 1e-3, norm clipping: 104.5 % after 20 samples) move the forces by
arbitrary amounts: the loss has three regimes (on the table L ≈ 9 m², missing the basket and
falling freely L ≈ 3000 m², in it L ≈ 0) and its gradient spans nine orders of magnitude. So
the step is chosen where the open-loop method chooses it, in force space: the Gauss–Newton
step of contact-free flight for forces held over one policy interval, ``ΔF_q = −s g_q`` with
``s`` from :func:`~clothgrad.experiments.control.open_loop.free_flight_step`. The network takes
it in two parts, each clipped to ``±step_limit`` per entry as the open-loop controls are:

- its constant part, ``mean_q ΔF_q``, goes to the output bias: a force held over the whole
  control window (in flight, 96 % of the Gauss–Newton step of such a force);
- the rest, ``R_q = ΔF_q − mean_q ΔF_q`` (centred again after clipping), is fitted by the
  other parameters θ' with the
  smallest change that produces it to first order, the damped (Levenberg–Marquardt) step

      Δθ' = J'ᵀ (J' J'ᵀ + μ I)⁻¹ R,   J' = ∂F/∂θ' at the visited states [12 Q, P'],
      μ = damping · mean diag(J' J'ᵀ)

  (``J' J'ᵀ`` is the network's tangent kernel on the visited states, in closed form).

The damping decides how fast the feedback may change, and it is chosen by measurement on the
basket task (700 steps, budget 60): with ``damping`` 0.1 the loss grew from 9 m² to 8e6 m² and
the 42nd rollout ran away (best 136 %), with 1 the 26th ran away (best 182 %), with 10 (the
default: the fit realizes about a tenth of the rest per step, the constant part all of it) the
loss stayed under ~4000 m² and training reached 8.0 % after 38 samples.

Clipping after the split matters: where the cloth touches something, one query's gradient can
be 1e6 × the others'; the open-loop method sums an interval's gradient before clipping, and so
does the mean here, while clipping each query first and averaging turned such a step into a
majority vote of the many small entries, often of the other sign.

Why split: in the joint least-norm fit the output bias is the most expensive way to change a
force (a unit change of the force costs a unit of bias, but only 1/‖h‖² of output weights,
‖h‖² ≈ 8 for the hidden features h), so a constant change went almost all into ``W₂ h``; as
ReLU features grow linearly with the state, the learnt change then grew with the speed and
height of the throw, and the feedback ran away (a loss of 19873 m² after a step, best 100 %
after 50 samples). The gradient is the true gradient of the whole rollout; the physics enters
only through the step size.
"""

from __future__ import annotations

import torch
from torch import nn

from clothgrad import State
from clothgrad.experiments.control.open_loop import free_flight_step, hover_controls
from clothgrad.experiments.control.task import CORNER_NODES, BasketTask, MethodResult
from clothgrad.experiments.control.training import check_positive, train_through_simulator


class FCPolicy(nn.Module):
    """State feedback: cloth positions [m] and velocities [m/s] → corner forces [N], [4, 3].

    Args:
        vertex_count: Number of cloth nodes V (input size 6 V).
        target: Target position [m], [3]; positions enter relative to it.
        position_scale: Length [m] that positions (relative to the target) are divided by.
        velocity_scale: Speed [m/s] that velocities are divided by.
        initial_forces: Corner forces [N], [4, 3], of the initial (constant) policy: the output
            bias; the output weights start at zero. None: PyTorch's default initialization.
        hidden: Hidden layer width.

    The parameters have the target's dtype.
    """

    def __init__(
        self, vertex_count: int, target: torch.Tensor, *, position_scale: float = 1.0, velocity_scale: float = 1.0,
        initial_forces: torch.Tensor | None = None, hidden: int = 200,
    ):
        super().__init__()
        if not (position_scale > 0 and velocity_scale > 0):
            raise ValueError(f"scales must be positive, got {position_scale} m and {velocity_scale} m/s")
        dtype = target.dtype
        self.network = nn.Sequential(
            nn.Linear(6 * vertex_count, hidden, dtype=dtype), nn.ReLU(),
            nn.Linear(hidden, 3 * len(CORNER_NODES), dtype=dtype),
        )
        self.register_buffer("target", target.detach().clone())
        self.position_scale, self.velocity_scale = float(position_scale), float(velocity_scale)
        if initial_forces is not None:
            output = self.network[-1]
            with torch.no_grad():
                output.weight.zero_()
                output.bias.copy_(initial_forces.reshape(-1))

    def observe(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The network's input [6 V] for positions x [m] and velocities v [m/s], [V, 3]."""
        return torch.cat([((x - self.target) / self.position_scale).reshape(-1), (v / self.velocity_scale).reshape(-1)])

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """Corner forces [N], [..., 4, 3], for observations [..., 6 V] (:meth:`observe`)."""
        return self.network(observation).reshape(*observation.shape[:-1], len(CORNER_NODES), 3)

    def tangent_kernel(self, observations: torch.Tensor) -> torch.Tensor:
        """``J' J'ᵀ`` [12 Q, 12 Q] at observations [Q, 6 V], J' = ∂(outputs [Q, 12])/∂(W₁, b₁, W₂).

        The output bias is left out (:func:`force_space_step` moves it separately). In closed
        form for F = W₂ h + b₂, h = relu(z), z = W₁ o + b₁: ∂F_i/∂W₂ = e_i hᵀ and
        ∂F_i/∂(W₁, b₁) = (W₂[i] ⊙ relu'(z)) (oᵀ, 1), so entry ((q, i), (p, j)) is
        ``δ_ij h_q·h_p + (W₂[i] ⊙ a_q)·(W₂[j] ⊙ a_p) (o_q·o_p + 1)``, a = relu'(z).
        """
        first, _, last = self.network
        pre = first(observations).detach()
        hidden, active = pre.clamp_min(0), (pre > 0).to(pre.dtype)
        outputs = last.out_features
        output_weights = torch.kron(hidden @ hidden.T, torch.eye(outputs, dtype=pre.dtype))
        gated = last.weight.detach()[None] * active[:, None, :]  # [Q, 12, H]
        inputs = observations @ observations.T + 1
        hidden_layer = torch.einsum("qih,pjh,qp->qipj", gated, gated, inputs)
        count = observations.shape[0] * outputs
        return output_weights + hidden_layer.reshape(count, count)

    def feature_parameters(self) -> list[nn.Parameter]:
        """W₁, b₁, W₂: the parameters of :meth:`tangent_kernel` (all but the output bias)."""
        first, _, last = self.network
        return [first.weight, first.bias, last.weight]


def make_policy(task: BasketTask, *, seed: int = 0) -> FCPolicy:
    """The task's policy at its initialization (module docstring), in the task's dtype."""
    start = task.centre_of_mass(task.sim.initial_state().x)
    distance = float((start - task.target).norm())
    window = task.settings.control_steps * task.sim.dt
    torch.manual_seed(seed)
    return FCPolicy(
        task.sim.num_vertices, task.target, position_scale=distance, velocity_scale=distance / window,
        initial_forces=hover_controls(task)[0],
    )


def force_space_step(
    policy: FCPolicy, observations: torch.Tensor, force_step: torch.Tensor, *, step_limit: float, damping: float
) -> float:
    """Change the policy's forces at the visited states by a force step (module docstring).

    The output bias takes the constant part ``mean_q ΔF_q``, clipped to ``±step_limit``; W₁, b₁
    and W₂ take ``J'ᵀ (J' J'ᵀ + μ I)⁻¹ R`` for the rest R, clipped to ``±step_limit`` and centred
    again (a spike's clipped rest is mostly ``−step_limit``: uncentred, its fit cancelled the
    constant part, and the forces moved by 4 % of it).

    Args:
        policy: The policy, updated in place.
        observations: The visited observations [Q, 6 V].
        force_step: The wanted change ΔF of the forces at them [N], [Q, 4, 3], before clipping.
        step_limit: Largest change of the constant part and of the rest, per entry [N].
        damping: μ relative to the mean diagonal of ``J' J'ᵀ``.

    Returns:
        The fit's relative residual ``‖F(θ + Δθ) − F(θ) − ΔF_clipped‖ / ‖ΔF_clipped‖`` at the
        visited states (the damping, which leaves part of R out, and the network's nonlinearity).
    """
    mean = force_step.mean(dim=0)
    constant = mean.clamp(-step_limit, step_limit)
    rest = (force_step - mean).clamp(-step_limit, step_limit)
    rest = rest - rest.mean(dim=0)  # clipping a spike leaves a mean; it must not undo the constant
    kernel = policy.tangent_kernel(observations)
    shift = damping * kernel.diagonal().mean() * torch.eye(kernel.shape[0], dtype=kernel.dtype)
    coefficients = torch.linalg.solve(kernel + shift, rest.reshape(-1))
    parameters = policy.feature_parameters()
    before = policy(observations)
    # Δθ' = J'ᵀ c: a vector-Jacobian product of the outputs at the visited states
    delta = torch.autograd.grad(before, parameters, grad_outputs=coefficients.view_as(before))
    with torch.no_grad():
        for parameter, change in zip(parameters, delta):
            parameter.add_(change)
        policy.network[-1].bias.add_(constant.reshape(-1))
        wanted = constant + rest
        residual = policy(observations) - before - wanted
    return float(residual.norm() / wanted.norm().clamp_min(1e-300))


def train_fc_policy(
    task: BasketTask,
    *,
    budget: int = 100,
    step_limit: float = 0.1,
    damping: float = 10.0,
    success_error: float = 0.1,
    seed: int = 0,
    progress: bool = True,
) -> MethodResult:
    """Train the policy (:func:`make_policy`) through the simulator by force-space Gauss–Newton steps.

    One sample is one rollout with the policy in the loop and its backward pass; the loop
    (success stop, best rollout, a runaway ending it) is
    :func:`~clothgrad.experiments.control.training.train_through_simulator`'s.

    Args:
        task: The task (its settings fix the policy's queries and the horizon).
        budget: Most samples (rollouts).
        step_limit: Largest change per step of one corner force component [N], for the
            constant part of the step and for the rest.
        damping: Levenberg–Marquardt damping of the fit, relative to the kernel's mean diagonal.
        success_error: Stop once the metric is at most this.
        seed: Seeds the hidden layer's initialization.
        progress: Show a progress bar.
    """
    check_positive("step_limit", step_limit)
    check_positive("damping", damping)
    s = task.settings
    query_count = s.control_steps // s.policy_interval_steps
    step_size = free_flight_step(task, s.policy_interval_steps)
    policy = make_policy(task, seed=seed)
    gradient_norms: list[float] = []
    fit_residuals: list[float] = []
    # a zero offset on each query's forces: its gradient is ∂L/∂F_q
    offsets = task.target.new_zeros(query_count, len(CORNER_NODES), 3, requires_grad=True)
    observations: dict[int, torch.Tensor] = {}  # by query (checkpointing re-runs queries)
    forces: dict[int, torch.Tensor] = {}

    def controller(step: int, state: State) -> torch.Tensor:
        query = step // s.policy_interval_steps
        observation = policy.observe(state.x, state.v)
        observations[query] = observation.detach()
        output = policy(observation) + offsets[query]
        forces[query] = output.detach()
        return output

    def rollout() -> tuple[torch.Tensor, torch.Tensor]:
        positions = task.rollout_closed_loop(controller)
        return positions, torch.stack([forces[q] for q in range(query_count)])

    def improve(loss: torch.Tensor) -> None:
        force_gradient, *parameter_gradients = torch.autograd.grad(loss, [offsets, *policy.parameters()])
        gradient_norms.append(float(torch.cat([g.reshape(-1) for g in parameter_gradients]).norm()))
        visited = torch.stack([observations[q] for q in range(query_count)])
        step = -step_size * force_gradient
        fit_residuals.append(force_space_step(policy, visited, step, step_limit=step_limit, damping=damping))

    return train_through_simulator(
        task, name="ours + FC", budget=budget, success_error=success_error, rollout=rollout, improve=improve,
        controls_key="forces", env_steps_per_sample=query_count, progress=progress,
        details={
            "gradient_norms": gradient_norms, "fit_residuals": fit_residuals,
            "step_size": step_size, "step_limit": step_limit, "damping": damping,
            "position_scale_m": policy.position_scale, "velocity_scale_m_per_s": policy.velocity_scale,
            "parameters": sum(p.numel() for p in policy.parameters()),
        },
    )
