"""clothgrad: differentiable cloth simulation as a PyTorch layer.

Liang, Lin, Koltun, "Differentiable Cloth Simulation for Inverse Problems" (NeurIPS 2019), with
exact gradients through the implicit solve and through collision handling (repulsion, friction,
impact-zone QPs with their contact geometry).
"""

from clothgrad.errors import SimulationError
from clothgrad.gradients import GradientReport, gradcheck
from clothgrad.response.impact_zones import CollisionFallbackWarning, CollisionResolutionError
from clothgrad.scene import Scene, load_scene, scene_names
from clothgrad.simulator import Simulator
from clothgrad.state import Params, State

__all__ = [
    "CollisionFallbackWarning",
    "CollisionResolutionError",
    "GradientReport",
    "Params",
    "Scene",
    "SimulationError",
    "Simulator",
    "State",
    "gradcheck",
    "load_scene",
    "scene_names",
]

__version__ = "0.1.0"
