"""Cloth materials: the measured fabrics as package data, and the file loader.

``clothgrad.materials.lookup`` holds the differentiable table lookups.
"""

from clothgrad.materials.library import FABRICS, RawMaterial, load_material, material_names

__all__ = ["FABRICS", "RawMaterial", "load_material", "material_names"]
