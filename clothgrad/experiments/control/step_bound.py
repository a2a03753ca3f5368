"""The per-entry bound on the control methods' force steps, adapted to the rollouts' losses.

The basket task's loss is rough: a step that is exact in free flight (the Gauss–Newton step of
:func:`~clothgrad.experiments.control.open_loop.free_flight_step`) can make the cloth catch the
obstacle's edge or miss the basket, and the final loss then jumps by orders of magnitude
(measured: the open-loop controls went 9.3 → 7.6 → 2700 m² in three samples; the FC policy's
loss grew to 1.4e6 m² within 25 samples). Near a throw that lands, it changes by 4.5 % for
1e-6 N on every control and by 600× for 1e-3 N (the landing is decided at the basket's rim), so
a strict descent rule (reject every rise) stalls on such a point. The rule here rejects only
blow-ups:

- a rollout whose loss is at most ``reject_factor`` × the best so far is *accepted*: its
  gradient gives the next step; a new best lets the bound grow back (``grow``×, never past its
  start value);
- a larger loss is *rejected*: the method returns to the last accepted point and retries its
  step direction with the bound ``shrink``× smaller (no backward pass is needed for a rejected
  rollout; it still counts as a sample).
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class StepBound:
    """The largest change of one force entry per step [N], adapted by :meth:`update`.

    Args:
        limit: The bound at the start, and the most it grows back to [N].
        reject_factor: A loss above this many times the best so far is rejected (≥ 1; 1 is a
            strict descent rule).
        grow: Factor on a new best loss (≥ 1).
        shrink: Factor on a rejected rollout (in (0, 1)).
    """

    limit: float
    reject_factor: float = 10.0
    grow: float = 2.0
    shrink: float = 0.5
    value: float = dataclasses.field(init=False)
    best_loss: float = dataclasses.field(init=False, default=float("inf"))

    def __post_init__(self) -> None:
        if not (self.limit > 0):
            raise ValueError(f"step_limit must be positive, got {self.limit}")
        if not (self.reject_factor >= 1):
            raise ValueError(f"reject_factor must be at least 1, got {self.reject_factor}")
        if not (self.grow >= 1):
            raise ValueError(f"grow must be at least 1, got {self.grow}")
        if not (0 < self.shrink < 1):
            raise ValueError(f"shrink must lie in (0, 1), got {self.shrink}")
        self.value = self.limit

    def update(self, loss: float) -> bool:
        """Accept (``True``) or reject the rollout of ``loss`` [m²] and adapt the bound."""
        accepted = loss <= self.reject_factor * self.best_loss
        if loss < self.best_loss:
            self.best_loss = loss
            self.value = min(self.value * self.grow, self.limit)
        elif not accepted:
            self.value *= self.shrink
        return accepted
