"""Segment checkpointing: memory that grows with T / K + K, not T; gradients; bad arguments."""

from __future__ import annotations

import pytest
import torch

import clothgrad as cg
from clothgrad.benchmarks.memory import HEAP_COUNTED, rollout_memory

from conftest import hanging_sheet


@pytest.mark.skipif(not HEAP_COUNTED, reason="needs glibc's mallinfo2 to count heap bytes")
def test_checkpointed_memory_grows_with_the_segments_not_the_steps():
    """``checkpoint_every=K`` keeps T / K states and one segment's graph: a 400-step rollout
    checkpointed every 10 steps peaks below a 100-step rollout without checkpointing (which
    keeps every step's graph), and further steps at the same K add little."""
    sim = cg.Simulator(hanging_sheet(3))
    # kernels loaded, solver analysed, its factor pool filled: not part of the measurement
    rollout_memory(sim, 20, None)
    rollout_memory(sim, 20, 10)
    plain_100, checkpointed_100, checkpointed_400 = (
        rollout_memory(sim, steps, every)["peak_bytes"] for steps, every in ((100, None), (100, 10), (400, 10))
    )
    assert checkpointed_400 < 0.5 * plain_100, (checkpointed_400, plain_100)
    # what each further step keeps (its statistics, every 10th state) is a tenth of what a
    # recorded step keeps, or less
    assert (checkpointed_400 - checkpointed_100) / 300 < 0.1 * plain_100 / 100, (checkpointed_400, checkpointed_100, plain_100)


def test_checkpointing_a_callable_schedule_gives_the_same_gradient():
    """A callable force schedule (a controller whose weights are no input of the rollout) is
    checkpointed by torch's non-reentrant checkpointing: the gradients to its weights and to
    the initial velocity are those of the plain rollout."""
    sim = cg.Simulator(hanging_sheet(3))
    gain = torch.tensor([0.02, -0.01, 0.03], dtype=torch.float64, requires_grad=True)
    grads = []
    for every in (None, 2):
        v0 = sim.initial_state().v.clone().requires_grad_(True)
        xs = sim.rollout(
            6, state=cg.State(x=sim.initial_state().x, v=v0), forces=lambda k, state: gain * state.v,
            checkpoint_every=every,
        )
        grads.append(torch.autograd.grad(xs[-1].square().sum(), (gain, v0)))
    for a, b in zip(*grads):
        assert float(a.abs().max()) > 0
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-14 * float(a.abs().max()))


@pytest.mark.parametrize("every", [True, 0, -2, 2.0])
def test_checkpoint_every_must_be_a_positive_int(every):
    """``checkpoint_every=True`` (and other non-counts) is refused, naming the argument."""
    sim = cg.Simulator(hanging_sheet(2))
    with pytest.raises(ValueError, match="checkpoint_every must be a positive int"):
        sim.rollout(3, checkpoint_every=every)
