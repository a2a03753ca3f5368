"""Collision detection: continuous collision detection of vertex–face and edge–edge pairs."""

from clothgrad.collision.ccd import (
    CCDResult,
    ccd_edge_edge,
    ccd_edge_edge_detailed,
    ccd_vertex_face,
    ccd_vertex_face_detailed,
    impact_time_gradient,
)

__all__ = [
    "CCDResult",
    "ccd_edge_edge",
    "ccd_edge_edge_detailed",
    "ccd_vertex_face",
    "ccd_vertex_face_detailed",
    "impact_time_gradient",
]
