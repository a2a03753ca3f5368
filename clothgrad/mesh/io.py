"""Mesh files by suffix: ``.obj`` (ARCSim dialect or plain OBJ) and ``.ply``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from clothgrad.mesh.obj import read_obj, write_obj
from clothgrad.mesh.ply import read_ply, write_ply
from clothgrad.mesh.trimesh import TriMesh

_SUFFIXES = (".obj", ".ply")


def read_mesh(path: str | os.PathLike) -> TriMesh:
    """Reads an ``.obj`` (:func:`read_obj`) or ``.ply`` (:func:`read_ply`) file.

    Args:
        path: The mesh file; the suffix (case-insensitive) picks the format.

    Returns:
        The mesh.

    Raises:
        ValueError: For another suffix, or what the format's reader raises.
    """
    suffix = _suffix(path)
    return read_obj(path) if suffix == ".obj" else read_ply(path)


def write_mesh(
    path: str | os.PathLike, mesh: TriMesh, *, positions: np.ndarray | None = None
) -> None:
    """Writes ``mesh`` as ``.obj`` (:func:`write_obj`) or ``.ply`` (:func:`write_ply`).

    PLY keeps only positions and faces (no material coordinates or velocities).

    Args:
        path: The file to write; the suffix (case-insensitive) picks the format.
        mesh: The mesh.
        positions: Node positions [m], float [V, 3], written instead of ``mesh.vertices``.

    Raises:
        ValueError: For another suffix, or what the format's writer raises.
    """
    if _suffix(path) == ".obj":
        write_obj(path, mesh, positions=positions)
    else:
        write_ply(path, mesh.vertices if positions is None else positions, mesh.faces)


def _suffix(path: str | os.PathLike) -> str:
    """The lower-case suffix of ``path``, if it is a supported one."""
    suffix = Path(path).suffix.lower()
    if suffix not in _SUFFIXES:
        raise ValueError(f"{path}: unsupported mesh suffix {suffix!r}; expected one of {_SUFFIXES}")
    return suffix
