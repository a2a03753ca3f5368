"""Warp initialisation without its CUDA-driver warning on machines that have no CUDA driver.

``wp.init()`` prints "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver" from
native code (a plain ``fprintf`` to stderr that no Warp setting silences, Warp 1.20) on every
machine without the driver, i.e. on every CPU-only ``import`` of the simulator. Where the
driver library cannot be loaded, that one line is filtered out of what ``wp.init()`` writes to
the stderr file descriptor; everything else it writes is passed on. With a driver present,
``wp.init()`` runs untouched.
"""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile

import warp as wp

_NO_DRIVER_WARNING = "Could not find or load the NVIDIA CUDA driver"
_DRIVER_LIBRARIES = {"win32": ("nvcuda.dll",), "linux": ("libcuda.so", "libcuda.so.1")}


def init_warp() -> None:
    """``wp.init()``, quiet about a missing CUDA driver (module docstring)."""
    if _cuda_driver_loadable():
        wp.init()
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        lines = captured.read().decode("utf-8", errors="replace").splitlines(keepends=True)
    passed_on = "".join(line for line in lines if _NO_DRIVER_WARNING not in line)
    if passed_on:
        sys.stderr.write(passed_on)


def _cuda_driver_loadable() -> bool:
    """Whether the CUDA driver library loads (what Warp's own probe tries; False on macOS)."""
    for name in _DRIVER_LIBRARIES.get(sys.platform, ()):
        try:
            ctypes.CDLL(name)
        except OSError:
            continue
        return True
    return False
