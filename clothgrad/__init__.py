"""clothgrad: differentiable cloth simulation as a PyTorch layer.

Liang, Lin, Koltun, "Differentiable Cloth Simulation for Inverse Problems" (NeurIPS 2019), with
exact gradients through the implicit solve (and, in later modules, through collisions).
"""

from clothgrad.errors import SimulationError
from clothgrad.scene import Scene, load_scene, scene_names
from clothgrad.simulator import Simulator
from clothgrad.state import Params, State

__all__ = [
    "Params",
    "Scene",
    "SimulationError",
    "Simulator",
    "State",
    "load_scene",
    "scene_names",
]

__version__ = "0.1.0"
