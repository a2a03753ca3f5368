"""clothgrad: differentiable cloth simulation as a PyTorch layer.

Liang, Lin, Koltun, "Differentiable Cloth Simulation for Inverse Problems" (NeurIPS 2019), with
exact gradients through the implicit solve and through collision handling (repulsion, friction,
impact-zone QPs with their contact geometry).

The public names load on first use (PEP 562), so ``import clothgrad`` and the command line
start without importing PyTorch and Warp until something needs them.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from clothgrad.errors import SimulationError
    from clothgrad.gradients import GradientReport, gradcheck
    from clothgrad.response.impact_zones import CollisionFallbackWarning, CollisionResolutionError
    from clothgrad.scene import Scene, load_scene, scene_names
    from clothgrad.simulator import Simulator
    from clothgrad.state import Params, State

_SOURCES = {
    "CollisionFallbackWarning": "clothgrad.response.impact_zones",
    "CollisionResolutionError": "clothgrad.response.impact_zones",
    "GradientReport": "clothgrad.gradients",
    "Params": "clothgrad.state",
    "Scene": "clothgrad.scene",
    "SimulationError": "clothgrad.errors",
    "Simulator": "clothgrad.simulator",
    "State": "clothgrad.state",
    "gradcheck": "clothgrad.gradients",
    "load_scene": "clothgrad.scene",
    "scene_names": "clothgrad.scene",
}

__all__ = sorted(_SOURCES)

__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name in _SOURCES:
        value = getattr(importlib.import_module(_SOURCES[name]), name)
    elif not name.startswith("_") and importlib.util.find_spec(f"clothgrad.{name}") is not None:
        value = importlib.import_module(f"clothgrad.{name}")  # a subpackage: clothgrad.collision, ...
    else:
        raise AttributeError(f"module 'clothgrad' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
