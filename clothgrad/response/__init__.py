"""Collision response: the impact-zone QP, its forward solve and its QR and KKT backward modes."""

from clothgrad.response.qp import (
    BackwardMode,
    KKTResidual,
    QPError,
    QPGradient,
    QPSolution,
    ZoneQP,
    kkt_residual,
    qp_backward_kkt,
    qp_backward_qr,
    solve_zone_qp,
    zone_qp,
)

__all__ = [
    "BackwardMode",
    "KKTResidual",
    "QPError",
    "QPGradient",
    "QPSolution",
    "ZoneQP",
    "kkt_residual",
    "qp_backward_kkt",
    "qp_backward_qr",
    "solve_zone_qp",
    "zone_qp",
]
