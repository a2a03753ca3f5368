"""Errors raised by the simulator when a simulation cannot go on."""

from __future__ import annotations


class SimulationError(RuntimeError):
    """The simulation blew up (non-finite or runaway state) at a given step.

    Attributes:
        step: Index of the step that failed (0-based: the step from time ``step·dt``).
        reason: What was detected.
    """

    def __init__(self, step: int, reason: str):
        super().__init__(f"simulation failed at step {step}: {reason}")
        self.step = step
        self.reason = reason
