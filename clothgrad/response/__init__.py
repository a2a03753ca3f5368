"""Collision response: the impact-zone QP, its forward solve and its QR and KKT backward modes."""

from clothgrad.response.qp import (
    ADJOINTS,
    BackwardMode,
    KKTResidual,
    QPError,
    QPGradient,
    QPSolution,
    RecordedBackward,
    ZoneQP,
    kkt_residual,
    qp_backward_kkt,
    qp_backward_qr,
    record_backwards,
    solve_zone_qp,
    zone_qp,
)

__all__ = [
    "ADJOINTS",
    "BackwardMode",
    "KKTResidual",
    "QPError",
    "QPGradient",
    "QPSolution",
    "RecordedBackward",
    "ZoneQP",
    "kkt_residual",
    "qp_backward_kkt",
    "qp_backward_qr",
    "record_backwards",
    "solve_zone_qp",
    "zone_qp",
]
