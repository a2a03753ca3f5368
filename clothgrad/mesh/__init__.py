"""Triangle meshes on the host (NumPy): the container, file I/O, grids, topology, validation."""

from clothgrad.mesh.box import box_mesh
from clothgrad.mesh.grid import grid_mesh
from clothgrad.mesh.io import read_mesh, write_mesh
from clothgrad.mesh.obj import read_obj, write_obj
from clothgrad.mesh.ply import read_ply, write_ply
from clothgrad.mesh.topology import MeshTopology, build_topology, mesh_edges, validate_mesh
from clothgrad.mesh.trimesh import TriMesh

__all__ = [
    "MeshTopology",
    "TriMesh",
    "box_mesh",
    "build_topology",
    "grid_mesh",
    "mesh_edges",
    "read_mesh",
    "read_obj",
    "read_ply",
    "validate_mesh",
    "write_mesh",
    "write_obj",
    "write_ply",
]
