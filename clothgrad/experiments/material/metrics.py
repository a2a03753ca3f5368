"""The paper's metrics of material estimation (§4.2, eqs. 22–23)."""

from __future__ import annotations

import torch

from clothgrad.experiments.observed import simulation_error

PARAMETER_METRICS: tuple[str, ...] = (
    "density_error",
    "stretching_error",
    "stretching_linear_error",
    "stretching_nonlinear_error",
    "bending_error",
)
"""The parameter errors, each ``E(P) = ‖P − P0‖_F / ‖P0‖_F`` (eq. 22)."""


def relative_error(estimate: torch.Tensor, truth: torch.Tensor) -> float:
    """Eq. 22: ``‖P − P0‖_F / ‖P0‖_F`` of two tensors of one shape (any units, the same for both).

    Raises:
        ValueError: For different shapes or a zero ``truth``.
    """
    estimate, truth = torch.as_tensor(estimate, dtype=torch.float64), torch.as_tensor(truth, dtype=torch.float64)
    if estimate.shape != truth.shape:
        raise ValueError(f"relative_error: shapes differ, {tuple(estimate.shape)} vs {tuple(truth.shape)}")
    scale = float(torch.linalg.vector_norm(truth))
    if scale == 0.0:
        raise ValueError("relative_error: the true value is zero")
    return float(torch.linalg.vector_norm(estimate - truth)) / scale


def parameter_errors(estimate: dict[str, torch.Tensor], truth: dict[str, torch.Tensor]) -> dict[str, float]:
    """The five parameter errors of eq. 22.

    Args:
        estimate, truth: ``{"density": [] kg/m², "stretching": [6, 4] N/m, "bending": [3, 5] N·m}``
            (any consistent units: the errors are relative).

    Returns:
        ``density_error``, ``stretching_error`` (whole table), ``stretching_linear_error``
        (row 0, the zero-strain coefficients), ``stretching_nonlinear_error`` (rows 1–5) and
        ``bending_error`` (whole table), as fractions (not %).
    """
    s, s0 = torch.as_tensor(estimate["stretching"]), torch.as_tensor(truth["stretching"])
    return {
        "density_error": relative_error(estimate["density"], truth["density"]),
        "stretching_error": relative_error(s, s0),
        "stretching_linear_error": relative_error(s[0], s0[0]),
        "stretching_nonlinear_error": relative_error(s[1:], s0[1:]),
        "bending_error": relative_error(estimate["bending"], truth["bending"]),
    }


def trajectory_error(simulated: torch.Tensor, observed: torch.Tensor, cloth_size: float = 1.0) -> float:
    """Eq. 23, ``E(X) = 1/(n T L) Σ_t Σ_j ‖X_tj − Y_tj‖``, over frames 1 … T of ``[T + 1, V, 3]``
    positions (frame 0, the shared start, is left out), with ``L = cloth_size`` [m]."""
    if simulated.shape != observed.shape or simulated.shape[0] < 2:
        raise ValueError(
            f"trajectory_error: expected two [T + 1, V, 3] trajectories with T >= 1, got "
            f"{tuple(simulated.shape)} and {tuple(observed.shape)}"
        )
    return float(simulation_error(simulated[1:], observed[1:], cloth_size).mean())
