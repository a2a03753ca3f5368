"""The per-entry bound on the control methods' force steps, adapted to the rollouts' losses.

The basket task's loss is far from smooth: a step that is exact in free flight (the Gauss–Newton
step of :func:`~clothgrad.experiments.control.open_loop.free_flight_step`) can make the cloth
catch the obstacle's edge or miss the basket, and the final loss then jumps from ~1 m² to
~10³ m² (measured: the open-loop controls went 9.3 → 7.8 → 2385 m² in three samples, the FC
policy 11 → 2020 → 8900 m²). Both methods therefore step from the best point so far, a
trust-region rule on the clipped step:

- a rollout whose loss is lower than the best so far is *accepted*: its gradient gives the next
  step, and the bound grows back (``grow``×, never past its start value);
- otherwise it is *rejected*: the method returns to the best point and retries the same step
  direction with the bound ``shrink``× smaller (no backward pass is needed for a rejected
  rollout; it still counts as a sample).

While every rollout improves, the rule changes nothing: each step is the clipped step of the
plain method.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class StepBound:
    """The largest change of one force entry per step [N], adapted by :meth:`update`.

    Args:
        limit: The bound at the start, and the most it grows back to [N].
        grow: Factor on an accepted rollout (≥ 1).
        shrink: Factor on a rejected rollout (in (0, 1)).
    """

    limit: float
    grow: float = 2.0
    shrink: float = 0.5
    value: float = dataclasses.field(init=False)
    best_loss: float = dataclasses.field(init=False, default=float("inf"))

    def __post_init__(self) -> None:
        if not (self.limit > 0):
            raise ValueError(f"step_limit must be positive, got {self.limit}")
        if not (self.grow >= 1):
            raise ValueError(f"grow must be at least 1, got {self.grow}")
        if not (0 < self.shrink < 1):
            raise ValueError(f"shrink must lie in (0, 1), got {self.shrink}")
        self.value = self.limit

    def update(self, loss: float) -> bool:
        """Accept (``True``, the loss is the best so far) or reject the rollout of ``loss`` [m²]
        and adapt the bound."""
        accepted = loss < self.best_loss
        if accepted:
            self.best_loss = loss
            self.value = min(self.value * self.grow, self.limit)
        else:
            self.value *= self.shrink
        return accepted
