"""The Warp runtime: initialisation without its CUDA-driver warning on machines that have no
CUDA driver, and CPU launches split over threads (``run_in_chunks``).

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
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch
import warp as wp

T = TypeVar("T")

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


_MIN_CHUNK = 2048
"""Fewest items per chunk of a split CPU launch (below it, a thread's dispatch costs more than it saves)."""
_POOLS: dict[int, ThreadPoolExecutor] = {}
_LAUNCHED: set[object] = set()


def run_in_chunks(count: int, run: Callable[[int, int], T], *, kernel: object, device: torch.device) -> list[T]:
    """``run(start, stop)`` on contiguous chunks of ``range(count)``, in chunk order.

    On the CPU the chunks run concurrently in ``torch.get_num_threads()`` threads (Warp releases
    the GIL inside a kernel, so the launches of the chunks overlap), as many as give every chunk
    ``_MIN_CHUNK`` items; elsewhere, and on a kernel's first launch (which compiles and loads its
    module, once, in one thread), as one chunk. ``run`` must write only its own chunk's outputs.

    Args:
        count: Items (kernel threads) in all.
        run: Launches the kernel on items ``start … stop − 1``.
        kernel: The kernel ``run`` launches (its first launch runs alone).
        device: The device of the launch.
    """
    threads = min(torch.get_num_threads(), count // _MIN_CHUNK) if device.type == "cpu" else 1
    if threads <= 1 or kernel not in _LAUNCHED:
        result = [run(0, count)]
        _LAUNCHED.add(kernel)
        return result
    pool = _POOLS.get(threads)
    if pool is None:
        pool = _POOLS[threads] = ThreadPoolExecutor(max_workers=threads - 1, thread_name_prefix="clothgrad-launch")
    bounds = [count * k // threads for k in range(threads + 1)]
    others = [pool.submit(run, bounds[k], bounds[k + 1]) for k in range(1, threads)]
    first = run(bounds[0], bounds[1])
    return [first, *(future.result() for future in others)]
